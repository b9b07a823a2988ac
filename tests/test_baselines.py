"""Baselines, closed-loop rollouts and ``sacclf simulate``."""

from __future__ import annotations

import re

import numpy as np
import pytest

from sacclf_core import ConfigError, FilterParams, design_clf, make_system
from sacclf_core.baselines import CONTROLLERS, Controller, LQRController, RandomController, make_controller
from sacclf_core.cli import main
from sacclf_core.evaluation import rollout
from sacclf_core.safety import CLFQPFilter
from sacclf_core.systems.nct import NCT


def test_lqr_is_the_saturated_gain_of_the_clf_design(system, clf, rng) -> None:
    ctrl = LQRController(system, clf)
    assert isinstance(ctrl, Controller)
    for _ in range(20):
        x = system.sample_initial_state(rng) * (3.0 if system.name == "nct" else 1.0)
        u = ctrl(x)
        np.testing.assert_allclose(u, np.clip(-clf.K @ system.error(x), system.action_low, system.action_high))
    x = system.state_from_error(np.full(system.k, 0.9 / np.sqrt(system.k)) if system.name == "satellite"
                                else np.array([0.0, 20.0]))
    assert np.all((ctrl(x) == system.action_low) | (ctrl(x) == system.action_high))  # saturated


@pytest.mark.parametrize("name", CONTROLLERS)
def test_every_baseline_costs_at_least_the_known_optimum_on_nct(name) -> None:
    """V*(x0) bounds the cost of every controller from below (1 % allowance for the zero-order hold)."""
    sys = make_system("nct")
    ctrl = make_controller(name, sys, design_clf(sys), FilterParams(eta0=0.5), seed=3)
    x0 = np.array([1.0, -1.5])
    ro = rollout("nct", ctrl, seconds=20.0, x0=x0)
    assert not ro.terminated and ro.steps == 400
    cost = ro.J_total
    assert cost >= 0.99 * NCT.optimal_value(x0)
    assert cost >= ro.J
    assert cost == pytest.approx(float(np.sum(ro.state_cost + ro.control_cost)))
    assert ro.V[-1] < 0.1 * ro.V[0]


def test_lqr_is_near_optimal_close_to_the_origin() -> None:
    """Near x = 0 the NCT's optimal controller is its linearisation, i.e. LQR: costs agree to 2 %."""
    sys = make_system("nct")
    x0 = np.array([0.05, -0.05])
    ro = rollout("nct", LQRController(sys, design_clf(sys)), seconds=20.0, x0=x0)
    cost = ro.J_total
    assert cost == pytest.approx(NCT.optimal_value(x0), rel=0.02)


def test_the_optimal_controller_passes_the_paper_filter_untouched_at_the_optimal_cost() -> None:
    """NCT's u* meets the paper's Table 1 CLF condition everywhere on its path: the filter applies
    its commands as proposed and the total cost is V*(x0) (2 % for the zero-order hold of 0.05 s)."""
    sys = make_system("nct")
    params = FilterParams(eta0=0.1, omega_eta=0.0, k_eps=1e8, beta=0.0)
    for x0 in ([1.0, -1.5], [-0.8, 0.9], [0.3, 1.2]):
        ro = rollout("nct", make_controller("optimal", sys, design_clf(sys), params), seconds=20.0, x0=np.array(x0))
        np.testing.assert_array_equal(ro.u, ro.u_rl)
        np.testing.assert_allclose(ro.u[:, 0], [-(np.cos(2 * x[0]) + 2) * x[1] for x in ro.x[:-1]])
        assert pytest.approx(NCT.optimal_value(np.array(x0)), rel=0.02) == ro.J_total


def test_optimal_is_refused_for_a_system_without_a_known_optimum() -> None:
    sys = make_system("satellite")
    with pytest.raises(ConfigError, match=r"controller 'optimal'.*satellite has none"):
        make_controller("optimal", sys, design_clf(sys))


def test_rollout_records_the_filter_and_is_reproducible() -> None:
    sys = make_system("satellite")
    clf = design_clf(sys)
    params = FilterParams(eta0=0.2, beta=1.0)
    runs = [rollout("satellite", RandomController(sys, seed=5), seconds=3.0, seed=2,
                    filter=CLFQPFilter(sys, clf, params)) for _ in range(2)]
    ro = runs[0]
    np.testing.assert_array_equal(ro.x, runs[1].x)
    assert ro.controller == "random-filtered"
    assert ro.x.shape == (61, 7) and ro.e.shape == (61, 6) and ro.u.shape == (60, 3) and ro.t[-1] == pytest.approx(3.0)
    assert np.all(ro.eta == 0.2) and np.all(ro.slack >= 0) and ro.eta0 == 0.2
    assert not np.allclose(ro.u, ro.u_rl)  # beta = 1 smooths the proposals
    np.testing.assert_allclose(ro.V, [clf.V(e) for e in ro.e])
    lqr = rollout("satellite", LQRController(sys, clf), seconds=1.0)
    assert np.all(np.isnan(lqr.eta)) and np.array_equal(lqr.u, lqr.u_rl)


def test_rollout_refuses_bad_arguments() -> None:
    sys = make_system("nct")
    with pytest.raises(ConfigError, match=r"seconds must be in \(0, inf\), got -1"):
        rollout("nct", LQRController(sys, design_clf(sys)), seconds=-1)
    with pytest.raises(ConfigError, match=r"filter.dt must equal the env's dt = 0.05 s, got 0.01"):
        rollout("nct", LQRController(sys, design_clf(sys)), filter=CLFQPFilter(sys, design_clf(sys), dt=0.01))
    with pytest.raises(ConfigError,
                       match="controller must be one of 'lqr', 'clf-qp', 'random-filtered', 'optimal', got 'pid'"):
        make_controller("pid", sys, design_clf(sys))


def test_simulate_prints_the_cost_and_saves_the_figure(tmp_path, capsys) -> None:
    out = tmp_path / "fig.png"
    rc = main(["simulate", "--env", "nct", "--controller", "random-filtered", "--seconds", "3", "--bias", "both",
               "--omega-eta", "1", "--plot", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    assert "5 episodes from the shared start states reset(seed=7000000 + i)" in text
    assert "J       = " in text and "J_total = " in text and "return  = " in text and "eta: " in text
    assert out.stat().st_size > 20_000 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--env", "satellite", "--x0", "1", "2"], r"--x0 needs 7 numbers for satellite, got 2"),
        (["--eta0", "-1"], r"eta0 must be in \(0, 100\], got -1.0"),
        (["--bias", "wind"], "bias must be one of 'none', 'inertia', 'torque', 'both' for satellite"),
    ],
)
def test_simulate_reports_bad_options(argv, match, capsys) -> None:
    assert main(["simulate", "--seconds", "1", *argv]) == 2
    assert re.search(match, capsys.readouterr().err)
