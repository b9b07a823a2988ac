"""The sampled-data CLF condition: its quadratic constraint, exact solver, cross-check, filter.

The sampled condition asks V(e(x_pred(u))) <= exp(-eta dt) V(e(x)) + eps dt over the held step
(see :mod:`sacclf_core.safety.condition`); the exact solver works on the one-dimensional dual of
min w ||u - u_bar||^2 + K max(0, q(u)) over the box (see :mod:`sacclf_core.safety.sampled`).
"""

from __future__ import annotations

import itertools
import math

import gymnasium
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sacclf_core import CLFQPFilter, FilterParams, design_clf, make_system
from sacclf_core.errors import ConfigError
from sacclf_core.safety import sampled
from sacclf_core.safety.condition import SAMPLED_UTOL, SampledCondition
from sacclf_core.safety.sampled import (
    QuadraticConstraint,
    _q_tolerance,
    box_qp,
    solve_sampled_exact,
    solve_sampled_qpsolvers,
)
from sacclf_core.safety.sampled_reference import box_minimiser, solve_sampled_reference
from sacclf_core.safety.wrapper import CLFFilterWrapper

AGREE = 1e-6


# --------------------------------------------------------------------------- instances
def _random_constraint(rng: np.random.Generator, m: int, *, diagonal: bool) -> tuple:
    """A random problem shaped like the filter's: H = G'PG / dt, box like the actuators."""
    u_max = 0.5 if m == 3 else 10.0
    hi = u_max * rng.uniform(0.5, 1.5, size=m)
    lo = -u_max * rng.uniform(0.5, 1.5, size=m)
    k = m + 1
    A = rng.normal(size=(k, k))
    P = A @ A.T + 0.1 * np.eye(k)
    G = rng.normal(size=(k, m)) * 10.0 ** rng.uniform(-2, 0)
    H = G.T @ P @ G
    if diagonal:
        H = np.diag(np.diag(H))
    e0 = rng.normal(size=k)
    h = G.T @ P @ e0
    u_bar = rng.uniform(1.3 * lo, 1.3 * hi)
    # c picks the regime: the proposal already safe, the constraint active, or no box point safe.
    u0 = np.clip(u_bar, lo, hi)
    q_bar = float(u0 @ H @ u0 + 2 * h @ u0)
    u_min = box_qp(H + 1e-12 * np.eye(m), -h, lo, hi, u0)
    q_min = float(u_min @ H @ u_min + 2 * h @ u_min)
    spread = q_bar - q_min + 1e-3
    regime = rng.integers(3)
    if regime == 0:
        c = -q_bar - rng.uniform(0.0, 1.0) * spread
    elif regime == 1:
        c = -q_min - rng.uniform(0.0, 1.0) * spread
    else:
        c = -q_min + rng.uniform(1e-3, 1.0) * spread
    weight = 1.0 + (rng.uniform(0.1, 20.0) if rng.random() < 0.5 else 0.0)
    return u_bar, QuadraticConstraint(H, h, c), lo, hi, weight


