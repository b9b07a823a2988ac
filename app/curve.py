"""The y axis of the learning curve and of the episode-cost chart: diverged episodes do not decide it.

A training episode whose plant diverged costs orders of magnitude more than the rest (about
10,000 against 25 on a badly weighted plant), and an axis stretched to it flattens the policy's
evaluations and the LQR line into the bottom. So the axis is chosen from the lines that matter:

* the *lines* (the policy's evaluations, the reference lines, another run's curve) always fit;
* the *training episodes* fit only up to :data:`OUTLIER_FACTOR` times their median; those above the
  top are cut off at the chart's edge, and the axis label says so;
* when the lines themselves span more than :data:`LOG_SPREAD` (a diverged reference or
  evaluation among them), the axis is logarithmic, with ticks at 1, 2, 5 (or 1, 3, or 1) times a
  power of ten, so that none of them is flattened.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

#: lines spanning more than this factor are drawn on a log scale
LOG_SPREAD = 20.0
#: training episodes above this multiple of their median are cut off (not fitted)
OUTLIER_FACTOR = 5.0
#: a log axis reaches this factor beyond its data at both ends
LOG_PAD = 1.3


@dataclass(frozen=True)
class CurveAxis:
    """A chart's y axis: ``ticks`` as :func:`app.learning.nice_axis` returns them (range, positions,
    labels), whether it is logarithmic, and whether diverged training episodes (above
    :data:`OUTLIER_FACTOR` times the median) rise above its top."""

    ticks: tuple[tuple[float, float], tuple[float, ...], tuple[str, ...]]
    log: bool
    clipped: bool

    def scale(self) -> dict[str, Any]:
        """The uPlot ``y`` scale of this axis."""
        out: dict[str, Any] = {"range": self.ticks[0]}
        if self.log:
            out.update(distr=3, log=10)
        return out

    def label(self, base: str, name: str) -> str:
        """The y label: ``base``, or on a log axis the metric's ``name`` and that the axis is logarithmic."""
        return f"{name}, log scale" if self.log else base

    def episodes_label(self, base: str) -> str:
        """The training episodes' series label ``base``, saying when diverged ones are cut off."""
        return f"{base} (diverged: above the top)" if self.clipped else base


def _finite(values: Any) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64).ravel()
    return v[np.isfinite(v)]


def typical(values: Any, factor: float = OUTLIER_FACTOR) -> np.ndarray:
    """The finite ``values`` at most ``factor`` times their median (all of them when the median is not positive)."""
    v = _finite(values)
    if not v.size:
        return v
    med = float(np.median(v))
    return v[v <= factor * med] if med > 0 else v


def log_axis(values: Any) -> tuple[tuple[float, float], tuple[float, ...], tuple[str, ...]]:
    """Log-scale ticks for positive ``values``: 1, 2, 5 times powers of ten over up to 2 decades, 1
    and 3 over up to 4, powers of ten beyond; the range is the ticks just outside the data widened
    by :data:`LOG_PAD`."""
    v = _finite(values)
    v = v[v > 0]
    if not v.size:
        v = np.ones(1)
    vmin, vmax = float(v.min()) / LOG_PAD, float(v.max()) * LOG_PAD  # no line on the chart's edge
    lo_e, hi_e = math.floor(math.log10(vmin)), math.ceil(math.log10(vmax))
    hi_e = max(hi_e, lo_e + 1)
    decades = hi_e - lo_e
    mults = (1.0, 2.0, 5.0) if decades <= 2 else (1.0, 3.0) if decades <= 4 else (1.0,)
    every = max(1, math.ceil(decades / 8))  # at most about 8 labels
    hi_e = lo_e + every * math.ceil(decades / every)
    cand = sorted({float(f"{m * 10.0 ** e:.12g}") for e in range(lo_e, hi_e + 1) if (e - lo_e) % every == 0
                   for m in mults})
    eps = 1e-9
    lo = max((c for c in cand if c <= vmin * (1 + eps)), default=cand[0])
    hi = min((c for c in cand if c >= vmax * (1 - eps)), default=cand[-1])
    pos = tuple(c for c in cand if lo <= c <= hi)
    if len(pos) < 3:  # keep three labels at least
        pos = tuple(cand[max(0, cand.index(lo) - 1):cand.index(hi) + 2])
        lo, hi = pos[0], pos[-1]
    return (lo, hi), pos, tuple(f"{p:g}" for p in pos)


