"""Gymnasium environments: API checks, seeding, options, termination, truncation, reward."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import sacclf_core  # noqa: F401  (registers the environments)
from sacclf_core import ConfigError, ControlEnv
from sacclf_core.envs import ENV_IDS

IDS = list(ENV_IDS.values())


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_env_checker_passes(env_id) -> None:
    env = gymnasium.make(env_id)
    gym_check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id", IDS)
def test_sb3_check_env_passes(env_id) -> None:
    import warnings

    from stable_baselines3.common import env_checker as sb3_env_checker

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # SB3 warns about anything it would have to work around
        sb3_env_checker.check_env(gymnasium.make(env_id).unwrapped, warn=True)


@pytest.mark.parametrize("env_id", IDS)
def test_seeded_resets_are_reproducible(env_id) -> None:
    env = gymnasium.make(env_id)
    runs = []
    for seed in (3, 3, 4):
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        traj = [obs]
        for _ in range(5):
            traj.append(env.step(env.action_space.sample())[0])
        runs.append(np.array(traj))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0][0], runs[2][0])


def test_options_x0_sets_the_initial_state() -> None:
    env = gymnasium.make("sacclf/Satellite-v0")
    q = np.array([0.0, 0.0, 2.0, 2.0])  # not unit: the env normalises it
    obs, info = env.reset(options={"x0": np.concatenate([q, [0.1, 0.0, -0.1]])})
    np.testing.assert_allclose(info["x"][:4], [0, 0, 2**-0.5, 2**-0.5])
    np.testing.assert_allclose(obs[:7], info["x"], rtol=1e-6)
    np.testing.assert_allclose(obs[7:], info["e"], rtol=1e-6)
    assert obs.dtype == np.float32 and obs.shape == (13,)
    with pytest.raises(ConfigError, match=r"options\['x0'\] must have shape \(7,\), got shape \(2,\)"):
        env.reset(options={"x0": [1.0, 2.0]})
    with pytest.raises(ConfigError, match=r"unknown reset option\(s\) \['x_0'\]"):
        env.reset(options={"x_0": [1.0, 2.0]})


def test_actions_scale_to_the_actuator_box_and_reward_is_minus_cost() -> None:
    env = ControlEnv("nct")
    env.reset(options={"x0": np.array([0.5, -0.5])})
    _, reward, _, _, info = env.step(np.array([1.0], dtype=np.float32))
    np.testing.assert_array_equal(info["u"], [10.0])
    assert info["control_cost"] == pytest.approx(100.0 * env.dt)
    assert reward == pytest.approx(-(info["state_cost"] + info["control_cost"]))
    assert info["state_cost"] > 0 and info["t"] == pytest.approx(env.dt)
    _, _, _, _, info = env.step(np.array([-0.25]))
    np.testing.assert_array_equal(info["u"], [-2.5])
    _, _, _, _, info = env.step(np.array([7.0]))  # out of range: clipped
    np.testing.assert_array_equal(info["u"], [10.0])


def test_truncation_at_the_horizon() -> None:
    env = gymnasium.make("sacclf/NCT-v0")
    env.reset(seed=0, options={"x0": np.zeros(2)})  # the equilibrium: u = 0 keeps it there
    for k in range(1, 201):
        _, _, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
        assert not terminated
        assert truncated == (k == 200)
    assert gymnasium.make("sacclf/Satellite-v0").unwrapped.horizon == 400


def test_termination_on_divergence() -> None:
    env = ControlEnv("nct")
    env.reset(options={"x0": np.array([0.0, 15.0])})  # x2' = 4 x2 + 3u near x1 = 0: unstable
    for _ in range(50):
        _, reward, terminated, truncated, info = env.step(np.ones(1))
        if terminated:
            break
    assert terminated and not truncated
    assert np.isfinite(reward)
    assert np.max(np.abs(info["x"])) > 20.0


def test_invalid_env_parameters_are_refused() -> None:
    with pytest.raises(ConfigError, match=r"dt must be in \(0, 1\], got 0"):
        ControlEnv("nct", dt=0)
    with pytest.raises(ConfigError, match=r"substeps must be an integer in \[1, 100\], got 0"):
        ControlEnv("nct", substeps=0)
