"""A policy's evaluation as one compiled call: every episode, step by step, in the kernel.

:func:`compiled_rollout` hands an evaluation on a built-in plant (NCT, the satellite and
subclasses that change only their parameters), by an SB3 MLP actor, LQR or the filter alone,
through a filter the kernel steps, to :func:`sacclf_core.safety.kernel.rollout`: the actor in
float32, the filter's compiled step or the monitor's measurement, the plant's RK4 step, the learned
model's fit, k_eta's law and the episode's sums, with no Python between steps. Its records are the
Python path's up to the actor's float32 rounding (``tests/test_fast_eval.py``,
``benchmarks/results/eval.md``); an episode the kernel hands back reruns on the Python path, and
anything else returns None for the caller's Python path. Why and how it stays equal:
docs/design-notes.md#sacclf_core.training.fast_eval.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from sacclf_core.baselines import LQRController, ZeroController
from sacclf_core.evaluation import PolicyController, rollout_episodes
from sacclf_core.safety import kernel as _k
from sacclf_core.safety.mismatch import PRIOR
from sacclf_core.safety.report import VIOLATION_ATOL, VIOLATION_RTOL
from sacclf_core.safety.wrapper import CLFFilterWrapper, feature_terms
from sacclf_core.systems.base import ControlAffineSystem
from sacclf_core.systems.nct import NCT
from sacclf_core.systems.satellite import Satellite
from sacclf_core.telemetry import EpisodeAccumulator, EpisodeRecord

#: what the plant's step is made of: a subclass that overrides one of them is not the kernel's plant
PLANT_METHODS = ("true_dynamics", "bias", "state_cost", "is_diverged", "normalize_state", "canonical_state",
                 "saturate", "has_input_constraints")
_ACTIVATIONS = {"ReLU": _k.ACT_RELU, "Tanh": _k.ACT_TANH}


def plant_params(system: ControlAffineSystem) -> np.ndarray | None:
    """The true plant's parameters for the kernel (``tp`` of :data:`sacclf_core.safety.kernel.PLANT_SIZE`)
    of a built-in plant, or None."""
    model = system.compiled_model()
    cls = Satellite if isinstance(system, Satellite) else NCT if isinstance(system, NCT) else None
    if model is None or cls is None or model.kind not in _k.MODELS or system.has_input_constraints() \
            or not all(getattr(type(system), name) is getattr(cls, name) for name in PLANT_METHODS):
        return None
    biased = system.bias_name != "none"
    if cls is NCT:
        weak, drift = system.bias_name in ("weak-actuator", "both"), system.bias_name in ("drift", "both")
        tp = [biased, weak, system.actuator_gain, drift, system.drift]
    else:
        torque, inertia = system.bias_name in ("torque", "both"), system.bias_name in ("inertia", "both")
        tp = [biased, torque, *system.disturbance, inertia, *system.J_true]
    return np.array(tp, dtype=np.float64)


def actor_arrays(controller: Any) -> tuple[np.ndarray, np.ndarray, int] | None:
    """The actor of a :class:`PolicyController` as the kernel's (NW float32, LT, entries dropped from
    the observation's end), or None when it is not an MLP of Linear, ReLU and Tanh layers with a
    squashed Gaussian's mean."""
    if not isinstance(controller, PolicyController) or controller._layers is None or not controller._squashed_mean \
            or not controller.policy.squash_output:
        return None
    weights: list[np.ndarray] = []
    table: list[list[int]] = []
    offset = 0
    for layer in controller._layers:
        name = type(layer).__name__
        if name in ("Identity", "Flatten"):
            continue
        if name in _ACTIVATIONS:
            if not table or table[-1][4] != _k.ACT_NONE:
                return None
            table[-1][4] = _ACTIVATIONS[name]
            continue
        if not hasattr(layer, "weight") or layer.bias is None:
            return None
        w = layer.weight.detach().cpu().numpy().astype(np.float32).T.ravel()  # (in, out)
        b = layer.bias.detach().cpu().numpy().astype(np.float32)
        d_out, d_in = layer.weight.shape
        table.append([d_in, d_out, offset, offset + w.size, _k.ACT_NONE])
        weights += [w, b]
        offset += w.size + b.size
    if not table or table[-1][4] != _k.ACT_NONE:
        return None
    table[-1][4] = _k.ACT_TANH  # the deterministic action: tanh of the mean
    drop = int(getattr(controller._extract, "drop", 0))
    return np.concatenate(weights), np.array(table, dtype=np.int64), drop


def feedback_gain(controller: Any, system: ControlAffineSystem) -> np.ndarray | None:
    """K of a :func:`~sacclf_core.evaluation.state_feedback_controller` on ``LQRController`` (or 0
    on ``ZeroController``) without a trim input or input limits, for the kernel's u = sat(-K e); else None."""
    inner = getattr(controller, "controller", None)
    if isinstance(inner, LQRController) and inner._u_eq is None and not inner._limited:
        return inner.K
    if isinstance(inner, ZeroController) and not np.any(inner._u):
        return np.zeros((system.m, system.k))
    return None


