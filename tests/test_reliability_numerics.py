"""The safety filter under bad input and failing solvers (the table in sacclf_core.safety.guard).

Each case either raises a named error or takes a documented fallback; the command is always
finite and inside the box. Solver failures are the real proxsuite failing: asked for tolerance 0
it stops at its iteration limit (its bound on time) and reports PROXQP_MAX_ITER_REACHED.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sacclf_core import CLFQPFilter, FilterParams, design_clf, make_system
from sacclf_core.errors import ConfigError, FilterError, SolverError
from sacclf_core.safety import qp
from sacclf_core.safety.guard import FALLBACKS, NonFiniteError, record_fallback, safe_command
from sacclf_core.safety.qp import QuadraticConstraint

CONDITIONS = ("sampled", "continuous")
BAD = (math.nan, math.inf, -math.inf)


def _filter(name: str, **params: object) -> CLFQPFilter:
    sys = make_system(name)
    return CLFQPFilter(sys, design_clf(sys), FilterParams(**params), nonfinite_proposal="fallback")


def _x0(name: str) -> np.ndarray:
    sys = make_system(name)
    rng = np.random.default_rng(3)
    x = sys.x_desired.copy()
    if name == "nct":
        return np.array([1.0, -0.5])
    x[:4] = x[:4] + 0.3 * rng.normal(size=4)
    x[:4] /= np.linalg.norm(x[:4])
    x[4:] = 0.2 * rng.normal(size=3)
    return x


def _in_box(flt: CLFQPFilter, u: np.ndarray) -> bool:
    sys = flt.system
    return bool(np.all(np.isfinite(u)) and np.all(u >= sys.action_low) and np.all(u <= sys.action_high))


def _proxsuite_times_out(monkeypatch: pytest.MonkeyPatch) -> None:
    """The real proxsuite backends, asked for tolerance 0: they stop at their iteration limit."""
    monkeypatch.setitem(qp.SOLVERS, "proxsuite", functools.partial(qp.solve_proxsuite, tol=0.0))
    monkeypatch.setitem(qp.SAMPLED_SOLVERS, "proxsuite", functools.partial(qp.solve_sampled_qpsolvers, tol=0.0))


# ------------------------------------------------------------------------------ states
@pytest.mark.parametrize("condition", CONDITIONS)
@pytest.mark.parametrize("name", ["nct", "satellite"])
@pytest.mark.parametrize("bad", BAD)
def test_non_finite_state_raises_a_named_error_and_changes_nothing(name: str, condition: str, bad: float) -> None:
    flt = _filter(name, condition=condition)
    x = _x0(name)
    flt.filter(x, np.zeros(flt.system.m))
    before = (flt.u_prev.copy(), flt.k_eta)
    x_bad = x.copy()
    x_bad[-1] = bad
    with pytest.raises(NonFiniteError, match=r"x must be finite \(no NaN or inf\)"):
        flt.filter(x_bad, np.zeros(flt.system.m))
    with pytest.raises(NonFiniteError, match=r"x_next must be finite"):
        flt.observe(x_bad)
    assert np.array_equal(flt.u_prev, before[0]) and flt.k_eta == before[1]
    assert issubclass(NonFiniteError, FilterError)


@pytest.mark.parametrize("name", ["nct", "satellite"])
def test_lie_derivatives_that_overflow_raise_a_named_error(name: str) -> None:
    flt = _filter(name)
    x = _x0(name)
    x[-1] = 1e200  # finite, but V and L_fV overflow
    with pytest.raises(NonFiniteError, match="Lie derivatives are not finite"):
        flt.filter(x, np.zeros(flt.system.m))


# ------------------------------------------------------------------------------ proposals
@pytest.mark.parametrize("condition", CONDITIONS)
@pytest.mark.parametrize("name", ["nct", "satellite"])
def test_non_finite_proposal_entries_are_replaced_by_the_last_applied_command(name: str, condition: str) -> None:
    flt, twin = _filter(name, condition=condition, beta=0.5), _filter(name, condition=condition, beta=0.5)
    x = _x0(name)
    m = flt.system.m
    first = flt.filter(x, np.full(m, 0.3))
    twin.filter(x, np.full(m, 0.3))
    for k, bad in enumerate(BAD, start=1):
        u_rl = np.full(m, 0.2)
        u_rl[0] = bad
        res = flt.filter(x, u_rl)
        expected = u_rl.copy()
        expected[0] = twin.u_prev[0]  # what the filter promises to use instead
        ref = twin.filter(x, expected)
        assert res.fallback == "nonfinite_proposal" and "NaN or inf" in res.fallback_reason
        assert _in_box(flt, res.u) and math.isfinite(res.slack) and res.slack >= 0.0
        np.testing.assert_allclose(res.u, ref.u, rtol=0, atol=1e-12)
        assert np.all(np.isfinite(res.u_rl)) and math.isfinite(res.vdot_rl)
        assert flt.fallbacks["nonfinite_proposal"] == k
    assert first.fallback is None and twin.fallbacks.total() == 0


# ------------------------------------------------------------------------------ parameters
@pytest.mark.parametrize("field", ["eta0", "omega_eta", "k_eps", "beta", "eps", "k_eta_min", "k_eta_max"])
@pytest.mark.parametrize("bad", BAD)
def test_non_finite_parameters_are_refused_by_name_and_the_filter_keeps_its_own(field: str, bad: float) -> None:
    flt = _filter("nct", eta0=0.3)
    with pytest.raises(ConfigError, match=rf"^{field} must be in .*, got {bad!r}$".replace("(", r"\(")):
        flt.params = flt.params.replace(**{field: bad})
    assert flt.params.eta0 == 0.3 and getattr(flt.params, field) == getattr(FilterParams(eta0=0.3), field)


# ------------------------------------------------------------------------------ gradient
@pytest.mark.parametrize("condition", CONDITIONS)
@pytest.mark.parametrize("x2", [0.0, 1e-300, 1e-160, -1e-12])
def test_near_singular_clf_gradient_gives_a_finite_command_in_the_box(condition: str, x2: float) -> None:
    """NCT: L_gV = 2 P22 x2 (cos 2 x1 + 2) vanishes with x2; the box cannot help, slack takes it."""
    flt = _filter("nct", condition=condition, eta0=5.0)
    res = flt.filter(np.array([2.0, x2]), np.array([7.0]))
    assert res.fallback is None
    assert _in_box(flt, res.u) and math.isfinite(res.slack) and res.slack >= 0.0
    assert res.slack > 0.0  # V = 0.5 x1^2 cannot fall at rate 5 when u barely acts
    a0 = qp.solve_exact(np.array([0.3, 0.2]), np.zeros(2), 1.0, -np.ones(2), np.ones(2))
    assert np.array_equal(a0.u, [0.3, 0.2]) and a0.slack == 1.0  # a = 0: the row is void, u stays


# ------------------------------------------------------------------------------ infeasible in every corner
@pytest.mark.parametrize("m", [1, 2, 3])
def test_infeasible_qp_lands_on_each_corner_of_the_box_with_the_violation_as_slack(m: int) -> None:
    rng = np.random.default_rng(m)
    lo, hi = -0.5 * np.ones(m), np.array([0.5, 2.0, 1.0])[:m]
    for signs in itertools.product((-1.0, 1.0), repeat=m):
        a = np.array(signs) * rng.uniform(0.5, 2.0, m)
        corner = np.where(a > 0, lo, hi)
        b = 10.0  # a'u + b > 0 on the whole box
        violation = b + float(a @ corner)
        u_bar = rng.uniform(-3, 3, m)
        for solve in (qp.solve_exact, qp.solve_proxsuite):
            sol = solve(u_bar, a, b, lo, hi, weight=1.5)
            np.testing.assert_allclose(sol.u, corner, atol=1e-9, err_msg=f"{solve.__name__} {signs}")
            assert abs(sol.slack - violation) <= 1e-9 * violation
        # sampled condition, linear in u (H = 0): q(u) = 2 h'u + c, least violation at the same corner
        con = QuadraticConstraint(H=np.zeros((m, m)), h=a / 2.0, c=b)
        sol = qp.solve_sampled_exact(u_bar, con, lo, hi, weight=1.5)
        np.testing.assert_allclose(sol.u, corner, atol=1e-9)
        assert abs(sol.slack - violation) <= 1e-9 * violation
        assert np.array_equal(safe_command(a, b, u_bar, lo, hi).u, corner)


@pytest.mark.parametrize("condition", CONDITIONS)
def test_filter_with_an_unreachable_rate_stays_in_the_box_and_reports_slack(condition: str) -> None:
    flt = _filter("satellite", condition=condition, eta0=100.0)
    rng = np.random.default_rng(11)
    for _ in range(40):
        x = _x0("satellite")
        x[4:] = rng.uniform(-2, 2, 3)
        res = flt.filter(x, rng.uniform(-5, 5, 3))
        assert _in_box(flt, res.u) and math.isfinite(res.slack) and res.slack > 0.0 and res.fallback is None


# ------------------------------------------------------------------------------ solver failures
@pytest.mark.parametrize("condition", CONDITIONS)
def test_proxsuite_failure_falls_back_to_the_exact_solver(condition: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Satellite (3 torques): a 1-D NCT projection can converge to zero residual even at tolerance 0."""
    name = "satellite"
    x = _x0(name)
    _, _, Lg = _filter(name).lie_derivatives(x)
    u_rl = 0.45 * np.sign(Lg)  # raises V: the QP has to act
    exact = _filter(name, condition=condition).filter(x, u_rl)
    assert exact.intervened
    _proxsuite_times_out(monkeypatch)
    with pytest.raises(SolverError, match=r"PROXQP_MAX_ITER_REACHED"):
        qp.SOLVERS["proxsuite"](np.array([0.3, 0.1, -0.2]), np.array([1.0, -2.0, 0.5]), 0.2, -0.5 * np.ones(3),
                                0.5 * np.ones(3))
    flt = _filter(name, condition=condition, backend="proxsuite")
    res = flt.filter(x, u_rl)
    assert res.fallback == "backend_failed" and "proxsuite" in res.fallback_reason
    assert res.backend == "exact" and flt.fallbacks["backend_failed"] == 1
    np.testing.assert_allclose(res.u, exact.u, atol=1e-12)
    assert res.slack == exact.slack


