"""SACCLF on stable-baselines3: what the replay buffer holds, real short training, determinism."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from _support import TINY
from stable_baselines3.common.callbacks import BaseCallback

from sacclf_core.config import FilterParams, RunConfig
from sacclf_core.errors import ConfigError
from sacclf_core.training import SACCLF, Runner, build_clf, build_env, build_system


def tiny_config(env: str, steps: int, *extra: str) -> RunConfig:
    """A run small enough for a test that still performs gradient updates (learning_starts < steps)."""
    return RunConfig.for_env(env).with_overrides(
        [f"total_steps={steps}", "env.horizon=60", "final_eval=false", "checkpoint_interval=0", *TINY, *extra])


def _csv(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(path.read_text().splitlines()))


class _Record(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.applied: list[np.ndarray] = []
        self.proposed: list[np.ndarray] = []
        self.u: list[np.ndarray] = []

    def _on_step(self) -> bool:
        f = self.locals["infos"][0]["filter"]
        self.applied.append(f["action_applied"].copy())
        self.proposed.append(f["action_proposed"].copy())
        self.u.append(np.asarray(f["u"]).copy())
        return True


@pytest.mark.parametrize("store_action", ["applied", "proposed"])
def test_replay_buffer_holds_the_chosen_action(store_action: str) -> None:
    cfg = tiny_config("nct", 120)
    system = build_system(cfg.env)
    env = build_env(system, build_clf(system, cfg.clf), cfg.env, FilterParams(eta0=0.5), use_filter=True)
    model = SACCLF("MlpPolicy", env, store_action=store_action, learning_starts=40, batch_size=32, seed=3,
                   policy_kwargs={"net_arch": [8, 8]}, buffer_size=1000, device="cpu")
    rec = _Record()
    model.learn(120, callback=rec)
    n = len(rec.applied)
    assert n == 120 and model.replay_buffer.pos == n
    stored = model.replay_buffer.actions[:n, 0, :]
    applied, proposed = np.array(rec.applied), np.array(rec.proposed)
    # the filter really changed many actions, so the two cases are distinguishable
    changed = np.abs(applied - proposed).max(axis=1) > 1e-3
    assert changed.mean() > 0.2
    # applied == the filter's physical output in normalised units
    base = env.base
    np.testing.assert_allclose(applied[:, 0], [base.normalized_action(u)[0] for u in rec.u], atol=1e-6)
    expected = applied if store_action == "applied" else proposed
    np.testing.assert_array_equal(stored, expected.astype(np.float32))
    assert model._n_updates > 0  # gradient steps ran on those transitions


def test_store_action_is_validated() -> None:
    with pytest.raises(ConfigError, match="store_action must be one of 'applied', 'proposed', 'both', got 'all'"):
        SACCLF("MlpPolicy", "Pendulum-v1", store_action="all")


@pytest.mark.parametrize("env_name", ["nct", "satellite"])
@pytest.mark.parametrize("use_filter", [True, False])
def test_short_real_training_runs_updates_and_writes_the_record(tmp_path: Path, env_name: str,
                                                                use_filter: bool) -> None:
    cfg = tiny_config(env_name, 200, f"use_filter={str(use_filter).lower()}")
    runner = Runner(cfg, tmp_path / "run")
    summary = runner.run()
    assert summary.state == "finished" and summary.steps == 200 and not summary.stopped
    assert runner.model._n_updates == 200 - 40
    progress = _csv(tmp_path / "run" / "tb" / "part0" / "progress.csv")
    losses = [float(r["train/critic_loss"]) for r in progress if r.get("train/critic_loss")]
    assert losses and all(np.isfinite(losses))
    assert any(k.startswith("clf/") for k in progress[0])
    episodes = _csv(tmp_path / "run" / "episodes.csv")
    assert len(episodes) >= 1 and summary.episodes == len(episodes)
    assert all(float(e["cost_J"]) >= 0 for e in episodes)
    cfg_back = RunConfig.from_dict(json.loads((tmp_path / "run" / "config.json").read_text()))
    assert cfg_back == cfg
    _, steps = runner.telemetry.read_steps(0)
    n, k, m = runner.system.n, runner.system.k, runner.system.m
    assert steps[-1].step == 200 and steps[-1].x.shape == (n,) and steps[-1].e.shape == (k,)
    assert steps[-1].u.shape == (m,) and steps[-1].u_rl.shape == (m,)
    if not use_filter:
        assert all(np.array_equal(s.u, s.u_rl) for s in steps)  # plain SAC: nothing filtered
        assert not any(s.intervened for s in steps)
    else:
        assert any(not np.allclose(s.u, s.u_rl) for s in steps)


def _first_losses_and_actions(out: Path, seed: int) -> tuple[list[float], np.ndarray]:
    cfg = tiny_config("nct", 150, f"seed={seed}", "trace_decimate=1", "env.horizon=30")
    Runner(cfg, out).run()
    progress = _csv(out / "tb" / "part0" / "progress.csv")
    losses = [float(r[c]) for r in progress for c in ("train/actor_loss", "train/critic_loss") if r.get(c)]
    actions = np.array([json.loads(line)["u_rl"] for line in (out / "steps.jsonl").read_text().splitlines()])
    return losses[:6], actions


def test_same_seed_gives_the_same_first_losses_and_actions(tmp_path: Path) -> None:
    l1, a1 = _first_losses_and_actions(tmp_path / "a", seed=11)
    l2, a2 = _first_losses_and_actions(tmp_path / "b", seed=11)
    l3, a3 = _first_losses_and_actions(tmp_path / "c", seed=12)
    assert len(l1) == 6 and len(a1) == 150
    assert l1 == l2
    np.testing.assert_array_equal(a1, a2)
    assert not np.array_equal(a1, a3) and l1 != l3


def test_sac_clf_keeps_the_clf_condition_from_the_first_step_and_plain_sac_does_not(tmp_path: Path) -> None:
    rates = {}
    for use_filter in (True, False):
        cfg = tiny_config("nct", 300, f"use_filter={str(use_filter).lower()}", "env.horizon=200")
        rates[use_filter] = Runner(cfg, tmp_path / str(use_filter)).run().slack_rate
    assert rates[True] <= 0.01       # zero slack on at least 99% of steps, warm-up included
    assert rates[False] >= 0.2       # the same proposals unfiltered break the condition often