def compiled_rollout(controller: Any, make_env: Callable[[], Any], *, episodes: int, seed: int,
                     on_step: Callable[[], None] | None = None) -> list[EpisodeRecord] | None:
    """``rollout_episodes(controller, make_env(), episodes=episodes, seed=seed)`` in one kernel call,
    or None when the kernel cannot run this evaluation (see the module doc).

    ``make_env()`` builds the evaluation's environment (the filter wrapper or the monitor on a
    ``ControlEnv``), whose filter's learned model every episode starts from. ``on_step`` is called
    once, after the evaluation (it takes milliseconds)."""
    env = make_env()
    plan = _plan(controller, env)
    if plan is None:
        return None
    base, flt, filtered = env.unwrapped, env.filter, isinstance(env, CLFFilterWrapper)
    p, kern = flt.params, flt.kernel
    tp, NW, LT, drop, K = plan
    X0 = np.empty((episodes, base.system.n))
    for i in range(episodes):
        base.reset(seed=seed + i)
        X0[i] = base.state
    M0, learn, kappa, bound_p = flt.model_args(p)
    floats = {"eta0": p.eta0, "beta": p.beta, "k_eps": p.k_eps, "kappa": kappa, "bound_p": bound_p,
              "omega_eta": p.omega_eta, "eps": p.eps, "k_eta_min": p.k_eta_min, "k_eta_max": p.k_eta_max,
              "lam": 1.0 - 1.0 / p.memory, "prior": PRIOR, "rtol": VIOLATION_RTOL, "atol": VIOLATION_ATOL}
    ints = {"filtered": filtered, "sampled": p.condition == "sampled", "learn": learn,
            "fit": filtered and p.model == "learned", "canonical": base.canonical_obs,
            "features": env.constraint_obs, "horizon": base.horizon, "substeps": base.substeps, "drop": drop,
            "linear": K.size > 0}
    D, center, _ = feature_terms(base)
    u_ref = base._u_ref if base._u_ref is not None else np.zeros(base.system.m)
    out = np.empty((episodes, _k.N_EPISODE))
    t0 = time.perf_counter()
    _k.rollout(kern.C, np.array(M0), X0, tp, np.array([float(floats[f]) for f in _k.ROLLOUT_FLOATS]),
               np.array([int(ints[f]) for f in _k.ROLLOUT_INTS], dtype=np.int64),
               np.clip(base.system.equilibrium_input(), flt._lo, flt._hi),
               np.array(u_ref, dtype=np.float64), np.array(base._R, dtype=np.float64), np.array(center),
               np.array(D, dtype=np.float64), NW, LT, *_action_box(controller, base.system.m), K, out)
    per_step = (time.perf_counter() - t0) / max(1.0, float(out[:, 1].sum())) if filtered else 0.0
    records = [_record(i, row, base.system.m, per_step) if row[0] == _k.OK
               else _python_episode(controller, make_env, seed, i) for i, row in enumerate(out)]
    if on_step is not None:
        on_step()
    return _numbered(records)


def _action_box(controller: Any, m: int) -> tuple[np.ndarray, np.ndarray]:
    """The actor's action space's bounds (float32, as SB3 unscales with them); [-1, 1] for state feedback."""
    space = getattr(controller, "space", None)
    if space is None:
        return -np.ones(m, dtype=np.float32), np.ones(m, dtype=np.float32)
    return np.asarray(space.low, dtype=np.float32), np.asarray(space.high, dtype=np.float32)


def _plan(controller: Any, env: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, np.ndarray] | None:
    """(tp, NW, LT, drop, K) of the kernel's call, or None when it cannot run this evaluation."""
    flt = getattr(env, "filter", None)
    base = getattr(env, "unwrapped", None)
    if flt is None or flt.kernel is None or not hasattr(base, "horizon") or not _k.AVAILABLE:
        return None
    p = flt.params
    if not (flt.kernel_takes(p) if isinstance(env, CLFFilterWrapper) else
            p.condition == "continuous" or p.predictor == "rk4"):
        return None
    plant = plant_params(base.system)
    if plant is None:
        return None
    K = feedback_gain(controller, base.system)
    if K is not None:
        none = np.zeros((1, 5), dtype=np.int64)
        return plant, np.zeros(1, dtype=np.float32), none, 0, np.ascontiguousarray(K, dtype=np.float64)
    actor = actor_arrays(controller)
    n_obs = int(np.prod(env.observation_space.shape))
    if actor is None or env.observation_space.shape != (n_obs,) or int(actor[1][0, 0]) != n_obs - actor[2]:
        return None
    return plant, *actor, np.zeros((0, 0))


def _record(i: int, row: np.ndarray, m: int, per_step: float) -> EpisodeRecord:
    """The record of the kernel's episode row: its sums through ``EpisodeAccumulator.finish``."""
    sums = dict(zip(_k.EPISODE_FIELDS, row.tolist(), strict=True))
    terminated = bool(sums.pop("terminated"))
    del sums["status"]
    length = int(sums["length"])
    acc = EpisodeAccumulator()
    acc.load_state_dict({**sums, "length": length, "du_count": max(length - 1, 0) * m, "solve_time": per_step * length})
    return acc.finish(episode=i, step=0, terminated=terminated)


def _python_episode(controller: Any, make_env: Callable[[], Any], seed: int, i: int) -> EpisodeRecord:
    """Episode i on the Python path, from the evaluation's starting model (a fresh environment has it)."""
    return replace(rollout_episodes(controller, make_env(), episodes=1, seed=seed + i)[0], episode=i)


def _numbered(records: list[EpisodeRecord]) -> list[EpisodeRecord]:
    """``step``: the steps over the evaluation up to each episode's end, as ``rollout_episodes`` counts."""
    out, step = [], 0
    for rec in records:
        step += rec.length
        out.append(replace(rec, step=step))
    return out


__all__ = ["PLANT_METHODS", "actor_arrays", "compiled_rollout", "feedback_gain", "plant_params"]
