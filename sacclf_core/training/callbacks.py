"""The run loop as SB3 callbacks: each job of a training step in its own callback.

:func:`run_loop` composes them, in this order, after every environment step SB3 takes:
:class:`ResumeRestore`, :class:`StepRecorder`, :class:`LiveControls`, :class:`PeriodicEvaluation`,
:class:`PolicySelectionEvaluation`, :class:`Checkpoints`, :class:`PauseAndStop`, then the runner's
``extra_callbacks`` (none unless a caller adds them). They share the runner's state
(:class:`~sacclf_core.training.run_state.RunState`), which the runner's control methods change
from other threads. What each does, and how an evaluation applies live filter
parameters between its steps: docs/design-notes.md#sacclf_core.training.callbacks.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from sacclf_core.safety.guard import record_fallback
from sacclf_core.safety.report import StepReport
from sacclf_core.telemetry import EpisodeRecord, StepRecord
from sacclf_core.training.run_state import RunState
from sacclf_core.training.vec_env import crossed

log = logging.getLogger(__name__)


class RunnerCallback(BaseCallback):
    """One job of the runner's step; ``runner`` holds the state it reads and changes."""

    def __init__(self, runner: RunState) -> None:
        super().__init__(verbose=0)
        self.runner = runner

    def _on_step(self) -> bool:
        return True


class ResumeRestore(RunnerCallback):
    """A resumed run's state at the start; the configured ``train_freq`` after the first rollout."""

    def _on_training_start(self) -> None:
        self.runner._on_training_start()

    def _on_rollout_end(self) -> None:
        self.runner._on_rollout_end()


class StepRecorder(RunnerCallback):
    """What the step was: fallback events, episode metrics, telemetry, trace and counters."""

    def _on_training_start(self) -> None:
        """The episode each environment is in, numbered as they start (after a resume's counters
        are back), and the next episode's number."""
        r, n = self.runner, self.runner.n_envs
        r._ep_ids, r._next_ep = [r._episodes + i for i in range(n)], r._episodes + n
        self._model = r.filter.model_in_use()
        r.record.event("filter_model", r._step, model=self._model, samples=r.filter.mismatch.samples)
        self._first = True

    def _on_step(self) -> bool:
        r, loc = self.runner, self.locals
        last = int(r.model.num_timesteps)
        n = len(loc["infos"])  # environments: their steps are numbered last - n + 1 .. last, in order
        for i in range(n):
            self._record(i, last - n + 1 + i, loc["infos"][i], bool(loc["dones"][i]), float(loc["rewards"][i]))
        with r._lock:
            r._step = last
            if last % 32 < n or len(r._rate) < 2:
                r._rate.append((time.monotonic(), last))
        if (model := r.filter.model_in_use()) != self._model:  # e.g. the learned model has its data
            self._model = model
            r.record.event("filter_model", last, model=model, samples=r.filter.mismatch.samples)
        if self._first:  # the run's start, timed (sacclf_core.training.startup)
            self._first = False
            r._startup.first_step(r.record, last)
        return True

    def _record(self, i: int, step: int, info: dict, done: bool, reward: float) -> None:
        """Environment i's step ``step``: its fallback, its episode's metrics, telemetry (the first
        environment's steps: the dashboard follows one plant), trace and the run's counters."""
        r = self.runner
        flt: StepReport = info["filter"]
        terminated = done and not info.get("TimeLimit.truncated", False)
        if flt.fallback:  # a documented filter fallback (sacclf_core.safety.guard) -> events.jsonl
            record_fallback(r.record, step, flt, r.filter.fallbacks)
        acc = r._accs[i]
        acc.add_report(flt, state_cost=info["state_cost"], reward=reward)
        tel, cfg = r.telemetry, r.config
        want_tel, want_trace = i == 0 and tel.wants(step), step % cfg.trace_decimate == 0
        if want_tel or want_trace:
            rec = StepRecord.of(flt, info, step=step, episode=r._ep_ids[i], reward=reward)
            if want_tel:
                tel.push_step(rec)
            if want_trace:
                r.record.step(rec)
        ep: EpisodeRecord | None = None
        if done:
            ep = acc.finish(episode=r._ep_ids[i], step=step, terminated=terminated)
            acc.reset()
            tel.push_episode(ep)
            r.record.episode(ep)
            self._log_episode(ep)
        with r._lock:
            r._violations += bool(flt.violated)
            r._slack_steps += bool(flt.slack > 0.0)
            if ep is not None:
                r._episodes += 1
                r._last_cost = ep.cost_J
                r._ep_ids[i], r._next_ep = r._next_ep, r._next_ep + 1

    def _log_episode(self, ep: EpisodeRecord) -> None:
        lg = self.runner.model.logger
        lg.record("rollout/cost_J", ep.cost_J)
        lg.record("rollout/return", ep.return_)
        lg.record("rollout/ep_len", ep.length)
        lg.record("clf/violation_rate", ep.violation_rate)
        lg.record("clf/slack_sum", ep.slack_sum)
        lg.record("clf/slack_rate", ep.slack_rate)
        lg.record("clf/intervention_rate", ep.intervention_rate)
        lg.record("clf/eta_min", ep.eta_min)
        lg.record("clf/eta_max", ep.eta_max)
        lg.record("clf/solve_time_mean", ep.solve_time_mean)
        lg.record("control/smoothness", ep.smoothness)
        lg.record("control/total_variation", ep.total_variation)


