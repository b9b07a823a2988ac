"""What the dashboard adds to a run: the learning curve, its reference lines, chart markers and the
ghost.

:class:`RunFiles` follows a run directory's ``evaluations.jsonl`` and ``events.jsonl``;
:func:`reference_costs` computes the reference lines once per run (saturated LQR, the filter alone,
NCT's optimum J*); :class:`Ghost` flies the plant with saturated LQR beside the training one;
:func:`nice_axis` picks y-axis ticks on the server. The curve is the state cost J on the satellite
and the total cost J_total on every other system (NCT: J_total / J* is the studies' optimality gap),
named and defined as everywhere else (:mod:`sacclf_core.costs`), on the shared start states.
More: docs/design-notes.md#app.learning.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: the metric the learning curve draws, per environment (see the module docstring).
METRIC_LABEL = {"satellite": "state cost J = ∫ (|q_v|² + |ω|²) dt", "nct": "J_total = ∫ (x'x + u²) dt"}


def metric_label(env: str) -> str:
    """The learning curve's y label for ``env``: any system but the satellite draws the total cost
    J_total (state + control; :mod:`sacclf_core.costs`)."""
    return METRIC_LABEL.get(env, "J_total = ∫ (r_e(x) + u'Ru) dt")


def metric_name(env: str) -> str:
    """The short name of the learning curve's metric: ``J`` (state cost) or ``J_total``."""
    return "J" if env == "satellite" else "J_total"


def curve_metric(env: str, record: Any) -> float:
    """The learning-curve value of an evaluation (dict) or an episode record (``EpisodeRecord``):
    its state cost J on the satellite, its total cost J_total (-return) elsewhere."""
    from sacclf_core.costs import total_cost

    get = record.get if isinstance(record, dict) else lambda k, d=None: getattr(record, k, d)
    if env != "satellite":
        return total_cost({k: get(k) for k in ("J_total", "return_")})
    try:
        v = float(get("cost_J"))
    except (TypeError, ValueError):
        return math.nan
    return v if math.isfinite(v) else math.nan


def eval_seed(config: Any) -> int:
    """Seed of the start states of the runner's evaluations (episode i: ``seed + i``): the shared ones."""
    from sacclf_core.training.evaluate import SHARED_EVAL_SEED

    return int(SHARED_EVAL_SEED)


