"""Figures of the studies, in the paper's style: mean over seeds as a line, one std as a band.

Every function takes the grouped summaries (``{env: {variant: [summary, ...]}}``) and a path, and
writes one PNG with matplotlib's non-interactive Agg backend.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib import ticker

from sacclf_core.studies.analysis import (
    Curve,
    binned_curve,
    cumulative_violation_curve,
    eval_curve,
)

Grouped = dict[str, dict[str, list[dict[str, Any]]]]
ENV_TITLES = {"nct": "NCT system", "satellite": "Satellite"}
DPI = 110


def _band(ax: Any, c: Curve, label: str, color: Any, *, scale: float = 1.0) -> None:
    ok = np.isfinite(c.mean)
    if not np.any(ok):
        return
    x, m, s = c.step[ok], c.mean[ok] * scale, c.std[ok] * scale
    ax.plot(x, m, color=color, lw=1.6, label=label)
    ax.fill_between(x, m - s, m + s, color=color, alpha=0.2, lw=0)


def _colors(n: int) -> list[Any]:
    cmap = plt.get_cmap("tab10")
    return [cmap(i % 10) for i in range(n)]


def _total_steps(runs: Sequence[dict[str, Any]]) -> int:
    return int(runs[0]["config"]["total_steps"])


def learning_curves(groups: Grouped, path: Path, *, title: str, rows: Sequence[str] = ("cost", "eval", "viol"),
                    baselines: Grouped | None = None, levels: dict[str, tuple[str, float]] | None = None) -> Path:
    """Rows of panels over training steps, one column per system.

    Rows: ``"cost"`` training-episode cost J, ``"eval"`` evaluation cost J (deterministic policy),
    ``"viol"`` per-episode CLF violation rate, ``"cumviol"`` cumulative violation fraction,
    ``"eta"`` per-episode largest eta(t). Baselines (untrained) are drawn as horizontal lines on
    the cost rows; ``levels`` (system -> (label, J)) as a dotted line on the evaluation row.
    """
    envs = list(groups)
    fig, axes = plt.subplots(len(rows), len(envs), figsize=(5.2 * len(envs), 2.8 * len(rows)), squeeze=False)
    labels = {"cost": "training episode cost J", "eval": "evaluation cost J", "viol": "CLF violation rate",
              "cumviol": "cumulative violation rate", "eta": "max eta(t) per episode [1/s]",
              "smooth": "training mean |du| per step"}
    for j, env in enumerate(envs):
        variants = groups[env]
        colors = _colors(len(variants) + (len(baselines.get(env, {})) if baselines else 0))
        for r, row in enumerate(rows):
            ax = axes[r][j]
            for (label, runs), color in zip(variants.items(), colors, strict=False):
                total = _total_steps(runs)
                if row == "cost":
                    c = binned_curve(runs, "cost_J", total)
                elif row == "eval":
                    c = eval_curve(runs, "cost_J")
                elif row == "viol":
                    c = binned_curve(runs, "violation_rate", total)
                elif row == "cumviol":
                    c = cumulative_violation_curve(runs)
                elif row == "eta":
                    c = binned_curve(runs, "eta_max", total)
                elif row == "smooth":
                    c = binned_curve(runs, "smoothness", total)
                else:
                    raise ValueError(f"row must be one of {sorted(labels)}, got {row!r}")
                _band(ax, c, f"{label} (n={len(runs)})", color)
            if baselines and row in ("cost", "eval"):
                for (label, runs), color in zip(baselines.get(env, {}).items(), colors[len(variants):], strict=False):
                    J = float(np.mean([s["final"]["mean"]["cost_J"] for s in runs]))
                    ax.axhline(J, color=color, ls="--", lw=1.2, label=f"{label} (J={J:.3g})")
            if levels and row == "eval" and env in levels:
                level = ax.axhline(levels[env][1], color="k", ls=":", lw=1.2, label=levels[env][0])
                ax.legend(handles=[level], fontsize=7, loc="best")
            if row in ("cost", "eval"):
                ax.set_yscale("log")
                ax.yaxis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
                ax.yaxis.set_major_formatter(ticker.FormatStrFormatter("%g"))
                ax.yaxis.set_minor_formatter(ticker.NullFormatter())
            if row == "cumviol":
                ax.set_xscale("log")
            ax.set_ylabel(labels[row])
            ax.grid(alpha=0.3)
            if r == 0:
                ax.set_title(ENV_TITLES.get(env, env))
            if r == len(rows) - 1:
                ax.set_xlabel("training steps")
            if r == 0:
                ax.legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def command_traces(groups: Grouped, path: Path, *, title: str, seed: int = 0, trace_key: str = "trace") -> Path:
    """Applied command u(t) per variant: ``trace_key="trace"`` the final policy's first evaluation
    episode, ``"train_trace"`` one training episode (stochastic policy) from the middle of the run.

    One panel per input channel (NCT: u; satellite: three torques), one column per system.
    Runs without the trace are left out.
    """
    groups = {e: {lab: [s for s in runs if s.get(trace_key)] for lab, runs in vs.items()} for e, vs in groups.items()}
    groups = {e: {lab: runs for lab, runs in vs.items() if runs} for e, vs in groups.items()}
    groups = {e: vs for e, vs in groups.items() if vs}
    envs = list(groups)
    m_max = max(len(np.atleast_1d(next(iter(groups[e].values()))[0][trace_key]["u"][0])) for e in envs)
    fig, axes = plt.subplots(m_max, len(envs), figsize=(5.2 * len(envs), 2.2 * m_max), squeeze=False)
    for j, env in enumerate(envs):
        variants = groups[env]
        colors = _colors(len(variants))
        m = None
        for (label, runs), color in zip(variants.items(), colors, strict=False):
            run = next((s for s in runs if int(s["config"]["seed"]) == seed), runs[0])
            tr = run[trace_key]
            t = np.asarray(tr["t"], dtype=float)
            u = np.asarray(tr["u"], dtype=float).reshape(len(t), -1)
            m = u.shape[1]
            for i in range(m):
                axes[i][j].step(t, u[:, i], where="pre", color=color, lw=1.0,
                                label=f"{label}, seed {run['config']['seed']}")
        for i in range(m_max):
            ax = axes[i][j]
            if m is not None and i >= m:
                ax.axis("off")
                continue
            ax.set_ylabel("u [-]" if env == "nct" else f"torque {'xyz'[i]} [N m]")
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(ENV_TITLES.get(env, env))
                ax.legend(fontsize=7)
            if m is not None and i == m - 1:
                ax.set_xlabel("t [s]")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def ratio_bars(rows: Sequence[dict[str, Any]], path: Path, *, title: str) -> Path:
    """Bar chart of J / J* (NCT) per controller, with the std over seeds as error bars."""
    sel = [r for r in rows if r["env"] == "nct" and np.isfinite(r["J_ratio_mean"])]
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    x = np.arange(len(sel))
    ax.bar(x, [r["J_ratio_mean"] for r in sel], yerr=[r["J_ratio_std"] for r in sel], color=_colors(len(sel)),
           capsize=4)
    ax.axhline(1.0, color="k", lw=1.0, ls=":", label="optimum J = V*(x0)")
    ax.set_xticks(x, [r["variant"] for r in sel], fontsize=8, rotation=20, ha="right")
    ax.set_ylabel("J / J*  (NCT, total cost)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path
