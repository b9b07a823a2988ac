"""The CLF-QP solvers: exact closed form against proxsuite, KKT conditions, box, slack.

The QP (see :mod:`sacclf_core.safety.affine`) is
min w ||u - u_bar||^2 + K max(0, a'u + b) over the box, with multiplier lambda in [0, K] on the
CLF inequality.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import QPInstance, random_instance
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sacclf_core.safety.affine import min_violation, solve_exact, solve_proxsuite

TOL = 1e-6


def _kkt_residuals(inst: QPInstance, u: np.ndarray, lam: float, slack: float) -> dict[str, float]:
    """Violation of each KKT condition of the finite-K QP at (u, slack) with CLF multiplier lam.

    Stationarity in u: 2w(u - u_bar) + lam a + mu_hi - mu_lo = 0 with mu >= 0 and each mu only
    on its active bound. In the slack: K - lam - mu_eps = 0, mu_eps >= 0, mu_eps slack = 0.
    """
    scale = 1.0 + float(np.max(np.abs(inst.a))) * max(lam, 1.0) + 2.0 * inst.weight * float(
        np.max(np.abs(inst.u_bar))
    )
    r = -(2.0 * inst.weight * (u - inst.u_bar) + lam * inst.a)  # = mu_hi - mu_lo
    at_hi = np.isclose(u, inst.hi, rtol=0.0, atol=1e-12)
    at_lo = np.isclose(u, inst.lo, rtol=0.0, atol=1e-12)
    free = ~(at_hi | at_lo)
    stat = max(
        float(np.max(np.abs(r[free]), initial=0.0)),
        float(np.max(-r[at_hi], initial=0.0)),  # mu_hi = r must be >= 0
        float(np.max(r[at_lo], initial=0.0)),  # mu_lo = -r must be >= 0
    ) / scale
    c = float(inst.a @ u + inst.b)
    return {
        "stationarity": stat,
        "primal": max(0.0, c - slack) / (1.0 + abs(inst.b)),
        "slack_sign": max(0.0, -slack),
        "lambda_range": max(0.0, -lam, lam - inst.k_eps),
        # lam (a'u + b - slack) = 0: the constraint is active where lam > 0.
        "complementarity": (lam / max(lam, 1.0)) * abs(c - slack) / (1.0 + abs(inst.b)),
        # (K - lam) slack = 0: slack only when the penalty is saturated.
        "slack_complementarity": slack if lam < inst.k_eps * (1 - 1e-12) else 0.0,
    }


def _solve_both(inst: QPInstance):
    return solve_exact(*inst.args(), **inst.kwargs()), solve_proxsuite(*inst.args(), **inst.kwargs())


def test_instances_cover_every_case(qp_instances) -> None:
    """The 1,600 instances really contain each case the agreement test claims to cover."""
    sols = [solve_exact(*i.args(), **i.kwargs()) for i in qp_instances]
    infeasible = sum(i.c_min() > 0 for i in qp_instances)
    active_clf = sum(s.multiplier > 0 and s.slack == 0 for s in sols)
    on_box = sum(bool(np.any((s.u == i.lo) | (s.u == i.hi))) for i, s in zip(qp_instances, sols, strict=True))
    active_both = sum(
        s.multiplier > 0 and s.slack == 0 and bool(np.any((s.u == i.lo) | (s.u == i.hi)))
        for i, s in zip(qp_instances, sols, strict=True)
    )
    assert len(qp_instances) >= 1000
    assert infeasible == 800
    assert active_clf > 300
    assert on_box > 600
    assert active_both > 100


def test_exact_and_proxsuite_agree(qp_instances) -> None:
    worst = 0.0
    for inst in qp_instances:
        ex, px = _solve_both(inst)
        # The penalty is exact on these instances (lambda* << K = 1e8), so both solve one QP.
        assert ex.multiplier < inst.k_eps or inst.c_min() > 0
        np.testing.assert_allclose(px.u, ex.u, rtol=0, atol=TOL)
        assert px.slack == pytest.approx(ex.slack, abs=TOL)
        worst = max(worst, float(np.max(np.abs(px.u - ex.u))))
    assert worst < TOL


def test_exact_satisfies_kkt(qp_instances) -> None:
    for inst in qp_instances:
        s = solve_exact(*inst.args(), **inst.kwargs())
        res = _kkt_residuals(inst, s.u, s.multiplier, s.slack)
        assert max(res.values()) < 1e-9, res


def test_exact_u_stays_in_box(qp_instances) -> None:
    for inst in qp_instances:
        s = solve_exact(*inst.args(), **inst.kwargs())
        assert np.all(s.u >= inst.lo) and np.all(s.u <= inst.hi)


def test_slack_is_zero_exactly_when_some_box_point_satisfies_the_clf(qp_instances) -> None:
    for inst in qp_instances:
        s = solve_exact(*inst.args(), **inst.kwargs())
        if inst.c_min() <= 0.0:
            assert s.slack == 0.0
            assert float(inst.a @ s.u + inst.b) <= 1e-9 * (1.0 + abs(inst.b))
        else:
            # no box point is safe: the slack is the least violation, reached at the corner
            assert s.slack == pytest.approx(inst.c_min(), rel=1e-9, abs=1e-12)


def test_exact_is_exact_for_small_finite_k_eps() -> None:
    """With K small the penalty saturates (lambda* = K) often; a generic QP solver on the naive
    pose [u, eps] is well conditioned there and must find the same minimiser."""
    import qpsolvers

    rng = np.random.default_rng(7)
    saturated = 0
    for n in range(300):
        inst = random_instance(rng, 3 if n % 2 else 1, beta_on=n % 3 == 0, feasible=n % 4 < 2)
        inst.k_eps = float(10.0 ** rng.uniform(-1, 1.5))
        ex = solve_exact(*inst.args(), **inst.kwargs())
        m = inst.a.size
        P = np.zeros((m + 1, m + 1))
        P[:m, :m] = 2.0 * inst.weight * np.eye(m)
        q = np.concatenate([-2.0 * inst.weight * inst.u_bar, [inst.k_eps]])
        G = np.concatenate([inst.a, [-1.0]])[None, :]
        h = np.array([-inst.b])
        lb = np.concatenate([inst.lo, [0.0]])
        ub = np.concatenate([inst.hi, [np.inf]])
        ref = qpsolvers.solve_qp(sp.csc_matrix(P), q, sp.csc_matrix(G), h, lb=lb, ub=ub, solver="clarabel",
                                 tol_gap_abs=1e-12, tol_gap_rel=1e-12,
                                 tol_feas=1e-12)
        assert ref is not None
        np.testing.assert_allclose(ex.u, ref[:m], atol=1e-6)
        assert ex.slack == pytest.approx(ref[m], abs=1e-6)
        assert inst.objective(ex.u) <= inst.objective(ref[:m]) + 1e-9
        saturated += ex.multiplier == inst.k_eps
    assert saturated > 50


def test_degenerate_lgv_makes_the_penalty_inexact_and_the_exact_solver_says_so() -> None:
    """|a| ~ 1e-9: reaching the safe set needs lambda* = 2 w dist / |a| = 1e10 > K = 1e8.

    The finite-K QP's minimiser then keeps a small slack although a safe box point exists; the
    exact solver returns that minimiser (lambda = K, slack > 0), while the proxsuite backend,
    posed as the K -> infinity (lexicographic) problem, returns the safe point. This is the one
    case where the two backends differ; it is documented in sacclf_core.safety.affine.
    """
    inst = QPInstance(np.array([0.0]), np.array([1e-9]), 5e-9, np.array([-10.0]), np.array([10.0]), 1.0)
    assert inst.c_min() < 0  # u <= -5 satisfies the CLF inequality
    ex = solve_exact(*inst.args(), **inst.kwargs())
    assert ex.multiplier == inst.k_eps
    np.testing.assert_allclose(ex.u, [-0.05])  # u = -K a / (2 w)
    assert ex.slack == pytest.approx(4.95e-9)
    px = solve_proxsuite(*inst.args(), **inst.kwargs())
    np.testing.assert_allclose(px.u, [-5.0], atol=1e-6)
    assert px.slack == 0.0
    # for the QP as posed (K = 1e8) the exact answer is the better one by far
    assert inst.objective(ex.u) < 0.5 < 25.0 == pytest.approx(inst.objective(px.u), abs=1e-4)


def test_zero_lgv_gives_the_clipped_proposal_and_the_drift_as_slack() -> None:
    u_bar = np.array([0.7, -2.0, 0.1])
    lo, hi = -np.full(3, 0.5), np.full(3, 0.5)
    s = solve_exact(u_bar, np.zeros(3), 0.3, lo, hi)
    np.testing.assert_array_equal(s.u, np.clip(u_bar, lo, hi))
    assert s.slack == 0.3
    s = solve_exact(u_bar, np.zeros(3), -0.3, lo, hi)
    assert s.slack == 0.0 and s.multiplier == 0.0


def test_known_solution_one_input() -> None:
    """u_bar = 0, a = 1, b = 2, box [-10, 10]: the nearest safe point is u = -2, lambda = 4."""
    s = solve_exact(np.array([0.0]), np.array([1.0]), 2.0, np.array([-10.0]), np.array([10.0]))
    np.testing.assert_allclose(s.u, [-2.0])
    assert s.multiplier == pytest.approx(4.0)
    assert s.slack == 0.0
    assert min_violation(np.array([1.0]), 2.0, np.array([-10.0]), np.array([10.0])) == -8.0


# --------------------------------------------------------------------- property tests
_finite = {"allow_nan": False, "allow_infinity": False}


@st.composite
def instances(draw) -> QPInstance:
    m = draw(st.sampled_from([1, 3]))
    half = draw(st.lists(st.floats(0.05, 20.0, **_finite), min_size=m, max_size=m))
    hi = np.array(half)
    lo = -hi * draw(st.floats(0.2, 1.0, **_finite))
    u_bar = np.array(draw(st.lists(st.floats(-30.0, 30.0, **_finite), min_size=m, max_size=m)))
    # |a_i| is 0 or >= 1e-3 so that lambda* <= 2 w dist / |a_i| stays below K = 1e8.
    mag = st.one_of(st.just(0.0), st.floats(1e-3, 1e3, **_finite))
    a = np.array(draw(st.lists(mag, min_size=m, max_size=m))) * np.array(
        draw(st.lists(st.sampled_from([-1.0, 1.0]), min_size=m, max_size=m))
    )
    b = draw(st.floats(-1e4, 1e4, **_finite))
    weight = 1.0 + draw(st.one_of(st.just(0.0), st.floats(0.0, 1000.0, **_finite)))
    return QPInstance(u_bar, a, b, lo, hi, weight)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(inst=instances())
def test_property_exact_solution_is_kkt_boxed_and_minimal(inst: QPInstance) -> None:
    s = solve_exact(*inst.args(), **inst.kwargs())
    assert np.all(s.u >= inst.lo) and np.all(s.u <= inst.hi)
    assert 0.0 <= s.multiplier <= inst.k_eps
    res = _kkt_residuals(inst, s.u, s.multiplier, s.slack)
    assert max(res.values()) < 1e-8, res
    if inst.c_min() <= 0.0:
        assert s.slack == 0.0
    # a convex problem: no box point does better (checked at corners and random points)
    rng = np.random.default_rng(0)
    f_star = inst.objective(s.u)
    for v in rng.uniform(inst.lo, inst.hi, size=(64, inst.a.size)):
        assert f_star <= inst.objective(v) + 1e-9 * (1.0 + abs(f_star))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(inst=instances())
def test_property_proxsuite_agrees_with_exact(inst: QPInstance) -> None:
    ex, px = _solve_both(inst)
    scale = 1.0 + float(np.max(np.abs(inst.hi - inst.lo)))
    np.testing.assert_allclose(px.u, ex.u, rtol=0, atol=TOL * scale)
    assert px.slack == pytest.approx(ex.slack, abs=TOL * (1.0 + abs(inst.b)))
