"""``sacclf study``: reproduce the paper's studies (figures, tables, per-run summaries).

Examples::

    sacclf study clf-design --profile quick --out results/quick
    sacclf study all --profile paper --workers 2 --out docs/results/paper5 --page docs/RESULTS.md
    sacclf study adaptive --profile paper --backend ray --address auto        # on a Ray cluster
    sacclf study all --profile paper --out docs/results/paper5 --page docs/RESULTS.md --render-only

Runs that share a configuration are run once; a stopped study resumes where it stopped (runs
with a summary in ``OUT/summaries`` are skipped).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

STUDY_CHOICES = ("clf-design", "adaptive", "smoothing", "safety", "all")
#: Where the runs of ``sacclf bench learning`` keep their summaries: the budget estimate's references.
DEFAULT_REFERENCES = Path("benchmarks") / "results" / "learning" / "summaries"


def _int_in(low: int, high: int) -> Any:
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer in [{low}, {high}], got {text!r}") from None
        if not low <= v <= high:
            raise argparse.ArgumentTypeError(f"must be an integer in [{low}, {high}], got {v}")
        return v
    return parse


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "study", help="run the paper's studies and write figures and tables",
        description="Run one of the paper's studies (or all): training runs in parallel worker processes, "
                    "once per configuration, resumable; then PNG figures, CSV and Markdown tables.",
    )
    p.add_argument("name", choices=STUDY_CHOICES, help="which study")
    p.add_argument("--env", action="append", metavar="SYSTEM",
                   help="system to run the study on (repeatable): nct, satellite or a user's System subclass as "
                        "module:Class (default nct and satellite; a user's system runs the NCT profile sizes)")
    p.add_argument("--profile", choices=("quick", "paper"), default="quick",
                   help="quick: minutes, tiny nets; paper: the sizes docs/RESULTS.md reports (default quick)")
    p.add_argument("--seeds", type=_int_in(1, 100), help="seeds per configuration (default: the profile's)")
    p.add_argument("--workers", type=_int_in(1, 64),
                   help="runs at once: worker processes (default 1), or Ray tasks in flight "
                        "(default: the cluster's CPUs)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: a process pool on this machine (default); ray: Ray tasks (pip install '.[ray]')")
    p.add_argument("--address", metavar="auto|HOST:PORT",
                   help="Ray only: join a running cluster ('auto' = the one `ray start --head` started on this "
                        "machine); without it a local Ray instance is started")
    p.add_argument("--retries", type=_int_in(0, 10), default=1,
                   help="extra attempts of a failed run before it is reported (default 1)")
    p.add_argument("--out", type=Path, help="output directory (default results/studies/<profile>)")
    p.add_argument("--render-only", action="store_true",
                   help="run nothing; redraw figures and tables from the summaries in --out")
    p.add_argument("--page", type=Path, metavar="MARKDOWN",
                   help="rewrite the studies block ('<!-- studies:begin' ... '<!-- studies:end -->') of this page "
                        "from the summaries: configurations, budgets, headline, figures, tables, verdicts")
    p.add_argument("--references", type=Path, action="append", metavar="DIR",
                   help="summaries directory of earlier runs for the page's budget estimate (repeatable; default "
                        f"{DEFAULT_REFERENCES} when it exists)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sacclf_core.errors import ConfigError
    from sacclf_core.studies import resolve_workers, run_studies
    from sacclf_core.studies.backends import make_backend

    out = args.out or Path("results") / "studies" / args.profile

    def progress(done: int, total: int, task: Any, outcome: Any) -> None:
        mark = "FAILED" if outcome.status == "failed" else f"{outcome.wall_time:6.1f} s"
        print(f"[{done}/{total}] {task.name:<40} {mark}", flush=True)

    references = args.references or ([DEFAULT_REFERENCES] if DEFAULT_REFERENCES.is_dir() else [])
    for ref in references:
        if not ref.is_dir():
            raise ConfigError(f"--references must be a directory of summaries, got {str(ref)!r}")
    workers = resolve_workers(out, args.workers, run=not args.render_only)
    command = " ".join(["sacclf study", args.name, "--profile", args.profile,
                        *(["--seeds", str(args.seeds)] if args.seeds else []),
                        "--workers", str(workers), "--out", out.as_posix(),
                        *(["--page", args.page.as_posix()] if args.page else [])])
    backend = make_backend(args.backend, workers=args.workers, address=args.address)
    results = run_studies([args.name], args.profile, out_dir=out, seeds=args.seeds, workers=workers,
                          run=not args.render_only, progress=progress, backend=backend, retries=args.retries,
                          envs=args.env, page=args.page, references=references, command=command)
    missing = 0
    for name, res in results.items():
        missing += res.missing
        print(f"{name}: {len(res.rows)} table rows, {len(res.figures)} figures"
              + (f", {res.missing} run(s) missing" if res.missing else ""))
        for p in [*res.figures, *res.tables]:
            print(f"  {p}")
    if missing:
        print(f"sacclf study: {missing} run(s) have no summary (failed or not run); see the log above",
              file=sys.stderr)
        return 1
    return 0
