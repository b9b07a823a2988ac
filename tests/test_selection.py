"""Policy selection: the final policy is the best one the run evaluated, and nothing else changes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from _support import TINY

from sacclf_core.config import RunConfig
from sacclf_core.errors import ConfigError
from sacclf_core.training import SACCLF, Runner
from sacclf_core.training.evaluate import evaluate_policy, evaluate_run_dir, summarize
from sacclf_core.training.selection import SELECT_SEED, SELECTION_FILE

BASE = ["total_steps=120", "env.horizon=25", "final_eval=false", "checkpoint_interval=60", *TINY,
        "sac.learning_starts=10", "learn.select_episodes=2", "learn.select_every=0"]  # each test sets its own


def _config(*more: str) -> RunConfig:
    return RunConfig.for_env("nct").with_overrides([*BASE, *more])


def _actor(path: Path) -> dict[str, torch.Tensor]:
    return SACCLF.load(path / "model.zip", device="cpu").actor.state_dict()


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _selection_return(runner: Runner) -> float:
    recs = evaluate_policy(runner.model, runner.system, runner.clf, runner.config,
                           episodes=runner.config.learn.select_episodes, use_filter=True, seed=SELECT_SEED)
    return float(summarize(recs)["return_"])


def test_the_final_policy_is_the_best_evaluated_one_and_training_is_unchanged(tmp_path: Path) -> None:
    plain = Runner(_config(), tmp_path / "plain")
    plain.run()
    chosen = Runner(_config("learn.select_every=30"), tmp_path / "chosen")
    summary = chosen.run()

    history = chosen.selection.history
    assert [s for s, _ in history] == [30, 60, 90, 120]
    best_step, best_score = max(history, key=lambda h: h[1])
    assert summary.selection == {"step": best_step, "score": best_score, "evaluations": 4}
    # the model's actor is the kept one: it scores the recorded return again on the same starts
    assert _selection_return(chosen) == pytest.approx(best_score, rel=1e-9)
    # the checkpoint holds the last weights, the same as the run without selection (training unchanged)
    ckpt = tmp_path / "chosen" / "checkpoints" / "step_0000000120"
    assert (ckpt / SELECTION_FILE).is_file()
    assert _same(_actor(ckpt), _actor(tmp_path / "plain" / "checkpoints" / "step_0000000120"))
    assert _same(_actor(ckpt), plain.model.actor.state_dict())
    chosen.restore_last_policy()
    assert _same(chosen.model.actor.state_dict(), plain.model.actor.state_dict())
    # the run says which policy it ended with; an evaluation of the run directory uses the same one
    events = [json.loads(line) for line in (tmp_path / "chosen" / "events.jsonl").read_text().splitlines()]
    final = [e for e in events if e["event"] == "final_policy"]
    assert len(final) == 1 and final[0]["selected_step"] == best_step
    assert evaluate_run_dir(tmp_path / "chosen", episodes=1)["selection"]["step"] == best_step
    assert evaluate_run_dir(tmp_path / "plain", episodes=1)["selection"] is None


def test_a_resumed_run_carries_its_selection_on(tmp_path: Path) -> None:
    whole = Runner(_config("learn.select_every=30"), tmp_path / "whole")
    whole.run()
    Runner(_config("learn.select_every=30", "total_steps=60"), tmp_path / "parts").run()
    extended = Runner.from_checkpoint(tmp_path / "parts", config=_config("learn.select_every=30"))
    extended.run()
    assert [s for s, _ in extended.selection.history] == [30, 60, 90, 120]
    assert [v for _, v in extended.selection.history] == pytest.approx([v for _, v in whole.selection.history],
                                                                        rel=1e-9)
    assert extended.selection.step == whole.selection.step
    assert _same(extended.model.actor.state_dict(), whole.model.actor.state_dict())


def test_selection_settings_are_checked_and_off_leaves_the_run_key_as_it_was() -> None:
    from sacclf_core.studies import train_task

    with pytest.raises(ConfigError, match=r"learn\.select_every must be .*got -1"):
        RunConfig().with_overrides(["learn.select_every=-1"])
    with pytest.raises(ConfigError, match=r"learn\.select_episodes must be an integer in \[1, 1000\], got 0"):
        RunConfig().with_overrides(["learn.select_episodes=0"])
    off = RunConfig.for_env("nct").with_overrides(["learn.select_every=0"]).to_dict()
    before = {**off, "learn": {k: v for k, v in off["learn"].items() if not k.startswith("select_")}}
    task = lambda c: train_task(c, eval_episodes=20, name="x", order=(0,))  # noqa: E731
    assert task(off).key == task(before).key  # as the run was keyed before selection existed
    on = RunConfig.for_env("nct").with_overrides(["learn.select_every=500"]).to_dict()
    assert task(on).key != task(off).key


def test_the_last_policy_is_a_candidate_even_off_the_selection_grid(tmp_path: Path) -> None:
    runner = Runner(_config("learn.select_every=50"), tmp_path / "run")  # 120 steps: evaluated at 50, 100
    summary = runner.run()
    assert [s for s, _ in runner.selection.history] == [50, 100]
    stored = torch.load(tmp_path / "run" / "checkpoints" / "step_0000000120" / SELECTION_FILE, weights_only=True)
    assert [s for s, _ in stored["history"]] == [50, 100] and stored["end"][0] == 120  # the end's evaluation
    best = max([*stored["history"], stored["end"][:2]], key=lambda h: h[1])
    assert summary.selection["step"] == best[0] and summary.selection["score"] == pytest.approx(best[1])
    assert evaluate_run_dir(tmp_path / "run", episodes=1)["selection"]["step"] == best[0]


def test_selection_is_on_by_default_and_off_in_the_paper_preset() -> None:
    assert RunConfig.for_env("satellite").learn.select_every == 500
    assert RunConfig.for_env("nct").learn.select_every == 500
    assert RunConfig.preset("paper", "satellite").learn.select_every == 0
    assert RunConfig.from_dict({"env": {"name": "nct"}}).learn.select_every == 500


@pytest.mark.parametrize("env", ["nct", "satellite"])
def test_the_evaluation_controller_acts_exactly_as_predict(tmp_path: Path, env: str) -> None:
    """Evaluations (curves, selection, final) use :func:`policy_controller`, which skips predict's
    per-call mode switch and the distribution object: its actions are predict's, to the bit, also
    right after a gradient step has put the policy back in training mode."""
    import numpy as np

    from sacclf_core.evaluation import policy_controller

    runner = Runner(RunConfig.for_env(env).with_overrides([*BASE, "total_steps=40", "env.horizon=20"]), tmp_path)
    runner.run()
    model, act = runner.model, policy_controller(runner.model)
    obs = [runner.env.observation_space.sample() for _ in range(25)]
    for i, o in enumerate(obs):
        if i % 10 == 5:
            model.train(gradient_steps=1, batch_size=8)
            assert model.policy.training
        ours = act(o, runner.env)
        ref = np.asarray(model.predict(o, deterministic=True)[0], dtype=np.float64)
        assert ours.shape == ref.shape == model.action_space.shape
        np.testing.assert_array_equal(ours, ref)
    np.testing.assert_array_equal(act(np.stack(obs), runner.env),
                                  model.predict(np.stack(obs), deterministic=True)[0].astype(np.float64))
    np.testing.assert_array_equal(act.rows(np.stack(obs)), np.stack([act(o, runner.env) for o in obs]))


def test_an_extra_callback_sees_each_step_after_the_selection_and_held_is_the_choice_so_far(tmp_path: Path) -> None:
    from stable_baselines3.common.callbacks import BaseCallback

    runner = Runner(_config("learn.select_every=30"), tmp_path / "run")
    seen: list[tuple[int, int, dict, dict]] = []

    class Watch(BaseCallback):
        def _on_step(self) -> bool:
            seen.append((self.num_timesteps, len(runner.selection.history), runner.selection.held(runner.model.actor),
                         {k: v.clone() for k, v in runner.model.actor.state_dict().items()}))
            return True

    runner.extra_callbacks.append(Watch())
    runner.run()
    assert [s for s, *_ in seen] == list(range(1, 121))
    actors = {s: actor for s, _, _, actor in seen}
    for step, evaluations, held, actor in seen:
        assert evaluations == step // 30  # the selection's evaluation of this step came first
        if not evaluations:
            assert _same(held, actor)  # nothing chosen yet: the current actor
        else:
            best = max(runner.selection.history[:evaluations], key=lambda h: h[1])[0]
            assert _same(held, actors[best])
