"""The part of a checkpoint that makes a resumed run the same run: ``resume_state.pkl``.

Besides the model, the replay buffer, ``runner.json`` and ``filter.json``, checkpoint format 2
(:data:`CHECKPOINT_FORMAT`) saves every random stream, SB3's counters and next observation, how far
the current rollout got, the *pending step* (taken and reported, not yet stored or trained on: a
resume finishes it with :func:`finish_pending_step`), the filter's fallback counts and the episode's
telemetry. A format-1 checkpoint still loads, approximately. What each part is:
docs/design-notes.md#sacclf_core.training.resume_state.
"""

from __future__ import annotations

import copy
import pickle
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import should_collect_more_steps

from sacclf_core.training.checkpoint import CHECKPOINT_FORMAT, RESUME_KEYS, RESUME_STATE

#: SB3 attributes that decide what the next steps do (copied as they are at the checkpoint).
SB3_ATTRS = ("num_timesteps", "_episode_num", "_n_updates", "_current_progress_remaining", "_last_obs",
             "_last_original_obs", "_last_episode_starts", "_stats_window_size")
#: Locals of SB3's ``collect_rollouts`` that make up the pending step.
PENDING_LOCALS = ("buffer_actions", "new_obs", "rewards", "dones", "infos")


# --------------------------------------------------------------------------- random generators
def _generator_state(gen: np.random.Generator | None) -> dict[str, Any] | None:
    return None if gen is None else copy.deepcopy(gen.bit_generator.state)


def _set_generator(gen: np.random.Generator | None, state: dict[str, Any] | None) -> np.random.Generator | None:
    """``gen`` with ``state`` (in place when the bit generator kinds match, else a new generator)."""
    if state is None:
        return gen
    if gen is not None and type(gen.bit_generator).__name__ == state["bit_generator"]:
        gen.bit_generator.state = copy.deepcopy(state)
        return gen
    bitgen = getattr(np.random, state["bit_generator"])()
    bitgen.state = copy.deepcopy(state)
    return np.random.Generator(bitgen)


def capture_rng(model: Any, env: Any) -> dict[str, Any]:
    """Every random stream the training loop draws from, as plain picklable values."""
    base = env.unwrapped
    cuda = None
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        cuda = [bytes(s.numpy().tobytes()) for s in torch.cuda.get_rng_state_all()]
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": bytes(torch.get_rng_state().numpy().tobytes()),
        "torch_cuda": cuda,
        "env": _generator_state(getattr(base, "_np_random", None)),
        "model_action_space": _generator_state(getattr(model.action_space, "_np_random", None)),
        "env_action_space": _generator_state(getattr(env.action_space, "_np_random", None)),
        "warmup_rng": _generator_state(getattr(model, "warmup_rng", None)),
    }


