"""``sacclf sweep``: grid or random search over filter and SAC parameters, with seeds, locally or on Ray.

Examples::

    sacclf sweep --grid filter.eta0=0.03,0.1,0.3 --grid filter.beta=0,1 --seeds 3 --workers 2
    sacclf sweep --random 20 --range filter.eta0=0.01:1:log --range sac.learning_rate=1e-4:1e-3:log
    sacclf sweep --grid filter.omega_eta=0,0.01,1 --set env.bias=drift --backend ray --address auto

Every point x seed is one training run with the studies' profile sizes; runs go to
``OUT/runs/<key>``, their summaries to ``OUT/summaries/<key>.json``, the table and figures to
``OUT/sweep/``. Running the same command again skips the runs that have a summary; failed runs
are retried ``--retries`` times, then reported (exit status 1) while the rest goes on.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from sacclf_core.commands.study import _int_in


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "sweep", help="grid or random search over filter and SAC parameters, with seeds (local or Ray)",
        description="Train one run per parameter point and seed (on a local process pool or a Ray cluster), "
                    "resumable; then a CSV/Markdown table and figures over the swept parameters.",
    )
    p.add_argument("--env", default="nct", metavar="SYSTEM",
                   help="system: nct, satellite or a user's System subclass as module:Class (default nct; a user's "
                        "system runs the NCT profile sizes)")
    p.add_argument("--profile", choices=("quick", "paper"), default="quick",
                   help="run sizes as for `sacclf study` (default quick: tiny nets, 300 steps)")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="grid dimension, e.g. filter.eta0=0.03,0.1,0.3 (repeat for a Cartesian product)")
    p.add_argument("--random", type=_int_in(1, 10_000), metavar="N", help="draw N random points from the --range's")
    p.add_argument("--range", action="append", default=[], metavar="KEY=LOW:HIGH[:lin|log|int]",
                   help="random-search dimension, e.g. filter.eta0=0.01:1:log (repeatable)")
    p.add_argument("--sample-seed", type=_int_in(0, 2**31 - 1), default=0,
                   help="seed of the random points (the same seed draws the same points; default 0)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override for every run, e.g. total_steps=1000 or env.bias=drift (repeatable)")
    p.add_argument("--seeds", type=_int_in(1, 100), default=1, help="training seeds per point (default 1)")
    p.add_argument("--eval-episodes", type=_int_in(1, 1000),
                   help="episodes of each run's final evaluation (default: the profile's)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: a process pool on this machine (default); ray: Ray tasks (pip install '.[ray]')")
    p.add_argument("--address", metavar="auto|HOST:PORT",
                   help="Ray only: join a running cluster ('auto' = the one started on this machine by "
                        "`ray start --head`); without it a local Ray instance is started")
    p.add_argument("--workers", type=_int_in(1, 1024),
                   help="runs at once (local default 1; Ray default: the cluster's CPUs)")
    p.add_argument("--retries", type=_int_in(0, 10), default=1,
                   help="extra attempts of a failed run before it is reported (default 1)")
    p.add_argument("--out", type=Path, default=Path("results") / "sweep",
                   help="output directory (default results/sweep)")
    p.add_argument("--render-only", action="store_true",
                   help="run nothing; redraw the table and figures from the summaries in --out")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sacclf_core.studies.backends import make_backend
    from sacclf_core.studies.sweep import SweepSpec, build_sweep, parse_grid, parse_range, run_sweep

    spec = SweepSpec(env=args.env, profile=args.profile, grid=tuple(parse_grid(g) for g in args.grid),
                     ranges=tuple(parse_range(r) for r in args.range), samples=args.random or 0,
                     sample_seed=args.sample_seed, seeds=args.seeds, fixed=tuple(args.set),
                     final_eval_episodes=args.eval_episodes)
    backend = make_backend(args.backend, workers=args.workers, address=args.address)
    n_points = len(build_sweep(spec)[1])  # validates every run's configuration before anything starts
    print(f"sweep: {n_points} point(s) x {spec.seeds} seed(s) on {args.backend}", flush=True)

    def progress(done: int, total: int, task: Any, outcome: Any) -> None:
        tries = f" after {outcome.attempts} attempts" if outcome.attempts > 1 else ""
        mark = f"FAILED{tries}" if outcome.status == "failed" else f"{outcome.wall_time:6.1f} s{tries}"
        print(f"[{done}/{total}] {task.name:<50} {mark}", flush=True)

    res = run_sweep(spec, args.out, backend=backend, retries=args.retries, run=not args.render_only,
                    progress=progress)
    skipped = sum(o.status == "skipped" for o in res.outcomes)
    print(f"sweep: {len(res.rows)} table row(s), {len(res.figures)} figure(s)"
          + (f", {skipped} finished run(s) skipped" if skipped else ""))
    for p in [*res.figures, *res.tables, res.manifest]:
        print(f"  {p}")
    for task, o in res.failed:
        first = (o.error.splitlines() or ["?"])[0]
        print(f"sacclf sweep: run {task.name} ({task.key}) failed after {o.attempts} attempt(s): {first}",
              file=sys.stderr)
    if res.failed or res.missing:
        print(f"sacclf sweep: {res.missing} run(s) have no summary; run the same command again to retry them",
              file=sys.stderr)
        return 1
    return 0