def test_a_failing_sampled_solve_falls_back_to_the_continuous_closed_form(monkeypatch: pytest.MonkeyPatch) -> None:
    """On the Python path (the patched solver is Python's); the kernel's failures hand their step to
    this path (tests/test_kernel.py)."""
    sys = make_system("satellite")
    flt = CLFQPFilter(sys, design_clf(sys), FilterParams(condition="sampled"), nonfinite_proposal="fallback",
                      compiled=False)
    x, u_rl = _x0("satellite"), np.array([0.4, -0.4, 0.4])
    reference = _filter("satellite", condition="continuous").filter(x, u_rl)

    def fails(*args: object, **kwargs: object) -> qp.QPSolution:
        raise SolverError("box QP active-set method did not finish in 100 iterations")  # what box_qp raises

    monkeypatch.setitem(qp.SAMPLED_SOLVERS, "exact", fails)
    res = flt.filter(x, u_rl)
    assert res.fallback == "sampled_failed" and "did not finish" in res.fallback_reason
    np.testing.assert_allclose(res.u, reference.u, atol=1e-12)
    assert flt.fallbacks.as_dict() == {"sampled_failed": 1}


def test_every_fallback_kind_is_documented() -> None:
    import sacclf_core.safety.guard as guard

    for kind in FALLBACKS:
        assert f'``"{kind}"``' in guard.__doc__


