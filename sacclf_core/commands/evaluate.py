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
                    "without it, saturated LQR and the filter alone, from the shared start states (episode i from "
                    "reset(seed=7000000 + i), as training's final evaluation, simulate, the dashboard and the "
                    "studies). Prints the mean state cost J, total cost J_total (state + control) and return "
                    "(-J_total) per controller, with a legend. Writes RUN_DIR/evaluation.json.",
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="the run directory (its config.json and checkpoints)")
    p.add_argument("--episodes", type=_positive_int, default=None,
                   help="episodes per controller (default: the run's eval_episodes, as its final evaluation)")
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
        sel = out["selection"]
        policy = "" if not sel or sel.get("step") is None else f", the policy selected at step {sel['step']:,}"
        print(f"{out['run_dir']} at step {out['step']:,} ({out['checkpoint']}{policy}):")
        print_evaluation(out["results"], seed=out["seed"])
    return 0


__all__ = ["register", "run"]
