"""The compiled filter step (sacclf_core/safety/kernel.py) against the Python path it mirrors.

The Python path (``CLFQPFilter(..., compiled=False)``) is the reference: on random instances the
two agree to 1e-9 in every reported number and take the same number of QP solves; what the kernel
does not do (large values, solver failures, other backends, user systems) goes to that path.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _support import Pendulum

from sacclf_core import CLFQPFilter, FilterParams, design_clf, make_system
from sacclf_core.safety import condition, kernel
from sacclf_core.systems.nct import NCT

TOL = 1e-9


def _close(a: float, b: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= TOL * max(1.0, abs(b))


def _pair(name: str):
    system = make_system(name)
    clf = design_clf(system)
    return system, CLFQPFilter(system, clf), CLFQPFilter(system, clf, compiled=False)


def _instances(system, rng: np.random.Generator, count: int):
    """States from sample_initial_state, proposals partly outside the box, u_prev in the box, beta on
    and off, eta0 from mild to infeasible and k_eta across its range."""
    lo, hi = system.action_low, system.action_high
    for i in range(count):
        x = system.sample_initial_state(rng)
        u_rl = rng.uniform(1.5 * lo, 1.5 * hi)
        u_prev = rng.uniform(lo, hi)
        beta = 0.0 if i % 2 else float(rng.choice([0.5, 3.0, 50.0]))
        eta0 = float(rng.choice([0.05, 0.5, 2.0, 20.0, 100.0]))
        yield x, u_rl, u_prev, beta, eta0, float(rng.uniform(-0.9, 3.0))


@pytest.mark.parametrize("name", ["nct", "satellite"])
@pytest.mark.parametrize("cond", ["continuous", "sampled"])
def test_the_kernel_and_the_python_path_agree_to_1e_9(name: str, cond: str) -> None:
    system, fast, ref = _pair(name)
    assert fast.kernel is not None and ref.kernel is None
    rng = np.random.default_rng(7 if cond == "sampled" else 8)
    seen = {"slack": 0, "intervened": 0, "free": 0, "chord": 0}
    for x, u_rl, u_prev, beta, eta0, k_eta in _instances(system, rng, 300):
        p = FilterParams(condition=cond, beta=beta, eta0=eta0)
        out = fast.kernel.one(x, u_rl, u_prev, k_eta, eta0, beta, p.k_eps, cond == "sampled", *fast.model_args(p))
        assert out[0] == kernel.OK  # the kernel took every one of these steps
        results = []
        for flt in (fast, ref):
            flt.params = p
            flt.reset()
            flt.u_prev, flt.k_eta = u_prev.copy(), k_eta
            results.append((flt.filter(x, u_rl), flt._last))
        (a, last_a), (b, last_b) = results
        np.testing.assert_allclose(a.u, b.u, rtol=0.0, atol=TOL * float(np.max(system.action_high)))
        for field in ("slack", "multiplier", "V", "vdot_pred", "vdot_rl", "eta", "v_next_pred"):
            assert _close(getattr(a, field), getattr(b, field)), (field, getattr(a, field), getattr(b, field))
        assert a.iterations == b.iterations and a.intervened == b.intervened
        assert (a.backend, a.condition, a.fallback, a.k_eta) == (b.backend, b.condition, b.fallback, b.k_eta)
        np.testing.assert_array_equal(a.u_rl, b.u_rl)
        assert (last_a[4] is None) == (last_b[4] is None)  # the prediction observe() will use
        if last_b[4] is not None:
            np.testing.assert_allclose(last_a[4], last_b[4], rtol=0.0, atol=TOL)
        seen["slack"] += a.slack > 0.0
        seen["intervened"] += a.intervened
        seen["free"] += not a.intervened
        seen["chord"] += a.iterations > 1
    assert seen["slack"] >= 20 and seen["intervened"] >= 50 and seen["free"] >= 20, seen  # infeasible cases too
    if cond == "sampled":
        assert seen["chord"] >= 20, seen


def test_the_kernel_and_observe_continue_an_episode_as_the_python_path() -> None:
    """A closed loop of filter() and observe() with eta(t) adapting and beta on: each step and each
    update of k_eta agree. The Python path gets the kernel's u_prev and k_eta before each step: the
    solver's root tolerance (1e-13 of q's size) leaves differences of ~1e-10 in a command, which
    beta and k_eta would otherwise carry from step to step."""
    system, fast, ref = _pair("satellite")
    rng = np.random.default_rng(3)
    for flt in (fast, ref):
        flt.params = FilterParams(omega_eta=5.0, beta=1.0, eta0=0.5)
    x = system.sample_initial_state(rng)
    for _ in range(60):
        ref.u_prev, ref.k_eta = fast.u_prev.copy(), fast.k_eta
        u_rl = rng.uniform(system.action_low, system.action_high)
        a, b = fast.filter(x, u_rl), ref.filter(x, u_rl)
        np.testing.assert_allclose(a.u, b.u, rtol=0.0, atol=TOL)
        assert a.iterations == b.iterations
        x_next = system.step(x, a.u, 0.05) + rng.normal(scale=1e-3, size=system.n)
        oa, ob = fast.observe(x_next), ref.observe(x_next)
        assert _close(oa.k_eta, ob.k_eta) and _close(oa.V_pred, ob.V_pred) and oa.violated == ob.violated
        x = system.normalize_state(x_next)
    assert fast.k_eta != 0.0


@pytest.mark.parametrize("name", ["nct", "satellite"])
def test_with_the_learned_model_acting_the_kernel_and_the_python_path_agree(name: str) -> None:
    """A model fitted on the biased plant, copied into both paths: every step (both conditions, the
    learned model, the bound's margin, the nominal model), the condition model, the measurement and
    the model's own update agree to 1e-9; the kinds of correction are all seen."""
    from sacclf_core.envs import ControlEnv

    system = make_system(name, bias="both")
    clf = design_clf(system)
    fast, ref = CLFQPFilter(system, clf), CLFQPFilter(system, clf, compiled=False)
    env = ControlEnv(system, dt=0.05, horizon=100)
    rng = np.random.default_rng(11)
    _, info = env.reset(seed=0)
    x = info["x"]
    for _ in range(100):  # the model fits along a closed loop, in both paths
        ref.u_prev, ref.k_eta = fast.u_prev.copy(), fast.k_eta
        u_rl = rng.uniform(system.action_low, system.action_high)
        a, b = fast.filter(x, u_rl), ref.filter(x, u_rl)
        np.testing.assert_allclose(a.u, b.u, rtol=0.0, atol=TOL)
        _, _, _, _, info = env.step(env.normalized_action(a.u))
        oa, ob = fast.observe(info["x"]), ref.observe(info["x"])
        assert _close(oa.V_model, ob.V_model) and _close(oa.innovation, ob.innovation)
        np.testing.assert_allclose(fast.mismatch.M, ref.mismatch.M, rtol=TOL, atol=TOL)
        x = info["x"]
    assert fast.mismatch.active
    kinds = set()
    models = [("learned", None), ("learned", 1e-3), ("learned", 0.05), ("nominal", None), ("nominal", 1e-3)]
    for i, (x, u_rl, u_prev, beta, eta0, k_eta) in enumerate(_instances(system, rng, 150)):
        model, bound = models[i % len(models)]
        p = FilterParams(condition=("continuous", "sampled")[(i // len(models)) % 2], beta=beta, eta0=eta0,
                         model=model, mismatch_bound=bound)
        for flt in (fast, ref):
            flt.params = p
            flt.u_prev, flt.k_eta = u_prev.copy(), k_eta
        a, b = fast.filter(x, u_rl), ref.filter(x, u_rl)
        np.testing.assert_allclose(a.u, b.u, rtol=0.0, atol=TOL * float(np.max(system.action_high)))
        for field in ("slack", "V", "vdot_pred", "vdot_rl", "v_next_pred", "margin", "correction"):
            assert _close(getattr(a, field), getattr(b, field)), (field, getattr(a, field), getattr(b, field))
        assert (a.model, a.iterations) == (b.model, b.iterations)
        kinds.add(a.model)
        ca, cb = fast.condition_model(x, np.zeros(system.m)), ref.condition_model(x, np.zeros(system.m))
        assert _close(ca.c, cb.c) and np.allclose(ca.h, cb.h, rtol=TOL, atol=TOL)
        ma, mb = fast.measure(x, a.u), ref.measure(x, a.u)
        assert _close(ma.q, mb.q) and _close(ma.vdot_pred, mb.vdot_pred)
        fast._last = ref._last = None
    assert kinds == {"nominal", "learned", "bound"}


def test_a_step_the_kernel_hands_back_takes_the_python_paths_fallbacks(monkeypatch: pytest.MonkeyPatch) -> None:
    from sacclf_core.errors import SolverError
    from sacclf_core.safety import qp

    system, fast, _ = _pair("satellite")
    x, u_rl = np.array([0.3, -0.2, 0.1, math.sqrt(0.86), 0.05, 0.0, -0.05]), np.array([0.4, -0.4, 0.4])
    expected = CLFQPFilter(system, design_clf(system), FilterParams(condition="continuous")).filter(x, u_rl)

    def fails(*args: object, **kwargs: object) -> qp.QPSolution:
        raise SolverError("box QP active-set method did not finish in 100 iterations")

    monkeypatch.setitem(qp.SAMPLED_SOLVERS, "exact", fails)
    def hands_back(*args: object) -> None:  # the kernel's answer for a step it leaves to Python
        args[-1][0] = kernel.PYTHON  # type: ignore[index]

    monkeypatch.setattr(fast.kernel, "step", hands_back)
    res = fast.filter(x, u_rl)
    assert res.fallback == "sampled_failed" and "did not finish" in res.fallback_reason
    np.testing.assert_allclose(res.u, expected.u, atol=1e-12)
    assert fast.fallbacks.as_dict() == {"sampled_failed": 1}


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the Python path's overflows, which it handles
@pytest.mark.parametrize("name", ["nct", "satellite"])
def test_values_beyond_the_kernels_range_go_to_the_python_path(name: str) -> None:
    system, fast, ref = _pair(name)
    x = system.x_desired
    x[-1] = 1e60  # V ~ 1e120: Python's float operations may overflow and raise here, numba's would not
    u = np.zeros(system.m)
    assert fast.kernel.one(x, u, u, 0.0, 0.1, 0.0, 1e8, True, *fast.model_args(fast.params))[0] == kernel.PYTHON
    outcomes = []
    for flt in (fast, ref):
        try:
            res = flt.filter(x, u)
            outcomes.append((res.u.tolist(), res.slack, res.fallback))
        except Exception as e:  # the Python path's own answer, whatever it is
            outcomes.append((type(e).__name__, str(e)))
    assert outcomes[0] == outcomes[1]


def test_the_other_backend_and_predictor_run_in_python() -> None:
    _, fast, ref = _pair("nct")
    x, u = np.array([1.0, -0.5]), np.array([10.0])
    for p in (FilterParams(backend="proxsuite"), FilterParams(predictor="euler")):
        fast.params = ref.params = p
        a, b = fast.filter(x, u), ref.filter(x, u)
        np.testing.assert_array_equal(a.u, b.u)
        assert a.slack == b.slack and a.iterations == b.iterations


def test_user_systems_and_changed_built_in_models_have_no_compiled_model() -> None:
    class StiffNCT(NCT):
        def nominal_floats(self, x, u):
            x1, x2 = x
            return [-2.0 * x1 + x2, -x2 + u[0]]

    assert make_system("nct").compiled_model().kind == "nct"
    assert make_system("satellite").compiled_model().params == (1.233, 0.163, 1.127)
    for system in (Pendulum(), StiffNCT()):
        assert system.compiled_model() is None
        flt = CLFQPFilter(system, design_clf(system))
        assert flt.kernel is None
        res = flt.filter(system.sample_initial_state(np.random.default_rng(0)), np.array([1.0]))
        assert np.all(np.abs(res.u) <= system.action_high)


def test_the_kernel_iterates_as_often_as_the_python_condition() -> None:
    assert kernel.SAMPLED_MAX_ITER == condition.SAMPLED_MAX_ITER


@pytest.mark.parametrize("name", ["nct", "satellite"])
@pytest.mark.parametrize("cond", ["continuous", "sampled"])
def test_the_condition_model_and_the_measurement_agree_with_the_python_path(name: str, cond: str) -> None:
    """What the constraint features of the observation (condition_model) and the monitor
    (measure) read, compiled, against the Python path."""
    system, fast, ref = _pair(name)
    rng = np.random.default_rng(11)
    for x, u, u0, _, eta0, k_eta in _instances(system, rng, 100):
        for flt in (fast, ref):
            flt.params = FilterParams(condition=cond, eta0=eta0)
            flt.k_eta = k_eta
        a, b = fast.condition_model(x, u0), ref.condition_model(x, u0)
        for got, want in ((a.H, b.H), (a.h, b.h), (np.array([a.c]), np.array([b.c]))):
            np.testing.assert_allclose(got, want, rtol=TOL, atol=TOL * max(1.0, float(np.max(np.abs(want)))))
        ma, mb = fast.measure(x, u), ref.measure(x, u)
        for field in ("V", "vdot_pred", "q", "v_next_pred", "eta", "k_eta"):
            assert _close(getattr(ma, field), getattr(mb, field)), (field, getattr(ma, field), getattr(mb, field))
        assert ma.condition == mb.condition
