"""A bounded, thread-safe stream of what a training run does, step by step and episode by episode.

The training thread pushes records; consumers in other threads read them with a cursor. Each
stream is a ring buffer, so memory is O(1) over a run and a consumer that falls behind skips what
was overwritten; the lock is held only to append one record or copy out a slice.
:class:`EpisodeAccumulator` turns one episode's steps into an :class:`EpisodeRecord`.

Example:
    >>> tel = Telemetry(step_capacity=4)
    >>> for i in range(6):
    ...     tel.push_step(StepRecord.empty(step=i + 1, n=2, k=2, m=1))
    >>> cursor, recs = tel.read_steps(0)
    >>> cursor, [r.step for r in recs]          # the first two were overwritten
    (6, [3, 4, 5, 6])
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from itertools import islice
from typing import Any

import numpy as np

from sacclf_core.safety.report import StepReport
from sacclf_core.validation import check_int


@dataclass(frozen=True)
class StepRecord:
    """One environment step as the filter and the plant saw it.

    Attributes:
        step: global environment step count after this step (1-based).
        episode: index of the episode the step belongs to (0-based).
        t: time within the episode after the step, s.
        x: (n,) plant state after the step, physical units.
        e: (k,) error state after the step.
        V: V(e) at the start of the step.
        eta: the CLF decay rate eta(t) the step used, 1/s.
        k_eta: the adaptation gain at the step.
        u_rl: (m,) command the policy proposed, physical units.
        u: (m,) command applied to the plant, physical units.
        slack: CLF slack of the applied command (0 when Vdot_pred <= -eta V held).
        intervened: the filter changed the command because of the CLF constraint.
        violated: the measured V broke the discrete decay rate (docs/ARCHITECTURE.md, decision 7).
        reward: the step's reward (minus its integrated cost).
        V_next: V(e) measured after the step.
        v_next_pred: V at the filter's prediction of the next state (the corrected one with the
            learned model; NaN for the continuous condition's nominal model).
        v_next_nominal: V at the nominal model's prediction.
        margin: the condition's tightening, sqrt(V) units.
        model: the model the condition used (``"nominal"``, ``"learned"``, ``"bound"``).
        correction: the size of the learned correction at the applied command, sqrt(V) units.
    """

    step: int
    episode: int
    t: float
    x: np.ndarray
    e: np.ndarray
    V: float
    eta: float
    k_eta: float
    u_rl: np.ndarray
    u: np.ndarray
    slack: float
    intervened: bool
    violated: bool
    reward: float = 0.0
    V_next: float = float("nan")
    v_next_pred: float = float("nan")
    v_next_nominal: float = float("nan")
    margin: float = 0.0
    model: str = "nominal"
    correction: float = 0.0

    @classmethod
    def empty(cls, *, step: int, n: int, k: int, m: int) -> StepRecord:
        """A record of zeros with the given sizes (for tests and placeholders)."""
        return cls(step=step, episode=0, t=0.0, x=np.zeros(n), e=np.zeros(k), V=0.0, eta=0.0, k_eta=0.0,
                   u_rl=np.zeros(m), u=np.zeros(m), slack=0.0, intervened=False, violated=False)

    @classmethod
    def of(cls, report: StepReport, info: dict[str, Any], *, step: int, episode: int, reward: float) -> StepRecord:
        """The record of one step from its filter report and the plant's ``info`` (``t``, ``x``, ``e``)."""
        return cls(
            step=step, episode=episode, t=float(info["t"]), x=info["x"], e=info["e"], V=float(report.V),
            eta=float(report.eta), k_eta=float(report.k_eta), u_rl=np.asarray(report.u_rl), u=np.asarray(report.u),
            slack=float(report.slack), intervened=bool(report.intervened), violated=bool(report.violated),
            reward=reward, V_next=float(report.V_next), v_next_pred=float(report.v_next_pred),
            v_next_nominal=float(report.v_next_nominal), margin=float(report.margin), model=report.model,
            correction=float(report.correction),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (arrays as lists, non-finite floats as None)."""
        return {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class EpisodeRecord:
    """Metrics of one finished episode.

    Attributes:
        episode: index of the episode (0-based).
        step: global environment step count at its end.
        cost_J: the paper's state cost, sum over steps of the integral of r_e(x) dt.
        return_: sum of rewards (minus the integrated state and control cost).
        length: steps in the episode.
        violation_rate: fraction of steps whose measured V broke the decay rate.
        slack_sum: sum of the CLF slack over the episode.
        slack_rate: fraction of steps that needed slack (the CLF condition failed at the command).
        intervention_rate: fraction of steps where the filter's CLF constraint was active.
        smoothness: mean over steps and inputs of |u_t - u_{t-1}|, physical units.
        total_variation: sum over steps and inputs of |u_t - u_{t-1}|, physical units.
        eta_min, eta_max: range of eta(t) over the episode, 1/s.
        solve_time_mean: mean QP wall time per step, s (0 without a filter).
        terminated: the episode ended because the state diverged.
        final_V: V(e) at the last state.
    """

    episode: int
    step: int
    cost_J: float
    return_: float
    length: int
    violation_rate: float
    slack_sum: float
    intervention_rate: float
    smoothness: float
    total_variation: float
    eta_min: float
    eta_max: float
    solve_time_mean: float
    slack_rate: float = 0.0
    terminated: bool = False
    final_V: float = float("nan")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (non-finite floats as None)."""
        return {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def fields(cls) -> list[str]:
        """Column names, in order (the header of ``episodes.csv``)."""
        return [f.name for f in dataclasses.fields(cls)]


class EpisodeAccumulator:
    """Collect the per-step quantities of one episode and summarise them as an :class:`EpisodeRecord`.

    Memory is O(1): only running sums and extremes are kept.
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Forget the episode collected so far."""
        self.length = 0
        self.cost_J = 0.0
        self.return_ = 0.0
        self.violations = 0
        self.slack_sum = 0.0
        self.slack_steps = 0
        self.interventions = 0
        self.du_sum = 0.0
        self.du_count = 0
        self.eta_min = math.inf
        self.eta_max = -math.inf
        self.solve_time = 0.0
        self.final_V = math.nan
        self._u_prev: np.ndarray | None = None

    def add(
        self,
        *,
        state_cost: float,
        reward: float,
        u: np.ndarray,
        slack: float,
        intervened: bool,
        violated: bool,
        eta: float,
        solve_time: float,
        V_next: float = math.nan,
    ) -> None:
        """Add one step (``u`` in physical units, (m,))."""
        self.length += 1
        self.cost_J += float(state_cost)
        self.return_ += float(reward)
        self.violations += bool(violated)
        self.slack_sum += float(slack)
        self.slack_steps += bool(slack > 0.0)
        self.interventions += bool(intervened)
        u = np.asarray(u, dtype=np.float64)
        if self._u_prev is not None:
            self.du_sum += float(np.abs(u - self._u_prev).sum())
            self.du_count += u.size
        self._u_prev = u.copy()
        self.eta_min = min(self.eta_min, float(eta))
        self.eta_max = max(self.eta_max, float(eta))
        self.solve_time += float(solve_time)
        self.final_V = float(V_next)

    def state_dict(self) -> dict[str, Any]:
        """The episode collected so far, JSON-ready (non-finite floats as None), for checkpoints."""
        d = {k: v for k, v in self.__dict__.items() if k != "_u_prev"}
        d["_u_prev"] = None if self._u_prev is None else self._u_prev.tolist()
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()} | {
            "eta_min": self.eta_min if math.isfinite(self.eta_min) else None,
            "eta_max": self.eta_max if math.isfinite(self.eta_max) else None,
        }

    def load_state_dict(self, d: dict[str, Any] | None) -> None:
        """Continue the episode :meth:`state_dict` saved (None or empty: keep the current one)."""
        if not d:
            return
        out = dict(d)
        out["_u_prev"] = None if d.get("_u_prev") is None else np.asarray(d["_u_prev"], dtype=np.float64)
        out["eta_min"] = math.inf if d.get("eta_min") is None else d["eta_min"]
        out["eta_max"] = -math.inf if d.get("eta_max") is None else d["eta_max"]
        out["final_V"] = math.nan if d.get("final_V") is None else d["final_V"]
        self.__dict__.update(out)

    def add_report(self, report: StepReport, *, state_cost: float, reward: float) -> None:
        """Add one step from its filter report (``info["filter"]``)."""
        self.add(state_cost=state_cost, reward=reward, u=report.u, slack=report.slack, intervened=report.intervened,
                 violated=report.violated, eta=report.eta, solve_time=report.solve_time, V_next=report.V_next)

    def finish(self, *, episode: int, step: int, terminated: bool = False) -> EpisodeRecord:
        """The record of the episode so far; call :meth:`reset` before the next one."""
        n = max(self.length, 1)
        return EpisodeRecord(
            episode=episode,
            step=step,
            cost_J=self.cost_J,
            return_=self.return_,
            length=self.length,
            violation_rate=self.violations / n,
            slack_sum=self.slack_sum,
            intervention_rate=self.interventions / n,
            smoothness=self.du_sum / self.du_count if self.du_count else 0.0,
            total_variation=self.du_sum,
            eta_min=self.eta_min if self.length else math.nan,
            eta_max=self.eta_max if self.length else math.nan,
            solve_time_mean=self.solve_time / n,
            slack_rate=self.slack_steps / n,
            terminated=bool(terminated),
            final_V=self.final_V,
        )


class _Ring:
    """A ring buffer with a monotonic sequence number per record."""

    def __init__(self, capacity: int) -> None:
        self.buf: deque[Any] = deque(maxlen=capacity)
        self.total = 0

    def push(self, item: Any) -> None:
        self.buf.append(item)
        self.total += 1

    def read(self, cursor: int, limit: int | None) -> tuple[int, list[Any]]:
        first = self.total - len(self.buf)
        start = max(int(cursor), first)
        if start >= self.total:
            return self.total, []
        want = self.total - start
        if limit is not None and want > limit:
            items = list(islice(self.buf, start - first, start - first + limit))
        else:  # the common case, a reader keeping up: walk only the new tail
            items = list(islice(reversed(self.buf), want))
            items.reverse()
        return start + len(items), items


class Telemetry:
    """Bounded, thread-safe stream of :class:`StepRecord` and :class:`EpisodeRecord`.

    Args:
        step_capacity: step records kept (older ones are overwritten). [1, 10_000_000].
        episode_capacity: episode records kept. [1, 10_000_000].
        decimate: the producer keeps every n-th step (see :meth:`wants`). [1, 1_000_000].

    A cursor is the count of records pushed so far that the consumer has seen; start at 0.
    """

    def __init__(self, step_capacity: int = 20_000, episode_capacity: int = 10_000, decimate: int = 1) -> None:
        self.step_capacity = check_int("step_capacity", step_capacity, low=1, high=10_000_000)
        self.episode_capacity = check_int("episode_capacity", episode_capacity, low=1, high=10_000_000)
        self.decimate = check_int("decimate", decimate, low=1, high=1_000_000)
        self._lock = threading.Lock()
        self._steps = _Ring(self.step_capacity)
        self._episodes = _Ring(self.episode_capacity)
        self._latest: StepRecord | None = None

    # ------------------------------------------------------------------ producer
    def wants(self, step: int) -> bool:
        """Whether the producer should build and push the record of global step ``step``."""
        return step % self.decimate == 0

    def push_step(self, record: StepRecord) -> None:
        """Append a step record (the training thread calls this)."""
        with self._lock:
            self._steps.push(record)
            self._latest = record

    def push_episode(self, record: EpisodeRecord) -> None:
        """Append an episode record."""
        with self._lock:
            self._episodes.push(record)

    def extend_episodes(self, records: Iterable[EpisodeRecord]) -> None:
        """Append several episode records (e.g. the history of a resumed run)."""
        with self._lock:
            for r in records:
                self._episodes.push(r)

    # ------------------------------------------------------------------ consumers
    def read_steps(self, cursor: int = 0, limit: int | None = None) -> tuple[int, list[StepRecord]]:
        """Step records pushed since ``cursor`` that are still held; returns (new_cursor, records)."""
        with self._lock:
            return self._steps.read(cursor, limit)

    def read_episodes(self, cursor: int = 0, limit: int | None = None) -> tuple[int, list[EpisodeRecord]]:
        """Episode records pushed since ``cursor`` that are still held; returns (new_cursor, records)."""
        with self._lock:
            return self._episodes.read(cursor, limit)

    def latest_step(self) -> StepRecord | None:
        """The most recent step record, or ``None`` before the first."""
        with self._lock:
            return self._latest

    @property
    def steps_pushed(self) -> int:
        """Step records pushed so far (including overwritten ones)."""
        with self._lock:
            return self._steps.total

    @property
    def episodes_pushed(self) -> int:
        """Episode records pushed so far (including overwritten ones)."""
        with self._lock:
            return self._episodes.total

    def __len__(self) -> int:
        with self._lock:
            return len(self._steps.buf)


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return [_jsonable(float(a)) for a in v.ravel()]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


__all__ = ["EpisodeAccumulator", "EpisodeRecord", "StepRecord", "Telemetry"]
