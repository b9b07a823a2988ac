"""Aggregate run summaries over seeds: learning curves (mean, std) and the final-metric tables.

All functions here are pure: they take summaries (dicts, see :mod:`sacclf_core.studies.runs`)
and return numbers; drawing and file formats live in :mod:`sacclf_core.studies.figures` and
:mod:`sacclf_core.studies.report`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Curve:
    """A learning curve over seeds.

    Attributes:
        step: (T,) environment steps.
        mean, std: (T,) over seeds (std is 0 with one seed); NaN where no seed has a value.
        n: (T,) number of seeds with a value.
    """

    step: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    n: np.ndarray


def _arr(values: Sequence[Any]) -> np.ndarray:
    return np.array([np.nan if v is None else float(v) for v in values], dtype=np.float64)


def _mean_std(stack: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column-wise nan-mean, nan-std (population) and count of a (seeds, T) array."""
    n = np.sum(np.isfinite(stack), axis=0)
    with np.errstate(invalid="ignore"):
        s = np.where(np.isfinite(stack), stack, 0.0)
        mean = np.where(n > 0, s.sum(axis=0) / np.maximum(n, 1), np.nan)
        var = np.where(n > 0, (np.where(np.isfinite(stack), stack - mean, 0.0) ** 2).sum(axis=0)
                       / np.maximum(n, 1), np.nan)
    return mean, np.sqrt(var), n


def binned_curve(summaries: Sequence[dict[str, Any]], metric: str, total_steps: int, bins: int = 20) -> Curve:
    """Training-episode ``metric`` averaged in step bins per seed, then mean and std over seeds.

    An episode falls in the bin containing the step at which it ended. Empty bins are left NaN
    for that seed.
    """
    edges = np.linspace(0.0, float(total_steps), bins + 1)
    centers = 0.5 * (edges[:-1] + edges[1:])
    rows = []
    for s in summaries:
        steps = _arr(s["train"]["step"])
        vals = _arr(s["train"][metric])
        idx = np.clip(np.searchsorted(edges, steps, side="left") - 1, 0, bins - 1)
        row = np.full(bins, np.nan)
        for b in range(bins):
            sel = (idx == b) & np.isfinite(vals)
            if np.any(sel):
                row[b] = float(np.mean(vals[sel]))
        rows.append(row)
    mean, std, n = _mean_std(np.array(rows) if rows else np.full((1, bins), np.nan))
    return Curve(centers, mean, std, n)


def eval_curve(summaries: Sequence[dict[str, Any]], metric: str = "cost_J") -> Curve:
    """The periodic evaluations during training, aligned on their steps, mean and std over seeds."""
    steps = sorted({int(st) for s in summaries for st in s.get("evals", {}).get("step", []) if st is not None})
    if not steps:
        return Curve(np.array([]), np.array([]), np.array([]), np.array([], dtype=int))
    pos = {st: i for i, st in enumerate(steps)}
    rows = np.full((len(summaries), len(steps)), np.nan)
    for r, s in enumerate(summaries):
        for st, v in zip(s["evals"]["step"], s["evals"][metric], strict=True):
            if st is not None and v is not None:
                rows[r, pos[int(st)]] = float(v)
    mean, std, n = _mean_std(rows)
    return Curve(np.array(steps, dtype=float), mean, std, n)


def cumulative_violation_curve(summaries: Sequence[dict[str, Any]]) -> Curve:
    """Fraction of training steps so far that violated the CLF condition, mean and std over seeds."""
    steps = sorted({int(st) for s in summaries for st in s["counts"]["cumulative"]["step"]})
    pos = {st: i for i, st in enumerate(steps)}
    rows = np.full((len(summaries), len(steps)), np.nan)
    for r, s in enumerate(summaries):
        c = s["counts"]["cumulative"]
        for st, v in zip(c["step"], c["violations"], strict=True):
            rows[r, pos[int(st)]] = v / st
    mean, std, n = _mean_std(rows)
    return Curve(np.array(steps, dtype=float), mean, std, n)


def _ms(values: Sequence[float | None]) -> tuple[float, float]:
    a = _arr(values)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return math.nan, math.nan
    return float(a.mean()), float(a.std())


