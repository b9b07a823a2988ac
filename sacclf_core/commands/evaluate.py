"""``sacclf evaluate RUN_DIR``: deterministic rollouts of a run's policy, with and without the filter, and LQR."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from sacclf_core.commands.train import _positive_int


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "evaluate", help="evaluate a run's policy (with and without the filter) against LQR",
        description="Load RUN_DIR's latest checkpoint and roll out the deterministic policy with the CLF-QP filter, "
                    "without it, and the LQR baseline, from the same initial states. Writes RUN_DIR/evaluation.json.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="the run directory (its config.json and checkpoints)")
    p.add_argument("--episodes", type=_positive_int, default=10, help="episodes per controller (default 10)")
    p.add_argument("--checkpoint", type=Path, help="a checkpoint directory instead of the latest")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sacclf_core.commands.train import print_evaluation
    from sacclf_core.training.evaluate import evaluate_run_dir
    from sacclf_core.training.record import write_json_atomic

    out = evaluate_run_dir(args.run_dir, episodes=args.episodes, checkpoint=args.checkpoint)
    write_json_atomic(Path(args.run_dir) / "evaluation.json", out)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{out['run_dir']} at step {out['step']} ({out['checkpoint']}), {out['episodes']} episodes each:")
        print_evaluation(out["results"])
    return 0


__all__ = ["register", "run"]