def curve_axis(lines: Any, episodes: Any, *, fit_episodes: bool, ticks: int = 5) -> CurveAxis:
    """The y axis of a chart of ``lines`` (always fitted) over the training ``episodes``.

    ``fit_episodes``: fit the typical episodes too (:func:`typical`; before the first evaluation,
    and on a chart of episodes alone); otherwise the episodes are drawn but do not widen the axis.
    """
    from app.learning import nice_axis

    line_v, ep_v = _finite(lines), _finite(episodes)
    span = np.concatenate([line_v, typical(ep_v)]) if fit_episodes or not line_v.size else line_v
    if not span.size:
        span = np.zeros(1)
    positive = span[span > 0]
    log = bool(positive.size == span.size and positive.size >= 2 and positive.max() > LOG_SPREAD * positive.min())
    t = log_axis(span) if log else nice_axis(span, ticks=ticks)
    outliers = ep_v[ep_v > OUTLIER_FACTOR * np.median(ep_v)] if ep_v.size else ep_v
    return CurveAxis(t, log, bool(outliers.size and outliers.max() > t[0][1]))


def for_log(values: np.ndarray, axis: CurveAxis) -> np.ndarray:
    """``values`` as a log axis can draw them: the non-positive ones left out (NaN)."""
    return np.where(values > 0, values, np.nan) if axis.log else values


@dataclass(frozen=True)
class LearningChart:
    """What the learning curve's chart draws: its columns (training steps; the policy's evaluations,
    the training episodes, saturated LQR, the filter alone, another run; on NCT the optimum J* and
    J_total / J*), its y axis, its right axis (NCT's ratio) and its extra scales."""

    data: list[np.ndarray]
    axis: CurveAxis
    right: tuple[Any, ...] | None
    scales: dict[str, Any]


def learning_chart(lv: Any, history: Any) -> LearningChart:
    """The learning curve of :class:`app.plots.LearningView` ``lv`` over the training episodes of
    :class:`app.plots.EpisodeHistory` ``history``, on one x axis of training steps.

    The lines always fit the y axis; the training episodes only until the first evaluation, and not
    the diverged ones (:func:`curve_axis`).
    """
    from app.learning import curve_metric, nice_axis

    ep_steps = np.asarray(history.step, dtype=np.float64)
    ep_values = np.asarray([curve_metric(lv.env, {"cost_J": c, "return_": r})
                            for c, r in zip(history.cost, history.return_, strict=True)], dtype=np.float64)
    parts = {"eval": (np.asarray(lv.eval_steps, dtype=np.float64), np.asarray(lv.eval_values, dtype=np.float64)),
             "train": (ep_steps, ep_values),
             "other": (np.asarray(lv.overlay_steps, dtype=np.float64), np.asarray(lv.overlay_values, dtype=np.float64))}
    x = np.unique(np.concatenate([np.zeros(1)] + [s for s, _ in parts.values()]))
    cols = {}
    for name, (steps, values) in parts.items():
        col = np.full(len(x), np.nan)
        if len(steps):
            col[np.searchsorted(x, steps)] = values
        cols[name] = col
    refs = lv.refs or {}

    def flat(key: str) -> np.ndarray:
        v = refs.get(key)
        return np.full(len(x), float(v) if v is not None else np.nan)

    data = [x, cols["eval"], cols["train"], flat("lqr"), flat("filter_alone"), cols["other"]]
    lines = [cols["eval"], cols["other"], data[3][:1], data[4][:1]]
    right, scales = None, {}
    if lv.env == "nct":
        j_star = refs.get("J_star")
        ratio = cols["eval"] / j_star if j_star else np.full(len(x), np.nan)
        data += [flat("J_star"), ratio]
        lines.append(data[6][:1])
        ratio_ticks = nice_axis(ratio, ticks=4)
        right = ("J_total / J*", ratio_ticks, "ratio")
        scales["ratio"] = {"range": ratio_ticks[0]}
    axis = curve_axis(np.concatenate(lines), ep_values, fit_episodes=not np.isfinite(cols["eval"]).any())
    last = 7 if lv.env == "nct" else 6  # the ratio has a scale of its own
    data[1:last] = [for_log(c, axis) for c in data[1:last]]
    scales["y"] = axis.scale()
    return LearningChart(data, axis, right, scales)


__all__ = ["LOG_SPREAD", "OUTLIER_FACTOR", "CurveAxis", "LearningChart", "curve_axis", "for_log", "learning_chart",
           "log_axis", "typical"]
