"""Compile the numba kernels into numba's on-disk cache now: ``python -m sacclf_core.precompile``.

The kernels are the filter's compiled step for the built-in systems and the filter-aware update's
projection (its float32 variant, the one SB3's networks use). Compiling them takes about 45 s on
a quiet 2-core machine; a process that finds them in the cache loads them in about a second.
``scripts/setup.sh`` runs this after installing, and the Docker image at build time (into
``NUMBA_CACHE_DIR``, which its user can read and extend), so that the first dashboard run starts
from the cache rather than compiling.
"""

from __future__ import annotations

import time


def precompile() -> float:
    """Build a filter for each built-in system and warm the projection up; returns the seconds taken."""
    from sacclf_core import CLFQPFilter, design_clf, make_system
    from sacclf_core.training.projection import warm_up

    t0 = time.perf_counter()
    for name in ("nct", "satellite"):
        system = make_system(name)
        CLFQPFilter(system, design_clf(system))
    warm_up()
    return time.perf_counter() - t0


def main() -> int:
    print(f"numba kernels compiled or loaded from the cache in {precompile():.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