def _filter_instances(rng: np.random.Generator, n: int) -> list[tuple]:
    """Constraints the filter itself builds on NCT and the satellite at random states."""
    out = []
    for name in ("nct", "satellite"):
        system = make_system(name)
        flt = CLFQPFilter(system, design_clf(system), FilterParams(condition="sampled"))
        for _ in range(n // 2):
            x = system.sample_initial_state(rng)
            e = system.error(x)
            V = flt.value(x)
            eta = rng.uniform(0.05, 2.0)
            u_ref = rng.uniform(system.action_low, system.action_high)
            e_ref = flt.error_near(x, system.step(x, u_ref, flt.dt, nominal=True))
            G = flt.sampled.predict_jacobian(x, u_ref)
            con = flt.sampled_constraint(e_ref - G @ u_ref, G, V, eta)
            assert e.shape == (system.k,)
            out.append((rng.uniform(system.action_low, system.action_high), con,
                        system.action_low, system.action_high, 1.0))
    return out


@pytest.fixture(scope="module")
def instances() -> list[tuple]:
    """1,200 seeded instances: m in {1, 2, 3} x diagonal / full H, plus 200 built by the filter."""
    rng = np.random.default_rng(8)
    out = []
    for m, diagonal in itertools.product((1, 2, 3), (True, False)):
        if m == 1 and not diagonal:
            continue
        out += [_random_constraint(rng, m, diagonal=diagonal) for _ in range(200)]
    return out + _filter_instances(rng, 200)


# --------------------------------------------------------------------------- exact solver
def test_exact_agrees_with_proxsuite_cross_check_on_1000_instances(instances: list[tuple]) -> None:
    kinds = {"inactive": 0, "active": 0, "slack": 0}
    worst = 0.0
    for u_bar, con, lo, hi, w in instances:
        ex = solve_sampled_exact(u_bar, con, lo, hi, weight=w)
        cx = solve_sampled_qpsolvers(u_bar, con, lo, hi, weight=w)
        diff = float(np.max(np.abs(ex.u - cx.u)))
        worst = max(worst, diff)
        assert diff <= AGREE, (u_bar, con, lo, hi, w, ex, cx)
        assert ex.slack == pytest.approx(cx.slack, abs=AGREE)
        kinds["slack" if ex.slack > 0 else "active" if ex.multiplier > 0 else "inactive"] += 1
    assert len(instances) >= 1000
    # the set exercises every branch of the solver, each many times
    assert min(kinds.values()) >= 100, kinds


def test_exact_agrees_with_the_numpy_reference(instances: list[tuple]) -> None:
    """The fast list-based solver against the plain numpy oracle (active sets tried one by one,
    the multiplier bisected) on a third of the instances, every regime included."""
    kinds = {"inactive": 0, "active": 0, "slack": 0}
    for u_bar, con, lo, hi, w in instances[::3]:
        ex = solve_sampled_exact(u_bar, con, lo, hi, weight=w)
        u, slack, lam = solve_sampled_reference(u_bar, con, lo, hi, weight=w)
        assert float(np.max(np.abs(ex.u - u))) <= AGREE, (u_bar, con, lo, hi, w, ex, u)
        assert ex.slack == pytest.approx(slack, abs=AGREE)
        assert (ex.multiplier > 0.0) == (lam > 0.0)
        kinds["slack" if slack > 0 else "active" if lam > 0 else "inactive"] += 1
    assert min(kinds.values()) >= 30, kinds


def test_exact_takes_both_paths_and_a_multiplier_hint_changes_nothing(instances: list[tuple]) -> None:
    """The interior (secular-equation) path and the active-set path both run on the instances,
    and a guess of the multiplier, good or bad, gives the same solution as none."""
    rng = np.random.default_rng(11)
    paths = {"interior": 0, "active set": 0}
    for u_bar, con, lo, hi, w in instances[::3]:
        ref = solve_sampled_exact(u_bar, con, lo, hi, weight=w)
        if ref.multiplier == 0.0 or ref.slack > 0.0:
            continue
        inner = sampled._Inner(u_bar.tolist(), con, lo.tolist(), hi.tolist(), w)
        took = inner.interior_root(0.0, 1e8, _q_tolerance(con, lo, hi)) is not None
        paths["interior" if took else "active set"] += 1
        for lam0 in (ref.multiplier * (1 + 1e-6), ref.multiplier * rng.uniform(0.01, 100.0)):
            hinted = solve_sampled_exact(u_bar, con, lo, hi, weight=w, lam0=lam0)
            np.testing.assert_allclose(hinted.u, ref.u, atol=AGREE)
            assert hinted.slack == 0.0
    assert min(paths.values()) >= 20, paths


def test_exact_agrees_with_clarabel_cross_check(instances: list[tuple]) -> None:
    for u_bar, con, lo, hi, w in instances[::12]:
        ex = solve_sampled_exact(u_bar, con, lo, hi, weight=w)
        cx = solve_sampled_qpsolvers(u_bar, con, lo, hi, weight=w, solver="clarabel", tol=1e-10)
        assert np.max(np.abs(ex.u - cx.u)) <= 1e-5, (u_bar, con, lo, hi, w)


def test_exact_solution_is_feasible_optimal_and_in_box(instances: list[tuple]) -> None:
    rng = np.random.default_rng(3)
    for u_bar, con, lo, hi, w in instances[:400]:
        sol = solve_sampled_exact(u_bar, con, lo, hi, weight=w)
        assert np.all(np.isfinite(sol.u)) and np.all(sol.u >= lo) and np.all(sol.u <= hi)
        q = con.value(sol.u)
        if sol.slack == 0.0:
            assert q <= _q_tolerance(con, lo, hi)
            # no feasible box point is nearer to u_bar
            cand = rng.uniform(lo, hi, size=(300, len(lo)))
            ok = np.array([con.value(c) <= 0.0 for c in cand])
            if np.any(ok):
                d = np.min(np.sum((cand[ok] - u_bar) ** 2, axis=1))
                assert float((sol.u - u_bar) @ (sol.u - u_bar)) <= d + 1e-9
        else:
            assert sol.multiplier == 1e8
            assert sol.slack == pytest.approx(q)
            # no box point does better than the reported least violation (up to 1/K)
            cand = rng.uniform(lo, hi, size=(300, len(lo)))
            assert min(con.value(c) for c in cand) >= sol.slack - 1e-6 * (1.0 + abs(sol.slack))


def test_inactive_constraint_returns_the_clipped_proposal() -> None:
    con = QuadraticConstraint(np.eye(2), np.zeros(2), -100.0)
    lo, hi = -np.ones(2), np.ones(2)
    sol = solve_sampled_exact(np.array([3.0, -0.2]), con, lo, hi)
    np.testing.assert_array_equal(sol.u, [1.0, -0.2])
    assert sol.slack == 0.0 and sol.multiplier == 0.0


def test_known_solution_on_a_disc() -> None:
    # q(u) = |u|^2 - 1: the nearest point of the unit disc to u_bar = (3, 4) is (0.6, 0.8).
    con = QuadraticConstraint(np.eye(2), np.zeros(2), -1.0)
    sol = solve_sampled_exact(np.array([3.0, 4.0]), con, -10 * np.ones(2), 10 * np.ones(2))
    np.testing.assert_allclose(sol.u, [0.6, 0.8], atol=1e-12)
    # multiplier: 2 (u - u_bar) + 2 lam u = 0 -> lam = |u_bar| - 1 = 4
    assert sol.multiplier == pytest.approx(4.0, rel=1e-9)


def test_infeasible_box_gives_least_violation_as_slack() -> None:
    # q(u) = (u - 5)^2 - 1 <= 0 needs u in [4, 6]; the box stops at 2: u = 2, slack = 8.
    con = QuadraticConstraint(np.array([[1.0]]), np.array([-5.0]), 24.0)
    sol = solve_sampled_exact(np.array([0.0]), con, np.array([-2.0]), np.array([2.0]))
    assert sol.u[0] == pytest.approx(2.0)
    assert sol.slack == pytest.approx(8.0)


def test_non_finite_constraint_is_a_solver_error() -> None:
    from sacclf_core.errors import SolverError

    con = QuadraticConstraint(np.eye(1), np.array([math.nan]), 0.0)
    with pytest.raises(SolverError, match="non-finite"):
        solve_sampled_exact(np.zeros(1), con, -np.ones(1), np.ones(1))


def test_a_constraint_that_overflows_on_the_box_is_a_solver_error() -> None:
    """Finite data whose q overflows cannot certify any command: the filter's fallback takes over."""
    from sacclf_core.errors import SolverError

    con = QuadraticConstraint(np.full((2, 2), 1e308), np.ones(2), 1.0)
    with pytest.raises(SolverError, match="overflow"):
        solve_sampled_exact(np.zeros(2), con, -np.ones(2), np.ones(2))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    m=st.integers(1, 3),
    seed=st.integers(0, 2**32 - 1),
    scale=st.floats(1e-6, 1e6),
    c=st.floats(-1e6, 1e6),
    k_eps=st.sampled_from([1.0, 1e3, 1e8]),
)
def test_exact_never_fails_nor_leaves_the_box(m: int, seed: int, scale: float, c: float, k_eps: float) -> None:
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(m, m)) * scale
    if rng.random() < 0.3:
        G[:, 0] = 0.0  # a singular H
    H = G.T @ G
    h = rng.normal(size=m) * scale
    lo = -rng.uniform(0.01, 10, size=m)
    hi = rng.uniform(0.01, 10, size=m)
    u_bar = rng.normal(size=m) * 20
    sol = solve_sampled_exact(u_bar, QuadraticConstraint(H, h, c), lo, hi, weight=1.0 + rng.uniform(0, 5),
                              k_eps=k_eps)
    assert np.all(np.isfinite(sol.u)) and np.all(sol.u >= lo) and np.all(sol.u <= hi)
    assert math.isfinite(sol.slack) and sol.slack >= 0.0
    assert 0.0 <= sol.multiplier <= k_eps


