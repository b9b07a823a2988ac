"""The learned mismatch model (sacclf_core/safety/mismatch.py): it recovers a known mismatch, its
margin covers what it does not know, the filter keeps the CLF rate on biased plants with it, a true
bound holds the condition from the first step, and bad settings are refused."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from _support import TINY, Pendulum

from sacclf_core import CLFQPFilter, FilterParams, design_clf, make_system
from sacclf_core.config import RunConfig
from sacclf_core.envs import ControlEnv
from sacclf_core.errors import ConfigError, FilterError
from sacclf_core.safety import kernel, mismatch, results
from sacclf_core.training import Runner

DT = 0.05
PRESETS = [("nct", "weak-actuator", 0.1), ("nct", "drift", 0.1), ("nct", "both", 0.1),
           ("satellite", "inertia", 0.3), ("satellite", "torque", 0.3), ("satellite", "both", 0.3)]


def closed_loop(name: str, bias: str, params: FilterParams, *, episodes: int, seed: int = 0,
                on_step=None) -> CLFQPFilter:
    """Uniformly random proposals (the hardest proposer) through the filter on the biased plant."""
    plant = make_system(name, bias=bias)
    flt = CLFQPFilter(plant, design_clf(plant), params)
    env = ControlEnv(plant, dt=DT, horizon=plant.default_horizon)
    rng = np.random.default_rng(seed)
    for ep in range(episodes):
        _, info = env.reset(seed=100 * seed + ep)
        flt.reset()
        x, done = info["x"], False
        while not done:
            res = flt.filter(x, rng.uniform(plant.action_low, plant.action_high))
            if on_step is not None:
                on_step(flt, plant, x, res)
            _, _, terminated, truncated, info = env.step(env.normalized_action(res.u))
            ob = flt.observe(info["x"])
            if on_step is not None:
                on_step(flt, plant, x, res, ob, info["x"])
            x, done = info["x"], terminated or truncated
    return flt


def test_the_estimator_recovers_the_satellites_constant_torque_and_ncts_drift() -> None:
    """At the target with u = 0 the satellite's one-step error is dt J^-1 d in the rates: the learned
    offset gives d back to 0.1 %. NCT's drift enters the x2 residual with the coefficient
    d rho2 / d x2 at the origin (0.5 dt to first order, 0.618 dt with RK4's second-order terms,
    computed here from the plant): the learned coefficient matches it to 2 %."""
    flt = closed_loop("satellite", "torque", FilterParams(eta0=0.3), episodes=3)
    plant = flt.system
    corr = flt.mismatch.correction(plant.x_desired, 0.0, learn=True, kappa=4.0, bound=None)
    d_hat = plant.J * corr.a[3:] / DT
    np.testing.assert_allclose(d_hat, plant.disturbance, rtol=1e-3, atol=1e-3 * np.abs(plant.disturbance).max())

    flt = closed_loop("nct", "drift", FilterParams(eta0=0.1), episodes=3)
    plant, h = flt.system, 1e-4

    def rho2(x2: float) -> float:
        x = np.array([0.0, x2])
        return float((plant.step(x, np.zeros(1), DT) - plant.step(x, np.zeros(1), DT, nominal=True))[1])

    exact = (rho2(h) - rho2(-h)) / (2 * h)
    learned = flt.mismatch.W[1, 2]  # output x2, feature e2 (the features are [1, e1, e2, (G0 u)[rows]])
    assert learned == pytest.approx(exact, rel=0.02)
    assert exact / DT == pytest.approx(0.618, abs=0.01)  # the first-order 0.5 plus RK4's terms


@pytest.mark.parametrize(("name", "bias", "eta0"), PRESETS)
def test_the_margin_covers_the_true_residual_on_99_percent_of_held_out_transitions(name: str, bias: str,
                                                                                   eta0: float) -> None:
    """Each transition is predicted before the model fits it (held out): the true one-step error of
    the corrected prediction lies within the margin, |rho - (a + B u)|_P <= margin, on at least
    99 % of them, with uniformly random proposals (the widest spread of commands)."""
    hits: list[bool] = []

    def check(flt, plant, x, res, ob=None, x_next=None) -> None:
        if ob is None or res.model != "learned":
            return
        x_nom = plant.step(x, res.u, DT, nominal=True)
        rho = plant.error_jacobian(x) @ (x_next - x_nom)
        corr = pending[0]
        d = rho - corr.offset(res.u)
        hits.append(math.sqrt(float(d @ flt.clf.P @ d)) <= corr.margin)

    pending: list = [None]

    def step(flt, plant, x, res, *rest) -> None:
        if not rest:  # before observe(): the correction the step used
            pending[0] = flt.mismatch.correction(x, flt.value(x), learn=True, kappa=flt.params.kappa, bound=None)
        else:
            check(flt, plant, x, res, *rest)

    closed_loop(name, bias, FilterParams(eta0=eta0), episodes=8, on_step=step)
    assert len(hits) > 1500
    assert np.mean(hits) >= 0.99, f"covered {np.mean(hits):.4f} of {len(hits)}"


@pytest.mark.parametrize(("name", "bias", "eta0"), [PRESETS[2], PRESETS[5]])
def test_the_learned_model_keeps_the_rate_where_the_nominal_one_breaks_it(name: str, bias: str, eta0: float) -> None:
    """Random proposals on a biased plant: with the nominal model the measured V breaks the rate on
    many steps; with the learned one, once it has its data (after the first episode), on none."""
    counts = {}
    for model in ("nominal", "learned"):
        late = [0, 0, 0]  # steps, steps after the first episode, their violations

        def count(flt, plant, x, res, ob=None, x_next=None, late=late) -> None:
            if ob is None:
                return
            late[0] += 1
            if late[0] > plant.default_horizon:
                late[1] += 1
                late[2] += ob.violated

        closed_loop(name, bias, FilterParams(eta0=eta0, model=model), episodes=4, on_step=count)
        counts[model] = late[2] / late[1]
    assert counts["nominal"] > 0.05 and counts["learned"] <= 0.002, counts


def test_on_the_nominal_plant_the_learned_model_adds_nothing_measurable() -> None:
    """Without a mismatch the learned model fits rounding only: its correction and its margin stay
    below 1e-6 of sqrt(V), against the 2.5e-3 sqrt(V) a step must decrease by at eta0 0.1, and no step
    breaks the rate. (Commands agree with the nominal filter's to rounding until a closed loop of
    random proposals amplifies a 1e-16 difference at an active-set change, so the comparison is of the
    model's size, not of trajectories.)"""
    for name in ("nct", "satellite"):
        seen: list[tuple[float, float, bool]] = []

        def record(flt, p, x, res, ob=None, x_next=None, seen=seen) -> None:
            if ob is not None and res.model == "learned":
                seen.append((res.correction / math.sqrt(res.V), res.margin / math.sqrt(res.V), ob.violated))

        flt = closed_loop(name, "none", FilterParams(eta0=0.1), episodes=2, on_step=record)
        assert flt.mismatch.active and len(seen) > flt.system.default_horizon
        corr, margin, violated = (np.array(v) for v in zip(*seen, strict=True))
        assert corr.max() < 1e-6 and margin.max() < 1e-6 and not violated.any(), (corr.max(), margin.max())
        assert closed_loop(name, "none", FilterParams(model="nominal"), episodes=1).mismatch.updates == 0


@pytest.mark.parametrize(("name", "bias"), [("nct", "drift"), ("satellite", "torque")])
def test_a_true_bound_holds_the_condition_from_the_first_step(name: str, bias: str) -> None:
    """filter.mismatch_bound with the nominal model: every mismatch within the bound is covered from
    step 0, so a step breaks the rate only where the QP reports slack (no command meets the
    tightened condition there); the bound is checked on every step taken."""
    plant, nominal = make_system(name, bias=bias), make_system(name)
    rng = np.random.default_rng(1)
    X = [nominal.state_from_error(nominal.error(nominal.sample_initial_state(rng)) * rng.uniform(0, 1.2))
         for _ in range(3000)]
    U = rng.uniform(nominal.action_low, nominal.action_high, size=(3000, nominal.m))
    errs = [np.linalg.norm(nominal.error_jacobian(x) @ (plant.step(x, u, DT) - nominal.step(x, u, DT, nominal=True)))
            for x, u in zip(X, U, strict=True)]
    bound = 1.2 * float(np.max(errs))
    seen = {"steps": 0, "slack": 0, "unexcused": 0, "worst": 0.0, "kinds": set()}

    def check(flt, p, x, res, ob=None, x_next=None) -> None:
        if ob is None:
            return
        e = np.linalg.norm(p.error_jacobian(x) @ (x_next - p.step(x, res.u, DT, nominal=True)))
        seen["worst"] = max(seen["worst"], e / bound)
        seen["steps"] += 1
        seen["slack"] += res.slack > 0.0
        seen["unexcused"] += ob.violated and not res.slack > 0.0
        seen["kinds"].add(res.model)

    params = FilterParams(eta0=0.1, model="nominal", mismatch_bound=bound)
    flt = closed_loop(name, bias, params, episodes=2, on_step=check)
    assert seen["worst"] <= 1.0  # the bound held on every step
    assert seen["kinds"] == {"bound"} and flt.model_in_use() == "bound"
    assert seen["unexcused"] == 0 and seen["slack"] > 0, seen


def test_without_data_the_filter_is_nominal_only_and_the_run_record_says_when_the_model_acts(tmp_path) -> None:
    cfg = RunConfig.for_env("satellite").with_overrides(
        [*TINY, "env.bias=torque", "total_steps=120", "env.horizon=60", "final_eval=false", "learn.select_every=0",
         "trace_decimate=1", "checkpoint_interval=0"])
    runner = Runner(cfg, tmp_path / "run")
    assert runner.status().filter_model == "nominal-only"
    runner.run()
    events = [json.loads(line) for line in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    kinds = [(e["step"], e["model"]) for e in events if e["event"] == "filter_model"]
    assert kinds[0] == (0, "nominal-only") and kinds[1][1] == "learned" and 10 < kinds[1][0] < 60, kinds
    steps = [json.loads(line) for line in (tmp_path / "run" / "steps.jsonl").read_text().splitlines()]
    assert steps[0]["model"] == "nominal" and steps[-1]["model"] == "learned" and steps[-1]["margin"] > 0.0
    assert runner.status().filter_model == "learned"


def test_bad_settings_are_refused_naming_the_field_and_its_range() -> None:
    for kwargs, msg in ((dict(model="learnt"), r"model must be one of 'nominal', 'learned'"),
                        (dict(kappa=-1.0), r"kappa must be in \[0, 100\]"),
                        (dict(kappa=math.nan), r"kappa"),
                        (dict(memory=5.0), r"memory must be in \[10, 1e\+?0?9\]"),
                        (dict(mismatch_bound=-0.1), r"mismatch_bound must be in \[0, 1e\+?0?6\]"),
                        (dict(mismatch_bound="wide"), r"mismatch_bound")):
        with pytest.raises(ConfigError, match=msg):
            FilterParams(**kwargs)
    with pytest.raises(ConfigError, match=r"filter\.kappa=200.*kappa must be in \[0, 100\]"):
        RunConfig.for_env("nct").with_overrides(["filter.kappa=200"])
    # a live change that is refused leaves the filter as it was
    plant = make_system("nct")
    flt = CLFQPFilter(plant, design_clf(plant))
    before = flt.params
    with pytest.raises(ConfigError):
        flt.params = FilterParams(model="x")
    assert flt.params is before
    # a saved model of another feature family is refused, naming what it should be
    other = CLFQPFilter(make_system("satellite"), design_clf(make_system("satellite")), compiled=False)
    with pytest.raises(FilterError, match=r"does not fit this filter's \(5 features"):
        flt.mismatch.load_state_dict(other.mismatch.state_dict())


class BiasedPendulum(Pendulum):
    """A user's plant with a bias of its own: the real pendulum has less friction and a steady torque
    offset that its model does not know (an actuator box that holds it upright from its starts)."""

    name = "biased-pendulum"
    bias_presets = ("none", "offset")
    action_low, action_high = (-15.0,), (15.0,)

    def sample_initial_state(self, rng):
        return rng.uniform(-0.4, 0.4, size=2)

    def bias(self, x, u):
        return np.array([0.0, 0.1 * x[1] + 0.5])


def test_a_user_system_with_a_bias_of_its_own_trains_with_the_learned_model_and_keeps_the_rate(tmp_path) -> None:
    """No compiled model (the Python path) and no extra code: after the first episode the learned
    model keeps the rate where the nominal one breaks it."""
    import sys

    sys.modules[__name__].BiasedPendulum = BiasedPendulum  # reachable by import path, as a user's would be
    rates = {}
    for model in ("learned", "nominal"):
        cfg = RunConfig.for_env(f"{__name__}:BiasedPendulum").with_overrides(
            [*TINY, "env.bias=offset", "total_steps=600", "env.horizon=100", "final_eval=false",
             "learn.select_every=0", "trace_decimate=1", "checkpoint_interval=0", f"filter.model={model}"])
        runner = Runner(cfg, tmp_path / model)
        assert runner.filter.kernel is None
        runner.run()
        steps = [json.loads(line) for line in (tmp_path / model / "steps.jsonl").read_text().splitlines()]
        late = [s for s in steps if s["step"] > 100]
        rates[model] = sum(s["violated"] for s in late) / len(late)
    assert rates["learned"] <= 0.01 and rates["nominal"] > 0.05, rates


def test_the_result_kinds_are_the_models() -> None:
    assert results._KINDS == mismatch.KINDS
    assert kernel.MM_HEAD == 8 + 2 * kernel.MM_BINS
