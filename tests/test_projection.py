"""The filter inside SAC's update: the batched torch projection against its numpy reference and
against the exact float64 filter, its implicit gradient, and the filter-aware critics."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th

from sacclf_core.config import FilterParams, RunConfig
from sacclf_core.safety.wrapper import constraint_size
from sacclf_core.training import SACCLF, Runner, build_clf, build_env, build_system, projection
from sacclf_core.training.projection import (
    FilterAwarePolicy,
    PlantObservation,
    ProjectedCritic,
    project,
    project_np,
    project_with_gap,
    unpack,
)
from sacclf_core.training.replay import ProjectedReplayBuffer


def _random_features(rng: np.random.Generator, m: int, n: int, curved: bool) -> np.ndarray:
    out = []
    for _ in range(n):
        A = rng.normal(size=(m, m)) * 0.5
        H = A @ A.T if curved else np.zeros((m, m))
        h = rng.normal(size=m)
        h /= 2.0 * np.linalg.norm(h)
        out.append(np.concatenate([H[np.triu_indices(m)], h, [rng.normal() * 0.7]]))
    return np.array(out)


@pytest.mark.parametrize("m", [1, 3])
@pytest.mark.parametrize("curved", [True, False])
def test_torch_projection_matches_the_numpy_reference(m: int, curved: bool) -> None:
    rng = np.random.default_rng(m + 10 * curved)
    F = _random_features(rng, m, 400, curved)
    A = rng.uniform(-1, 1, size=(400, m))
    got = project(th.tensor(F), th.tensor(A)).numpy()
    want = np.array([project_np(f, a) for f, a in zip(F, A, strict=True)])
    np.testing.assert_allclose(got, want, atol=1e-9)
    moved = np.linalg.norm(want - A, axis=1) > 1e-6
    assert 0.2 < moved.mean() < 0.95  # both active and inactive instances


@pytest.mark.parametrize("m", [1, 2, 3])
def test_the_compiled_kernel_matches_the_numpy_path(m: int) -> None:
    assert projection._solve_rows is not None, "numba is a dependency: the compiled projection must load"
    rng = np.random.default_rng(20 + m)
    n = 2000
    A = rng.normal(size=(n, m, m))
    H = 0.5 * (A + A.transpose(0, 2, 1)) * rng.uniform(0, 1, size=(n, 1, 1))  # indefinite too
    H[: n // 4] = 0.0  # the continuous condition's half-spaces
    h, c, a = rng.normal(size=(n, m)), rng.normal(size=(n, 1)), rng.uniform(-1.5, 1.5, size=(n, m))
    F = np.concatenate([H[:, *np.triu_indices(m)], h, c], axis=1)
    np.testing.assert_array_equal(np.concatenate(unpack(F, m)[1:], axis=1), F[:, -(m + 1):])
    np.testing.assert_array_equal(unpack(F, m)[0], H)
    fast = projection._solve(F, a, 9, compiled=True)
    slow = projection._solve(F, a, 9, compiled=False)
    finite = (np.abs(slow[4]) < 1e6).all((1, 2)) & (np.abs(slow[6]) < 1e6).all(1)  # not near-singular M
    assert finite.mean() > 0.9 and 0.2 < slow[3].mean() < 0.8
    np.testing.assert_array_equal(fast[3], slow[3])
    for got, want in zip(fast, slow, strict=True):
        np.testing.assert_allclose(got[finite], want[finite], rtol=1e-9, atol=1e-9)
    g, g_gap = rng.normal(size=(n, m)), rng.normal(size=(n, 1))
    np.testing.assert_allclose(projection._vjp(g, g_gap, fast[2:], compiled=True)[finite],
                               projection._vjp(g, g_gap, slow[2:], compiled=False)[finite], rtol=1e-9, atol=1e-9)


def test_the_projection_is_the_closest_point_of_the_condition() -> None:
    rng = np.random.default_rng(3)
    F = _random_features(rng, 3, 200, True)
    A = rng.uniform(-1, 1, size=(200, 3)) * 0.3  # the box rarely binds
    checked = 0
    for f, a in zip(F, A, strict=True):
        b = project_np(f, a)
        H = np.zeros((3, 3))
        H[np.triu_indices(3)] = f[:6]
        H = H + np.triu(H, 1).T

        def q(v: np.ndarray, H: np.ndarray = H, f: np.ndarray = f) -> float:
            return float(v @ H @ v + 2 * f[6:9] @ v + f[9])

        if q(a) <= 0:
            np.testing.assert_allclose(b, a, atol=1e-12)
            continue
        if f[9] - f[6:9] @ np.linalg.solve(H, f[6:9]) > -0.05:  # the set {q <= 0} is empty or a speck
            continue
        if np.any(np.abs(b) >= 1.0):
            continue
        assert abs(q(b)) < 1e-8
        # KKT: b - a is parallel to -grad q(b)
        g = 2 * (H @ b + f[6:9])
        cos = float((a - b) @ g) / (np.linalg.norm(a - b) * np.linalg.norm(g))
        assert cos > 1 - 1e-8
        checked += 1
    assert checked > 40


def test_the_projection_gradient_is_the_implicit_derivative() -> None:
    rng = np.random.default_rng(5)
    F = th.tensor(_random_features(rng, 3, 6, True))
    A = th.tensor(rng.uniform(-0.3, 0.3, size=(6, 3)), requires_grad=True)
    assert th.autograd.gradcheck(lambda a: project_with_gap(F, a), (A,), eps=1e-6, atol=1e-5)
    b, gap = project_with_gap(F, A)
    th.testing.assert_close(gap, th.linalg.vector_norm(A - b, dim=-1, keepdim=True))


@pytest.mark.parametrize("name", ["nct", "satellite"])
@pytest.mark.parametrize("condition", ["sampled", "continuous"])
def test_the_projection_of_the_observed_condition_is_close_to_the_exact_filter(name: str, condition: str) -> None:
    cfg = RunConfig.for_env(name)
    system = build_system(cfg.env)
    env = build_env(system, build_clf(system, cfg.clf), cfg.env, FilterParams(condition=condition), use_filter=True,
                    constraint_obs=True)
    m, k = system.m, constraint_size(system.m)
    assert env.observation_space.shape == (system.n + system.k + k,)
    rng = np.random.default_rng(0)
    errs = []
    for i in range(80):
        obs, _ = env.reset(seed=i)
        for _ in range(int(rng.integers(0, 60))):
            obs, *_ = env.step(rng.uniform(-0.3, 0.3, m))
        assert env.observation_space.contains(obs)
        a = rng.uniform(-1, 1, m)
        res = env.filter.filter(env.base.state, env.base.physical_action(a))
        env.filter.reset()
        if res.intervened:
            errs.append(np.linalg.norm(project_np(obs[-k:].astype(np.float64), a) - env.base.normalized_action(res.u)))
    errs = np.array(errs)
    assert len(errs) > 20
    if condition == "continuous":  # exact: the condition is affine in u (float32 features)
        assert np.median(errs) < 1e-5
    else:  # the quadratic model of the prediction at the box centre
        assert np.median(errs) < 5e-3 and np.percentile(errs, 75) < 3e-2


def test_filter_aware_critics_see_the_projected_action_and_the_penalty(tmp_path: Path) -> None:
    cfg = RunConfig.for_env("satellite").with_overrides(["total_steps=60", "env.horizon=30", "final_eval=false",
                                                         "checkpoint_interval=0", "sac.learning_starts=20",
                                                         "sac.batch_size=16", "sac.net_arch=8,8"])
    assert cfg.learn.filter_aware
    runner = Runner(cfg, tmp_path / "run")
    runner.run()
    model = runner.model
    assert isinstance(model.policy, FilterAwarePolicy)
    for critic in (model.critic, model.critic_target):
        assert isinstance(critic, ProjectedCritic) and critic.penalty == cfg.learn.proposal_penalty
    obs = th.tensor(model.replay_buffer.observations[:20, 0])
    acts = th.rand(20, 3) * 2 - 1
    with th.no_grad():
        q1, _ = model.critic(obs, acts)
        applied = model.critic.project(obs, acts)
        base_q1, _ = super(ProjectedCritic, model.critic).forward(obs, applied)
    gap = th.linalg.vector_norm(acts - applied, dim=-1, keepdim=True)
    assert float(gap.max()) > 0.1
    th.testing.assert_close(q1, base_q1 - cfg.learn.proposal_penalty * gap)
    loaded = SACCLF.load(runner._last_checkpoint / "model.zip")
    assert isinstance(loaded.critic, ProjectedCritic) and loaded.policy.proposal_penalty == cfg.learn.proposal_penalty
    plain = RunConfig.for_env("satellite").with_overrides(["use_filter=false"])
    system = build_system(plain.env)
    env = build_env(system, build_clf(system, plain.clf), plain.env, plain.filter, use_filter=False)
    assert env.observation_space.shape == (system.n + system.k,)


def test_without_the_constraint_input_the_networks_see_the_plant_and_the_critics_still_project(tmp_path: Path) -> None:
    cfg = RunConfig.for_env("satellite").with_overrides(["total_steps=60", "env.horizon=30", "final_eval=false",
                                                         "checkpoint_interval=0", "sac.learning_starts=20",
                                                         "sac.batch_size=16", "sac.net_arch=8,8",
                                                         "learn.constraint_input=false"])
    runner = Runner(cfg, tmp_path / "run")
    runner.run()
    model, system = runner.model, runner.system
    plant, k = system.n + system.k, constraint_size(system.m)
    assert model.observation_space.shape == (plant + k,)  # stored and observed with the condition
    assert model.actor.latent_pi[0].in_features == plant
    for critic in (model.critic, model.critic_target):
        assert isinstance(critic.features_extractor, PlantObservation) and critic.qf0[0].in_features == plant + 3
    obs = th.tensor(model.replay_buffer.observations[:20, 0])
    acts = th.rand(20, 3) * 2 - 1
    with th.no_grad():
        q1, _ = model.critic(obs, acts)
        applied = project(obs[:, -k:], acts)
        base_q1, _ = super(ProjectedCritic, model.critic).forward(obs, applied)
        # the networks read the plant's entries only: other condition entries change no Q value
        other = obs.clone()
        other[:, -k:] = th.rand(20, k)
        same_q1, _ = super(ProjectedCritic, model.critic).forward(other, applied)
    gap = th.linalg.vector_norm(acts - applied, dim=-1, keepdim=True)
    assert float(gap.max()) > 0.1
    th.testing.assert_close(q1, base_q1 - cfg.learn.proposal_penalty * gap)
    th.testing.assert_close(same_q1, base_q1, rtol=0, atol=0)
    loaded = SACCLF.load(runner._last_checkpoint / "model.zip")
    assert isinstance(loaded.actor.features_extractor, PlantObservation)
    assert loaded.actor.latent_pi[0].in_features == plant
    resumed = Runner.from_checkpoint(tmp_path / "run", config=cfg.with_overrides(["total_steps=80"]))
    assert resumed.run().steps == 80
    with pytest.raises(ValueError, match=r"drop must be in \(0, 23\) for an observation of 23 entries, got 23"):
        PlantObservation(model.observation_space, drop=23)


def _filter_aware_model(buffer_class: Any, seed: int = 3) -> SACCLF:
    cfg = RunConfig.for_env("satellite").with_overrides(["env.horizon=40"])
    system = build_system(cfg.env)
    env = build_env(system, build_clf(system, cfg.clf), cfg.env, cfg.filter, use_filter=True, constraint_obs=True)
    return SACCLF(FilterAwarePolicy, env, store_action="both", proposal_penalty=10.0, seed=seed, learning_starts=60,
                  batch_size=32, policy_kwargs={"net_arch": [16, 16], "proposal_penalty": 10.0},
                  replay_buffer_class=buffer_class, verbose=0)


def test_kept_replay_projections_train_the_same_model_bit_for_bit_with_one_solve_fewer(monkeypatch, tmp_path) -> None:
    from stable_baselines3.common.buffers import ReplayBuffer

    calls = {"n": 0}
    solve = projection._solve

    def counted(F, a, steps, compiled=None):
        calls["n"] += len(a)
        return solve(F, a, steps, compiled)

    monkeypatch.setattr(projection, "_solve", counted)
    rows = {}
    models = {}
    for name, cls in (("solved each time", ReplayBuffer), ("kept", None)):
        th.manual_seed(0)
        model = _filter_aware_model(cls)
        calls["n"] = 0  # from here: the kernel's warm-up at construction is not counted
        model.learn(160)
        rows[name], models[name] = calls["n"], model
    kept = models["kept"]
    assert isinstance(kept.replay_buffer, ProjectedReplayBuffer) and kept.critic.replay is kept.replay_buffer
    assert not isinstance(models["solved each time"].replay_buffer, ProjectedReplayBuffer)
    for a, b in zip(models["solved each time"].policy.state_dict().values(), kept.policy.state_dict().values(),
                    strict=True):
        assert th.equal(a, b)
    # 100 gradient steps of 32 rows: three solves each, or two plus one row per stored transition
    stored = kept.replay_buffer.pos
    assert rows["solved each time"] == 3 * 32 * 100 and rows["kept"] == 2 * 32 * 100 + stored
    # the kept numbers are the batched solve's
    buf = kept.replay_buffer
    k = constraint_size(3)
    out, gap = project_with_gap(th.tensor(buf.observations[:stored, 0, -k:]), th.tensor(buf.actions[:stored, 0]))
    assert np.array_equal(np.concatenate([out.numpy(), gap.numpy()], axis=1), buf.kept[:stored, 0])
    assert float(buf.kept[:stored, 0, 3].max()) > 0.1  # proposals outside the set are among them
    # saved and loaded with its projections; a plain buffer loaded into the model gets them
    kept.save_replay_buffer(tmp_path / "kept.pkl")
    models["solved each time"].save_replay_buffer(tmp_path / "plain.pkl")
    for path in ("kept.pkl", "plain.pkl"):
        kept.load_replay_buffer(tmp_path / path)
        assert isinstance(kept.replay_buffer, ProjectedReplayBuffer) and kept.critic.replay is kept.replay_buffer
        assert kept.replay_buffer._sampled is None
        assert np.array_equal(kept.replay_buffer.kept[:stored], buf.kept[:stored])


def test_the_projection_without_a_gradient_gives_the_autograd_numbers() -> None:
    rng = np.random.default_rng(5)
    F = th.tensor(_random_features(rng, 3, 64, curved=True), dtype=th.float32)
    a = th.tensor(rng.uniform(-1.5, 1.5, (64, 3)), dtype=th.float32)
    with th.no_grad():
        plain = project_with_gap(F, a)
    graded = project_with_gap(F, a.clone().requires_grad_(True))
    assert graded[0].requires_grad and not plain[0].requires_grad
    assert th.equal(plain[0], graded[0].detach()) and th.equal(plain[1], graded[1].detach())
