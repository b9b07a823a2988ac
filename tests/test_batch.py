"""CLFQPFilter.filter_batch: N states at once, row by row what filter() returns."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _support import Pendulum

from sacclf_core import CLFQPFilter, FilterError, FilterParams, design_clf, make_system
from sacclf_core.safety.guard import NonFiniteError

SCALARS = ("slack", "multiplier", "eta", "k_eta", "V", "vdot_pred", "vdot_rl", "v_next_pred", "iterations",
           "intervened", "backend", "fallback", "fallback_reason", "condition")


def _batch(system, rng: np.random.Generator, N: int):
    lo, hi = system.action_low, system.action_high
    X = np.array([system.sample_initial_state(rng) for _ in range(N)])
    U = rng.uniform(1.5 * lo, 1.5 * hi, size=(N, system.m))
    U[3, 0] = np.nan  # sanitised to u_prev's entry, as filter() does
    X[5, -1] = 1e60  # beyond the kernel's range: the Python path does this row
    return X, U, rng.uniform(lo, hi, size=(N, system.m)), rng.uniform(-0.9, 3.0, size=N)


def _same_as_filter_row_by_row(flt: CLFQPFilter, X, U, U_prev, K) -> None:
    out = flt.filter_batch(X, U, u_prev=U_prev, k_eta=K)
    assert len(out) == X.shape[0]
    single = CLFQPFilter(flt.system, flt.clf, flt.params, nonfinite_proposal="fallback",
                         compiled=flt.kernel is not None)
    for i in range(X.shape[0]):
        single.reset()
        single.u_prev, single.k_eta = U_prev[i].copy(), float(K[i])
        with np.errstate(all="ignore"):
            ref = single.filter(X[i], U[i])
        row = out.row(i)
        np.testing.assert_array_equal(row.u, ref.u)
        np.testing.assert_array_equal(row.u_rl, ref.u_rl)
        for name in SCALARS:
            a, b = getattr(row, name), getattr(ref, name)
            assert a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)), (i, name, a, b)
        x_pred = single._last[4]
        if x_pred is None:
            assert np.all(np.isnan(out.x_pred[i]))
        else:
            np.testing.assert_array_equal(out.x_pred[i], x_pred)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the Python path on the row with a huge state
@pytest.mark.parametrize("name", ["nct", "satellite"])
@pytest.mark.parametrize("cond", ["continuous", "sampled"])
@pytest.mark.parametrize("beta", [0.0, 2.0])
def test_each_row_is_what_filter_returns(name: str, cond: str, beta: float) -> None:
    system = make_system(name)
    rng = np.random.default_rng(hash((name, cond, beta)) % 2**32)
    X, U, U_prev, K = _batch(system, rng, 80)
    for eta0 in (0.1, 30.0):  # mostly feasible; mostly infeasible
        flt = CLFQPFilter(system, design_clf(system), FilterParams(condition=cond, beta=beta, eta0=eta0),
                          nonfinite_proposal="fallback")
        assert flt.kernel is not None
        _same_as_filter_row_by_row(flt, X, U, U_prev, K)
        out = flt.filter_batch(X, U, u_prev=U_prev, k_eta=K)
        assert out.fallback[3] == "nonfinite_proposal"
        assert all(f is None for i, f in enumerate(out.fallback) if i not in (3, 5))  # 5: whatever Python does
        if eta0 > 1.0:
            assert np.sum(out.slack > 0.0) > 10


def test_the_python_path_and_user_systems_batch_the_same_way() -> None:
    rng = np.random.default_rng(5)
    for system, compiled in ((Pendulum(), True), (make_system("satellite"), False)):
        flt = CLFQPFilter(system, design_clf(system), FilterParams(beta=1.0), nonfinite_proposal="fallback",
                          compiled=compiled)
        assert flt.kernel is None
        X = np.array([system.sample_initial_state(rng) for _ in range(12)])
        U = rng.uniform(system.action_low, system.action_high, size=(12, system.m))
        _same_as_filter_row_by_row(flt, X, U, rng.uniform(system.action_low, system.action_high, (12, system.m)),
                                   rng.uniform(0.0, 1.0, 12))


def test_the_batch_leaves_the_filters_episode_state_alone_and_defaults_to_a_reset_episode() -> None:
    system = make_system("nct")
    flt = CLFQPFilter(system, design_clf(system), FilterParams(beta=1.0))
    flt.u_prev, flt.k_eta = np.array([3.0]), 0.7
    X, U = np.array([[1.0, -0.5], [0.2, 0.1]]), np.array([[10.0], [-4.0]])
    out = flt.filter_batch(X, U)
    assert flt.u_prev.tolist() == [3.0] and flt.k_eta == 0.7 and flt._last is None
    fresh = CLFQPFilter(system, design_clf(system), FilterParams(beta=1.0))
    for i in range(2):
        fresh.reset()
        np.testing.assert_array_equal(out.u[i], fresh.filter(X[i], U[i]).u)
    assert out.k_eta.tolist() == [0.0, 0.0]
    np.testing.assert_allclose(flt.filter_batch(X, U, k_eta=0.5).eta, [0.15, 0.15], rtol=1e-15)  # eta0 (1 + k_eta)


def test_batch_inputs_are_checked() -> None:
    system = make_system("nct")
    flt = CLFQPFilter(system, design_clf(system))
    X, U = np.zeros((3, 2)), np.zeros((3, 1))
    with pytest.raises(FilterError, match=r"X must have shape \(N, 2\), got shape \(3, 3\)"):
        flt.filter_batch(np.zeros((3, 3)), U)
    with pytest.raises(FilterError, match=r"U_rl must have shape \(3, 1\), got shape \(2, 1\)"):
        flt.filter_batch(X, U[:2])
    with pytest.raises(FilterError, match=r"u_prev must have shape \(3, 1\)"):
        flt.filter_batch(X, U, u_prev=np.zeros(3))
    X[1, 0] = np.inf
    with pytest.raises(NonFiniteError, match=r"X must be finite \(no NaN or inf\), got row 1"):
        flt.filter_batch(X, U)
    X[1, 0] = 0.0
    U[2, 0] = np.nan
    with pytest.raises(NonFiniteError, match=r"u_rl must be finite \(no NaN or inf\), got row 2"):
        flt.filter_batch(X, U)
    with pytest.raises(FilterError, match="u_prev and k_eta must be finite"):
        flt.filter_batch(X, np.zeros((3, 1)), k_eta=np.array([0.0, np.nan, 0.0]))
    assert len(flt.filter_batch(np.zeros((0, 2)), np.zeros((0, 1)))) == 0
