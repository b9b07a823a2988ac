"""Live uPlot charts of the running training, and the buffers they are drawn from.

:class:`EpisodeTrace` accumulates the per-step records of the current episode (it starts over
when the episode changes); :class:`EpisodeHistory` keeps the per-episode metrics of the run.
:class:`LivePlots` owns five charts and pushes new data by assigning ``handle.data``:

1. V(e) over the current episode with the eta-decay reference V0 exp(-int eta dt);
2. eta(t) with eta0;
3. commands per axis, proposed by the policy vs applied after the filter;
4. episode cost J over episodes;
5. filter activity in the current episode: QP intervened (0/1), CLF violated (0/1), slack.

A chart is only re-sent when its data changed since the previous push.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser
import viser.uplot as uplot

AXIS_COLORS = ("#d62728", "#2ca02c", "#1f77b4")  # x, y, z (satellite); the NCT input uses the first


class EpisodeTrace:
    """Per-step records of the episode being trained on now.

    Args:
        max_len: keep at most this many steps (oldest dropped); an episode is 200-400 steps.
    """

    def __init__(self, max_len: int = 5000) -> None:
        self.max_len = max_len
        self.clear()

    def clear(self) -> None:
        self.episode: int | None = None
        self._rows: deque[tuple[Any, ...]] = deque(maxlen=self.max_len)
        self.version = 0

    def extend(self, records: list[Any]) -> None:
        """Append step records (``StepRecord``); a record of a new episode clears the trace first."""
        for r in records:
            if r.episode != self.episode:
                self._rows.clear()
                self.episode = r.episode
            self._rows.append((r.t, r.V, r.eta, r.k_eta, np.asarray(r.u_rl, dtype=np.float64),
                               np.asarray(r.u, dtype=np.float64), r.slack, r.intervened, r.violated,
                               np.asarray(r.x, dtype=np.float64)))
        if records:
            self.version += 1

    def __len__(self) -> int:
        return len(self._rows)

    def arrays(self) -> dict[str, np.ndarray]:
        """Columns as arrays: t (T,), V, eta, k_eta, u_rl (T, m), u (T, m), slack, intervened, violated, x (T, n)."""
        rows = list(self._rows)
        if not rows:
            return {}
        cols = list(zip(*rows, strict=True))
        names = ("t", "V", "eta", "k_eta", "u_rl", "u", "slack", "intervened", "violated", "x")
        return {name: np.asarray(col, dtype=np.float64) for name, col in zip(names, cols, strict=True)}

    @property
    def latest_x(self) -> np.ndarray | None:
        return None if not self._rows else self._rows[-1][9]


def decay_reference(t: np.ndarray, V: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """The CLF bound V0 exp(-int_0^t eta ds) along an episode.

    Args:
        t: (T,) times in s (the first is the episode's first recorded step).
        V: (T,) V(e) at those times; V0 = V[0].
        eta: (T,) eta(t) in 1/s, held over each step (left rectangle rule).

    Returns:
        (T,) the reference.
    """
    if len(t) == 0:
        return np.zeros(0)
    dt = np.diff(t, prepend=t[0])
    integral = np.cumsum(np.concatenate([[0.0], eta[:-1]]) * dt)
    return V[0] * np.exp(-integral)


@dataclass
class EpisodeHistory:
    """Per-episode metrics of the run, bounded (older episodes are thinned by 2 when full)."""

    max_len: int = 2000
    episode: list[float] = field(default_factory=list)
    cost: list[float] = field(default_factory=list)
    violation_rate: list[float] = field(default_factory=list)
    intervention_rate: list[float] = field(default_factory=list)
    version: int = 0

    def extend(self, records: list[Any]) -> None:
        for r in records:
            self.episode.append(float(getattr(r, "episode", len(self.episode))))
            self.cost.append(_finite(getattr(r, "cost_J", math.nan)))
            self.violation_rate.append(_finite(getattr(r, "violation_rate", math.nan)))
            self.intervention_rate.append(_finite(getattr(r, "intervention_rate", math.nan)))
        if len(self.episode) > self.max_len:
            for name in ("episode", "cost", "violation_rate", "intervention_rate"):
                values = getattr(self, name)
                setattr(self, name, values[:-self.max_len // 2:2] + values[-self.max_len // 2:])
        if records:
            self.version += 1

    def clear(self) -> None:
        self.episode, self.cost, self.violation_rate, self.intervention_rate = [], [], [], []
        self.version += 1


def _finite(v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f if math.isfinite(f) else math.nan


def _axis(label: str, **extra: Any) -> uplot.Axis:
    return {"label": label, **extra}  # type: ignore[return-value]


def _series(label: str, stroke: str, *, width: float = 1.5, dash: list[int] | None = None,
            scale: str | None = None) -> uplot.Series:
    s: dict[str, Any] = {"label": label, "stroke": stroke, "width": width, "points": {"show": False}}
    if dash:
        s["dash"] = dash
    if scale:
        s["scale"] = scale
    return s  # type: ignore[return-value]


class LivePlots:
    """The five charts; :meth:`configure` (re)builds them for an environment.

    Args:
        server: the viser server; charts are added in the current GUI container.
    """

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self.handles: dict[str, Any] = {}
        self._sent: dict[str, int] = {}
        self._m = 0
        self._u_unit = ""

    def configure(self, m: int, u_unit: str, container: Any) -> None:
        """Build the charts for an input dimension ``m`` with command unit ``u_unit``, in ``container``."""
        for h in self.handles.values():
            h.remove()
        self.handles, self._sent = {}, {}
        self._m, self._u_unit = m, u_unit
        gui = self.server.gui
        empty2 = (np.zeros(1), np.full(1, np.nan))
        common = {"height": 130}
        x_t = {"x": {"time": False}}
        with container:
            self.handles["V"] = gui.add_uplot(
                (np.zeros(1), np.ones(1), np.ones(1)),
                (_series("t [s]", "#000"), _series("V(e)", "#1f77b4", width=2),
                 _series("V0·exp(−∫η dt) bound", "#ff7f0e", dash=[6, 4])),
                title="CLF value V(e) this episode",
                scales=x_t,
                axes=(_axis("time in episode [s]"), _axis("V(e)")), **common,
            )
            self.handles["eta"] = gui.add_uplot(
                (np.zeros(1), np.full(1, np.nan), np.full(1, np.nan)),
                (_series("t [s]", "#000"), _series("η(t)", "#9467bd", width=2),
                 _series("η0 (slider)", "#7f7f7f", dash=[4, 4])),
                title="Constraint rate η(t) this episode",
                scales=x_t, axes=(_axis("time in episode [s]"), _axis("η [1/s]")), **common,
            )
            series = [_series("t [s]", "#000")]
            names = ("x", "y", "z") if m == 3 else tuple(str(i + 1) for i in range(m))
            for i in range(m):
                c = AXIS_COLORS[i % len(AXIS_COLORS)]
                series.append(_series(f"u_{names[i]} proposed", c, width=1, dash=[3, 3]))
                series.append(_series(f"u_{names[i]} applied", c, width=2))
            self.handles["u"] = gui.add_uplot(
                tuple([np.zeros(1)] + [np.full(1, np.nan)] * (2 * m)), tuple(series),
                title="Commands: proposed by SAC (dashed) vs applied after the filter (solid)",
                scales=x_t, axes=(_axis("time in episode [s]"), _axis(f"u [{u_unit}]")), **common,
            )
            self.handles["cost"] = gui.add_uplot(
                (*empty2, np.full(1, np.nan)),
                (_series("episode", "#000"), _series("cost J", "#8c564b", width=2),
                 _series("CLF violation rate", "#e377c2", scale="rate")),
                title="Episode cost J over episodes (lower is better)",
                scales={**x_t, "rate": {"range": (0.0, 1.0)}},
                axes=(_axis("episode"), _axis("cost J"),
                      _axis("viol. rate", side=1, scale="rate", grid={"show": False}, size=40)), **common,
            )
            self.handles["filter"] = gui.add_uplot(
                (np.zeros(1), np.full(1, np.nan), np.full(1, np.nan), np.full(1, np.nan)),
                (_series("t [s]", "#000"), _series("QP intervened (1 = yes)", "#17becf", width=1.5),
                 _series("CLF violated (1 = yes)", "#d62728", width=1),
                 _series("slack ε", "#bcbd22", width=2, scale="slack")),
                title="Safety filter activity this episode",
                scales={**x_t, "y": {"range": (-0.05, 1.05)}},
                axes=(_axis("time in episode [s]"), _axis("0 / 1"),
                      _axis("slack", side=1, scale="slack", grid={"show": False}, size=40)), **common,
            )

    def update(self, trace: EpisodeTrace, history: EpisodeHistory) -> None:
        """Push the data that changed since the last call (call inside ``server.atomic()``)."""
        if self.handles and self._sent.get("trace") != trace.version and len(trace) > 0:
            self._sent["trace"] = trace.version
            a = {k: v.astype(np.float32) for k, v in trace.arrays().items()}  # half the bytes on the wire
            t = a["t"]
            self.handles["V"].data = (t, a["V"], decay_reference(t, a["V"], a["eta"]))
            eta0 = a["eta"] / (1.0 + a["k_eta"])  # eta = eta0 (1 + k_eta): the eta0 each step used
            self.handles["eta"].data = (t, a["eta"], eta0)
            cols: list[np.ndarray] = [t]
            nan = np.full_like(t, np.nan)
            for i in range(self._m):  # a trace of another system (just after a switch) gives NaN columns
                cols.append(a["u_rl"][:, i] if i < a["u_rl"].shape[1] else nan)
                cols.append(a["u"][:, i] if i < a["u"].shape[1] else nan)
            self.handles["u"].data = tuple(cols)
            self.handles["filter"].data = (t, a["intervened"], a["violated"], a["slack"])
        if self.handles and self._sent.get("history") != history.version and history.episode:
            self._sent["history"] = history.version
            self.handles["cost"].data = (np.asarray(history.episode, dtype=np.float32),
                                         np.asarray(history.cost, dtype=np.float32),
                                         np.asarray(history.violation_rate, dtype=np.float32))
