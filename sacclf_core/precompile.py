"""Compile the numba kernels into numba's on-disk cache now: ``python -m sacclf_core.precompile``.

The kernels are those a default run of a built-in system calls (an episode of each environment,
filtered and monitored, a few steps of the filter's Python path and an evaluation the kernel runs
whole, :mod:`sacclf_core.training.fast_eval`, compile them) and the
filter-aware update's projection (its float32 variant, the one SB3's networks use): 45-90 s on a
2-core machine; a process that finds them in the cache loads them in a few seconds.
``scripts/setup.sh`` runs this after installing, and the Docker image at build time (into
``NUMBA_CACHE_DIR``, which its user can read and extend), so that the first dashboard run starts
from the cache rather than compiling.
"""

from __future__ import annotations

import time


def precompile() -> float:
    """Step each built-in system's default environments (filtered, as a run trains; monitored, as
    the dashboard's reference runs) and its filter's Python path, and warm the projection up;
    returns the seconds taken."""
    import numpy as np

    from sacclf_core.baselines import LQRController
    from sacclf_core.config import RunConfig
    from sacclf_core.evaluation import state_feedback_controller
    from sacclf_core.safety.filter import CLFQPFilter
    from sacclf_core.training.build import build_clf, build_env, build_system, observes_constraint
    from sacclf_core.training.evaluate import evaluate_controller
    from sacclf_core.training.projection import warm_up

    t0 = time.perf_counter()
    for name in ("nct", "satellite"):
        config = RunConfig.for_env(name)
        system = build_system(config.env)
        clf = build_clf(system, config.clf)
        for use_filter in (True, False):
            env = build_env(system, clf, config.env, config.filter, use_filter=use_filter,
                            constraint_obs=use_filter and observes_constraint(config))
            env.action_space.seed(0)
            env.reset(seed=0)
            for _ in range(config.env.horizon):  # an episode: the learned model acts after some steps
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                if terminated or truncated:
                    env.reset()
            env.close()
        # the Python path (user systems, an evaluation's parameter holder) calls kernels of its own
        flt = CLFQPFilter(system, clf, config.filter, dt=config.env.dt, compiled=False)
        rng = np.random.default_rng(0)
        x = system.sample_initial_state(rng)
        for _ in range(20):
            u = flt.filter(x, rng.uniform(system.action_low, system.action_high)).u
            x = system.step(x, u, config.env.dt)
            flt.observe(x)
        # the evaluations' kernel (one specialisation for every plant, policy and filter setting)
        evaluate_controller(state_feedback_controller(LQRController(system, clf)), system, clf, config.env,
                            config.filter, use_filter=True, episodes=1, seed=0)
    warm_up()
    return time.perf_counter() - t0


def main() -> int:
    print(f"numba kernels compiled or loaded from the cache in {precompile():.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