def test_box_qp_matches_enumeration_of_active_sets() -> None:
    rng = np.random.default_rng(5)
    for _ in range(200):
        m = int(rng.integers(1, 4))
        A = rng.normal(size=(m, m))
        Q = A @ A.T + 0.05 * np.eye(m)
        r = rng.normal(size=m) * 3
        lo, hi = -rng.uniform(0.1, 1, size=m), rng.uniform(0.1, 1, size=m)
        u = box_qp(Q, r, lo, hi, rng.uniform(lo, hi))
        best = box_minimiser(Q, r, lo, hi)
        np.testing.assert_allclose(u, best, atol=1e-10)


# --------------------------------------------------------------------------- the constraint
@pytest.mark.parametrize("name", ["nct", "satellite"])
def test_euler_constraint_is_the_discrete_decrease_of_v(name: str) -> None:
    """q(u) = (V(e(x + dt (f + g u))) - exp(-eta dt) V(e(x))) / dt, from the system's f, g directly."""
    system = make_system(name)
    clf = design_clf(system)
    flt = CLFQPFilter(system, clf, FilterParams(condition="sampled", predictor="euler"), dt=0.05)
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = system.sample_initial_state(rng)
        eta = rng.uniform(0.05, 1.0)
        Je = system.error_jacobian(x)
        con = flt.sampled_constraint(system.error(x) + 0.05 * Je @ system.f(x), 0.05 * Je @ system.g(x),
                                     flt.value(x), eta)
        for _ in range(5):
            u = rng.uniform(system.action_low, system.action_high)
            x_pred = x + 0.05 * (system.f(x) + system.g(x) @ u)
            e = system.error(x_pred)
            expected = (clf.V(e) - math.exp(-eta * 0.05) * flt.value(x)) / 0.05
            assert con.value(u) == pytest.approx(expected, rel=1e-9, abs=1e-12)


