"""``sacclf bench NAME``: run a benchmark (filter, train, train_vec, dashboard, sweep, sampled, learning,
eval, mismatch, polytope, certify, run, time_to_quality, startup).

The scripts live in ``benchmarks/`` at the top of the repository (beside ``sacclf_core/``); each
writes its table to ``benchmarks/results/<name>.md``. Options after the benchmark's name go to
the script (``sacclf bench filter --help`` lists them). An installed package without the
repository checkout has no benchmarks; the command then says so.

Examples::

    sacclf bench filter
    sacclf bench filter --instances 50
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path
from typing import Any

from sacclf_core.errors import ConfigError

#: benchmark name -> script, relative to the repository's ``benchmarks/`` directory.
BENCHMARKS: dict[str, str] = {
    "filter": "filter_bench.py",
    "train": "train_bench.py",
    "train_vec": "vec_train_bench.py",
    "dashboard": "dashboard_bench.py",
    "sweep": "sweep_bench.py",
    "sampled": "sampled_bench.py",
    "learning": "learning_bench.py",
    "eval": "eval_bench.py",
    "mismatch": "mismatch_bench.py",
    "polytope": "polytope_bench.py",
    "certify": "certify_bench.py",
    "run": "run_bench.py",
    "time_to_quality": "time_to_quality.py",
    "startup": "startup_bench.py",
}


def benchmarks_dir() -> Path:
    """The repository's ``benchmarks/`` directory (beside the ``sacclf_core`` package)."""
    import sacclf_core

    return Path(sacclf_core.__file__).resolve().parent.parent / "benchmarks"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "bench",
        help="run a benchmark (filter, train, train_vec, dashboard, sweep, sampled, learning, eval, mismatch, "
             "polytope, certify, run, time_to_quality, startup) and write benchmarks/results/<name>.md",
        description="Run one of the benchmark scripts under benchmarks/; options after the name go to the script.",
    )
    p.add_argument("name", choices=sorted(BENCHMARKS), help="which benchmark")
    p.add_argument("script_args", nargs=argparse.REMAINDER, help="options for the benchmark script")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    script = benchmarks_dir() / BENCHMARKS[args.name]
    if not script.is_file():
        raise ConfigError(
            f"benchmark {args.name!r} needs {script}, which does not exist; the benchmarks ship with the "
            f"repository checkout, not with an installed package"
        )
    return subprocess.call([sys.executable, str(script), *args.script_args])
