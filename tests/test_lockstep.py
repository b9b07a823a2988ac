"""Evaluations step their episodes together (one policy forward per step) and get the records of
one episode after the other, number for number."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from _support import TINY

import sacclf_core.evaluation as evaluation
from sacclf_core.config import RunConfig
from sacclf_core.evaluation import PolicyController, policy_controller, rollout_episodes
from sacclf_core.training import Runner
from sacclf_core.training.build import build_env, observes_constraint
from sacclf_core.training.evaluate import evaluate_policy


def _trained(env: str, tmp_path: Path, horizon: int = 30, extra: tuple[str, ...] | list[str] = ()) -> Runner:
    runner = Runner(RunConfig.for_env(env).with_overrides(
        ["total_steps=80", f"env.horizon={horizon}", "final_eval=false", "learn.select_every=0", *TINY, *extra]),
        tmp_path)
    runner.run()
    return runner


def _one_by_one(runner: Runner, *, use_filter: bool, episodes: int, seed: int) -> list:
    env = build_env(runner.system, runner.clf, runner.config.env, runner.filter.params, use_filter=use_filter,
                    constraint_obs=observes_constraint(runner.config))
    return rollout_episodes(policy_controller(runner.model), env, episodes=episodes, seed=seed)


def _numbers(records: list) -> list[dict]:
    return [{k: v for k, v in r.to_dict().items() if k != "solve_time_mean"} for r in records]


@pytest.mark.parametrize("env", ["nct", "satellite"])
@pytest.mark.parametrize("use_filter", [True, False], ids=["filtered", "monitored"])
def test_side_by_side_episodes_give_the_one_by_one_records(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                          env: str, use_filter: bool) -> None:
    runner = _trained(env, tmp_path)
    monkeypatch.setattr(evaluation, "LOCKSTEP_WIDTH", 3)  # 7 episodes: groups of 3, 3 and 1
    together = evaluate_policy(runner.model, runner.system, runner.clf, runner.config, episodes=7,
                               use_filter=use_filter, params=runner.filter.params, seed=123, compiled=False)
    alone = _one_by_one(runner, use_filter=use_filter, episodes=7, seed=123)
    assert _numbers(together) == _numbers(alone)
    assert [r.episode for r in together] == list(range(7))
    assert [r.step for r in together] == list(np.cumsum([r.length for r in together]))


def test_episodes_of_different_lengths_end_on_their_own_steps(tmp_path: Path) -> None:
    """A policy that drives the open-loop-unstable NCT off without the filter: most episodes end
    early (diverged), each at its own step, while the others go on."""
    runner = _trained("nct", tmp_path, horizon=60)
    with torch.no_grad():
        runner.model.actor.mu.weight.zero_()
        runner.model.actor.mu.weight[0, 0] = 3.0
    together = evaluate_policy(runner.model, runner.system, runner.clf, runner.config, episodes=7,
                               use_filter=False, seed=0, compiled=False)
    lengths = [r.length for r in together]
    assert any(r.terminated for r in together) and not all(r.terminated for r in together)
    assert len(set(lengths)) > 2
    assert _numbers(together) == _numbers(_one_by_one(runner, use_filter=False, episodes=7, seed=0))


@pytest.mark.parametrize("env", ["nct", "satellite", "satellite without the constraint input"])
def test_a_batch_of_rows_acts_as_each_row_alone(tmp_path: Path, env: str) -> None:
    """A batched matrix product rounds differently from a one-row product; the rows path does not."""
    extra = ["learn.constraint_input=false"] if "without" in env else []
    runner = _trained(env.split()[0], tmp_path, extra=extra)
    act = policy_controller(runner.model)
    assert isinstance(act, PolicyController) and act._layers is not None  # the row-by-row path
    obs = np.stack([runner.env.observation_space.sample() for _ in range(40)])
    alone = np.stack([runner.model.predict(o, deterministic=True)[0].astype(np.float64) for o in obs])
    for rows in (1, 2, 17, 40):
        np.testing.assert_array_equal(act.rows(obs[:rows]), alone[:rows])