def test_satellite_error_keeps_the_current_branch() -> None:
    system = make_system("satellite")
    flt = CLFQPFilter(system, design_clf(system))
    x = np.array([0.0, 0.0, 1.0, 1e-3, 0.0, 0.0, 0.0])
    x = system.normalize_state(x)
    x_new = np.array([0.0, 0.0, 1.0, -1e-3, 0.0, 0.0, 0.0])
    # system.error flips the sign across q3 = 0; the prediction's error stays on x's branch
    assert system.error(x_new)[2] == pytest.approx(-1.0, abs=1e-5)
    assert flt.error_near(x, x_new)[2] == pytest.approx(1.0, abs=1e-5)


# --------------------------------------------------------------------------- the filter
def _rollout(name: str, params: FilterParams, steps: int, seed: int = 0, dt: float = 0.05) -> dict[str, float]:
    system = make_system(name)
    flt = CLFQPFilter(system, design_clf(system), params, dt=dt)
    rng = np.random.default_rng(seed)
    n = viol = feas = rose = 0
    x = system.sample_initial_state(rng)
    for _ in range(steps):
        res = flt.filter(x, rng.uniform(system.action_low, system.action_high))
        assert res.condition == params.condition
        assert np.all(res.u >= system.action_low) and np.all(res.u <= system.action_high)
        x = system.step(x, res.u, dt)
        obs = flt.observe(x)
        n += 1
        rose += obs.rose
        if res.slack == 0.0:
            feas += 1
            viol += obs.violated
            if params.condition == "sampled":
                assert obs.V_next == pytest.approx(res.v_next_pred, rel=1e-9, abs=1e-12)
    return {"violated": viol / max(feas, 1), "rose": rose / n, "feasible": feas / n}


@pytest.mark.parametrize("name", ["nct", "satellite"])
def test_sampled_condition_keeps_measured_decrease_where_continuous_breaks_it(name: str) -> None:
    """Random proposals, nominal plant, dt = 0.05 s: the measured V keeps the discrete rate."""
    sampled = _rollout(name, FilterParams(condition="sampled"), 150)
    continuous = _rollout(name, FilterParams(condition="continuous"), 150)
    assert sampled["feasible"] > 0.9
    assert sampled["violated"] <= 0.001
    assert sampled["rose"] == 0.0
    assert continuous["violated"] > 0.1  # the leak the sampled condition closes


def test_euler_predictor_does_not_hold_the_rate_on_nct() -> None:
    """Why the default predictor is RK4: the Euler prediction misses the O(dt^2) effect of u."""
    euler = _rollout("nct", FilterParams(condition="sampled", predictor="euler"), 150)
    assert euler["violated"] > 0.1


