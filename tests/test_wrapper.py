"""The gym wrapper, closed loop: what the filter guarantees with random proposals, and eta(t)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import sacclf_core  # noqa: F401  (registers the environments)
from sacclf_core import CLFFilterWrapper, ControlEnv, FilterParams, design_clf, make_system


def _episode(name: str, *, bias: str = "none", omega_eta: float = 0.0, seed: int = 1,
             condition: str = "continuous", model: str = "learned") -> list[dict]:
    """One full episode of uniformly random proposals through the filter (eta0 = 0.1)."""
    params = FilterParams(eta0=0.1, omega_eta=omega_eta, condition=condition, model=model)
    env = CLFFilterWrapper(ControlEnv(name, bias=bias), params=params)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    records = []
    while True:
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        records.append(info["filter"].as_dict() | {"x": info["x"], "terminated": terminated})
        if terminated or truncated:
            return records


@pytest.mark.parametrize("name", ["nct", "satellite"])
@pytest.mark.parametrize("seed", [1, 2])
def test_random_proposals_keep_the_predicted_decrease_and_V_falls(name, seed) -> None:
    """The paper's QP (condition="continuous"): Vdot_pred <= -eta V wherever no slack was needed."""
    recs = _episode(name, seed=seed)
    assert not recs[-1]["terminated"] and len(recs) == ControlEnv(name).horizon
    feasible = [r for r in recs if r["slack"] == 0.0]
    assert len(feasible) >= 0.9 * len(recs)
    for r in feasible:
        assert r["vdot_pred"] <= -r["eta"] * r["V"] + 1e-9 * (1.0 + r["V"])
    assert sum(r["intervened"] for r in recs) > 0.2 * len(recs)  # random proposals do need the filter
    V = np.array([r["V"] for r in recs] + [recs[-1]["V_next"]])
    # Over the episode V goes down, although single steps may see it rise: on NCT V rises on about
    # a third of the steps and spikes above V[0] on some seeds (docs/ARCHITECTURE.md, decision 7: the
    # constraint holds at the start of each step only), so the claim is about the level V settles at.
    assert V[-1] < 0.5 * V[0]
    assert np.median(V[len(V) // 2 :]) < 0.5 * V[0]


@pytest.mark.parametrize("name", ["nct", "satellite"])
def test_sampled_condition_also_brings_V_down(name) -> None:
    """The default condition="sampled" through the same loop: V settles lower, no slack needed."""
    recs = _episode(name, seed=1, condition="sampled")
    assert all(r["condition"] == "sampled" for r in recs)
    assert sum(r["slack"] == 0.0 for r in recs) >= 0.9 * len(recs)
    V = np.array([r["V"] for r in recs] + [recs[-1]["V_next"]])
    assert V[-1] < 0.5 * V[0]
    assert np.median(V[len(V) // 2 :]) < 0.5 * V[0]


@pytest.mark.parametrize(("name", "bias"), [("nct", "both"), ("nct", "drift"), ("satellite", "both")])
def test_destabilising_bias_raises_eta(name, bias) -> None:
    """The adaptation law on the nominal model: the bias the model does not know raises eta(t)."""
    biased = np.array([r["eta"] for r in _episode(name, bias=bias, omega_eta=1.0, model="nominal")])
    nominal = np.array([r["eta"] for r in _episode(name, omega_eta=1.0, model="nominal")])
    assert biased[0] == nominal[0] == pytest.approx(0.1)
    assert biased.mean() > 1.2 * 0.1
    assert biased.mean() > nominal.mean() + 0.01
    assert np.all(np.abs(nominal - 0.1) < 0.01)  # no model error: the gain stays near zero


def test_info_reports_proposed_and_applied_actions_in_both_units() -> None:
    env = CLFFilterWrapper(gymnasium.make("sacclf/Satellite-v0"))
    env.reset(seed=0)
    a = np.array([1.0, -1.0, 0.5], dtype=np.float32)
    _, _, _, _, info = env.step(a)
    f = info["filter"]
    np.testing.assert_array_equal(f["action_proposed"], a)
    np.testing.assert_allclose(f["u_rl"], 0.5 * a)
    np.testing.assert_allclose(f["u"], info["u"], rtol=1e-14)  # the env applied the filtered command
    np.testing.assert_allclose(f["action_applied"], f["u"] / 0.5, rtol=1e-6)
    assert f["action_applied"].dtype == np.float32
    assert {"slack", "eta", "k_eta", "V", "V_next", "vdot_pred", "intervened", "violated", "rose",
            "solve_time"} <= set(f)


def test_wrapped_env_passes_sb3_check_env() -> None:
    """SB3's checker on the wrapped envs. (gymnasium's checker compares the infos of two seeded
    steps for equality; the wrapper's info carries the QP's wall-clock solve time, so it cannot
    pass that one. The unwrapped envs pass it: tests/test_envs.py.)"""
    from stable_baselines3.common import env_checker as sb3

    for env_id in ("sacclf/NCT-v0", "sacclf/Satellite-v0"):
        sb3.check_env(CLFFilterWrapper(gymnasium.make(env_id).unwrapped))


def test_wrapper_refuses_foreign_envs() -> None:
    with pytest.raises(TypeError, match="CLFFilterWrapper requires a ControlEnv underneath, got PendulumEnv"):
        CLFFilterWrapper(gymnasium.make("Pendulum-v1"))


@pytest.mark.parametrize("use_filter", [True, False])
def test_both_wrappers_report_one_typed_step_report(use_filter: bool) -> None:
    """The filter wrapper and the monitor put the same StepReport in info["filter"]; its violation
    flag is the rule of sacclf_core.safety.report.violates; item access still works."""
    from sacclf_core.config import EnvConfig
    from sacclf_core.safety.report import StepReport, violates
    from sacclf_core.training.build import build_env

    system = make_system("nct")
    env = build_env(system, design_clf(system), EnvConfig(name="nct"), FilterParams(), use_filter=use_filter)
    env.reset(seed=3)
    for _ in range(20):
        _, _, terminated, _, info = env.step(env.action_space.sample())
        r = info["filter"]
        assert isinstance(r, StepReport)
        assert r["u"] is r.u and r.get("missing") is None and set(r) == set(r.as_dict())
        if not terminated:
            assert r.violated == violates(r.V, r.V_next, r.eta, env.base.dt)
        assert r.intervened is False or use_filter
        assert np.isfinite(r.v_next_pred)  # the default condition is sampled: both predict
