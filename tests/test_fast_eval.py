"""An evaluation the kernel runs whole (sacclf_core.training.fast_eval) gives the records of the
Python path: to float32 rounding of the actor for a policy, to float64 rounding for LQR and the
filter on a zero proposal; and what the kernel cannot run still runs, on the Python path."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _support import TINY

import sacclf_core.training.fast_eval as fast_eval
from sacclf_core.baselines import LQRController, ZeroController
from sacclf_core.config import RunConfig
from sacclf_core.evaluation import policy_controller, state_feedback_controller
from sacclf_core.safety import kernel as _k
from sacclf_core.systems.satellite import Satellite
from sacclf_core.training import Runner
from sacclf_core.training.build import observes_constraint
from sacclf_core.training.evaluate import evaluate_controller

#: what the two paths may differ by in a record's sums and means on these short runs (a policy's
#: actions differ by float32 rounding, about 1e-7, which a trajectory carries on: measured up to
#: 1.3e-5 on NCT). A trained policy that chatters carries it further (benchmarks/results/eval.md).
RTOL = 1e-4


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Runner]:
    """Short SAC-CLF runs on both plants under a bias preset, their learned models active."""
    out = {}
    for env, bias in (("nct", "both"), ("satellite", "both")):
        runner = Runner(RunConfig.for_env(env).with_overrides(
            ["total_steps=120", "env.horizon=60", f"env.bias={bias}", "final_eval=false", "learn.select_every=0",
             *TINY]), tmp_path_factory.mktemp(env))
        runner.run()
        assert runner.filter.mismatch.active
        out[env] = runner
    return out


def _evaluate(runner: Runner, controller, *, use_filter: bool, compiled: bool, episodes: int = 6,
              constraint_obs: bool | None = None) -> list:
    cfg = runner.config
    obs = observes_constraint(cfg) if constraint_obs is None else constraint_obs
    return evaluate_controller(controller, runner.system, runner.clf, cfg.env, runner.filter.params,
                               use_filter=use_filter, episodes=episodes, seed=321, constraint_obs=obs,
                               mismatch=runner.filter.mismatch if use_filter else None, compiled=compiled)


def _assert_close(compiled: list, python: list, rtol: float) -> None:
    assert len(compiled) == len(python)
    for a, b in zip(compiled, python, strict=True):
        da, db = a.to_dict(), b.to_dict()
        for name in da:
            if name == "solve_time_mean":
                continue
            if name in ("episode", "step", "length", "terminated"):
                assert da[name] == db[name], (name, da[name], db[name])
            elif name.endswith("_rate"):  # a count over the episode: at most one step apart
                assert abs(da[name] - db[name]) <= 1.0 / b.length + 1e-12, (name, da[name], db[name])
            elif db[name] is None:
                assert da[name] is None, name
            else:
                assert math.isclose(da[name], db[name], rel_tol=rtol, abs_tol=1e-12), (name, da[name], db[name])


@pytest.mark.parametrize("env", ["nct", "satellite"])
@pytest.mark.parametrize("use_filter", [True, False], ids=["filtered", "monitored"])
def test_a_policy_gets_the_python_records(runs: dict[str, Runner], env: str, use_filter: bool,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    runner = runs[env]
    calls = []
    real = _k.rollout
    monkeypatch.setattr(_k, "rollout", lambda *a: calls.append(1) or real(*a))
    act = policy_controller(runner.model)
    compiled = _evaluate(runner, act, use_filter=use_filter, compiled=True)
    assert calls, "the kernel did not run the evaluation"
    python = _evaluate(runner, act, use_filter=use_filter, compiled=False)
    _assert_close(compiled, python, RTOL)
    assert [r.step for r in compiled] == list(np.cumsum([r.length for r in compiled]))


@pytest.mark.parametrize("env", ["nct", "satellite"])
@pytest.mark.parametrize("baseline", ["lqr", "clf_qp"])
def test_lqr_and_the_filter_alone_get_the_python_records(runs: dict[str, Runner], env: str, baseline: str) -> None:
    runner = runs[env]
    ctrl = LQRController(runner.system, runner.clf) if baseline == "lqr" else ZeroController(runner.system)
    kw = {"use_filter": baseline == "clf_qp", "constraint_obs": False}
    compiled = _evaluate(runner, state_feedback_controller(ctrl), compiled=True, **kw)
    python = _evaluate(runner, state_feedback_controller(ctrl), compiled=False, **kw)
    _assert_close(compiled, python, 1e-9)


def test_an_episode_the_kernel_hands_back_runs_on_the_python_path(runs: dict[str, Runner],
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """Episode 2's row comes back PYTHON: that record is the Python path's, number for number."""
    runner = runs["satellite"]
    real = _k.rollout

    def hand_back(*args):
        real(*args)
        args[-1][2, 0] = _k.PYTHON
    monkeypatch.setattr(_k, "rollout", hand_back)
    act = policy_controller(runner.model)
    mixed = _evaluate(runner, act, use_filter=True, compiled=True, episodes=4)
    python = _evaluate(runner, act, use_filter=True, compiled=False, episodes=4)
    strip = [{k: v for k, v in r.to_dict().items() if k != "solve_time_mean"} for r in (mixed[2], python[2])]
    assert strip[0] == strip[1]
    _assert_close(mixed, python, RTOL)


def test_episodes_that_diverge_end_on_the_python_paths_steps(runs: dict[str, Runner]) -> None:
    """A policy that drives the open-loop-unstable NCT off without the filter: episodes end early
    (diverged), each at its own step, with the Python path's records."""
    runner = runs["nct"]
    mu = runner.model.actor.mu.weight
    saved = mu.detach().clone()
    try:
        with torch.no_grad():
            mu.zero_()
            mu[0, 0] = 3.0
        act = policy_controller(runner.model)
        compiled = _evaluate(runner, act, use_filter=False, compiled=True, episodes=7)
        python = _evaluate(runner, act, use_filter=False, compiled=False, episodes=7)
    finally:
        with torch.no_grad():
            mu.copy_(saved)
    assert any(r.terminated for r in python) and not all(r.terminated for r in python)
    _assert_close(compiled, python, RTOL)


