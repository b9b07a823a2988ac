"""Systems: the paper's dynamics, error states, linearisations, bias presets and physics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sacclf_core import ConfigError, ControlEnv, make_system
from sacclf_core.systems import rk4
from sacclf_core.systems.nct import NCT


def test_make_system_refuses_unknown_names_and_overrides() -> None:
    with pytest.raises(ConfigError, match=r"system must be one of 'nct', 'satellite'.* or an import path "
                                          r"'package.module:Class'.*got 'cartpole'"):
        make_system("cartpole")
    with pytest.raises(ConfigError, match="invalid override for system 'nct'"):
        make_system("nct", mass=3.0)
    with pytest.raises(ConfigError, match=r"bias must be one of 'none', 'weak-actuator', 'drift', 'both' for nct"):
        make_system("nct", bias="wind")
    with pytest.raises(ConfigError, match=r"inertia must be positive.*got \[1.0, -1.0, 1.0\]"):
        make_system("satellite", inertia=(1.0, -1.0, 1.0))
    with pytest.raises(ConfigError, match=r"u_max must be in \(0, inf\), got -1"):
        make_system("nct", u_max=-1)


def test_nct_dynamics_match_the_paper(rng) -> None:
    sys = make_system("nct")
    for x in rng.uniform(-3, 3, size=(20, 2)):
        c = math.cos(2 * x[0]) + 2
        f_paper = [-x[0] + x[1], -0.5 * x[0] - 0.5 * x[1] * (1 - c**2)]
        np.testing.assert_allclose(sys.f(x), f_paper, rtol=1e-14)
        np.testing.assert_allclose(sys.g(x), [[0.0], [c]], rtol=1e-14)
    np.testing.assert_array_equal(sys.action_low, [-10.0])
    np.testing.assert_array_equal(sys.action_high, [10.0])


def test_nct_optimal_pair_solves_the_hjb_equation(rng) -> None:
    """0 = x'x + u*^2 + grad V* . (f + g u*) at every x: V*, u* are the optimum of the paper's cost."""
    sys = make_system("nct")
    for x in rng.uniform(-3, 3, size=(50, 2)):
        u = NCT.optimal_control(x)
        grad = np.array([x[0], 2 * x[1]])
        hjb = x @ x + float(u @ u) + grad @ sys.nominal_dynamics(x, u)
        assert abs(hjb) < 1e-12 * (1 + x @ x)


def _quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product, scalar last."""
    pv, ps, qv, qs = p[:3], p[3], q[:3], q[3]
    return np.concatenate([ps * qv + qs * pv + np.cross(pv, qv), [ps * qs - pv @ qv]])


def test_satellite_dynamics_are_quaternion_kinematics_and_eulers_equations(rng) -> None:
    sys = make_system("satellite")
    J = np.array([1.233, 0.163, 1.127])
    for _ in range(20):
        x = sys.sample_initial_state(rng)
        x[4:] = rng.normal(size=3)
        u = rng.uniform(-0.5, 0.5, size=3)
        xdot = sys.nominal_dynamics(x, u)
        np.testing.assert_allclose(xdot[:4], 0.5 * _quat_mul(x[:4], np.concatenate([x[4:], [0.0]])), atol=1e-14)
        w = x[4:]
        np.testing.assert_allclose(J * xdot[4:], -np.cross(w, J * w) + u, atol=1e-13)
    np.testing.assert_array_equal(sys.action_high, [0.5, 0.5, 0.5])


def test_satellite_error_takes_the_short_way_round(rng) -> None:
    sys = make_system("satellite")
    for _ in range(20):
        x = sys.sample_initial_state(rng)
        flipped = x.copy()
        flipped[:4] *= -1
        np.testing.assert_array_equal(sys.error(x), sys.error(flipped))
        assert sys.error(x) @ sys.error(x) <= 1.0 + 1e-12


def test_error_jacobian_matches_finite_differences(system, rng) -> None:
    x = system.sample_initial_state(rng)
    h = 1e-6
    fd = np.column_stack([(system.error(x + h * d) - system.error(x - h * d)) / (2 * h) for d in np.eye(system.n)])
    np.testing.assert_allclose(system.error_jacobian(x), fd, atol=1e-8)


def test_nominal_step_on_floats_is_the_array_rk4_of_f_plus_g_u(system, rng) -> None:
    for _ in range(10):
        x = system.sample_initial_state(rng)
        u = rng.uniform(system.action_low, system.action_high)
        np.testing.assert_allclose(system.nominal_floats(x.tolist(), u.tolist()), system.f(x) + system.g(x) @ u,
                                   rtol=1e-14, atol=1e-15)
        by_arrays = system.normalize_state(rk4(lambda x, u: system.f(x) + system.g(x) @ u, x, u, 0.05))
        np.testing.assert_allclose(system.step(x, u, 0.05, nominal=True), by_arrays, rtol=1e-13, atol=1e-15)


