"""The costs of an episode, named once for ``sacclf train``, ``evaluate``, ``simulate``, the
dashboard and the studies: from the plant's per-step integrals (:class:`~sacclf_core.envs.ControlEnv`),

* **J**, the *state cost*: the integral of r_e(x) dt (the paper's cost); key ``cost_J``;
* **J_total**, the *total cost*: state plus control cost, the integral of r_e(x) + u'Ru dt (the
  control cost on u - u_eq where the system declares a trim input); key ``J_total``;
* **return**: the sum of the rewards, -J_total; key ``return_``. A step whose cost is not finite
  is rewarded -1e6, and a record's J_total, read as -return, counts it as 1e6.

A table gives the mean over its episodes, episode i from ``reset(seed=SHARED_EVAL_SEED + i)``
(:data:`sacclf_core.training.evaluate.SHARED_EVAL_SEED`, the studies' start states) unless told
otherwise. More: docs/getting-started.md#a-first-training-run.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

#: (key in a metrics dict, printed name, definition): the three costs, in the order they are printed.
COSTS = (
    ("cost_J", "J", "state cost: the integral of r_e(x) dt over the episode (the paper's cost)"),
    ("J_total", "J_total", "total cost: state cost + control cost, the integral of r_e(x) + u'Ru dt"),
    ("return_", "return", "sum of the rewards = -J_total (a step whose cost is not finite counts -1e6)"),
)
#: the printed name of each cost key
NAMES = {key: name for key, name, _ in COSTS}


def total_cost(metrics: Mapping[str, Any]) -> float:
    """J_total of a metrics dict: its ``J_total`` if present, else minus its ``return_`` (NaN if neither)."""
    for key, sign in (("J_total", 1.0), ("return_", -1.0)):
        v = metrics.get(key)
        if v is not None:
            try:
                f = sign * float(v)
            except (TypeError, ValueError):
                continue
            return f if math.isfinite(f) else math.nan
    return math.nan


def starts(episodes: int, seed: int, *, shared: bool = True) -> str:
    """The sentence that says which episodes a number is the mean of."""
    which = "the shared start states" if shared else "the start states"
    return f"{episodes} episode{'s' if episodes != 1 else ''} from {which} reset(seed={seed} + i)"


def legend() -> list[str]:
    """The lines that explain the cost columns of a table."""
    width = max(len(name) for _, name, _ in COSTS)
    return [f"  {name:<{width}}  {text}" for _, name, text in COSTS]


__all__ = ["COSTS", "NAMES", "legend", "starts", "total_cost"]
