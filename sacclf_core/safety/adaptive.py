r"""The adaptation law of the CLF decay rate eta(t): eta = eta0 (1 + k_eta), where k_eta follows the
mismatch between the V the plant reached and the V the filter predicted (first-order, at rate
omega_eta, clamped so that eta stays positive). A destabilising bias raises eta (decision 3 of
docs/ARCHITECTURE.md). The law with its maths: docs/design-notes.md#sacclf_core.safety.adaptive
and the manual's page on the safety filter.
"""

from __future__ import annotations

import math


def adapt_k_eta(
    k_eta: float,
    mismatch: float,
    V: float,
    *,
    eta0: float,
    omega_eta: float,
    eps: float,
    dt: float,
    k_min: float,
    k_max: float,
) -> float:
    """One step of the k_eta law; returns the new, clamped k_eta.

    Args:
        k_eta: current gain.
        mismatch: m = (V_measured - V_predicted) / dt in 1/s units of V.
        V: V(e) at the start of the step.
        eta0, omega_eta, eps: the law's parameters.
        dt: step length in s.
        k_min, k_max: clamp.
    """
    if omega_eta <= 0.0:
        return min(max(k_eta, k_min), k_max)
    target = mismatch / (eta0 * V + eps)
    if not math.isfinite(target):
        return min(max(k_eta, k_min), k_max)
    alpha = 1.0 - math.exp(-omega_eta * dt)
    k_new = k_eta + alpha * (target - k_eta)
    return min(max(k_new, k_min), k_max)


def eta_of(k_eta: float, eta0: float) -> float:
    """eta = eta0 (1 + k_eta)."""
    return eta0 * (1.0 + k_eta)