# ------------------------------------------------------------------------------ counted and recorded
def test_a_training_run_records_each_fallback_in_events_jsonl(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from sacclf_core.config import RunConfig
    from sacclf_core.training import Runner

    def times_out(*args: object, **kwargs: object) -> qp.QPSolution:
        # what solve_proxsuite raises at its iteration limit (the real one is driven there above;
        # here every step must fail, quickly, to count and record 120 of them)
        raise SolverError("proxsuite returned no solution (status QPSolverOutput.PROXQP_MAX_ITER_REACHED)")

    monkeypatch.setitem(qp.SOLVERS, "proxsuite", times_out)
    cfg = RunConfig.for_env("nct").with_overrides(
        ["total_steps=120", "final_eval=false", "checkpoint_interval=0", "save_replay_buffer=false",
         "sac.learning_starts=40", "sac.batch_size=32", "sac.net_arch=8,8", "filter.backend=proxsuite",
         "filter.condition=continuous"])
    runner = Runner(cfg, tmp_path / "run")
    summary = runner.run()
    assert summary.state == "finished" and summary.steps == 120
    events = [json.loads(line) for line in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    fallbacks = [e for e in events if e["event"] == "filter_fallback"]
    assert len(fallbacks) == 100  # the first 100 of a kind, then every 1000th
    assert {e["fallback"] for e in fallbacks} == {"backend_failed"}
    assert [e["count"] for e in fallbacks] == list(range(1, 101))
    assert "PROXQP_MAX_ITER_REACHED" in fallbacks[0]["reason"]
    end = next(e for e in events if e["event"] == "end")
    assert end["fallbacks"] == {"backend_failed": 120}
    steps = [json.loads(line) for line in (tmp_path / "run" / "steps.jsonl").read_text().splitlines()]
    u = np.array([s["u"] for s in steps])
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 10.0)


def test_fallback_events_are_rate_limited_with_a_running_count(tmp_path: Path) -> None:
    from sacclf_core.training.record import RunRecord

    flt = _filter("nct")
    record = RunRecord(tmp_path, trace_decimate=1)
    written = 0
    for step in range(1, 2101):
        flt.fallbacks.add("safe_command")
        written += record_fallback(record, step, {"fallback": "safe_command", "fallback_reason": "r"}, flt.fallbacks)
    assert not record_fallback(record, 1, {"fallback": None}, flt.fallbacks)
    record.close()
    counts = [json.loads(x)["count"] for x in (tmp_path / "events.jsonl").read_text().splitlines()]
    assert written == len(counts) == 102 and counts[-2:] == [1000, 2000]


# ------------------------------------------------------------------------------ property test
finite = functools.partial(st.floats, allow_nan=False, allow_infinity=False)


@st.composite
def cases(draw: st.DrawFn, condition: str) -> tuple:
    name = draw(st.sampled_from(["nct", "satellite"]))
    n, m = (2, 1) if name == "nct" else (7, 3)
    scale = draw(st.sampled_from([1.0, 1e3, 1e6]))
    x = np.array(draw(st.lists(finite(-scale, scale), min_size=n, max_size=n)))
    u_rl = np.array(draw(st.lists(finite(-1e12, 1e12), min_size=m, max_size=m)))
    u_prev = np.array(draw(st.lists(finite(-1e3, 1e3), min_size=m, max_size=m)))
    params = FilterParams(
        eta0=draw(finite(1e-6, 100.0)), beta=draw(st.sampled_from([0.0, draw(finite(0.0, 1000.0))])),
        k_eps=draw(st.sampled_from([1e8, draw(finite(1e-3, 1e12))])), condition=condition,
        predictor=draw(st.sampled_from(["rk4", "euler"])))
    k_eta = draw(finite(params.k_eta_min, params.k_eta_max))
    return name, x, u_rl, u_prev, params, k_eta


FILTERS = {
    name: CLFQPFilter(make_system(name), design_clf(make_system(name)), nonfinite_proposal="fallback")
    for name in ("nct", "satellite")
}


def _check(case: tuple) -> None:
    name, x, u_rl, u_prev, params, k_eta = case
    flt = FILTERS[name]
    flt.params = params
    flt.load_state_dict({"k_eta": k_eta, "u_prev": u_prev.tolist()})
    try:
        res = flt.filter(x, u_rl)
    except NonFiniteError:
        with np.errstate(all="ignore"):
            V, Lf, Lg = flt.lie_derivatives(x)
        assert not (math.isfinite(V) and math.isfinite(Lf) and np.all(np.isfinite(Lg)))
        return
    assert _in_box(flt, res.u), (res.u, res.fallback, res.fallback_reason)
    assert math.isfinite(res.slack) and res.slack >= 0.0
    assert math.isfinite(res.eta) and res.eta > 0.0 and math.isfinite(res.V)
    assert res.fallback in (None, *FALLBACKS)


def _property(condition: str, examples: int):
    @settings(max_examples=examples, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(cases(condition))
    def test(case: tuple) -> None:
        _check(case)

    return test


# 1,000 cases a condition in the default suite, 10,000 under -m slow.
test_property_sampled_condition_any_finite_input_gives_a_finite_command_in_the_box = _property("sampled", 1000)
test_property_continuous_condition_any_finite_input_gives_a_finite_command_in_the_box = _property("continuous", 1000)
test_property_sampled_condition_10k = pytest.mark.slow(_property("sampled", 10_000))
test_property_continuous_condition_10k = pytest.mark.slow(_property("continuous", 10_000))
