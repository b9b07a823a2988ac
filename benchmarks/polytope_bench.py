"""What input limits beyond the box cost per filter step: the polytope solver against the box's exact solvers.

``sacclf bench polytope`` (this script) runs the PVTOL example (``examples/pvtol.py``: the thrust
cone |F1| <= 0.1 F2 as two rows A u <= b) through the filter, with the cone (the polytope solver,
``sacclf_core.safety.polytope``) and with the same plant's box alone (the exact solvers; both on
the Python path, as every user system), for two proposers: uniformly random commands in the box
(the hardest: most break the cone) and saturated LQR (a good policy's commands). Each episode
starts from the system's start states (seeded), the plant integrates the applied command, and
each ``filter()`` call is timed in the calling thread's CPU time (``time.thread_time``, which a
loaded machine's other processes do not inflate). It writes ``benchmarks/results/polytope.md``.

Usage::

    python benchmarks/polytope_bench.py                 # the committed table
    python benchmarks/polytope_bench.py --episodes 2    # a quick look
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from _report import publish  # noqa: E402

from examples.pvtol import PVTOL  # noqa: E402
from sacclf_core import CLFQPFilter, FilterParams, design_clf  # noqa: E402
from sacclf_core.baselines import LQRController  # noqa: E402
from sacclf_core.envs import ControlEnv  # noqa: E402


class BoxOnlyPVTOL(PVTOL):
    """The PVTOL with its box alone (no cone): the exact solvers' reference."""

    name = "pvtol-box"

    def input_constraints(self, x):
        return None


def measure(plant: PVTOL, proposer: str, condition: str, episodes: int, horizon: int) -> dict[str, float]:
    """CPU time of each filter() call over ``episodes`` closed-loop episodes, and what the steps did."""
    clf = design_clf(plant)
    flt = CLFQPFilter(plant, clf, FilterParams(condition=condition))
    lqr = LQRController(plant, clf)
    env = ControlEnv(plant, horizon=horizon)
    rng = np.random.default_rng(0)
    times, active, slack, cone = [], 0, 0, 0
    for ep in range(episodes):
        _, info = env.reset(seed=ep)
        flt.reset()
        x, done = info["x"], False
        while not done:
            u_rl = rng.uniform(plant.action_low, plant.action_high) if proposer == "random" else lqr(x)
            t0 = time.thread_time()
            res = flt.filter(x, u_rl)
            times.append(time.thread_time() - t0)
            active += res.intervened or not np.array_equal(res.u, u_rl)
            slack += res.slack > 0.0
            cone += abs(res.u[0]) > 0.1 * res.u[1] * (1.0 + 1e-9)
            _, _, terminated, truncated, info = env.step(env.normalized_action(res.u))
            flt.observe(info["x"])
            x, done = info["x"], terminated or truncated
    t = np.array(times) * 1e3
    return {"steps": len(t), "mean": float(t.mean()), "median": float(np.median(t)), "p99": float(np.percentile(t, 99)),
            "active": active / len(t), "slack": slack / len(t), "cone": cone, "fallbacks": flt.fallbacks.total()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=5, help="episodes per row (default 5)")
    p.add_argument("--horizon", type=int, default=200, help="steps per episode (default 200)")
    p.add_argument("--out", type=Path, default=HERE / "results" / "polytope.md", help="the table's file")
    args = p.parse_args(argv)
    # compile the enumeration kernel (or load numba's cache) before anything is timed
    measure(PVTOL(), "random", "sampled", 1, 5)
    load = os.getloadavg()[0]
    rows = []
    for condition in ("sampled", "continuous"):
        for proposer in ("random", "lqr"):
            for plant, limits in ((PVTOL(), "box + cone (polytope solver)"), (BoxOnlyPVTOL(), "box only (exact)")):
                r = measure(plant, proposer, condition, args.episodes, args.horizon)
                rows.append(f"| {condition} | {proposer} | {limits} | {r['steps']} | {r['mean']:.3f} | "
                            f"{r['median']:.3f} | {r['p99']:.3f} | {100 * r['active']:.1f} % | "
                            f"{100 * r['slack']:.1f} % | {r['cone']} | {r['fallbacks']} |")
    cmd = " ".join(["python benchmarks/polytope_bench.py", *(argv if argv is not None else sys.argv[1:])])
    publish(args.out, [
        "# Input limits beyond the box: the cost per filter step", "",
        f"`{cmd}` on {platform.machine()}, Python {platform.python_version()}, {time.strftime('%Y-%m-%d')} (load",
        f"average {load:.1f} at the start, {os.getloadavg()[0]:.1f} at the end, on {os.cpu_count()} cores): the",
        "PVTOL example through `CLFQPFilter.filter` (the Python path, the learned model on), each call in the",
        "calling thread's CPU time. *box + cone*: the thrust cone |F1| <= 0.1 F2 as two rows, solved by the",
        "polytope solver; *box only*: the same plant without the cone, solved by the exact box solvers.",
        "*changed*: steps whose command differs from the proposal; *slack*: steps that needed slack;",
        "*outside cone*: applied commands with |F1| > 0.1 F2 (the box-only rows show how often the cone",
        "would be broken without it).", "",
        "| condition | proposer | limits | steps | mean ms | median ms | p99 ms | changed | slack | outside cone "
        "| fallbacks |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        *rows, ""])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
