"""The learning mechanisms of SAC-CLF: reward scale, the proposal transition, feasible warm-up,
the canonical quaternion observation, and the paper preset that switches them off."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _support import TINY
from stable_baselines3.common.callbacks import BaseCallback

from sacclf_core import CLFQPFilter, FilterParams, design_clf, make_system
from sacclf_core.config import LEGACY_LEARN, PAPER_OVERRIDES, RunConfig
from sacclf_core.errors import ConfigError
from sacclf_core.training import SACCLF, Runner, build_clf, build_env, build_system


class _Steps(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.infos: list[dict] = []
        self.rewards: list[float] = []

    def _on_step(self) -> bool:
        self.infos.append(dict(self.locals["infos"][0]["filter"]))
        self.rewards.append(float(self.locals["rewards"][0]))
        return True


def _nct_env(params: FilterParams | None = None):
    cfg = RunConfig.for_env("nct").with_overrides(["env.horizon=60"])
    system = build_system(cfg.env)
    return build_env(system, build_clf(system, cfg.clf), cfg.env, params or cfg.filter, use_filter=True)


@pytest.mark.parametrize("condition", ["sampled", "continuous"])
@pytest.mark.parametrize("name", ["nct", "satellite"])
def test_a_feasible_sample_passes_the_filter_unchanged(name: str, condition: str) -> None:
    system = make_system(name)
    flt = CLFQPFilter(system, design_clf(system), FilterParams(condition=condition))
    rng = np.random.default_rng(1)
    found = 0
    for _ in range(30):
        x = system.sample_initial_state(rng)
        U = rng.uniform(system.action_low, system.action_high, size=(50, system.m))
        mask = flt.feasible_mask(x, U)
        assert 0 < mask.sum() < len(U)  # the test sees both sides of the boundary
        for u, ok in zip(U[:10], mask[:10], strict=True):
            res = flt.filter(x, u)
            # a command that meets the condition is left alone; one that does not is moved
            assert res.intervened != ok, (x, u, ok)
            flt.reset()
        u = flt.sample_feasible(x, rng, tries=64)
        if u is not None:
            found += 1
            assert np.all(u >= system.action_low) and np.all(u <= system.action_high)
            assert flt.meets_condition(x, u)
            assert not flt.filter(x, u).intervened
            flt.reset()
    assert found == 30


def test_feasible_warmup_explores_inside_the_set_and_uniform_warmup_does_not() -> None:
    counts = {}
    for warmup in ("uniform", "feasible"):
        env = _nct_env()
        sampler = (lambda i, rng, env=env: env.sample_feasible_action(rng, 512)) if warmup == "feasible" else None
        model = SACCLF("MlpPolicy", env, store_action="applied", learning_starts=300, batch_size=32, seed=0,
                       policy_kwargs={"net_arch": [8, 8]}, buffer_size=1000, warmup_sampler=sampler)
        rec = _Steps()
        model.learn(300, callback=rec)
        counts[warmup] = np.mean([f["intervened"] for f in rec.infos])
        if warmup == "feasible":
            assert model.warmup_misses < 15  # states whose feasible interval is under 0.2 % of the box
            spread = np.std([f["action_applied"][0] for f in rec.infos])
            assert spread > 0.1  # the warm-up actions are spread over the set, not on one boundary point
    assert counts["uniform"] > 0.5
    assert counts["feasible"] < 0.1


def test_both_stores_the_proposal_with_a_penalty_and_scales_every_reward() -> None:
    env = _nct_env()
    scale, c = 50.0, 2.0
    model = SACCLF("MlpPolicy", env, store_action="both", reward_scale=scale, proposal_penalty=c, learning_starts=100,
                   batch_size=32, seed=3, policy_kwargs={"net_arch": [8, 8]}, buffer_size=1000)
    rec = _Steps()
    model.learn(100, callback=rec)
    buf = model.replay_buffer
    row = 0
    changed = 0
    for info, r in zip(rec.infos, rec.rewards, strict=True):
        a_app, a_prop = info["action_applied"], info["action_proposed"]
        np.testing.assert_array_equal(buf.actions[row, 0], a_app)
        assert buf.rewards[row, 0] == pytest.approx(scale * r, rel=1e-5)
        row += 1
        gap = float(np.linalg.norm(a_prop.astype(np.float64) - a_app.astype(np.float64)))
        if gap > 1e-6:
            changed += 1
            np.testing.assert_array_equal(buf.actions[row, 0], a_prop)
            np.testing.assert_array_equal(buf.observations[row], buf.observations[row - 1])
            np.testing.assert_array_equal(buf.next_observations[row], buf.next_observations[row - 1])
            assert buf.rewards[row, 0] == pytest.approx(scale * r - c * gap, rel=1e-4, abs=1e-5)
            row += 1
    assert changed > 20 and buf.pos == row


def test_canonical_observation_picks_the_quaternion_with_nonnegative_scalar_part() -> None:
    cfg = RunConfig.for_env("satellite")
    x = np.array([0.1, -0.2, 0.3, 0.0, 0.01, 0.02, 0.03])
    x[3] = -np.sqrt(1 - np.sum(x[:3] ** 2))
    obs = {}
    for canonical in (True, False):
        env = build_env(build_system(cfg.env), build_clf(build_system(cfg.env), cfg.clf),
                        cfg.env.replace(canonical_obs=canonical), cfg.filter, use_filter=True)
        o, _ = env.reset(options={"x0": x})
        o2, _ = env.reset(options={"x0": np.concatenate([-x[:4], x[4:]])})
        obs[canonical] = (o, o2)
    np.testing.assert_array_equal(obs[True][0], obs[True][1])  # q and -q: one observation
    assert obs[True][0][3] >= 0
    assert not np.array_equal(obs[False][0], obs[False][1])


def test_learn_config_refuses_bad_values_naming_the_field() -> None:
    with pytest.raises(ConfigError, match=r"learn.reward_scale must be in \(0, 1e\+06\], got 0"):
        RunConfig().with_overrides(["learn.reward_scale=0"])
    with pytest.raises(ConfigError, match=r"learn\.warmup must be one of 'uniform', 'feasible', got 'x'"):
        RunConfig().with_overrides(["learn.warmup=x"])
    with pytest.raises(ConfigError, match=r"env\.canonical_obs must be true or false"):
        RunConfig().with_overrides(["env.canonical_obs=2"])
    with pytest.raises(ConfigError, match=r"learn\.lr_decay must be in \[0, 1\], got 1\.5"):
        RunConfig().with_overrides(["learn.lr_decay=1.5"])


def _logged_rates(run: Path, segment: int) -> list[tuple[int, float]]:
    import csv

    with (run / "tb" / f"part{segment}" / "progress.csv").open() as f:
        return [(int(r["time/total_timesteps"]), float(r["train/learning_rate"])) for r in csv.DictReader(f)
                if r.get("train/learning_rate")]


def test_lr_decay_lowers_the_rate_along_the_run_and_a_resume_continues_the_line(tmp_path: Path) -> None:
    cfg = RunConfig.for_env("nct").with_overrides(
        ["total_steps=100", "env.horizon=25", "final_eval=false", "checkpoint_interval=50", *TINY,
         "sac.learning_rate=0.001", "learn.lr_decay=0.8", "sac.learning_starts=10"])
    first = Runner(cfg.with_overrides(["total_steps=50"]), tmp_path / "run")
    first.run()
    # the rate SB3 logs at step t is the one its last update used: 1 - (t - 1) / total of the way
    logged = _logged_rates(tmp_path / "run", 0)
    assert [t for t, _ in logged] == [25, 50]
    assert all(lr == pytest.approx(1e-3 * (1 - 0.8 * (t - 1) / 50)) for t, lr in logged)
    model = first.model
    assert all(o.param_groups[0]["lr"] == pytest.approx(2e-4)  # actor, critics and alpha: all at the end
               for o in (model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer))
    Runner.from_checkpoint(tmp_path / "run", config=cfg).run()  # extended to 100 steps
    logged = _logged_rates(tmp_path / "run", 1)
    assert [t for t, _ in logged] == [75, 100]
    assert all(lr == pytest.approx(1e-3 * (1 - 0.8 * (t - 1) / 100)) for t, lr in logged)  # not restarted
    Runner(cfg.with_overrides(["learn.lr_decay=0", "total_steps=50"]), tmp_path / "plain").run()
    assert [lr for _, lr in _logged_rates(tmp_path / "plain", 0)] == [1e-3, 1e-3]


def test_a_late_field_at_its_neutral_value_leaves_the_run_key_as_it_was() -> None:
    from sacclf_core.config import MODEL_FIELDS, NEUTRAL_LATE_FIELDS, key_view
    from sacclf_core.studies import train_task

    # the default with every late field at its neutral value (selection, the learned model and the
    # fused update are on by default: off here); the learned model's settings act on nothing with
    # the nominal model
    cfg = RunConfig.for_env("satellite").with_overrides(["learn.select_every=0", "filter.model=nominal",
                                                          "sac.fast_update=false"]).to_dict()
    before = {s: {k: v for k, v in part.items() if (s, k) not in NEUTRAL_LATE_FIELDS
                  and not (s == "filter" and k in MODEL_FIELDS)} if isinstance(part, dict)
              else part for s, part in cfg.items()}  # as written before the late fields
    task = lambda c: train_task(c, eval_episodes=20, name="x", order=(0,))  # noqa: E731
    assert key_view(cfg) == before and task(cfg).key == task(before).key
    learned = RunConfig.for_env("satellite").with_overrides(["learn.select_every=0", "sac.fast_update=false"]).to_dict()
    assert task(learned).key != task(cfg).key  # the learned model is another run
    # ... whose settings are keyed, while plain SAC's monitor, which learns no model, is keyed as nominal
    assert task({**learned, "filter": {**learned["filter"], "kappa": 1.0}}).key != task(learned).key
    plain = [{**c, "use_filter": False} for c in (cfg, learned)]
    assert task(plain[0]).key == task(plain[1]).key
    decayed = RunConfig.for_env("satellite").with_overrides(["learn.lr_decay=1"]).to_dict()
    assert task(decayed).key != task(cfg).key
    # selection's episode count changes nothing while selection is off, and the run key says so
    other = RunConfig.for_env("satellite").with_overrides(["learn.select_every=0", "learn.select_episodes=7",
                                                           "filter.model=nominal", "sac.fast_update=false"])
    assert task(other.to_dict()).key == task(cfg).key
    on = [RunConfig.for_env("satellite").with_overrides([f"learn.select_episodes={n}"]).to_dict() for n in (5, 20)]
    assert len({task(on[0]).key, task(on[1]).key, task(cfg).key}) == 3
    # the networks' constraint input changes nothing without the filter-aware update (NCT, plain SAC)
    for env, extra in (("nct", []), ("satellite", ["use_filter=false"]), ("satellite", ["learn.filter_aware=false"])):
        with_input, without = (RunConfig.for_env(env).with_overrides([*extra, f"learn.constraint_input={v}"]).to_dict()
                               for v in ("true", "false"))
        assert task(with_input).key == task(without).key, (env, extra)
    hidden = RunConfig.for_env("satellite").with_overrides(["learn.select_every=0", "learn.constraint_input=false"])
    assert task(hidden.to_dict()).key != task(cfg).key


def test_paper_preset_switches_every_mechanism_off_and_old_configs_keep_theirs() -> None:
    paper = RunConfig.preset("paper", "satellite")
    assert paper.filter.condition == "continuous" and paper.store_action == "applied"
    assert paper.learn.reward_scale == 1.0 and paper.learn.warmup == "uniform" and not paper.env.canonical_obs
    assert paper == RunConfig.for_env("satellite").with_overrides(PAPER_OVERRIDES)
    with pytest.raises(ConfigError, match="preset must be one of 'default', 'paper', got 'fast'"):
        RunConfig.preset("fast", "nct")
    old = RunConfig.for_env("nct").to_dict()
    del old["learn"]
    del old["env"]["canonical_obs"]
    loaded = RunConfig.from_dict(old)
    assert loaded.learn == LEGACY_LEARN and not loaded.env.canonical_obs


def test_the_filter_aware_update_is_on_by_default_for_several_inputs_only() -> None:
    assert RunConfig.for_env("satellite").learn.filter_aware
    assert not RunConfig.for_env("nct").learn.filter_aware
    assert not RunConfig.for_env("examples.pendulum:Pendulum").learn.filter_aware
    # a partial configuration gets its system's default; an explicit value is kept
    assert not RunConfig.from_dict({"env": {"name": "nct"}, "learn": {"warmup": "uniform"}}).learn.filter_aware
    assert RunConfig.from_dict({"env": {"name": "satellite"}}).learn.filter_aware
    assert RunConfig.from_dict({"env": {"name": "nct"}, "learn": {"filter_aware": True}}).learn.filter_aware
    assert RunConfig.for_env("nct").with_overrides(["learn.filter_aware=true"]).learn.filter_aware


def test_one_input_systems_price_the_proposal_transition_at_5_and_runs_it_does_not_act_on_keep_their_keys() -> None:
    from sacclf_core.config import key_view
    from sacclf_core.studies import train_task

    assert RunConfig.for_env("nct").learn.proposal_penalty == 5.0
    assert RunConfig.for_env("satellite").learn.proposal_penalty == 10.0
    # a partial configuration gets its system's value; an explicit one is kept
    assert RunConfig.from_dict({"env": {"name": "nct"}, "learn": {"warmup": "uniform"}}).learn.proposal_penalty == 5.0
    assert RunConfig.from_dict({"env": {"name": "nct"}, "learn": {"proposal_penalty": 10}}).learn.proposal_penalty == 10
    assert RunConfig.from_dict({"env": {"name": "satellite"}}).learn.proposal_penalty == 10.0
    key = lambda cfg: train_task(cfg.to_dict(), eval_episodes=20, name="x", order=(0,)).key  # noqa: E731
    nct = RunConfig.for_env("nct")
    at = lambda c, *more: nct.with_overrides([f"learn.proposal_penalty={c}", *more])  # noqa: E731
    assert key(nct) == key(at(5)) != key(at(10))  # it prices the second transition: a different run
    # where nothing is priced the penalty changes nothing, and the run keeps the key it had at 10
    for inert in (["use_filter=false"], ["store_action=applied"], ["store_action=proposed"]):
        assert key(at(5, *inert)) == key(at(10, *inert)) == key(at(0.5, *inert))
        assert key_view(at(5, *inert).to_dict())["learn"]["proposal_penalty"] == 10.0
    # filter-aware critics use it whatever is stored
    aware = ["store_action=applied", "learn.filter_aware=true"]
    assert key(at(5, *aware)) != key(at(10, *aware))


def test_a_default_run_warms_up_inside_the_set_and_stays_safe(tmp_path: Path) -> None:
    cfg = RunConfig.for_env("nct").with_overrides(
        ["total_steps=160", "env.horizon=80", "final_eval=false", "checkpoint_interval=0", "trace_decimate=1", *TINY,
         "sac.learning_starts=120"])
    assert cfg.learn.warmup == "feasible" and not cfg.learn.filter_aware  # one input: see below
    summary = Runner(cfg, tmp_path / "run").run()
    steps = [json.loads(line) for line in (tmp_path / "run" / "steps.jsonl").read_text().splitlines()]
    warm = [s for s in steps if s["step"] <= 120]
    assert len(warm) == 120
    assert np.mean([s["intervened"] for s in warm]) < 0.1
    assert summary.violation_rate == 0.0 and summary.slack_rate == 0.0


def test_train_cli_preset_paper_writes_the_papers_setup(tmp_path: Path) -> None:
    from sacclf_core.cli import main as cli_main

    out = tmp_path / "paper"
    assert cli_main(["train", "--env", "nct", "--preset", "paper", "--steps", "30", "--out", str(out), "--quiet",
                     "--set", "final_eval=false", "--set", "sac.learning_starts=10", "--set", "sac.batch_size=8"]) == 0
    cfg = RunConfig.from_dict(json.loads((out / "config.json").read_text()))
    assert cfg == RunConfig.preset("paper", "nct").with_overrides(
        ["total_steps=30", "final_eval=false", "sac.learning_starts=10", "sac.batch_size=8"])
