"""Live uPlot charts of the running training, and the buffers they are drawn from.

:class:`EpisodeTrace` accumulates the current episode's steps, :class:`EpisodeHistory` the run's
episode metrics, and :class:`LivePlots` owns the six charts (the learning curve, V(e), eta(t), the
commands, the episode cost, the filter's activity), with parameter changes and kicks as labelled
markers and y ticks chosen on the server; a chart is re-sent only when its data changed. Each
chart: docs/design-notes.md#app.plots.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser
import viser.uplot as uplot

from app.curve import curve_axis, for_log, learning_chart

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
                               np.asarray(r.x, dtype=np.float64), float(r.step), r.V_next,
                               getattr(r, "v_next_nominal", math.nan), getattr(r, "v_next_pred", math.nan),
                               getattr(r, "margin", 0.0), getattr(r, "correction", 0.0),
                               float(getattr(r, "model", "nominal") == "learned")))
        if records:
            self.version += 1

    def __len__(self) -> int:
        return len(self._rows)

    def arrays(self) -> dict[str, np.ndarray]:
        """Columns: t (T,), V, eta, k_eta, u_rl (T, m), u (T, m), slack, intervened, violated, x (T, n),
        step, and the filter model's: V_next, V at the nominal and at the filter's prediction, the
        margin, the correction's size, whether the learned model acted (1 / 0)."""
        rows = list(self._rows)
        if not rows:
            return {}
        cols = list(zip(*rows, strict=True))
        names = ("t", "V", "eta", "k_eta", "u_rl", "u", "slack", "intervened", "violated", "x", "step", "V_next",
                 "v_nominal", "v_model", "margin", "correction", "learned")
        return {name: np.asarray(col, dtype=np.float64) for name, col in zip(names, cols, strict=True)}

    @property
    def latest_x(self) -> np.ndarray | None:
        return None if not self._rows else self._rows[-1][9]

    @property
    def latest_t(self) -> float | None:
        return None if not self._rows else float(self._rows[-1][0])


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
    step: list[float] = field(default_factory=list)
    return_: list[float] = field(default_factory=list)
    version: int = 0

    NAMES = ("episode", "cost", "violation_rate", "intervention_rate", "step", "return_")

    def extend(self, records: list[Any]) -> None:
        for r in records:
            self.episode.append(float(getattr(r, "episode", len(self.episode))))
            self.cost.append(_finite(getattr(r, "cost_J", math.nan)))
            self.violation_rate.append(_finite(getattr(r, "violation_rate", math.nan)))
            self.intervention_rate.append(_finite(getattr(r, "intervention_rate", math.nan)))
            self.step.append(_finite(getattr(r, "step", math.nan)))
            self.return_.append(_finite(getattr(r, "return_", math.nan)))
        if len(self.episode) > self.max_len:
            for name in self.NAMES:
                values = getattr(self, name)
                setattr(self, name, values[:-self.max_len // 2:2] + values[-self.max_len // 2:])
        if records:
            self.version += 1

    def clear(self) -> None:
        for name in self.NAMES:
            setattr(self, name, [])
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


@dataclass
class LearningView:
    """What the learning curve shows; the dashboard fills it and bumps :attr:`version` on change.

    Attributes:
        env: the run's system (the NCT chart has J* and J/J*).
        eval_steps, eval_values: the periodic evaluations (training step, metric).
        refs: :func:`app.learning.reference_costs` of the run, or ``None`` until computed.
        overlay_label, overlay_steps, overlay_values: another run's evaluations, or empty.
        markers: :class:`app.learning.Marker` list (parameter changes and kicks), oldest first.
    """

    env: str = "satellite"
    eval_steps: list[float] = field(default_factory=list)
    eval_values: list[float] = field(default_factory=list)
    refs: dict[str, Any] | None = None
    overlay_label: str = ""
    overlay_steps: list[float] = field(default_factory=list)
    overlay_values: list[float] = field(default_factory=list)
    markers: list[Any] = field(default_factory=list)
    version: int = 0


#: colours of the two marker kinds (parameter change, kick)
MARKER_COLORS = {"param": "#6a3d9a", "kick": "#e6550d"}
TITLES = {
    "learn": "Learning curve: deterministic policy through the filter (lower is better)",
    "V": "CLF value V(e) this episode",
    "eta": "Constraint rate η(t) this episode",
    "u": "Commands: proposed by SAC (dashed) vs applied after the filter (solid)",
    "cost": "Training episodes' state cost J (lower is better)",
    "filter": "Safety filter activity this episode",
    "model": "Filter model: V's change per step (÷ V), measured vs predicted; the correction and the margin",
    "state": "State x(t) this episode",
}
#: line colours of the state chart (a system without a 3-D model), one per state, cycled
STATE_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def _marker_axis(kind: str, positions: tuple[float, ...], labels: tuple[str, ...]) -> uplot.Axis:
    """A top axis whose grid lines are the markers of ``kind``, labelled at the top."""
    color = MARKER_COLORS[kind]
    return {"scale": "x", "side": 0, "splits": positions, "values": labels, "stroke": color, "size": 16,
            "gap": 2, "font": "10px sans-serif", "ticks": {"show": False},
            "grid": {"show": True, "stroke": color, "width": 1.5, "dash": [5, 3]}}  # type: ignore[return-value]


def _y_axis(label: str, ticks: tuple[tuple[float, float], tuple[float, ...], tuple[str, ...]], *,
            scale: str = "y", side: int = 3, grid: bool = True) -> uplot.Axis:
    _, pos, labels = ticks
    axis: dict[str, Any] = {"label": label, "scale": scale, "side": side, "splits": pos, "values": labels,
                            "size": 58, "font": "11px sans-serif"}
    if not grid:
        axis["grid"] = {"show": False}
    return axis  # type: ignore[return-value]


def _fits(old: tuple[Any, ...], new: tuple[Any, ...]) -> bool:
    """Whether the y range ``old`` can stay for data whose own nice range is ``new``.

    It stays while the data fit inside it and fill at least 40 % of it, so that a chart is not
    re-laid out on every push.
    """
    (olo, ohi), (nlo, nhi) = old[0], new[0]
    span = ohi - olo
    return olo <= nlo and nhi <= ohi and (nhi - nlo) >= 0.4 * span


def _round_up(v: float) -> float:
    """The next of 1, 2, 5 times a power of ten at or above ``v`` (at least 1)."""
    if v <= 1.0:
        return 1.0
    mag = 10.0 ** math.floor(math.log10(v))
    return next(m * mag for m in (1.0, 2.0, 5.0, 10.0) if m * mag >= v)


class LivePlots:
    """The six charts; :meth:`configure` (re)builds them for an environment.

    Args:
        server: the viser server; charts are added in the current GUI container.
    """

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self.handles: dict[str, Any] = {}
        self._sent: dict[str, Any] = {}
        self._layout: dict[str, Any] = {}
        self._m = 0
        self._u_unit = ""
        self._env = "satellite"

    def configure(self, m: int, u_unit: str, container: Any, env: str = "satellite", episode_s: float = 10.0,
                  state_labels: tuple[str, ...] | None = None) -> None:
        """Build the charts for an input dimension ``m`` with command unit ``u_unit``, in ``container``.

        ``episode_s`` is the episode's length in s: the per-episode charts span it, so an episode
        fills them from left to right. With ``state_labels`` (a system the scene has no 3-D model
        for) a seventh chart shows the state x(t) over the episode, one line per label.
        """
        from app.learning import metric_label, metric_name

        for h in self.handles.values():
            h.remove()
        self.handles, self._sent, self._layout = {}, {}, {}
        self._m, self._u_unit, self._env = m, u_unit, env
        self._episode_s = float(episode_s)
        self._n_state = 0 if state_labels is None else len(state_labels)
        gui = self.server.gui
        empty2 = (np.zeros(1), np.full(1, np.nan))
        common = {"height": 200}
        x_t = {"x": {"time": False}}
        nct = env == "nct"
        with container:
            learn_series = [_series("step", "#000"),
                            {**_series(f"policy {metric_name(env)} (eval)", "#8c564b", width=2.5),
                             "points": {"show": True, "size": 6},
                             "spanGaps": True},
                            {**_series("training episodes", "rgba(140,86,75,0.28)", width=1), "spanGaps": True},
                            _series("saturated LQR", "#2ca02c", dash=[8, 4]),
                            _series("filter alone (u_RL = u_eq)", "#d62728", dash=[8, 4]),
                            {**_series("other run", "#7f7f7f", width=1.5, dash=[2, 3]), "spanGaps": True}]
            if nct:
                learn_series += [_series("optimum J*", "#000", dash=[2, 2]),
                                 {**_series("J_total/J* (eval)", "#17becf", width=1.5, scale="ratio"),
                                  "spanGaps": True}]
            self.handles["learn"] = gui.add_uplot(
                tuple([np.zeros(1)] + [np.full(1, np.nan)] * (len(learn_series) - 1)), tuple(learn_series),
                title=TITLES["learn"], scales={**x_t, "ratio": {"auto": True}},
                axes=(_axis("training steps"), _axis(metric_label(env))), height=240,
            )
            if state_labels is not None:
                self.handles["state"] = gui.add_uplot(
                    tuple([np.zeros(1)] + [np.full(1, np.nan)] * len(state_labels)),
                    (_series("t [s]", "#000"), *(_series(label, STATE_COLORS[i % len(STATE_COLORS)], width=2)
                                                 for i, label in enumerate(state_labels))),
                    title=TITLES["state"], scales=x_t, axes=(_axis("time in episode [s]"), _axis("state x")),
                    **common,
                )
            self.handles["V"] = gui.add_uplot(
                (np.zeros(1), np.ones(1), np.ones(1)),
                (_series("t [s]", "#000"), _series("V(e)", "#1f77b4", width=2),
                 _series("V0·exp(−∫η dt) bound", "#ff7f0e", dash=[6, 4])),
                title=TITLES["V"], scales=x_t,
                axes=(_axis("time in episode [s]"), _axis("V(e)")), **common,
            )
            self.handles["eta"] = gui.add_uplot(
                (np.zeros(1), np.full(1, np.nan), np.full(1, np.nan)),
                (_series("t [s]", "#000"), _series("η(t)", "#9467bd", width=2),
                 _series("η0 (slider)", "#7f7f7f", dash=[4, 4])),
                title=TITLES["eta"], scales=x_t, axes=(_axis("time in episode [s]"), _axis("η [1/s]")), **common,
            )
            series = [_series("t [s]", "#000")]
            names = ("x", "y", "z") if m == 3 else tuple(str(i + 1) for i in range(m))
            for i in range(m):
                c = AXIS_COLORS[i % len(AXIS_COLORS)]
                series.append(_series(f"u_{names[i]} proposed", c, width=1, dash=[3, 3]))
                series.append(_series(f"u_{names[i]} applied", c, width=2))
            self.handles["u"] = gui.add_uplot(
                tuple([np.zeros(1)] + [np.full(1, np.nan)] * (2 * m)), tuple(series),
                title=TITLES["u"], scales=x_t, axes=(_axis("time in episode [s]"), _axis(f"u [{u_unit}]")), **common,
            )
            self.handles["cost"] = gui.add_uplot(
                (*empty2, np.full(1, np.nan)),
                (_series("episode", "#000"), _series("state cost J", "#8c564b", width=2),
                 _series("CLF violation rate", "#e377c2", scale="rate")),
                title=TITLES["cost"], scales={**x_t, "rate": {"range": (0.0, 1.0)}},
                axes=(_axis("episode"), _axis("state cost J")), **common,
            )
            self.handles["filter"] = gui.add_uplot(
                (np.zeros(1), np.full(1, np.nan), np.full(1, np.nan), np.full(1, np.nan)),
                (_series("t [s]", "#000"), _series("QP intervened (1 = yes)", "#17becf", width=1.5),
                 _series("CLF violated (1 = yes)", "#d62728", width=1),
                 _series("slack ε", "#bcbd22", width=2, scale="slack")),
                title=TITLES["filter"], scales={**x_t, "y": {"range": (-0.05, 1.05)}},
                axes=(_axis("time in episode [s]"), _axis("0 / 1")), **common,
            )
            self.handles["model"] = gui.add_uplot(
                tuple([np.zeros(1)] + [np.full(1, np.nan)] * 5),
                (_series("t [s]", "#000"), _series("measured", "#000", width=2),
                 _series("nominal model's prediction", "#d62728", dash=[6, 3]),
                 _series("filter's prediction (learned)", "#1f77b4", width=1.5),
                 _series("correction |a+Bu|_P / √V", "#2ca02c", scale="size"),
                 _series("margin / √V", "#ff7f0e", dash=[2, 2], scale="size")),
                title=TITLES["model"], scales={**x_t, "size": {"auto": True}},
                axes=(_axis("time in episode [s]"), _axis("ΔV / V per step")), **common,
            )
        self._y_labels = {"learn": metric_label(env), "state": "state x", "V": "V(e)", "eta": "η [1/s]",
                          "u": f"u [{u_unit}]",
                          "cost": "state cost J", "filter": "0 / 1", "model": "ΔV / V per step"}

    # ------------------------------------------------------------------ axes
    def _set_layout(self, name: str, y: tuple[Any, ...], right: tuple[Any, ...] | None, markers: tuple[Any, ...],
                    scales: dict[str, Any], x_max: float | None = None, y_label: str | None = None) -> None:
        """Re-send a chart's axes and scales if its x range, ticks, markers, y label or y scale changed.

        The x range is set here too (per-episode charts: the episode's length; others: a round
        number above the data), because viser keeps a rebuilt chart's x range relative to the old
        one's, which drifts when the axes change. ``scales`` may hold the ``y`` scale (a log one).
        """
        x_max = self._episode_s if x_max is None else x_max
        y_label = self._y_labels[name] if y_label is None else y_label
        log = scales.get("y", {}).get("distr") == 3
        old = self._layout.get(name)
        if old is not None and old[1:] == (right, markers, x_max, y_label, log) and _fits(old[0], y):
            return
        self._layout[name] = (y, right, markers, x_max, y_label, log)
        x_label = {"learn": "training steps", "cost": "episode"}.get(name, "time in episode [s]")
        axes: list[Any] = [_axis(x_label), _y_axis(y_label, y)]
        if right is not None:
            label, ticks, scale = right
            axes.append(_y_axis(label, ticks, scale=scale, side=1, grid=False))
        for kind in ("param", "kick"):
            pos = tuple(p for p, k, _ in markers if k == kind)
            labels = tuple(lab for _, k, lab in markers if k == kind)
            axes.append(_marker_axis(kind, pos, labels))
        h = self.handles[name]
        h.scales = {"x": {"time": False, "range": (0.0, x_max)}, "y": {"range": y[0]}, **scales}
        h.axes = tuple(axes)

    def _relabel(self, name: str, labels: dict[int, str]) -> None:
        """Give chart ``name``'s series these labels (by index), re-sending the series only on a change."""
        series = list(self.handles[name].series)
        if all(series[i].get("label") == label for i, label in labels.items()):
            return
        for i, label in labels.items():
            series[i] = {**series[i], "label": label}
        self.handles[name].series = tuple(series)

    @staticmethod
    def _episode_markers(markers: list[Any], steps: np.ndarray, t: np.ndarray) -> tuple[Any, ...]:
        """Markers inside the current episode, at their episode time."""
        if len(steps) == 0:
            return ()
        out = []
        for mk in markers:
            if steps[0] - 1 <= mk.step <= steps[-1]:
                out.append((float(np.interp(mk.step, steps, t)), mk.kind, mk.label))
        return tuple(out)

    # ------------------------------------------------------------------ data
    def update(self, trace: EpisodeTrace, history: EpisodeHistory, learning: LearningView | None = None) -> None:
        """Push the data that changed since the last call (call inside ``server.atomic()``)."""
        from app.learning import nice_axis

        markers = [] if learning is None else learning.markers
        mversion = 0 if learning is None else learning.version
        if self.handles and self._sent.get("trace") != (trace.version, mversion) and len(trace) > 0:
            self._sent["trace"] = (trace.version, mversion)
            a = trace.arrays()
            ep_markers = self._episode_markers(markers, a["step"], a["t"])
            a = {k: v.astype(np.float32) for k, v in a.items()}  # half the bytes on the wire
            t = a["t"]
            ref = decay_reference(t, a["V"], a["eta"])
            self.handles["V"].data = (t, a["V"], ref)
            self._set_layout("V", nice_axis(np.concatenate([a["V"], ref[:1]]), ticks=5), None, ep_markers, {})
            eta0 = a["eta"] / (1.0 + a["k_eta"])  # eta = eta0 (1 + k_eta): the eta0 each step used
            self.handles["eta"].data = (t, a["eta"], eta0)
            self._set_layout("eta", nice_axis(np.concatenate([a["eta"], eta0]), ticks=5), None, ep_markers, {})
            cols: list[np.ndarray] = [t]
            nan = np.full_like(t, np.nan)
            for i in range(self._m):  # a trace of another system (just after a switch) gives NaN columns
                cols.append(a["u_rl"][:, i] if i < a["u_rl"].shape[1] else nan)
                cols.append(a["u"][:, i] if i < a["u"].shape[1] else nan)
            self.handles["u"].data = tuple(cols)
            self._set_layout("u", nice_axis(np.concatenate(cols[1:]), ticks=5), None, ep_markers, {})
            if "state" in self.handles:
                x = a["x"]
                cols_x: list[np.ndarray] = [t] + [x[:, i] if i < x.shape[1] else nan for i in range(self._n_state)]
                self.handles["state"].data = tuple(cols_x)
                self._set_layout("state", nice_axis(np.concatenate(cols_x[1:]), ticks=5), None, ep_markers, {})
            self.handles["filter"].data = (t, a["intervened"], a["violated"], a["slack"])
            self._set_layout("filter", ((-0.05, 1.05), (0.0, 0.5, 1.0), ("0", "0.5", "1")),
                             ("slack ε", nice_axis(a["slack"], ticks=3), "slack"), ep_markers, {})
            self._push_model(t, a, ep_markers)
        if self.handles and self._sent.get("history") != (history.version, mversion) and history.episode:
            self._sent["history"] = (history.version, mversion)
            ep = np.asarray(history.episode, dtype=np.float32)
            cost = np.asarray(history.cost, dtype=np.float32)
            ends = np.asarray(history.step, dtype=np.float64)
            cost_markers = []
            for mk in markers:
                i = int(np.searchsorted(ends, mk.step))  # the episode the step fell in
                cost_markers.append((float(ep[i]) if i < len(ep) else float(ep[-1]) + 1.0, mk.kind, mk.label))
            rate_ticks = ((0.0, 1.0), (0.0, 0.25, 0.5, 0.75, 1.0), ("0%", "25%", "50%", "75%", "100%"))
            axis = curve_axis((), cost, fit_episodes=True)  # diverged episodes cut off (app.curve)
            self._relabel("cost", {1: axis.episodes_label("state cost J")})
            self.handles["cost"].data = (ep, for_log(cost, axis), np.asarray(history.violation_rate, dtype=np.float32))
            self._set_layout("cost", axis.ticks, ("viol. rate", rate_ticks, "rate"), tuple(cost_markers),
                             {"rate": {"range": (0.0, 1.0)}, "y": axis.scale()}, x_max=_round_up(float(ep[-1]) + 1.0),
                             y_label=axis.label(self._y_labels["cost"], "state cost J"))
        if learning is not None and self.handles:
            key = (learning.version, history.version)
            if self._sent.get("learn") != key and (learning.eval_steps or history.episode or learning.overlay_steps):
                self._sent["learn"] = key
                self._push_learning(learning, history)

    def _push_model(self, t: np.ndarray, a: dict[str, np.ndarray], ep_markers: tuple[Any, ...]) -> None:
        """The filter-model chart: V's change over each step relative to V, measured and as the nominal
        model and the filter's own model (the corrected one while the learned model acts) predicted
        it, with the correction's and the margin's size relative to sqrt(V) on the right axis."""
        from app.learning import nice_axis

        with np.errstate(divide="ignore", invalid="ignore"):
            V = np.where(a["V"] > 0, a["V"], np.nan)
            rel = [np.clip((a[k] - a["V"]) / V, -1.0, 1.0) for k in ("V_next", "v_nominal", "v_model")]
            root = np.sqrt(V)
            size = [a["correction"] / root, a["margin"] / root]
        rel[2] = np.where(a["learned"] > 0, rel[2], np.nan)  # the filter's own line only where the model acts
        self.handles["model"].data = (t, *rel, *size)
        finite = np.concatenate([r[np.isfinite(r)] for r in rel])
        right = np.concatenate([s[np.isfinite(s)] for s in size])
        self._set_layout("model", nice_axis(finite if finite.size else np.zeros(1), ticks=5),
                         ("÷ √V", nice_axis(right if right.size else np.zeros(1), ticks=3), "size"), ep_markers, {})

    def _push_learning(self, lv: LearningView, history: EpisodeHistory) -> None:
        from app.learning import metric_name

        chart = learning_chart(lv, history)  # the series and the y axis (app.curve)
        self.handles["learn"].data = tuple(np.asarray(c, dtype=np.float32) for c in chart.data)
        axis, right, scales = chart.axis, chart.right, chart.scales
        x = chart.data[0]
        marks = tuple((float(mk.step), mk.kind, mk.label) for mk in lv.markers)
        self._relabel("learn", {2: axis.episodes_label("training episodes"),
                                5: f"run {lv.overlay_label}" if lv.overlay_label else "other run (none)"})
        self._set_layout("learn", axis.ticks, right, marks, scales, x_max=_round_up(float(x[-1])),
                         y_label=axis.label(self._y_labels["learn"], metric_name(lv.env)))