class _OwnBias(Satellite):
    """A satellite whose plant is not the kernel's (its own bias term)."""

    def bias(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        d = np.zeros(7)
        d[4] = 0.01
        return d


def test_a_plant_the_kernel_does_not_know_runs_on_the_python_path(runs: dict[str, Runner]) -> None:
    runner = runs["satellite"]
    own = _OwnBias(bias="torque")
    assert fast_eval.plant_params(own) is None
    assert fast_eval.plant_params(Satellite(bias="both", disturbance=(0.1, 0.0, 0.0))) is not None
    cfg = runner.config
    act = policy_controller(runner.model)
    recs = evaluate_controller(act, own, runner.clf, cfg.env, runner.filter.params, use_filter=True, episodes=2,
                               seed=5, constraint_obs=True, compiled=True)
    ref = evaluate_controller(act, own, runner.clf, cfg.env, runner.filter.params, use_filter=True, episodes=2,
                              seed=5, constraint_obs=True, compiled=False)
    assert [r.to_dict() | {"solve_time_mean": 0} for r in recs] == [r.to_dict() | {"solve_time_mean": 0} for r in ref]


def test_the_python_only_filter_settings_run_on_the_python_path(runs: dict[str, Runner],
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    runner = runs["nct"]
    calls = []
    monkeypatch.setattr(_k, "rollout", lambda *a: calls.append(1))
    params = runner.filter.params.replace(predictor="euler")
    cfg = runner.config
    recs = evaluate_controller(policy_controller(runner.model), runner.system, runner.clf, cfg.env, params,
                               use_filter=True, episodes=2, seed=5, constraint_obs=observes_constraint(cfg))
    assert not calls and len(recs) == 2