def restore_rng(model: Any, env: Any, rng: dict[str, Any]) -> None:
    """Put back what :func:`capture_rng` saved."""
    random.setstate(rng["python"])
    np.random.set_state(rng["numpy"])
    torch.set_rng_state(torch.frombuffer(bytearray(rng["torch"]), dtype=torch.uint8))
    if rng.get("torch_cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([torch.frombuffer(bytearray(s), dtype=torch.uint8) for s in rng["torch_cuda"]])
    base = env.unwrapped
    if rng["env"] is not None:
        base.np_random = _set_generator(getattr(base, "_np_random", None), rng["env"])
    for space, key in ((model.action_space, "model_action_space"), (env.action_space, "env_action_space")):
        if rng[key] is not None:
            space._np_random = _set_generator(getattr(space, "_np_random", None), rng[key])
    if rng.get("warmup_rng") is not None and hasattr(model, "warmup_rng"):
        model.warmup_rng = _set_generator(model.warmup_rng, rng["warmup_rng"])


# --------------------------------------------------------------------------- SB3 state
def capture_sb3(model: Any) -> dict[str, Any]:
    out = {name: copy.deepcopy(getattr(model, name, None)) for name in SB3_ATTRS}
    out["ep_info_buffer"] = None if model.ep_info_buffer is None else list(model.ep_info_buffer)
    out["ep_success_buffer"] = None if model.ep_success_buffer is None else list(model.ep_success_buffer)
    return out


def restore_sb3(model: Any, sb3: dict[str, Any]) -> None:
    from collections import deque

    for name in SB3_ATTRS:
        if name in sb3 and not (name.startswith("_last") and sb3[name] is None):  # None: saved before any step
            setattr(model, name, copy.deepcopy(sb3[name]))
    window = int(sb3.get("_stats_window_size") or 100)
    for name in ("ep_info_buffer", "ep_success_buffer"):
        if sb3.get(name) is not None:
            setattr(model, name, deque(sb3[name], maxlen=window))


def train_freq_tuple(freq: TrainFreq) -> tuple[int, str]:
    return int(freq.frequency), TrainFrequencyUnit(freq.unit).value


def rollout_done(freq: tuple[int, str], steps: int, episodes: int) -> bool:
    """Whether SB3's rollout of ``train_freq`` ends after ``steps`` steps and ``episodes`` episodes."""
    return not should_collect_more_steps(TrainFreq(freq[0], TrainFrequencyUnit(freq[1])), steps, episodes)


def remaining_train_freq(freq: tuple[int, str], steps: int, episodes: int) -> TrainFreq:
    """The rollout that completes one of ``train_freq`` of which ``steps``/``episodes`` are done."""
    n, unit = freq
    done = steps if unit == TrainFrequencyUnit.STEP.value else episodes
    return TrainFreq(max(n - done, 1), TrainFrequencyUnit(unit))


def capture_pending(loc: dict[str, Any], rollout: dict[str, int], done_rollout: bool) -> dict[str, Any]:
    """The step SB3 has taken but not yet stored, from ``collect_rollouts``' locals."""
    out = {name: copy.deepcopy(loc[name]) for name in PENDING_LOCALS}
    out["rollout"] = dict(rollout)
    out["rollout_done"] = bool(done_rollout)
    return out


def finish_pending_step(model: Any, pending: dict[str, Any], *, log_interval: int = 1) -> None:
    """Do what SB3's ``collect_rollouts`` and ``learn`` do after the callback of the pending step.

    In order: the episode-info buffer, the replay-buffer transition (``_store_transition``, which
    also moves ``_last_obs`` on), the schedule's progress, ``_on_step``, the episode counter and
    its log dump when the step ended an episode, and the gradient update when the step completed
    a rollout (``OffPolicyAlgorithm.learn``: ``num_timesteps > learning_starts``).
    """
    infos, dones = pending["infos"], pending["dones"]
    model._update_info_buffer(infos, dones)
    model._store_transition(model.replay_buffer, pending["buffer_actions"], pending["new_obs"], pending["rewards"],
                            dones, infos)
    model._update_current_progress_remaining(model.num_timesteps, model._total_timesteps)
    model._on_step()
    for done in dones:
        if done:
            model._episode_num += 1
            if model.action_noise is not None:
                model.action_noise.reset()
            if log_interval is not None and model._episode_num % log_interval == 0:
                model.dump_logs()
    if pending["rollout_done"] and model.num_timesteps > 0 and model.num_timesteps > model.learning_starts:
        steps = pending["rollout"]["steps"] * model.env.num_envs
        gradient_steps = model.gradient_steps if model.gradient_steps >= 0 else steps
        if gradient_steps > 0:
            model.train(batch_size=model.batch_size, gradient_steps=gradient_steps)


# --------------------------------------------------------------------------- the file
def write_resume_state(path: Path, state: dict[str, Any]) -> None:
    missing = [k for k in RESUME_KEYS if k not in state]
    if missing:
        raise ValueError(f"resume state lacks {', '.join(missing)}")
    with open(path, "wb") as f:
        pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)


def read_resume_state(path: Path) -> dict[str, Any]:
    with open(path, "rb") as f:
        return pickle.load(f)  # the run's own checkpoint (verify_checkpoint read it)


__all__ = [
    "CHECKPOINT_FORMAT",
    "RESUME_KEYS",
    "RESUME_STATE",
    "capture_pending",
    "capture_rng",
    "capture_sb3",
    "finish_pending_step",
    "read_resume_state",
    "remaining_train_freq",
    "restore_rng",
    "restore_sb3",
    "rollout_done",
    "train_freq_tuple",
    "write_resume_state",
]