# --------------------------------------------------------------------------------- run files
class _Tail:
    """Complete JSON lines appended to a file since the last read."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._offset = 0
        self._partial = b""

    def read(self) -> list[dict[str, Any]]:
        try:
            size = self.path.stat().st_size
        except OSError:
            return []
        if size < self._offset:  # truncated (a resumed run rewinds its files)
            self._offset, self._partial = 0, b""
        if size == self._offset:
            return []
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            chunk = f.read(size - self._offset)
        self._offset += len(chunk)
        lines = (self._partial + chunk).split(b"\n")
        self._partial = lines.pop()
        out = []
        for line in lines:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return out


@dataclass
class Marker:
    """A labelled vertical marker: a parameter change or a kick, at a training step."""

    step: int
    kind: str  # "param" or "kick"
    label: str
    episode: int | None = None
    t: float | None = None


def marker_of_event(event: dict[str, Any]) -> Marker | None:
    """The chart marker of an ``events.jsonl`` record, or ``None`` for events not marked."""
    kind = event.get("event")
    step = int(event.get("step", 0))
    if kind == "set_filter_params":
        changed = event.get("changed") or {}
        if not changed:
            return None
        parts = [f"{k} {_short(v[1])}" for k, v in changed.items()]
        return Marker(step, "param", ", ".join(parts))
    if kind == "kick":
        return Marker(step, "kick", f"kick {_short(event.get('size'))}", episode=event.get("episode"),
                      t=event.get("t"))
    return None


def _short(v: Any) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, (int, float)):
        return f"{v:.3g}"
    return str(v)


@dataclass
class RunFiles:
    """The learning curve and markers of one run directory, read incrementally."""

    run_dir: Path
    env: str
    eval_steps: list[float] = field(default_factory=list)
    eval_values: list[float] = field(default_factory=list)
    markers: list[Marker] = field(default_factory=list)
    kicks: list[dict[str, Any]] = field(default_factory=list)
    eval_cpu_seconds: float = 0.0
    eval_seconds: float = 0.0
    #: episodes of the latest evaluation (from the shared start states), None before the first
    eval_episodes: int | None = None
    version: int = 0

    def __post_init__(self) -> None:
        self.run_dir = Path(self.run_dir)
        self._evals = _Tail(self.run_dir / "evaluations.jsonl")
        self._events = _Tail(self.run_dir / "events.jsonl")

    def poll(self, *, events: bool = True) -> bool:
        """Read what was appended; True if anything new arrived."""
        changed = False
        for rec in self._evals.read():
            if "step" not in rec:
                continue
            self.eval_steps.append(float(rec["step"]))
            self.eval_values.append(curve_metric(self.env, rec))
            self.eval_cpu_seconds += float(rec.get("eval_cpu_seconds") or 0.0)
            self.eval_episodes = int(rec["episodes"]) if rec.get("episodes") else self.eval_episodes
            self.eval_seconds += float(rec.get("eval_seconds") or 0.0)
            changed = True
        if events:
            for ev in self._events.read():
                if ev.get("event") == "kick":
                    self.kicks.append(ev)
                m = marker_of_event(ev)
                if m is not None:
                    self.markers.append(m)
                    changed = True
        if changed:
            self.version += 1
        return changed

    def certificate(self) -> dict[str, Any] | None:
        """The run's ``certificate.json`` (:mod:`sacclf_core.certify`, written at a SAC-CLF run's
        start), if the run wrote one with a finite level ``c_star``."""
        try:
            cert = json.loads((self.run_dir / "certificate.json").read_text())
            level = float(cert["c_star"])
        except (OSError, json.JSONDecodeError, TypeError, ValueError, KeyError):
            return None
        return cert if isinstance(cert, dict) and math.isfinite(level) else None

    def certified_level(self) -> float | None:
        """The certified level c* of the run's ``certificate.json``, if the run wrote one."""
        cert = self.certificate()
        return None if cert is None else float(cert["c_star"])

    def references(self) -> dict[str, Any] | None:
        """The run's ``references.json`` (written by :func:`write_references`), if any."""
        try:
            return json.loads((self.run_dir / "references.json").read_text())
        except (OSError, json.JSONDecodeError):
            return None


def learning_rows(env: str, values: list[float], files: RunFiles, refs: dict[str, Any] | None,
                  below: tuple[int, float] | None) -> list[tuple[str, str]]:
    """The status panel's rows about the learning curve: the evaluations (how many, of how many
    episodes each, the last value, their time), the reference lines and when the curve first fell
    below the filter-alone line; every number in the curve's metric (J or J_total), named."""
    name = metric_name(env)
    n = len(values)
    each = f" of {files.eval_episodes} episodes" if files.eval_episodes else ""
    rows = [("evaluations", "none yet" if n == 0 else f"{n}{each}, last {name} {values[-1]:.3g}"
             + (f" ({files.eval_seconds:.1f} s in all)" if files.eval_seconds else ""))]
    if refs:
        text = f"{name}: LQR {refs['lqr']:.3g}, filter alone {refs['filter_alone']:.3g}"
        if refs.get("J_star") is not None:
            text += f", J* {refs['J_star']:.3g}"
        rows.append(("references", text + (f" ({refs['episodes']} episodes)" if refs.get("episodes") else "")))
    rows.append(("below filter alone", "not yet" if below is None else f"step {below[0]:,}, {below[1]:.0f} s in"))
    return rows


def certificate_row(cert: dict[str, Any] | None) -> tuple[str, str] | None:
    """The status panel's "certified region" row of a run's certificate: the level c*, the
    condition and eta0 it holds for, and the share of the start states inside (None: no certificate)."""
    if not cert:
        return None
    try:
        level, share, starts = float(cert["c_star"]), float(cert["share_inside"]), int(cert["starts"])
    except (KeyError, TypeError, ValueError):
        return None
    text = (f"V(e) ≤ c* = {level:.3g} ({cert.get('condition', '?')}, eta0 {cert.get('eta0', '?')}): "
            f"{share:.0%} of {starts} starts inside")
    if share < 1.0:
        text += " — the rest not certified (sacclf check searches further)"
    return ("certified region", text)