@pytest.mark.parametrize("name", ["nct", "satellite"])
def test_early_end_of_the_chord_iteration_costs_nothing_that_matters(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The iteration may end before the command stops moving (SampledCondition._settle); against the fully
    converged fixed point the command still meets the exact prediction's condition and lies as near
    to the proposal, within a few times the iteration's tolerance (SAMPLED_UTOL of the box width)."""
    system = make_system(name)
    clf = design_clf(system)
    rng = np.random.default_rng(21)
    cases = []
    for _ in range(150):
        x = system.sample_initial_state(rng)
        cases.append((x, rng.uniform(system.action_low, system.action_high), rng.uniform(0.05, 2.0)))

    def run() -> list:  # the Python path, whose _settle is patched below
        out = []
        for x, u_rl, eta0 in cases:
            flt = CLFQPFilter(system, clf, FilterParams(condition="sampled", eta0=eta0), compiled=False)
            out.append(flt.filter(x, u_rl))
        return out

    tol = SAMPLED_UTOL * float(np.max(system.action_high - system.action_low))
    fast = run()
    monkeypatch.setattr(SampledCondition, "_settle", lambda self, *args: None)
    converged = run()
    settled = 0
    for (_, u_rl, _), a, b in zip(cases, fast, converged, strict=True):
        settled += a.iterations < b.iterations
        if a.slack > 0.0:
            continue
        target = math.exp(-a.eta * 0.05) * a.V
        assert a.v_next_pred <= target + 1e-6 * a.V  # the violation test allows 1e-3 V
        d_fast, d_conv = np.linalg.norm(a.u - u_rl), np.linalg.norm(b.u - u_rl)
        assert d_fast <= d_conv + 2.0 * tol  # measured at most 1.03 tol on 1,500 cases per system
    assert settled >= 30  # the early end is taken, and often


def test_sampled_smoothing_and_box_are_as_for_continuous() -> None:
    system = make_system("nct")
    clf = design_clf(system)
    x = np.array([0.0, 1.0])  # negative commands lower V under both conditions
    for cond in ("continuous", "sampled"):
        flt = CLFQPFilter(system, clf, FilterParams(condition=cond, beta=3.0))
        flt.u_prev = np.array([-4.0])
        res = flt.filter(x, np.array([0.0]))
        # constraint inactive: u = (u_rl + beta u_prev) / (1 + beta), exactly as for the continuous QP
        assert res.multiplier == 0.0 and res.slack == 0.0
        assert res.u[0] == pytest.approx(-3.0, abs=1e-12)
        flt.u_prev = np.array([-10.0])
        res = flt.filter(x, np.array([-50.0]))  # smoothed proposal outside the box: clipped
        assert res.u[0] == system.action_low[0]


def test_sampled_uses_the_same_eta_adaptation() -> None:
    """A destabilising bias raises eta under the sampled condition as under the continuous one."""
    for cond in ("continuous", "sampled"):
        true = make_system("nct", bias="drift", drift=2.0)
        nominal = make_system("nct")
        flt = CLFQPFilter(nominal, design_clf(nominal), FilterParams(condition=cond, omega_eta=5.0))
        x = np.array([1.0, 1.0])
        for _ in range(40):
            res = flt.filter(x, np.zeros(1))
            x = true.step(x, res.u, flt.dt)
            flt.observe(x)
        assert flt.k_eta > 0.0, cond


def test_sampled_slack_when_no_command_meets_the_rate() -> None:
    system = make_system("nct", u_max=0.01)
    flt = CLFQPFilter(system, design_clf(system), FilterParams(condition="sampled", eta0=50.0))
    res = flt.filter(np.array([1.5, 1.5]), np.zeros(1))
    assert res.slack > 0.0
    assert abs(res.u[0]) == pytest.approx(0.01)


def test_proxsuite_backend_runs_the_sampled_condition() -> None:
    system = make_system("satellite")
    clf = design_clf(system)
    rng = np.random.default_rng(2)
    x = system.sample_initial_state(rng)
    u_rl = rng.uniform(system.action_low, system.action_high)
    a = CLFQPFilter(system, clf, FilterParams(condition="sampled")).filter(x, u_rl)
    b = CLFQPFilter(system, clf, FilterParams(condition="sampled", backend="proxsuite")).filter(x, u_rl)
    assert b.backend == "proxsuite"
    np.testing.assert_allclose(a.u, b.u, atol=1e-6)


# --------------------------------------------------------------------------- config and reporting
def test_condition_is_validated_and_round_trips() -> None:
    with pytest.raises(ConfigError, match=r"condition must be one of 'continuous', 'sampled', got 'discrete'"):
        FilterParams(condition="discrete")
    with pytest.raises(ConfigError, match=r"predictor must be one of 'rk4', 'euler', got 'rk45'"):
        FilterParams(predictor="rk45")
    p = FilterParams(condition="sampled", predictor="euler")
    assert FilterParams.from_dict(p.to_dict()) == p


def test_wrapper_reports_the_condition() -> None:
    import sacclf_core  # noqa: F401  (registers the envs)

    for cond in ("continuous", "sampled"):
        env = CLFFilterWrapper(gymnasium.make("sacclf/NCT-v0"), params=FilterParams(condition=cond))
        env.reset(seed=0)
        _, _, _, _, info = env.step(env.action_space.sample())
        assert info["filter"]["condition"] == cond
