"""Several environments through one batched filter call (sac.n_envs > 1): each environment steps as it
would alone, a run trains with N of them and records each one's episodes, and what cannot take N > 1 says so."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from _support import TINY
from stable_baselines3.common.vec_env import DummyVecEnv

from sacclf_core.clf import design_clf
from sacclf_core.config import EnvConfig, FilterParams, RunConfig, key_view
from sacclf_core.errors import ConfigError
from sacclf_core.training import Runner
from sacclf_core.training.build import build_env, build_system
from sacclf_core.training.vec_env import FilteredVecEnv, crossed

REPORT = ("action_proposed", "action_applied", "u_rl", "u", "slack", "eta", "k_eta", "V", "V_next", "vdot_pred",
          "intervened", "violated", "rose", "condition", "v_next_pred", "fallback", "fallback_reason")


def _envs(name: str, bias: str, params: FilterParams, n: int, constraint_obs: bool):
    env_cfg = EnvConfig(name=name, bias=bias, horizon=30)
    system = build_system(env_cfg)
    clf = design_clf(system)
    return [build_env(system, clf, env_cfg, params, use_filter=True, constraint_obs=constraint_obs) for _ in range(n)]


def _same(a, b) -> bool:
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b, equal_nan=True)
    return a == b


@pytest.mark.parametrize(("name", "bias", "cond", "beta"), [("nct", "none", "sampled", 0.0),
                                                           ("satellite", "both", "sampled", 2.0),
                                                           ("nct", "both", "continuous", 1.0)])
def test_each_environment_steps_as_it_would_alone(name: str, bias: str, cond: str, beta: float) -> None:
    """N environments through one filter_batch call give, environment by environment and step by step,
    what each gives alone through CLFFilterWrapper (SB3's DummyVecEnv), across episode ends. (The
    nominal model: a learned one is shared by the N environments, and learns from all of them.)"""
    params = FilterParams(condition=cond, beta=beta, eta0=0.5, omega_eta=5.0, model="nominal")  # eta(t) adapts
    N = 3
    batched = FilteredVecEnv(_envs(name, bias, params, N, constraint_obs=True))
    alone = [DummyVecEnv([lambda e=e: e]) for e in _envs(name, bias, params, N, constraint_obs=True)]
    batched.seed(11)
    for i, v in enumerate(alone):
        v.seed(11 + i)  # DummyVecEnv([...N]).seed(s) seeds environment i with s + i
    obs = batched.reset()
    for i, v in enumerate(alone):
        np.testing.assert_array_equal(obs[i], v.reset()[0])
    rng = np.random.default_rng(3)
    m = batched.action_space.shape[0]
    ends = 0
    for _ in range(70):  # horizon 30: two episode ends in each environment
        A = rng.uniform(-1.3, 1.3, size=(N, m)).astype(np.float32)
        obs, rew, done, infos = batched.step(A)
        for i, v in enumerate(alone):
            o1, r1, d1, inf1 = v.step(A[i:i + 1])
            np.testing.assert_array_equal(obs[i], o1[0])
            assert rew[i] == r1[0] and done[i] == d1[0]
            a, b = infos[i]["filter"], inf1[0]["filter"]
            for f in REPORT:
                assert _same(getattr(a, f), getattr(b, f)), (i, f, getattr(a, f), getattr(b, f))
            if done[i]:
                ends += 1
                np.testing.assert_array_equal(infos[i]["terminal_observation"], inf1[0]["terminal_observation"])
        for i, v in enumerate(alone):
            assert batched.wrappers[i].filter.k_eta == v.envs[0].filter.k_eta
    assert ends == 2 * N
    assert any(w.filter.k_eta != 0.0 for w in batched.wrappers) or bias == "none"


def test_the_environments_share_one_learned_model_that_fits_every_step() -> None:
    """With the learned model the N environments' filters hold one model, the live filter's: it fits
    the transitions of all N plants, and each batch row is what filter() gives with that model."""
    params = FilterParams(eta0=0.3)
    N = 3
    batched = FilteredVecEnv(_envs("satellite", "both", params, N, constraint_obs=False))
    for w in batched.wrappers[1:]:
        w.filter.mismatch = batched.filter.mismatch  # as run_vec_env wires them
    batched.seed(5)
    batched.reset()
    rng = np.random.default_rng(4)
    for _ in range(40):
        batched.step(rng.uniform(-1, 1, size=(N, 3)).astype(np.float32))
    model = batched.filter.mismatch
    assert model.updates == 40 * N  # every step of every plant was fitted, into one model
    assert model.active
    w = batched.wrappers[1]
    x, u_rl = w.base.state, np.array([0.3, -0.2, 0.1])
    row = batched.filter.filter_batch(x[None, :], u_rl[None, :], u_prev=w.filter.u_prev[None, :],
                                      k_eta=np.array([w.filter.k_eta])).row(0)
    alone = w.filter.filter(x, u_rl)
    assert row.model == alone.model == "learned"
    np.testing.assert_array_equal(row.u, alone.u)
    assert row.margin == alone.margin


def test_crossed_is_the_modulo_test_for_one_environment_and_catches_each_multiple_for_more() -> None:
    for step in range(1, 40):
        assert crossed(step, 5, 1) == (step % 5 == 0)
    assert [s for s in range(4, 41, 4) if crossed(s, 10, 4)] == [12, 20, 32, 40]
    assert not crossed(8, 0, 4)


def _run_config(steps: int, *extra: str) -> RunConfig:
    return RunConfig.for_env("nct").with_overrides(
        [f"total_steps={steps}", "final_eval=false", "trace_decimate=1", "env.horizon=25", *TINY, *extra])


def test_a_run_trains_with_four_environments_through_the_filter_and_records_each(tmp_path: Path) -> None:
    cfg = _run_config(400, "sac.n_envs=4", "eval_interval=150", "eval_episodes=1", "checkpoint_interval=100")
    runner = Runner(cfg, tmp_path / "run")
    summary = runner.run()
    assert summary.state == "finished" and summary.steps == 400
    assert summary.violation_rate == 0.0  # nominal plant, the real (batched) filter
    assert runner.filter.fallbacks.as_dict() == {k: 0 for k in runner.filter.fallbacks.as_dict()}
    with open(tmp_path / "run" / "episodes.csv", newline="") as f:
        eps = list(csv.DictReader(f))
    assert len(eps) == 16  # 4 environments x 100 steps / 25
    assert sorted(int(e["episode"]) for e in eps) == list(range(16))
    assert all(int(e["length"]) == 25 and float(e["violation_rate"]) == 0.0 for e in eps)
    steps = [json.loads(line) for line in (tmp_path / "run" / "steps.jsonl").read_text().splitlines()]
    assert [s["step"] for s in steps] == list(range(1, 401))  # every environment step, each number once
    per_episode: dict[int, list[int]] = {}
    for s in steps:
        per_episode.setdefault(s["episode"], []).append(s["step"])
    assert sorted(per_episode) == list(range(16)) and all(len(v) == 25 for v in per_episode.values())
    # the four environments run side by side: an episode's steps are 4 apart, and its last is its row's step
    ends = {int(e["episode"]): int(e["step"]) for e in eps}
    for ep, st in per_episode.items():
        assert np.all(np.diff(st) == 4) and st[-1] == ends[ep]
    evals = [json.loads(line) for line in (tmp_path / "run" / "evaluations.jsonl").read_text().splitlines()]
    assert [e["step"] for e in evals] == [152, 300]  # the vector steps that passed 150 and 300
    ckpts = sorted(p.name for p in (tmp_path / "run" / "checkpoints").glob("step_*"))
    assert ckpts[-1] == "step_0000000400"
    assert runner.model.replay_buffer.n_envs == 4


def test_n_envs_is_left_out_of_the_run_key_at_one() -> None:
    from sacclf_core.studies import train_task

    one, four = RunConfig.for_env("nct").to_dict(), RunConfig.for_env("nct").with_overrides(["sac.n_envs=4"]).to_dict()
    assert "n_envs" not in key_view(one)["sac"] and key_view(four)["sac"]["n_envs"] == 4
    older = {**one, "sac": {k: v for k, v in one["sac"].items() if k != "n_envs"}}  # a config written before the field
    task = lambda c: train_task(c, eval_episodes=5, name="x", order=(0,))  # noqa: E731
    assert task(one).key == task(older).key != task(four).key


def test_a_bad_n_envs_is_refused_with_the_parameter_and_its_range(tmp_path: Path) -> None:
    for bad in ("0", "65", "2.5"):
        with pytest.raises(ConfigError, match=r"sac\.n_envs must be an integer in \[1, 64\]"):
            RunConfig.for_env("nct").with_overrides([f"sac.n_envs={bad}"])
    with pytest.raises(ConfigError, match=r"sac\.n_envs must be 1 for plain SAC \(use_filter=false\), got 2"):
        Runner(_run_config(40, "sac.n_envs=2", "use_filter=false"), tmp_path / "plain")
    with pytest.raises(ConfigError, match=r"total_steps must be a multiple of sac\.n_envs = 4 .* got 42"):
        Runner(_run_config(42, "sac.n_envs=4"), tmp_path / "odd")
    runner = Runner(_run_config(40, "sac.n_envs=2", "checkpoint_interval=0"), tmp_path / "two")
    with pytest.raises(ConfigError, match=r"kick acts on one plant: it needs sac\.n_envs = 1, this run has 2"):
        runner.kick(0.5)
    runner.run()
    with pytest.raises(ConfigError, match=r"resuming a run with sac\.n_envs = 2 is not supported yet"):
        Runner(None, tmp_path / "two", resume=True)