#: Columns of a study table, in order, with their meaning (the CSV header).
TABLE_COLUMNS = {
    "env": "system",
    "variant": "the row's configuration",
    "seeds": "runs averaged (training seeds; 1 for untrained baselines)",
    "train_steps": "training steps per run",
    "J_mean": "final state cost J (deterministic policy, shared start states), mean over seeds",
    "J_std": "its standard deviation over seeds",
    "J_ratio_mean": "NCT: sum of J_total over the evaluation episodes / sum of J* = V*(x0) (total = state + "
                    "control cost; V* is the optimum of that cost), mean over seeds",
    "J_ratio_std": "its standard deviation over seeds",
    "viol_first_1000": "fraction of the first 1,000 training steps whose measured V broke the decay rate",
    "viol_train": "the same over the whole run",
    "viol_final": "the same in the final evaluation",
    "rose_first_1000": "fraction of the first 1,000 training steps where V rose at all (V_next > V)",
    "rose_train": "the same over the whole run",
    "slack_rate_train": "fraction of training steps where the QP needed slack (CLF condition infeasible)",
    "slack_sum_final": "sum of slack per final-evaluation episode",
    "smoothness": "final evaluation: mean |u_t - u_(t-1)| per input, physical units",
    "smoothness_train": "the same over all training steps (stochastic, exploring policy)",
    "total_variation": "final evaluation: sum |u_t - u_(t-1)| per episode",
    "eta_min": "smallest eta(t) seen in training, 1/s",
    "eta_max": "largest eta(t) seen in training, 1/s",
    "wall_s": "training wall time per run, s (mean)",
}


def table_row(env: str, variant: str, summaries: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One table row: final metrics of a variant's runs (or of a baseline's one evaluation)."""
    finals = [s["final"] for s in summaries]
    J = _ms([f["mean"]["cost_J"] for f in finals])
    ratios = []
    for f in finals:
        per = f["per_episode"]
        if per.get("J_star") and per["J_star"][0] is not None:
            ratios.append(float(np.nansum(_arr(per["J_total"])) / np.nansum(_arr(per["J_star"]))))
    Jr = _ms(ratios) if ratios else (math.nan, math.nan)
    trained = [s for s in summaries if "counts" in s]
    row: dict[str, Any] = {
        "env": env,
        "variant": variant,
        "seeds": len(summaries),
        "train_steps": int(trained[0]["config"]["total_steps"]) if trained else 0,
        "J_mean": J[0],
        "J_std": J[1],
        "J_ratio_mean": Jr[0],
        "J_ratio_std": Jr[1],
        "viol_first_1000": math.nan,
        "viol_train": math.nan,
        "viol_final": _ms([f["mean"]["violation_rate"] for f in finals])[0],
        "rose_first_1000": math.nan,
        "rose_train": math.nan,
        "slack_rate_train": math.nan,
        "slack_sum_final": _ms([f["mean"]["slack_sum"] for f in finals])[0],
        "smoothness": _ms([f["mean"]["smoothness"] for f in finals])[0],
        "smoothness_train": math.nan,
        "total_variation": _ms([f["mean"]["total_variation"] for f in finals])[0],
        "eta_min": math.nan,
        "eta_max": math.nan,
        "wall_s": _ms([s.get("wall_time_s") for s in summaries])[0],
    }
    if trained:
        c = [s["counts"] for s in trained]
        row["viol_first_1000"] = sum(x["early_violations"] for x in c) / max(sum(x["early_steps"] for x in c), 1)
        row["viol_train"] = sum(x["violations"] for x in c) / max(sum(x["steps"] for x in c), 1)
        row["slack_rate_train"] = sum(x["slack_steps"] for x in c) / max(sum(x["steps"] for x in c), 1)
        if all("rose" in x for x in c):
            row["rose_first_1000"] = sum(x["early_rose"] for x in c) / max(sum(x["early_steps"] for x in c), 1)
            row["rose_train"] = sum(x["rose"] for x in c) / max(sum(x["steps"] for x in c), 1)
        row["smoothness_train"] = _ms([_weighted(s["train"]["smoothness"], s["train"]["length"])
                                       for s in trained])[0]
        emin = [v for s in trained for v in s["train"]["eta_min"] if v is not None]
        emax = [v for s in trained for v in s["train"]["eta_max"] if v is not None]
        row["eta_min"] = min(emin) if emin else math.nan
        row["eta_max"] = max(emax) if emax else math.nan
    else:  # a baseline: the evaluation's own numbers
        row["eta_min"] = min((v for f in finals for v in f["per_episode"]["eta_min"] if v is not None),
                             default=math.nan)
        row["eta_max"] = max((v for f in finals for v in f["per_episode"]["eta_max"] if v is not None),
                             default=math.nan)
    return row


def _weighted(values: Sequence[float | None], weights: Sequence[float | None]) -> float:
    v, w = _arr(values), _arr(weights)
    ok = np.isfinite(v) & np.isfinite(w)
    return float(np.sum(v[ok] * w[ok]) / np.sum(w[ok])) if np.any(ok) else math.nan


def early_rates(summaries: Sequence[dict[str, Any]]) -> tuple[float, float, float, float]:
    """Per-seed CLF violation rate over the first 1,000 steps and over the run: (mean, std) each."""
    early = [s["counts"]["early_violations"] / max(s["counts"]["early_steps"], 1) for s in summaries]
    whole = [s["counts"]["violations"] / max(s["counts"]["steps"], 1) for s in summaries]
    return (*_ms(early), *_ms(whole))
