"""Write the study tables as CSV (every number) and Markdown (the readable columns)."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sacclf_core.studies.analysis import TABLE_COLUMNS


def _fmt(v: Any, digits: int = 3) -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return ""
        return f"{v:.{digits}g}"
    return str(v)


def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """All columns of :data:`TABLE_COLUMNS`; non-finite numbers as empty cells."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(TABLE_COLUMNS))
        for r in rows:
            w.writerow([_csv_cell(r[k]) for k in TABLE_COLUMNS])
    return path


def _csv_cell(v: Any) -> Any:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else repr(v)
    return v


def _pct(v: float) -> str:
    return "" if not math.isfinite(v) else f"{100 * v:.2f} %"


def write_markdown(rows: Sequence[dict[str, Any]], path: Path, *, title: str, with_ratio: bool = False,
                   with_early: bool = False) -> Path:
    """A Markdown table: J mean +- std, violation and slack rates, smoothness, eta range, wall time."""
    lines = [f"**{title}**", "", *table_lines(rows, with_ratio=with_ratio, with_early=with_early)]
    lines += ["", "Column meanings: " + "; ".join(f"`{k}`: {v}" for k, v in TABLE_COLUMNS.items()) + ".", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))
    return path


def table_lines(rows: Sequence[dict[str, Any]], *, with_ratio: bool = False, with_early: bool = False) -> list[str]:
    """The lines of the Markdown table of :func:`write_markdown` (header, rule, one line a row)."""
    head = ["system", "variant", "seeds", "J (mean ± std)"]
    if with_ratio:
        head.append("J/J* (NCT)")
    if with_early:
        head += ["violations, first 1,000 steps", "V rose, first 1,000 steps", "V rose, training"]
    head += ["violations, training", "violations, final eval", "slack steps, training", "slack/episode, final",
             "mean abs du, final", "mean abs du, training", "eta range [1/s]", "wall s/run"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        J = f"{_fmt(r['J_mean'], 4)} ± {_fmt(r['J_std'], 2)}" if math.isfinite(r["J_mean"]) else ""
        cells = [r["env"], r["variant"], str(r["seeds"]), J]
        if with_ratio:
            cells.append(f"{_fmt(r['J_ratio_mean'], 4)} ± {_fmt(r['J_ratio_std'], 2)}"
                         if math.isfinite(r["J_ratio_mean"]) else "–")
        if with_early:
            cells += [_pct(r["viol_first_1000"]) or "–", _pct(r["rose_first_1000"]) or "–",
                      _pct(r["rose_train"]) or "–"]
        eta = (f"{_fmt(r['eta_min'])} – {_fmt(r['eta_max'])}"
               if math.isfinite(r["eta_min"]) and math.isfinite(r["eta_max"]) else "–")
        cells += [_pct(r["viol_train"]) or "–", _pct(r["viol_final"]), _pct(r["slack_rate_train"]) or "–",
                  _fmt(r["slack_sum_final"]), _fmt(r["smoothness"]), _fmt(r["smoothness_train"]) or "–", eta,
                  _fmt(r["wall_s"], 3) if r["seeds"] and r["train_steps"] else "–"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines
