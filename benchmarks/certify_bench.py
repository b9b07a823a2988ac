"""The certified region of the built-in systems at the paper's parameters, in one table.

``sacclf bench certify`` (this script) runs what ``sacclf check --env SYSTEM --preset paper
--condition both`` runs (:func:`sacclf_core.certify.certify_config` on the paper preset's
configuration, ``sacclf_core.config.PAPER_OVERRIDES``) for NCT and the satellite, for the sampled
and the continuous CLF condition, and writes ``benchmarks/results/certify.md``: the certified level
c*, the method, its resolution and run time, the sampled estimate, the share of the shared start
states inside, the worst start, the eta0 that holds every start, and the states where the sampled
estimate and the certificate disagree. The numbers are the certificates' own, as computed here.

Usage::

    python benchmarks/certify_bench.py                         # the committed table
    python benchmarks/certify_bench.py --systems nct --starts 100   # a quick look
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from _report import publish  # noqa: E402

from sacclf_core.certify import certify_config  # noqa: E402
from sacclf_core.config import PAPER_OVERRIDES, RunConfig  # noqa: E402

SYSTEMS = ("nct", "satellite")
#: each system's budget of cells per branch and bound: sacclf check's default for NCT; for the satellite's
#: six error dimensions a tenth of it, so that its nine searches (the level, then the eta0 bisection) of
#: each condition finish in minutes on a shared 2-core machine (the level certified stays sound)
MAX_CELLS = {"nct": 20_000, "satellite": 2_000}
CONDITIONS = ("sampled", "continuous")


def _load() -> str:
    try:
        return f"{os.getloadavg()[0]:.1f}"
    except OSError:
        return "unknown"


def _x(values: list[float] | tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{v:.3g}" for v in values) + ")"


def _eta(v: float | None) -> str:
    return "none > 0" if v is None else f"{v:.3g}"


def _beyond(c: Any) -> str:
    if not math.isfinite(c.c_infeasible):
        return "no infeasible state found"
    return f"{c.share_beyond:.1%} beyond V {c.c_infeasible:.4g}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--systems", nargs="+", choices=SYSTEMS, default=list(SYSTEMS))
    ap.add_argument("--starts", type=int, default=1000, help="start states drawn (default 1000, as sacclf check)")
    ap.add_argument("--samples", type=int, default=2000, help="states of the sampled estimate (default 2000)")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "certify.md")
    args = ap.parse_args(argv)
    for name, value in (("--starts", args.starts), ("--samples", args.samples)):
        if value < 1:
            ap.error(f"{name} must be a positive integer, got {value}")

    load_start = _load()
    rows, details = [], []
    for system in args.systems:
        cfg = RunConfig.for_env(system).with_overrides(PAPER_OVERRIDES)
        certs = certify_config(cfg, conditions=CONDITIONS, starts=args.starts, samples=args.samples,
                               max_cells=MAX_CELLS[system])
        for condition in CONDITIONS:
            c = certs[condition]
            res, w = c.resolution, c.worst_start
            configured = " (configured)" if condition == cfg.filter.condition else ""
            rows.append(
                f"| {system} | {condition}{configured} | {c.eta0:g} | {c.dt:g} | **{c.c_star:.4g}** | {c.stopped_by} "
                f"| {res['finest']:.3g} of radius {res['radius']:.4g}; {res['cells']:,} of {res['max_cells']:,} cells "
                f"| {c.time_s:.2f} "
                f"({c.cpu_s:.2f} CPU) | {c.c_estimate:.4g} ({res['samples']:,} states, {c.estimate_time_s:.2f} s) "
                f"| {c.share_inside:.1%} of {c.starts:,} ({_beyond(c)}) "
                f"| {_x(w.x)}, V {w.V:.4g}, {w.margin:.3g} V/s "
                f"| {_eta(c.eta0_all_starts)} (estimate {_eta(c.eta0_all_starts_estimate)}) |")
            details.append(f"- **{system}, {condition}**: " + (
                "none." if not c.disagreements else "; ".join(
                    f"{d['kind']} at x = {_x(d['x'])}, V = {d['V']:.4g}, condition {d['margin']:.3g} V/s"
                    for d in c.disagreements) + "."))
            method = c.method

    lines = [
        "# The certified region at the paper's parameters",
        "",
        f"`sacclf bench certify` (`python benchmarks/certify_bench.py`; for each system the same as "
        f"`sacclf check --env SYSTEM --preset paper --condition both --max-cells N`, N its budget below) on "
        f"{platform.machine()}, Python {platform.python_version()}, {datetime.date.today().isoformat()} "
        f"(load average {load_start} at the start, {_load()} at the end, on {os.cpu_count()} cores). The paper "
        f"preset's configuration of each system (`PAPER_OVERRIDES`: its CLF design, eta0 and step), the nominal "
        f"model, the actuator box; {args.starts:,} shared start states (episode i's from "
        f"`reset(seed=7000000 + i)`), {args.samples:,} states in the sampled estimate.",
        "",
        "*c\\**: every state with V(e) <= c\\* has a command in the box that meets the condition at eta0 "
        "without slack (the method's guarantee and its proviso: "
        "[the certified region](../../docs/safety-filter.md#the-certified-region)). *stopped by*: what ended "
        "the search (`resolution`: a cell at the finest width could not be bounded; `limit`: the search's "
        "outer level, 10x the largest V of the starts, was reached; `max_cells`: the budget). *resolution*: "
        "the finest cell width, relative to the search radius sqrt(c_limit) and to a face, and the cells "
        f"bounded of the budget ({MAX_CELLS['nct']:,} for NCT, sacclf check's default; {MAX_CELLS['satellite']:,} "
        "for the satellite's six error dimensions). *time*: the certificate's wall-clock seconds (its CPU "
        "seconds in brackets; the machine is shared). *estimate*: the least V of a sampled state where no "
        "command tried meets the condition. "
        "*starts inside*: the share of the starts with V <= c\\*, and in brackets those beyond the least V "
        "of a state found where no command tried meets the condition (outside whatever the budget). *worst "
        "start*: the start of the largest V, and the condition's value at the best command found there "
        "(<= 0: met). *eta0 for every start*: the largest eta0, certified, at which the region holds every "
        "start.",
        "",
        "| system | condition | eta0 1/s | dt s | c\\* | stopped by | resolution | time s | estimate | starts inside "
        "| worst start x0, V, condition | eta0 for every start |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        f"Method: {method}.",
        "",
        "## Where the estimate and the certificate disagree",
        "",
        "*uncertified*: a state below the estimate the search could not certify (where it stopped); *missed by "
        "the estimate*: an infeasible state the search found below the estimate's level; *contradiction*: a "
        "sampled state inside c\\* where no command tried met the condition (never expected). At most 5 of each.",
        "",
        *details,
        "",
    ]
    publish(args.out, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