class LiveControls(RunnerCallback):
    """Filter parameters set during the run take effect; a queued kick disturbs the plant."""

    def _on_step(self) -> bool:
        r = self.runner
        r._apply_pending()
        if r._kick is not None:
            self._apply_kick(int(r.model.num_timesteps), self.locals)
        return True

    def _apply_kick(self, step: int, loc: dict[str, Any]) -> None:
        """Add a queued :meth:`~sacclf_core.training.runner.Runner.kick` to the plant state (between two steps)."""
        r = self.runner
        with r._lock:
            request = r._kick
            if request is None or bool(loc["dones"][0]):  # just reset: kick the new episode's next step
                return
            r._kick = None
        base = r.env.base
        x_before = np.asarray(base.state, dtype=np.float64).copy()
        x_after = r.system.kick_state(x_before, np.asarray(request["delta"], dtype=np.float64))
        base.state = x_after
        obs = base._obs()
        observe = getattr(r.env, "_observe", None)  # the wrapper's own observation (e.g. the constraint)
        loc["new_obs"][0] = observe(obs) if observe is not None else obs  # SB3 acts on, and stores, the kicked state
        V = [r.clf.V(r.system.error(x)) for x in (x_before, x_after)]
        r.record.event("kick", step, episode=r._episodes, t=float(base.steps * base.dt), size=request["size"],
                       delta=request["delta"], x_before=x_before.tolist(), x_after=x_after.tolist(),
                       V_before=V[0], V_after=V[1])
        log.info("kick of size %g after step %d: V %.4g -> %.4g", request["size"], step, V[0], V[1])


class PeriodicEvaluation(RunnerCallback):
    """The deterministic policy on the shared start states every ``eval_interval`` steps (``evaluations.jsonl``)."""

    def _on_step(self) -> bool:
        r = self.runner
        step = int(r.model.num_timesteps)
        if crossed(step, r.config.eval_interval, r.n_envs):
            self._evaluate(step)
        return True

    def _evaluate(self, step: int) -> None:
        from sacclf_core.training.evaluate import SHARED_EVAL_SEED, evaluate_policy, summarize

        r = self.runner
        t0, c0 = time.monotonic(), time.thread_time()
        recs = evaluate_policy(r.model, r.system, r.clf, r.config, episodes=r.config.eval_episodes,
                               use_filter=r.config.use_filter, params=r.filter.params, seed=SHARED_EVAL_SEED,
                               on_step=r._apply_pending, mismatch=r.filter.mismatch)
        mean = summarize(recs)
        timing = {"eval_seconds": time.monotonic() - t0, "eval_cpu_seconds": time.thread_time() - c0}
        r.record.evaluation(step, {"use_filter": r.config.use_filter, **mean, **timing})
        for k in ("cost_J", "return_", "violation_rate", "slack_rate"):
            r.model.logger.record(f"eval/{k}", mean[k])