def run_env(run_dir: Path) -> str | None:
    """The system name in a run directory's ``config.json`` (``None`` if unreadable)."""
    try:
        return str(json.loads((Path(run_dir) / "config.json").read_text())["env"]["name"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError):
        return None


def list_runs(runs_dir: Path, exclude: Path | None = None) -> list[Path]:
    """Run directories under ``runs_dir`` with at least one evaluation, newest first."""
    root = Path(runs_dir)
    if not root.is_dir():
        return []
    found = []
    for d in root.iterdir():
        ev = d / "evaluations.jsonl"
        try:
            if d.is_dir() and ev.is_file() and ev.stat().st_size > 0 and (exclude is None or d.resolve() != exclude):
                found.append((ev.stat().st_mtime, d))
        except OSError:
            continue
    return [d for _, d in sorted(found, reverse=True)]


# ------------------------------------------------------------------------------- references
def reference_costs(config: Any, *, episodes: int | None = None) -> dict[str, Any]:
    """Reference costs on the periodic evaluations' start states, in the learning curve's metric.

    Returns:
        ``{"env", "episodes", "seed", "lqr", "filter_alone", "J_star"}``: mean over the start
        states of saturated LQR on the plant (no filter), the filter on a zero proposal, and for
        NCT the optimum V*(x0) of the total cost (``None`` on the satellite).
    """
    from sacclf_core.baselines import LQRController, ZeroController
    from sacclf_core.evaluation import state_feedback_controller, summarize
    from sacclf_core.training.build import build_clf, build_env, build_system
    from sacclf_core.training.evaluate import evaluate_controller

    n = int(episodes or config.eval_episodes)
    seed = eval_seed(config)
    system = build_system(config.env)
    clf = build_clf(system, config.clf)
    env_name = config.env.name

    def run(ctrl: Any, use_filter: bool) -> float:
        recs = evaluate_controller(state_feedback_controller(ctrl), system, clf, config.env, config.filter,
                                use_filter=use_filter, episodes=n, seed=seed)
        return curve_metric(env_name, summarize(recs))

    out: dict[str, Any] = {"env": env_name, "episodes": n, "seed": seed,
                           "lqr": run(LQRController(system, clf), False),
                           "filter_alone": run(ZeroController(system), True), "J_star": None}
    if env_name == "nct":
        from sacclf_core.systems.nct import NCT

        env = build_env(system, clf, config.env, config.filter, use_filter=False)
        starts = []
        for i in range(n):
            env.reset(seed=seed + i)
            starts.append(NCT.optimal_value(env.unwrapped.state))
        out["J_star"] = float(np.mean(starts))
    return out


def write_references(run_dir: Path, refs: dict[str, Any]) -> None:
    from sacclf_core.training.record import write_json_atomic

    write_json_atomic(Path(run_dir) / "references.json", refs)


# ------------------------------------------------------------------------------------ ghost
class Ghost:
    """The plant flown by saturated LQR from a given state, over the rest of an episode.

    Args:
        config: the run (system, bias, dt, horizon, CLF design).
    """

    def __init__(self, config: Any) -> None:
        from sacclf_core.baselines import LQRController
        from sacclf_core.envs import ControlEnv
        from sacclf_core.training.build import build_clf, build_system

        system = build_system(config.env)
        self.env = ControlEnv(system, dt=config.env.dt, horizon=10**9)
        self.ctrl = LQRController(system, build_clf(system, config.clf))
        self.dt = float(config.env.dt)
        self.horizon = int(config.env.horizon)
        self.name = config.env.name
        self.t = np.zeros(0)
        self.x = np.zeros((0, system.n))
        self.episode: int | None = None

    def fly(self, episode: int, t0: float, x0: np.ndarray) -> None:
        """Fly from ``x0`` at time ``t0`` to the episode's end."""
        self.episode = episode
        self.t, self.x = self._fly(t0, np.asarray(x0, dtype=np.float64))

    def _fly(self, t0: float, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        steps = max(round(self.horizon - t0 / self.dt), 0)
        self.env.reset(options={"x0": x0})
        xs = [self.env.state.copy()]
        for _ in range(steps):
            _, _, terminated, _, _ = self.env.step_physical(self.ctrl(self.env.state))
            xs.append(self.env.state.copy())
            if terminated:
                break
        return t0 + self.dt * np.arange(len(xs)), np.asarray(xs)

    def kick(self, t: float, delta: np.ndarray) -> None:
        """Apply the same jump the training plant got at time ``t`` and fly on from there."""
        if len(self.t) == 0:
            return
        i = int(np.searchsorted(self.t, t - 1e-9))
        i = min(i, len(self.t) - 1)
        x = self.env.system.kick_state(self.x[i], delta)  # the jump the runner made (kick_states entries)
        t_new, x_new = self._fly(float(self.t[i]), x)
        self.t = np.concatenate([self.t[:i], t_new])
        self.x = np.concatenate([self.x[:i], x_new])

    def at(self, t: float) -> np.ndarray | None:
        """The ghost's state at episode time ``t`` (held at its last state after the end)."""
        if len(self.t) == 0:
            return None
        i = int(np.clip(np.searchsorted(self.t, t - 1e-9), 0, len(self.t) - 1))
        return self.x[i]

    def until(self, t: float) -> np.ndarray:
        """The ghost's states up to episode time ``t``, (T, n)."""
        return self.x[: int(np.searchsorted(self.t, t + 1e-9))]


# -------------------------------------------------------------------------------- y-axis ticks
def nice_axis(values: Any, *, include_zero: bool = True, ticks: int = 5, unit: str = "") -> tuple[
        tuple[float, float], tuple[float, ...], tuple[str, ...]]:
    """A y range, tick positions and tick labels for ``values`` (NaNs ignored).

    Args:
        values: the data on the axis.
        include_zero: start the range at 0 when all values are positive (costs, V).
        ticks: about how many ticks.
        unit: appended to each label (``"1/s"``).

    Returns:
        ``((lo, hi), positions, labels)``; positions are multiples of 1, 2, 2.5 or 5 times a
        power of ten and cover the data.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    lo, hi = (float(v.min()), float(v.max())) if v.size else (0.0, 1.0)
    if include_zero:
        lo, hi = min(lo, 0.0), max(hi, 0.0)
    if hi - lo <= 1e-12 * max(abs(hi), abs(lo), 1e-300):
        pad = abs(hi) * 0.5 if hi != 0 else 1.0
        lo, hi = (lo - pad if not (include_zero and lo == 0.0) else lo), hi + pad
    raw = (hi - lo) / max(ticks - 1, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * mag >= raw * 0.999)
    first = math.floor(lo / step + 1e-9) * step
    last = math.ceil(hi / step - 1e-9) * step
    n = round((last - first) / step) + 1
    pos = tuple(float(round(first + i * step, 12)) for i in range(n))
    suffix = f" {unit}" if unit else ""
    labels = tuple(_tick_label(p, step) + suffix for p in pos)
    return (pos[0], pos[-1]), pos, labels


def _tick_label(p: float, step: float) -> str:
    if p == 0:
        return "0"
    if step < 1e-3 or abs(p) >= 1e5:
        return f"{p:.3g}"
    exp = math.floor(math.log10(step) + 1e-9)
    decimals = max(0, -exp) + (1 if round(step / 10.0 ** exp, 6) == 2.5 and exp <= 0 else 0)
    return f"{p:.{decimals}f}"


__all__ = ["METRIC_LABEL", "Ghost", "Marker", "RunFiles", "certificate_row", "curve_metric", "eval_seed",
           "learning_rows", "list_runs", "marker_of_event", "metric_label", "metric_name", "nice_axis",
           "reference_costs", "run_env", "write_references"]
