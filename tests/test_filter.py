"""CLFQPFilter: the constraint it enforces, its episode state, live parameters and input checks.

These tests pin the paper's QP, ``condition="continuous"`` (Vdot <= -eta V at the start of the
step); the sampled condition, the default, has its own tests.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from sacclf_core import CLFQPFilter, ConfigError, FilterError, FilterParams, design_clf, make_system


@pytest.fixture
def flt(system, clf) -> CLFQPFilter:
    return CLFQPFilter(system, clf, FilterParams(eta0=0.5, condition="continuous"))


def _random_proposal(system, rng) -> np.ndarray:
    return rng.uniform(system.action_low, system.action_high)


def test_lie_derivatives_are_the_time_derivative_of_V(flt, system, rng) -> None:
    """L_fV + L_gV u equals d/dt V(e(x(t))) along the nominal model (central differences)."""
    for _ in range(10):
        x = system.sample_initial_state(rng)
        u = _random_proposal(system, rng)
        v, Lf, Lg = flt.lie_derivatives(x)
        h = 1e-6
        xdot = system.nominal_dynamics(x, u)
        fd = (flt.value(x + h * xdot) - flt.value(x - h * xdot)) / (2 * h)
        assert Lf + Lg @ u == pytest.approx(fd, rel=1e-6, abs=1e-9)
        assert v == pytest.approx(flt.clf.V(system.error(x)))


def test_filtered_command_meets_the_clf_constraint_inside_the_box(flt, system, rng) -> None:
    for _ in range(200):
        x = system.sample_initial_state(rng)
        res = flt.filter(x, 3.0 * _random_proposal(system, rng))  # proposals partly outside the box
        assert np.all(res.u >= system.action_low) and np.all(res.u <= system.action_high)
        assert res.slack >= 0.0
        assert res.vdot_pred <= -res.eta * res.V + res.slack + 1e-9 * (1 + res.V)
        if res.slack == 0.0 and not res.intervened:
            np.testing.assert_allclose(res.u, np.clip(res.u_rl, system.action_low, system.action_high))


def test_safe_proposal_passes_unchanged(flt, system, clf) -> None:
    x = system.state_from_error(0.1 * np.ones(system.k))
    u_lqr = np.clip(-clf.K @ system.error(x), system.action_low, system.action_high)
    res = flt.filter(x, u_lqr)
    assert not res.intervened and res.slack == 0.0
    np.testing.assert_array_equal(res.u, u_lqr)


def test_beta_smooths_towards_the_previous_command_and_reset_forgets_it() -> None:
    sys = make_system("nct")
    flt = CLFQPFilter(sys, design_clf(sys), FilterParams(eta0=0.1, beta=3.0, condition="continuous"))
    x = np.array([0.0, 0.0])  # V = 0, a = 0: every command is safe
    assert flt.filter(x, np.array([8.0])).u == pytest.approx(2.0)  # (8 + 3 * 0) / 4
    assert flt.filter(x, np.array([8.0])).u == pytest.approx(3.5)  # (8 + 3 * 2) / 4
    flt.observe(x)
    flt.reset()
    assert flt.filter(x, np.array([8.0])).u == pytest.approx(2.0)
    assert flt.k_eta == 0.0


def test_backends_agree_through_the_filter(system, clf, rng) -> None:
    exact = CLFQPFilter(system, clf, FilterParams(eta0=0.5, beta=0.5, condition="continuous"))
    prox = CLFQPFilter(system, clf, FilterParams(eta0=0.5, beta=0.5, backend="proxsuite", condition="continuous"))
    for _ in range(50):
        x = system.sample_initial_state(rng)
        u_rl = _random_proposal(system, rng)
        a, b = exact.filter(x, u_rl), prox.filter(x, u_rl)
        assert b.backend == "proxsuite" and a.backend == "exact"
        np.testing.assert_allclose(b.u, a.u, atol=1e-6)


def test_params_can_be_replaced_from_another_thread(flt, system, rng) -> None:
    choices = [FilterParams(eta0=0.1, condition="continuous"), FilterParams(eta0=2.0, beta=1.0)]
    stop = threading.Event()

    def flip() -> None:
        i = 0
        while not stop.is_set():
            flt.params = choices[i % 2]
            i += 1

    t = threading.Thread(target=flip)
    t.start()
    try:
        etas = {flt.filter(system.sample_initial_state(rng), _random_proposal(system, rng)).eta for _ in range(300)}
    finally:
        stop.set()
        t.join()
    assert etas <= {0.1, 2.0}
    flt.params = FilterParams(eta0=0.7)
    assert flt.filter(system.sample_initial_state(rng), _random_proposal(system, rng)).eta == 0.7


def test_observe_needs_a_filter_call_and_state_dict_round_trips(flt, system, rng) -> None:
    with pytest.raises(FilterError, match=r"observe\(\) needs a filter\(\) call first"):
        flt.observe(system.x_desired)
    x = system.sample_initial_state(rng)
    res = flt.filter(x, _random_proposal(system, rng))
    obs = flt.observe(system.step(x, res.u, flt.dt, nominal=True))
    assert obs.mismatch == pytest.approx(0.0, abs=1e-9)  # nominal plant: the prediction is exact
    other = CLFQPFilter(system, flt.clf)
    other.load_state_dict(flt.state_dict())
    np.testing.assert_array_equal(other.u_prev, flt.u_prev)
    assert other.params == flt.params


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("eta0", 0.0, r"eta0 must be in \(0, 100\], got 0.0"),
        ("eta0", -1, r"eta0 must be in \(0, 100\], got -1"),
        ("beta", -0.5, r"beta must be in \[0, 1000\], got -0.5"),
        ("omega_eta", -1.0, r"omega_eta must be in \[0, 100\], got -1.0"),
        ("k_eps", 0.0, r"k_eps must be in \(0, inf\), got 0.0"),
        ("k_eps", float("nan"), r"k_eps must be in \(0, inf\), got nan"),
        ("eta0", "fast", r"eta0 must be a real number in \(0, 100\], got 'fast' of type str"),
        ("backend", "gurobi", r"backend must be one of 'exact', 'proxsuite', got 'gurobi'"),
    ],
)
def test_invalid_parameters_name_the_parameter_range_and_value(field, value, match) -> None:
    with pytest.raises(ConfigError, match=match):
        FilterParams(**{field: value})


def test_invalid_inputs_name_the_input_and_what_was_wrong() -> None:
    sys = make_system("satellite")
    flt = CLFQPFilter(sys, design_clf(sys))
    x = sys.x_desired
    with pytest.raises(FilterError, match=r"x must have shape \(7,\), got shape \(6,\)"):
        flt.filter(x[:6], np.zeros(3))
    with pytest.raises(FilterError, match=r"u_rl must have shape \(3,\), got shape \(1,\)"):
        flt.filter(x, np.zeros(1))
    bad = x.copy()
    bad[5] = np.nan
    with pytest.raises(FilterError, match=r"x must be finite \(no NaN or inf\), got \[.*nan.*\]"):
        flt.filter(bad, np.zeros(3))
    # a non-finite proposal is an error by default, and a documented fallback when asked for
    with pytest.raises(FilterError, match=r"u_rl must be finite \(no NaN or inf\), got \[0.0, inf, 0.0\]"):
        flt.filter(x, np.array([0.0, np.inf, 0.0]))
    with pytest.raises(FilterError, match=r"u_rl must be finite \(no NaN or inf\), got \[nan, 0.0, 0.0\]"):
        flt.filter(x, np.array([np.nan, 0.0, 0.0]))
    lenient = CLFQPFilter(sys, design_clf(sys), nonfinite_proposal="fallback")
    res = lenient.filter(x, np.array([0.0, np.inf, 0.0]))
    assert res.fallback == "nonfinite_proposal" and np.all(np.isfinite(res.u))
    with pytest.raises(FilterError, match="nonfinite_proposal must be 'raise' or 'fallback', got 'ignore'"):
        CLFQPFilter(sys, design_clf(sys), nonfinite_proposal="ignore")
    with pytest.raises(FilterError, match="params must be a FilterParams, got dict"):
        flt.params = {"eta0": 0.1}
    with pytest.raises(FilterError, match=r"clf.P must have shape \(6, 6\) for satellite, got \(2, 2\)"):
        CLFQPFilter(sys, design_clf(make_system("nct")))
    with pytest.raises(FilterError, match=r"dt must be in \(0, inf\) s, got -0.1"):
        CLFQPFilter(sys, design_clf(sys), dt=-0.1)


# --------------------------------------------------------------------------- the condition objects
def test_each_condition_builds_and_solves_its_constraint(system, clf, rng) -> None:
    """The filter's two conditions are objects: each builds its constraint (the one
    condition_model reports) and solves it with a named result; the filter's command is that
    solution and its x_pred is the prediction observe() uses (the Python path, whose step the
    conditions are; tests/test_kernel.py holds the compiled step to it)."""
    from sacclf_core.safety.condition import ConditionSolve, Linearisation

    for condition in ("continuous", "sampled"):
        flt = CLFQPFilter(system, clf, FilterParams(eta0=0.5, condition=condition), compiled=False)
        cond = flt.continuous if condition == "continuous" else flt.sampled
        assert cond.name == condition
        for _ in range(20):
            x = system.sample_initial_state(rng)
            u_rl = _random_proposal(system, rng)
            lin = Linearisation.at(system, 2.0 * clf.P, x)
            eta = flt.params.eta0  # k_eta = 0 after construction
            kwargs = {"backend": "exact", "k_eps": flt.params.k_eps}
            if condition == "sampled":
                kwargs["predictor"] = "rk4"
            res = cond.solve(lin, eta, u_rl, 1.0, **kwargs)
            assert isinstance(res, ConditionSolve) and res.iterations >= 1
            assert (res.x_pred is None) == (condition == "continuous")
            assert np.isnan(res.v_next_pred) == (condition == "continuous")
            out = flt.filter(x, u_rl)
            flt.reset()
            np.testing.assert_array_equal(out.u, res.solution.u)
            assert out.iterations == res.iterations and out.slack == res.solution.slack
            con = flt.condition_model(x, u_rl)
            built = cond.constraint(lin, eta) if condition == "continuous" else cond.constraint(lin, eta, u_rl)
            np.testing.assert_array_equal(con.H, built.H)
            np.testing.assert_array_equal(con.h, built.h)
            assert con.c == built.c


def test_a_command_clipped_into_the_box_is_predicted_again(system, clf, monkeypatch) -> None:
    """When rounding left the sampled solution just outside the box, the guard clips it and
    says so (BoxCheck.clipped); the filter then drops the prediction, so observe() predicts at
    the clipped command instead of trusting one made for the unclipped one (the Python path, whose
    solve is patched here; tests/test_kernel.py checks the kernel's clip)."""
    from sacclf_core.safety import guard
    from sacclf_core.safety.affine import QPSolution

    flt = CLFQPFilter(system, clf, FilterParams(eta0=0.5, condition="sampled"), compiled=False)
    lo, hi = flt._lo, flt._hi
    over = QPSolution(hi + 1e-12 * (hi - lo), 0.0, 1.0, "exact", 0.0)
    checked = guard.check_into_box(over, lo, hi)
    assert checked.clipped and np.all(checked.solution.u <= hi)
    inside = QPSolution(0.5 * (lo + hi), 0.0, 0.0, "exact", 0.0)
    assert guard.check_into_box(inside, lo, hi).clipped is False
    assert guard.check_into_box(inside, lo, hi).solution is inside

    def solve(self, lin, eta, u_bar, weight, **kw):  # a solver answer a rounding step outside the box
        from sacclf_core.safety.condition import ConditionSolve
        return ConditionSolve(over, 0.1, np.full(system.n, 7.0), 1)

    monkeypatch.setattr(type(flt.sampled), "solve", solve)
    x = system.sample_initial_state(np.random.default_rng(0))
    flt.filter(x, hi)
    assert flt._last is not None and flt._last[4] is None  # observe() will predict at the clipped u