class PolicySelectionEvaluation(RunnerCallback):
    """Every ``learn.select_every`` steps, the deterministic policy on the selection's own start
    states; the best actor so far is kept (:mod:`sacclf_core.training.selection`)."""

    def _on_step(self) -> bool:
        r = self.runner
        step = int(r.model.num_timesteps)
        if crossed(step, r.config.learn.select_every, r.n_envs):
            self._select(step)
        return True

    def _select(self, step: int) -> None:
        consider_policy(self.runner, step)


def consider_policy(r: RunState, step: int, *, end: bool = False) -> None:
    """Evaluate the model's deterministic policy on the selection starts; keep it if it is the best
    (``end``: as the run segment's last policy, :meth:`PolicySelection.consider_end`)."""
    from sacclf_core.training.evaluate import evaluate_policy, summarize
    from sacclf_core.training.selection import SELECT_SEED

    recs = evaluate_policy(r.model, r.system, r.clf, r.config, episodes=r.config.learn.select_episodes,
                           use_filter=r.config.use_filter, params=r.filter.params, seed=SELECT_SEED,
                           on_step=r._apply_pending, mismatch=r.filter.mismatch)
    score = float(summarize(recs)["return_"])
    if end:
        r.selection.consider_end(step, score, r.model.actor)
    elif r.selection.consider(step, score, r.model.actor):
        r.record.event("policy_selected", step, score=score)


def consider_last_policy(r: RunState) -> None:
    """At the end of a run with policy selection: the last policy is a candidate too, evaluated
    unless the run's last step already was."""
    step = int(r.model.num_timesteps)
    if r.config.learn.select_every and not (r.selection.history and r.selection.history[-1][0] == step):
        consider_policy(r, step, end=True)


class Checkpoints(RunnerCallback):
    """A checkpoint every ``checkpoint_interval`` steps, and one whenever another thread requests it."""

    def _on_step(self) -> bool:
        r = self.runner
        step = int(r.model.num_timesteps)
        req = r._ckpt_request
        if crossed(step, r.config.checkpoint_interval, r.n_envs) or req is not None:
            r._write_checkpoint()
            if req is not None:
                r._ckpt_request = None
                req.set()
        return True


class PauseAndStop(RunnerCallback):
    """Hold between two steps while paused (still serving parameter changes and checkpoint
    requests); end the run after a stop, with a checkpoint."""

    def _on_step(self) -> bool:
        r = self.runner
        step = int(r.model.num_timesteps)
        if not r._run_event.is_set() and not r._stop.is_set():
            self._hold(step)
        if r._stop.is_set() and step < r.config.total_steps:
            r._write_checkpoint()
            r.record.event("stop", step)
            return False
        return True  # a stop at the last step lets SB3 finish it (transition, update) like any run

    def _hold(self, step: int) -> None:
        r = self.runner
        r.record.event("pause", step)
        log.info("paused at step %d", step)
        while not r._run_event.wait(0.05):
            r._apply_pending()
            req = r._ckpt_request
            if req is not None:
                r._write_checkpoint()
                r._ckpt_request = None
                req.set()
        r._apply_pending()
        r._rate.clear()
        if not r._stop.is_set():
            r.record.event("resume", step)
            log.info("resumed at step %d", step)


class RunLoop(CallbackList):
    """The callbacks of :func:`run_loop`; while they run, the runner sees SB3's locals of the step
    (a checkpoint saves the step SB3 has taken but not yet stored)."""

    def __init__(self, runner: RunState, callbacks: list[BaseCallback]) -> None:
        super().__init__(callbacks)
        self.runner = runner

    def _on_step(self) -> bool:
        self.runner._step_locals = self.locals
        try:
            return super()._on_step()
        finally:
            self.runner._step_locals = None


def run_loop(runner: RunState) -> RunLoop:
    """Every callback of a run, in the order of the module's list, then the runner's ``extra_callbacks``."""
    jobs = (ResumeRestore, StepRecorder, LiveControls, PeriodicEvaluation, PolicySelectionEvaluation, Checkpoints,
            PauseAndStop)
    return RunLoop(runner, [job(runner) for job in jobs] + list(runner.extra_callbacks))


__all__ = [
    "Checkpoints",
    "LiveControls",
    "PauseAndStop",
    "PeriodicEvaluation",
    "PolicySelectionEvaluation",
    "ResumeRestore",
    "RunLoop",
    "RunnerCallback",
    "StepRecorder",
    "consider_last_policy",
    "consider_policy",
    "run_loop",
]
