"""Trim inputs and input limits beyond the box (sacclf_core/systems/inputs.py, checks.py,
safety/polytope.py): a system's equilibrium command and its rows A(x) u <= b(x) are accepted,
checked, and kept in physical units by the CLF design, the plant, the baselines and the filter,
and the polytope solver agrees with an independent solver and with the exact box solvers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import minimize

from examples.pvtol import PVTOL
from sacclf_core import CLFQPFilter, FilterParams, design_clf, make_system
from sacclf_core.baselines import LQRController, make_controller
from sacclf_core.envs import ControlEnv
from sacclf_core.errors import ConfigError
from sacclf_core.safety.affine import solve_exact
from sacclf_core.safety.polytope import solve_polytope, solve_polytope_affine
from sacclf_core.safety.sampled import QuadraticConstraint, solve_sampled_exact
from sacclf_core.systems import NCT, System, check_system
from sacclf_core.systems.inputs import ROW_RTOL, InputLimits

K_GRAV = 9.81


class HeldPendulum(System):
    """A pendulum held at 0.5 rad from hanging: its equilibrium command is a function of x_d."""

    name = "held-pendulum"
    desired_state = (0.5, 0.0)
    action_low, action_high = (-10.0,), (10.0,)

    def u_eq(self, x_d):
        return [K_GRAV * math.sin(x_d[0])]

    def f(self, x):
        return [x[1], -K_GRAV * math.sin(x[0]) - 0.1 * x[1]]

    def g(self, x):
        return [[0.0], [1.0]]

    def sample_initial_state(self, rng):
        return np.array([0.5, 0.0]) + rng.uniform(-0.3, 0.3, size=2)


class Coupled(System):
    """Two integrators with two inputs, and limits that couple the inputs and move with the state:
    u1 + u2 <= 1 + x1^2 and u1 - u2 <= 0.5."""

    name = "coupled"
    desired_state = (0.0, 0.0)
    action_low, action_high = (-2.0, -2.0), (2.0, 2.0)

    def f(self, x):
        return [0.2 * x[0], 0.1 * x[1]]

    def g(self, x):
        return [[1.0, 0.0], [0.0, 1.0]]

    def input_constraints(self, x):
        return [[1.0, 1.0], [1.0, -1.0]], [1.0 + x[0] ** 2, 0.5]

    def sample_initial_state(self, rng):
        return rng.uniform(-1.5, 1.5, size=2)


def test_a_trim_input_is_accepted_checked_and_linearised_at() -> None:
    """u_eq as a method of x_d: check_system accepts it and says what it does; the CLF is designed
    at (x_d, u_eq); a missing, wrong or unreachable u_eq is refused, naming the u_eq that holds x_d."""
    sys_ = HeldPendulum()
    u_eq = K_GRAV * math.sin(0.5)
    assert sys_.equilibrium_input().tolist() == [u_eq]
    report = check_system(sys_)
    assert report.u_eq == (u_eq,) and report.rows == 0
    assert "trim input u_eq = [4.703" in report.notes[0] and "u - u_eq" in report.notes[0]
    clf = design_clf(sys_)
    # the linearisation about the held angle: d(xdot2)/dx1 = -g cos(0.5), not the hanging -g
    assert clf.A[1, 0] == pytest.approx(-K_GRAV * math.cos(0.5), abs=1e-6)

    class Unheld(HeldPendulum):
        name = "unheld"
        u_eq = None

    with pytest.raises(ConfigError, match=r"is not an equilibrium of f: .* unless the system declares its "
                                          r"equilibrium command u_eq; declare u_eq = \[4.703"):
        check_system(Unheld())

    class Wrong(HeldPendulum):
        name = "wrong"
        u_eq = (1.0,)

    with pytest.raises(ConfigError, match=r"is not an equilibrium under u_eq = \[1.0\]: f\(x_d\) \+ g\(x_d\) u_eq"):
        check_system(Wrong())

    class Outside(HeldPendulum):
        name = "outside"
        action_low, action_high = (-1.0,), (1.0,)

    with pytest.raises(ConfigError, match=r"must contain the equilibrium command u_eq = \[4.703"):
        Outside()

    class TwoNumbers(HeldPendulum):
        name = "two-numbers"
        u_eq = (1.0, 2.0)

    with pytest.raises(ConfigError, match=r"u_eq must be finite and have one entry per input \(m = 1\), got "
                                          r"\[1.0, 2.0\]"):
        TwoNumbers()


def test_the_plant_the_baselines_and_the_filter_work_about_the_trim() -> None:
    """At x_d under u_eq the plant stays put at no control cost; LQR and the zero reference propose
    u_eq; the filter starts its episodes from u_eq (one step and a batch alike); cost_about_trim=False
    prices u itself."""
    sys_ = HeldPendulum()
    u_eq = sys_.equilibrium_input()
    env = ControlEnv(sys_)
    env.reset(options={"x0": sys_.x_desired})
    _, _, _, _, info = env.step_physical(u_eq)
    assert np.allclose(info["x"], sys_.x_desired, atol=1e-12) and info["control_cost"] == 0.0
    _, _, _, _, info = env.step_physical(u_eq + 1.0)
    assert info["control_cost"] == pytest.approx(1.0 * env.dt)
    clf = design_clf(sys_)
    assert np.array_equal(LQRController(sys_, clf)(sys_.x_desired), u_eq)
    flt = CLFQPFilter(sys_, clf, FilterParams(beta=1.0))
    assert np.array_equal(flt.u_prev, u_eq)
    x = sys_.x_desired + np.array([0.01, 0.0])
    one = flt.filter(x, u_eq + 2.0)
    # beta = 1 filters the point halfway between the proposal and u_prev = u_eq
    halfway = CLFQPFilter(sys_, clf, FilterParams(beta=0.0)).filter(x, u_eq + 1.0)
    assert one.u[0] == pytest.approx(halfway.u[0], abs=1e-9)
    batch = flt.filter_batch(x[None, :], (u_eq + 2.0)[None, :])
    assert np.array_equal(batch.u[0], one.u)
    ctl = make_controller("clf-qp", sys_, clf)
    assert np.array_equal(ctl.proposer(x), u_eq)

    class CostOnU(HeldPendulum):
        name = "cost-on-u"
        cost_about_trim = False

    env = ControlEnv(CostOnU())
    env.reset(options={"x0": sys_.x_desired})
    assert env.step_physical(u_eq)[4]["control_cost"] == pytest.approx(u_eq[0] ** 2 * env.dt)


def test_the_built_in_systems_keep_zero_trim_and_the_box_and_a_subclass_with_either_leaves_the_kernel() -> None:
    for name in ("nct", "satellite"):
        sys_ = make_system(name)
        assert not sys_.equilibrium_input().any() and not sys_.has_trim() and sys_.control_reference() is None
        assert not sys_.has_input_constraints() and sys_.input_limits(sys_.x_desired) is None
        assert sys_.compiled_model() is not None and check_system(sys_).notes == ()

    class TrimmedNCT(NCT):
        u_eq = (0.0,)

    class LimitedNCT(NCT):
        def input_constraints(self, x):
            return [[1.0]], [5.0]

    assert TrimmedNCT().compiled_model() is None and LimitedNCT().compiled_model() is None


def _oracle(u_bar: np.ndarray, con: QuadraticConstraint, lim: InputLimits) -> tuple[float, float]:
    """(least |u - u_bar|^2 over the admissible commands that meet q <= 0, least q over them), by
    SLSQP from several starts: an independent solver of the same problem."""
    rows = [{"type": "ineq", "fun": lambda u: lim.b - lim.A @ u}]
    bounds = list(zip(lim.lo, lim.hi, strict=True))
    starts = [0.5 * (lim.lo + lim.hi), np.clip(u_bar, lim.lo, lim.hi), lim.lo + 0.25 * (lim.hi - lim.lo)]
    q_min = min(minimize(con.value, s, bounds=bounds, constraints=rows, method="SLSQP",
                         options={"ftol": 1e-15, "maxiter": 500}).fun for s in starts)
    best = math.inf
    if q_min <= 0.0:
        cons = [*rows, {"type": "ineq", "fun": lambda u: -con.value(u)}]
        for s in starts:
            r = minimize(lambda u: float(np.sum((u - u_bar) ** 2)), s, bounds=bounds, constraints=cons,
                         method="SLSQP", options={"ftol": 1e-15, "maxiter": 500})
            if con.value(r.x) <= 1e-9 and np.all(lim.A @ r.x - lim.b <= 1e-9):
                best = min(best, float(r.fun))
    return best, q_min


@pytest.mark.parametrize("m", [2, 3])
def test_the_polytope_solver_agrees_with_an_independent_solver(m: int) -> None:
    """Random sampled and continuous conditions over random polytopes: the command meets the box and
    the rows; where some admissible command meets the condition it does, at the oracle's distance
    (up to the rows' 1e-9 tightening); where none does its slack is the least violation."""
    rng = np.random.default_rng(m)
    checked = infeasible = 0
    for trial in range(60):
        lo, hi = -rng.uniform(0.5, 3.0, m), rng.uniform(0.5, 3.0, m)
        A = rng.normal(size=(m + 1, m))
        lim = InputLimits(lo, hi, A, np.abs(rng.normal(size=m + 1)) * 0.5 + 0.1)  # u = 0 admitted
        G = rng.normal(size=(m + 2, m))
        H = np.zeros((m, m)) if trial % 4 == 0 else G.T @ G
        h = rng.normal(size=m)
        c = rng.uniform(-3.0, 3.0)
        u_bar = rng.uniform(lo - 1.0, hi + 1.0)
        con = QuadraticConstraint(H, h, c)
        sol = solve_polytope(u_bar, con, lo, hi, limits=lim, weight=1.0 + trial % 2)
        assert lim.admits(sol.u) and sol.backend == "polytope"
        best, q_min = _oracle(u_bar, con, lim)
        if q_min > 1e-6:
            infeasible += 1
            assert sol.slack == pytest.approx(q_min, rel=1e-5, abs=1e-8)
        elif best < math.inf:
            checked += 1
            assert sol.slack == 0.0 and con.value(sol.u) <= 1e-8 * (1.0 + abs(c))
            assert float(np.sum((sol.u - u_bar) ** 2)) == pytest.approx(best, rel=1e-6, abs=1e-7)
    assert checked >= 30 and infeasible >= 3, (checked, infeasible)


def test_with_no_rows_the_polytope_solver_is_the_exact_box_solver() -> None:
    """A polytope of the box alone: the polytope solver's command is the exact solvers' to 1e-9."""
    rng = np.random.default_rng(5)
    for trial in range(80):
        m = 1 + trial % 3
        lo, hi = -rng.uniform(0.5, 3.0, m), rng.uniform(0.5, 3.0, m)
        lim = InputLimits(lo, hi, np.zeros((0, m)), np.zeros(0))
        u_bar = rng.uniform(lo - 1.0, hi + 1.0)
        a, b = rng.normal(size=m), rng.uniform(-1.0, 3.0)
        ex, po = solve_exact(u_bar, a, b, lo, hi), solve_polytope_affine(u_bar, a, b, lo, hi, limits=lim)
        assert np.allclose(po.u, ex.u, atol=1e-9) and po.slack == pytest.approx(ex.slack, abs=1e-9)
        G = rng.normal(size=(m + 1, m))
        con = QuadraticConstraint(G.T @ G, rng.normal(size=m), rng.uniform(-2.0, 4.0))
        ex, po = solve_sampled_exact(u_bar, con, lo, hi), solve_polytope(u_bar, con, lo, hi, limits=lim)
        assert np.allclose(po.u, ex.u, atol=1e-7) and po.slack == pytest.approx(ex.slack, rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("condition", ["sampled", "continuous"])
@pytest.mark.parametrize("backend", ["exact", "proxsuite"])
def test_the_filter_keeps_every_command_inside_state_dependent_limits(condition: str, backend: str) -> None:
    """Random states and proposals: every command meets the box and the rows at its state, the
    polytope solver makes it (no fallback), and where a draw shows that an admissible command meets
    the condition the filter's command needs no slack."""
    sys_ = Coupled()
    flt = CLFQPFilter(sys_, design_clf(sys_), FilterParams(condition=condition, backend=backend, eta0=0.3))
    rng = np.random.default_rng(0)
    feasible = 0
    for _ in range(150):
        x = rng.uniform(-2.0, 2.0, size=2)
        flt.reset()
        res = flt.filter(x, rng.uniform(-3.0, 3.0, size=2))
        lim = sys_.input_limits(x)
        assert lim.admits(res.u) and res.fallback is None and res.backend == "polytope", (x, res)
        assert np.all(lim.excess(res.u) <= ROW_RTOL * lim.scale)
        drawn = flt.sample_feasible(x, rng)
        if drawn is not None:
            assert lim.admits(drawn) and flt.meets_condition(x, drawn)
            feasible += 1
            assert res.slack == 0.0
    assert feasible > 50


def test_the_plant_and_lqr_apply_only_admissible_commands() -> None:
    """A command outside the thrust cone reaches the PVTOL as its projection on the cone; LQR's
    command is one too; a built-in system's plant only clips."""
    sys_ = PVTOL()
    env = ControlEnv(sys_)
    env.reset(seed=0)
    x = env.state.copy()
    u = env.step_physical([5.0, 10.0])[4]["u"]  # |F1| = 5 > 0.1 F2 = 1
    lim = sys_.input_limits(x)
    assert lim.admits(u) and np.allclose(u, lim.project(np.array([5.0, 10.0])))
    assert u[0] == pytest.approx(0.1 * u[1], rel=1e-6)
    lqr = LQRController(sys_, design_clf(sys_))
    for x in np.random.default_rng(1).uniform(-3.0, 3.0, size=(20, 6)):
        assert sys_.input_limits(x).admits(lqr(x))
    nct = ControlEnv("nct")
    nct.reset(seed=0)
    assert nct.step_physical([12.0])[4]["u"].tolist() == [10.0]


class WeakThrust(PVTOL):
    """The PVTOL whose fan gives 10 % less thrust than commanded: a mismatch its model does not know."""

    name = "weak-thrust-pvtol"
    bias_presets = ("none", "weak")

    def bias(self, x, u):
        return -0.1 * (self.g(x) @ np.asarray(u, dtype=np.float64))


def test_the_learned_model_keeps_the_rate_on_a_plant_with_input_limits() -> None:
    """Random proposals on the weak-thrust PVTOL (the Python path, the polytope solver): with the
    nominal model the measured V breaks the rate on most steps after the first episode; with the
    learned one, on none; every command meets the cone."""
    plant = WeakThrust(bias="weak")
    rates = {}
    for model in ("nominal", "learned"):
        flt = CLFQPFilter(plant, design_clf(plant), FilterParams(eta0=0.1, model=model))
        assert flt.kernel is None
        env = ControlEnv(plant, horizon=150)
        rng = np.random.default_rng(0)
        late = [0, 0]
        acted = False
        for ep in range(3):
            _, info = env.reset(seed=ep)
            flt.reset()
            x, done = info["x"], False
            while not done:
                res = flt.filter(x, rng.uniform(plant.action_low, plant.action_high))
                assert plant.input_limits(x).admits(res.u) and res.fallback is None
                acted |= res.model == "learned"
                _, _, terminated, truncated, info = env.step(env.normalized_action(res.u))
                ob = flt.observe(info["x"])
                if ep > 0:
                    late[0] += 1
                    late[1] += ob.violated
                x, done = info["x"], terminated or truncated
        rates[model] = late[1] / late[0]
        assert acted == (model == "learned")
    assert rates["nominal"] > 0.3 and rates["learned"] <= 0.01, rates
