r"""The adaptation law of the CLF decay rate :math:`\eta(t)`.

The filter predicts, with the nominal model, what V will be after the step it commands; the
plant then shows what V really became. Their mismatch per unit time,

.. math::  m_k = \frac{V(e(x_{k+1})) - V(e(\hat x_{k+1}))}{\Delta t},

with :math:`\hat x_{k+1}` the nominal RK4 prediction from :math:`x_k` under the held command,
is positive when the unknown dynamics push V up (destabilise) and negative when they help. The
gain follows the first-order law

.. math::  \dot k_\eta = \omega_\eta \left( \frac{m}{\eta_0 V + \epsilon} - k_\eta \right),
           \qquad \eta = \eta_0 (1 + k_\eta),

discretised exactly for a target held over the step, and clamped to
``[k_eta_min, k_eta_max]`` so that :math:`\eta \in [\eta_0(1 + k_{\eta,min}),
\eta_0(1 + k_{\eta,max})]` stays positive. A destabilising bias therefore raises :math:`\eta`
(the paper's intent; its printed sign of :math:`\delta` would lower it).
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
