"""Saving a run's checkpoint, and restoring a resumed run to where one left it.

:func:`write_checkpoint` saves the model, the replay buffer, the filter's and the runner's state
and, for an exact continuation, the random streams, SB3's counters and the step SB3 has taken but
not stored (:mod:`~sacclf_core.training.resume_state`). :func:`load_model` and
:func:`restore_at_start` are the two halves of a resume: the model when the runner is built
(:meth:`~sacclf_core.training.runner.Runner.from_checkpoint`), the rest once SB3's ``learn`` has
reset the environment. They work on the :class:`~sacclf_core.training.runner.Runner`'s state.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from sacclf_core.telemetry import StepRecord
from sacclf_core.training import resume_state as rs
from sacclf_core.training.record import prune_checkpoints, write_json_atomic
from sacclf_core.training.run_state import RunState
from sacclf_core.training.sacclf import SACCLF
from sacclf_core.training.selection import SELECTION_FILE, PolicySelection

log = logging.getLogger(__name__)


def load_model(runner: RunState) -> SACCLF:
    """The checkpoint's model and replay buffer; the runner's counters and what restore_at_start needs."""
    ckpt = runner._resumed_from
    assert ckpt is not None  # checked by check_run_dir
    model = SACCLF.load(ckpt / "model.zip", env=runner.vec_env, device=runner.config.sac.device)
    model.fast_update = runner.config.sac.fast_update  # the run's setting (a checkpoint may predate the field)
    state = json.loads((ckpt / "runner.json").read_text())
    buffer = ckpt / "replay_buffer.pkl"
    if buffer.is_file():
        model.load_replay_buffer(buffer)
    else:
        model.learning_starts = state["step"] + runner.config.sac.batch_size
        log.warning("checkpoint %s has no replay buffer; refilling %d steps before updates resume",
                    ckpt, runner.config.sac.batch_size)
    runner._restore = {"runner": state, "filter": json.loads((ckpt / "filter.json").read_text()),
                       "exact": None, "approximate": None}
    fmt = int(state.get("format", 1))
    if fmt >= 2:
        runner._restore["exact"] = rs.read_resume_state(ckpt / rs.RESUME_STATE)
    else:
        runner._restore["approximate"] = (
            f"checkpoint {ckpt} is in format 1 (written before random-number states, SB3's counters and "
            f"the pending step were saved); the run resumes from its model, buffer, plant and filter state, "
            f"but its continuation is approximate, not the one the uninterrupted run takes")
        log.warning("%s", runner._restore["approximate"])
    if not buffer.is_file():
        runner._restore["approximate"] = runner._restore["approximate"] or (
            f"checkpoint {ckpt} has no replay buffer; the continuation is approximate")
    if (ckpt / SELECTION_FILE).is_file():
        runner.selection = PolicySelection.load(ckpt / SELECTION_FILE)
    runner._step = int(state["step"])
    runner._episodes = int(state["episodes"])
    runner._violations = int(state["violations"])
    runner._slack_steps = int(state["slack_steps"])
    runner._last_cost = float(state["last_cost"]) if state["last_cost"] is not None else math.nan
    runner._step_at_start = runner._step
    return model


def restore_at_start(runner: RunState) -> None:
    """Put the run back where the checkpoint left it (resume only).

    SB3's ``learn`` has reset the environment and reseeded everything by now; this undoes
    that. A format-2 checkpoint (:mod:`~sacclf_core.training.resume_state`) then also gets its
    random streams, SB3 counters, rollout progress and pending step back, so the run goes on
    exactly; a format-1 one only gets the plant, the filter and the counters.
    """
    if runner._restore is None:
        return
    r, f, exact = runner._restore["runner"], runner._restore["filter"], runner._restore["exact"]
    # a checkpoint saved before the first step: keep the episode SB3 has just started (the plant
    # state in runner.json is the constructor's placeholder)
    fresh = exact is not None and exact["sb3"].get("_last_obs") is None
    base = runner.env.base
    x = np.asarray(r["env_state"], dtype=np.float64)
    placed = not fresh and x.shape == (runner.system.n,) and np.all(np.isfinite(x))
    if placed:
        base.state = x
        base.steps = int(r["env_steps"])
        runner._accs[0].load_state_dict(r.get("accumulator"))
    runner.filter.load_state_dict(f)
    if placed:  # the observation of the restored state, as the training env forms it (format 2 overrides it)
        obs = base._obs()
        extend = getattr(runner.env, "_observe", None)  # a wrapper that appends to the plant's observation
        obs = (extend(obs) if callable(extend) else obs)[None, :]
        runner.model._last_obs = obs
        runner.model._last_original_obs = obs
    runner.model._episode_num = runner._episodes
    runner._restore = None
    if exact is None:
        return
    model = runner.model
    rs.restore_sb3(model, exact["sb3"])
    rs.restore_rng(model, runner.env, exact["rng"])
    runner.filter.fallbacks.restore(exact["fallbacks"])
    with runner._lock:
        runner._kick = exact.get("kick")
    for rec in exact["telemetry"]:
        runner.telemetry.push_step(rec)
    freq = tuple(exact["train_freq"])
    model.train_freq = rs.remaining_train_freq(freq, 0, 0)  # the configured one (a save may hold a shortened one)
    pending, rollout = exact["pending"], exact["rollout"]
    if pending is not None:
        rs.finish_pending_step(model, pending)
        rollout = {"steps": 0, "episodes": 0} if pending["rollout_done"] else pending["rollout"]
    if rollout["steps"] or rollout["episodes"]:  # the first rollout completes the interrupted one
        runner._train_freq = freq
        runner._rollout_offset = (int(rollout["steps"]), int(rollout["episodes"]))
        model.train_freq = rs.remaining_train_freq(freq, *runner._rollout_offset)


def after_rollout(runner: RunState) -> None:
    """A rollout completed: the next one has the configured ``train_freq`` again."""
    if runner._train_freq is not None:
        runner.model.train_freq = rs.remaining_train_freq(runner._train_freq, 0, 0)
        runner._train_freq = None
    runner._rollout_offset = (0, 0)


def resume_event_data(runner: RunState) -> dict[str, Any]:
    if runner._resumed_from is None or runner._restore is None:
        return {}
    why = runner._restore["approximate"]
    return {"exact": why is None, **({"approximate": why} if why else {})}


def rollout_progress(runner: RunState, loc: dict[str, Any]) -> tuple[dict[str, int], bool]:
    """Steps and episodes of the current rollout (with the reported step), and whether it ends there."""
    done = sum(bool(d) for d in loc["dones"])
    steps = runner._rollout_offset[0] + int(loc["num_collected_steps"])
    episodes = runner._rollout_offset[1] + int(loc["num_collected_episodes"]) + done
    freq = runner._train_freq or rs.train_freq_tuple(runner.model.train_freq)
    return {"steps": steps, "episodes": episodes}, rs.rollout_done(freq, steps, episodes)


def write_checkpoint(runner: RunState) -> Path:
    root = runner.out_dir / "checkpoints"
    root.mkdir(exist_ok=True)
    step = int(runner.model.num_timesteps)
    final = root / f"step_{step:010d}"
    tmp = root / f".tmp_step_{step:010d}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    runner.record.flush()  # the traces up to this step are on disk before the checkpoint that names them
    model = runner.model
    freq = runner._train_freq or rs.train_freq_tuple(model.train_freq)
    shortened, model.train_freq = model.train_freq, rs.remaining_train_freq(freq, 0, 0)
    try:
        model.save(tmp / "model.zip")
    finally:
        model.train_freq = shortened
    if runner.config.save_replay_buffer:
        model.save_replay_buffer(tmp / "replay_buffer.pkl")
    write_json_atomic(tmp / "filter.json", runner.filter.state_dict())
    if runner.selection.history or runner.selection.has_choice:
        runner.selection.save(tmp / SELECTION_FILE)
    loc = runner._step_locals
    pending, rollout = None, {"steps": 0, "episodes": 0}
    if loc is not None:
        rollout, ends = rollout_progress(runner, loc)
        pending = rs.capture_pending(loc, rollout, ends)
    rs.write_resume_state(tmp / rs.RESUME_STATE, {
        "format": rs.CHECKPOINT_FORMAT, "rng": rs.capture_rng(model, runner.env), "sb3": rs.capture_sb3(model),
        "train_freq": freq, "rollout": rollout, "pending": pending, "fallbacks": runner.filter.fallbacks.as_dict(),
        "telemetry": episode_telemetry(runner), "kick": runner._kick,  # a kick queued for the next step
    })
    with runner._lock:
        state = {
            "format": rs.CHECKPOINT_FORMAT,
            "step": step, "episodes": runner._episodes, "violations": runner._violations,
            "slack_steps": runner._slack_steps,
            "last_cost": None if math.isnan(runner._last_cost) else runner._last_cost,
            "env_state": runner.env.base.state.tolist(), "env_steps": int(runner.env.base.steps),
            "accumulator": runner._accs[0].state_dict(),
        }
    write_json_atomic(tmp / "runner.json", state)
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    write_json_atomic(root / "latest.json", {"dir": final.name, "step": step})
    prune_checkpoints(root, final)
    runner._last_checkpoint = final
    runner.record.event("checkpoint", step, path=str(final.relative_to(runner.out_dir)))
    return final


def episode_telemetry(runner: RunState) -> list[StepRecord]:
    """The telemetry step records of the episode in progress (a resumed dashboard redraws them)."""
    tel = runner.telemetry
    _, recent = tel.read_steps(max(tel.steps_pushed - runner.env.base.horizon, 0))
    return [r for r in recent if r.episode == runner._episodes]

__all__ = ["after_rollout", "episode_telemetry", "load_model", "restore_at_start", "resume_event_data",
           "rollout_progress", "write_checkpoint"]