def test_linearisations_match_the_analytic_ones() -> None:
    lin = make_system("nct").linearize()
    np.testing.assert_allclose(lin.A, [[-1.0, 1.0], [-0.5, 4.0]], atol=1e-8)
    np.testing.assert_allclose(lin.B, [[0.0], [3.0]], atol=1e-14)
    sat = make_system("satellite")
    lin = sat.linearize()
    A = np.zeros((6, 6))
    A[:3, 3:] = 0.5 * np.eye(3)
    np.testing.assert_allclose(lin.A, A, atol=1e-8)
    np.testing.assert_allclose(lin.B, np.vstack([np.zeros((3, 3)), np.diag(1 / sat.J)]), atol=1e-14)


def test_bias_presets_do_what_they_say(rng) -> None:
    x, u = np.array([0.3, -0.7]), np.array([2.0])
    nominal = make_system("nct").true_dynamics(x, u)
    weak = make_system("nct", bias="weak-actuator").true_dynamics(x, u)
    np.testing.assert_allclose(weak - nominal, -0.3 * make_system("nct").g(x) @ u)
    drift = make_system("nct", bias="drift").true_dynamics(x, u)
    np.testing.assert_allclose(drift - nominal, [0.0, 0.5 * -0.7])
    xs = np.array([0.0, 0.0, 0.0, 1.0, 0.1, -0.2, 0.3])
    us = np.zeros(3)
    torque = make_system("satellite", bias="torque")
    np.testing.assert_allclose(torque.true_dynamics(xs, us)[4:] - torque.nominal_dynamics(xs, us)[4:],
                               np.array([0.02, -0.02, 0.01]) / torque.J)
    for name in ("nct", "satellite"):
        sys = make_system(name)
        x = sys.sample_initial_state(rng)
        u = rng.uniform(sys.action_low, sys.action_high)
        assert sys.bias_name == "none"
        np.testing.assert_array_equal(sys.true_dynamics(x, u), sys.nominal_dynamics(x, u))


def test_torque_free_satellite_conserves_norm_energy_and_momentum() -> None:
    """u = 0, no bias, 10 s at the environment's dt = 0.05 s (one RK4 step each, no substeps).

    The environment renormalises q after every step; the check below also bounds how far one raw
    RK4 step leaves the unit sphere, so the renormalisation corrects round-off-sized drift only.
    Rates up to 1 rad/s (ten times the environment's initial range) make the test sensitive.
    """
    sys = make_system("satellite")
    env = ControlEnv(sys, horizon=1000)
    q = np.array([0.3, -0.5, 0.2, 0.6])
    x0 = np.concatenate([q / np.linalg.norm(q), [0.5, -0.8, 1.0]])
    env.reset(options={"x0": x0})
    E0, H0 = sys.kinetic_energy(x0), np.linalg.norm(sys.J * x0[4:])
    worst_raw = 0.0
    for _ in range(200):
        raw = rk4(sys.nominal_dynamics, env.state, np.zeros(3), env.dt)
        worst_raw = max(worst_raw, abs(np.linalg.norm(raw[:4]) - 1.0))
        env.step_physical(np.zeros(3))
    x = env.state
    assert worst_raw < 1e-7
    assert abs(np.linalg.norm(x[:4]) - 1.0) < 1e-12
    assert abs(sys.kinetic_energy(x) / E0 - 1.0) < 1e-6
    assert abs(np.linalg.norm(sys.J * x[4:]) / H0 - 1.0) < 1e-6


@pytest.mark.parametrize("x0", [[1.5, -1.0], [-2.0, 2.0], [0.5, 1.5]])
def test_nct_optimal_control_accumulates_the_optimal_value(x0) -> None:
    """The cost of u*(x) over 20 s matches V*(x0) within 1 %.

    u*(x) is held over each step (zero-order hold) and the environment integrates the cost with
    RK4. At the environment's dt = 0.05 s the hold alone costs up to 1.2 % (x0 = [0.5, 1.5]), so
    this test runs at dt = 0.01 s, where the hold's share is about 0.05 %.
    """
    env = ControlEnv("nct", dt=0.01, horizon=2000)
    env.reset(options={"x0": np.array(x0)})
    cost = 0.0
    for _ in range(2000):
        *_, info = env.step_physical(NCT.optimal_control(env.state))
        cost += info["cost"]
    assert cost == pytest.approx(NCT.optimal_value(np.array(x0)), rel=0.01)
    assert np.linalg.norm(env.state) < 1e-6
