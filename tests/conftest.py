"""Shared fixtures."""

from __future__ import annotations

import numpy as np
import pytest

import sacclf_core
from sacclf_core import design_clf, make_system


@pytest.fixture(params=["nct", "satellite"])
def system_name(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def system(system_name: str) -> sacclf_core.ControlAffineSystem:
    return make_system(system_name)


@pytest.fixture
def clf(system: sacclf_core.ControlAffineSystem) -> sacclf_core.QuadraticCLF:
    return design_clf(system)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


# --------------------------------------------------------------------- random CLF-QP instances
class QPInstance:
    """One CLF-QP: min w ||u - u_bar||^2 + k_eps max(0, a'u + b) on the box [lo, hi]."""

    def __init__(self, u_bar, a, b, lo, hi, weight, k_eps=1e8) -> None:
        self.u_bar, self.a, self.b, self.lo, self.hi = u_bar, a, float(b), lo, hi
        self.weight, self.k_eps = float(weight), float(k_eps)

    def __repr__(self) -> str:
        return (f"QPInstance(u_bar={self.u_bar.tolist()}, a={self.a.tolist()}, b={self.b!r}, lo={self.lo.tolist()}, "
                f"hi={self.hi.tolist()}, weight={self.weight!r}, k_eps={self.k_eps!r})")

    def kwargs(self) -> dict:
        return {"weight": self.weight, "k_eps": self.k_eps}

    def args(self) -> tuple:
        return self.u_bar, self.a, self.b, self.lo, self.hi

    def c_min(self) -> float:
        """min over the box of a'u + b: feasible when <= 0."""
        return float(self.b + np.sum(np.minimum(self.a * self.lo, self.a * self.hi)))

    def objective(self, u: np.ndarray) -> float:
        return self.weight * float((u - self.u_bar) @ (u - self.u_bar)) + self.k_eps * max(
            0.0, float(self.a @ u + self.b)
        )


def random_instance(rng: np.random.Generator, m: int, *, beta_on: bool, feasible: bool) -> QPInstance:
    """A random instance shaped like the filter's: a box like the actuators, u_bar near or outside it.

    ``feasible`` picks b so that the CLF inequality holds somewhere on the box (or nowhere).
    """
    u_max = 0.5 if m == 3 else 10.0
    hi = u_max * rng.uniform(0.5, 1.5, size=m)
    lo = -u_max * rng.uniform(0.5, 1.5, size=m)
    u_bar = rng.uniform(1.3 * lo, 1.3 * hi)  # sometimes outside the box (an unclipped proposal)
    a = rng.normal(size=m) * 10.0 ** rng.uniform(-2, 2)
    if m == 3 and rng.random() < 0.1:
        a[rng.integers(m)] = 0.0  # an input that does not act on V
    a_min = float(np.sum(np.minimum(a * lo, a * hi)))  # min of a'u over the box
    scale = float(np.abs(a) @ np.maximum(hi, -lo))
    # feasible: c_min in [-2 scale, 0], from "u_bar already safe" to "only a corner is safe"
    margin = -(rng.uniform(0.0, 1.0) ** 2) * 2.0 * scale if feasible else rng.uniform(1e-3, 1.0) * scale
    b = -a_min + margin
    weight = 1.0 + (rng.uniform(0.1, 20.0) if beta_on else 0.0)
    return QPInstance(u_bar, a, b, lo, hi, weight)


@pytest.fixture(scope="session")
def qp_instances() -> list[QPInstance]:
    """1,600 seeded instances: m in {1, 3} x beta on/off x feasible/infeasible, 200 each."""
    rng = np.random.default_rng(20261214)
    out = []
    for m in (1, 3):
        for beta_on in (False, True):
            for feasible in (True, False):
                out += [random_instance(rng, m, beta_on=beta_on, feasible=feasible) for _ in range(200)]
    return out
