"""The runner: one training run built from a :class:`~sacclf_core.config.RunConfig`.

Headless (``run()`` in the caller's thread) and under the dashboard (``start()`` in a background
thread) go through exactly the same code; the dashboard only reads telemetry and calls
``pause``/``resume``/``stop``/``set_filter_params``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.logger import configure
from stable_baselines3.common.utils import LinearSchedule

from sacclf_core.config import FilterParams, RunConfig
from sacclf_core.errors import ConfigError, SacClfError
from sacclf_core.telemetry import EpisodeAccumulator, Telemetry
from sacclf_core.training import save_restore
from sacclf_core.training.build import build_clf, build_env, build_system, observes_constraint
from sacclf_core.training.callbacks import consider_last_policy, run_loop
from sacclf_core.training.checkpoint import verify_checkpoint
from sacclf_core.training.projection import FilterAwarePolicy
from sacclf_core.training.record import (
    RunRecord,
    check_run_dir,
    latest_checkpoint,
    load_config_dict,
    prepare_run_dir,
    read_episodes_csv,
    truncate_after,
    write_json_atomic,
)
from sacclf_core.training.sacclf import SACCLF
from sacclf_core.training.selection import PolicySelection
from sacclf_core.training.startup import Startup
from sacclf_core.training.status import RunStatus, RunSummary
from sacclf_core.training.vec_env import refuse_kick, run_vec_env

log = logging.getLogger(__name__)

STATES = ("created", "running", "paused", "stopping", "finished", "failed")
#: largest kick :meth:`Runner.kick` accepts: satellite angular-velocity impulse in rad/s, NCT state jump.
KICK_MAX = {"satellite": 2.0, "nct": 4.0}


class Runner:
    """Build, run, pause, steer and checkpoint one SAC-CLF (or plain SAC) training run.

    Args:
        config: the run; with ``resume=True`` it may be ``None`` (the run directory's
            ``config.json`` is used).
        out_dir: the run directory (see :mod:`sacclf_core.training.record`).
        telemetry: a stream to push into; a new one (``config.telemetry_decimate``) otherwise.
        resume: continue the run in ``out_dir`` from its latest checkpoint.
        overwrite: replace an existing ``out_dir``.

    Building a runner builds the plant, the filter and the model and writes nothing: the run
    directory is prepared when the run starts (:meth:`run`, :meth:`start`, or a first
    :meth:`save_checkpoint` or parameter change). :meth:`from_checkpoint` builds the runner that
    continues a run (``resume=True`` is the same).

    Raises:
        ConfigError: ``out_dir`` exists without ``resume``/``overwrite``, or ``resume`` finds no
            checkpoint.

    Example:
        >>> from sacclf_core.config import RunConfig
        >>> runner = Runner(RunConfig.for_env("nct", total_steps=400), "runs/demo")  # doctest: +SKIP
        >>> summary = runner.run()                                                  # doctest: +SKIP
    """

    def __init__(self, config: RunConfig | None, out_dir: str | Path, *, telemetry: Telemetry | None = None,
                 resume: bool = False, overwrite: bool = False) -> None:
        self._startup = Startup()  # the run's start, timed from here (sacclf_core.training.startup)
        self.out_dir = Path(out_dir)
        check_run_dir(self.out_dir, resume=resume, overwrite=overwrite)
        self._overwrite = overwrite
        stored = RunConfig.from_dict(load_config_dict(self.out_dir)) if resume else None
        if config is None and stored is None:
            raise ConfigError("config is required unless resume=True")
        config = stored if config is None else config
        if not isinstance(config, RunConfig):
            raise ConfigError(f"config must be a RunConfig, got {type(config).__name__}")
        self.config = config
        self._resumed_from = latest_checkpoint(self.out_dir) if resume else None
        if self._resumed_from is not None:  # a damaged checkpoint is refused before the run dir is touched
            verify_checkpoint(self._resumed_from)
        self.telemetry = telemetry if telemetry is not None else Telemetry(decimate=config.telemetry_decimate)

        torch.set_num_threads(config.sac.torch_threads)
        self.system = build_system(config.env)
        self.clf = build_clf(self.system, config.clf)
        self.env = build_env(self.system, self.clf, config.env, config.filter, use_filter=config.use_filter,
                             constraint_obs=observes_constraint(config))
        self.filter = self.env.filter
        self.vec_env = run_vec_env(self, stored, resume=resume)  # sets n_envs (vec_env.py)

        self._lock = threading.Lock()
        self._run_event = threading.Event()
        self._run_event.set()
        self._stop = threading.Event()
        self._done = threading.Event()
        self._pending: FilterParams | None = None
        self._kick: dict[str, Any] | None = None
        self._state = "created"
        self._error: str | None = None
        self._thread: threading.Thread | None = None
        self._summary: RunSummary | None = None
        self.selection = PolicySelection()
        self._step = 0
        self._episodes = 0
        self._violations = self._slack_steps = 0
        self._last_cost = math.nan
        self._rate: deque[tuple[float, int]] = deque(maxlen=20)
        self._t_start = time.monotonic()
        self._step_at_start = 0
        self._accs = [EpisodeAccumulator() for _ in range(self.n_envs)]  # one per environment
        self._ep_time = 0.0
        self._restore: dict[str, Any] | None = None
        self._step_locals: dict[str, Any] | None = None  # SB3's locals while a step is being reported
        self._rollout_offset = (0, 0)  # steps, episodes of the current rollout done before a resume
        self._train_freq: tuple[int, str] | None = None  # the configured one while a resume shortens it
        self._last_checkpoint: Path | None = None
        self._ckpt_request: threading.Event | None = None
        self._train_ident: int | None = None
        self._open_lock = threading.Lock()
        #: the run record; opened, with the run directory, when the run starts (see :meth:`_open`)
        self.record: RunRecord | None = None
        #: SB3 callbacks a caller adds, run after the run loop's own every step (e.g. a benchmark's snapshots)
        self.extra_callbacks: list[Any] = []

        self.model = self._load_model() if resume else self._new_model()
        self.model.warmup_sampler = self._warmup_sampler()  # not saved with the model: it holds the env
        self._startup.mark("built")

    @classmethod
    def from_checkpoint(cls, out_dir: str | Path, *, config: RunConfig | None = None,
                        telemetry: Telemetry | None = None) -> Runner:
        """The run in ``out_dir``, to continue from its latest checkpoint (``sacclf train --resume``).

        Reads the run's ``config.json`` (unless ``config`` is given, e.g. with a new
        ``total_steps``), verifies the checkpoint and loads its model and replay buffer; like
        ``Runner(...)``, it writes nothing before the run starts.

        Raises:
            ConfigError: ``out_dir`` holds no complete checkpoint.
            CheckpointError: the checkpoint is damaged.
        """
        return cls(config, out_dir, telemetry=telemetry, resume=True)

    def _open(self) -> None:
        """Prepare the run directory and open the run record, once, before the run's first write.

        A new run's directory is created (emptied first with ``overwrite``); a resumed run's
        records are cut back to its checkpoint. Then ``config.json``, the record and the
        TensorBoard segment (``tb/part<N>``) are set up.
        """
        with self._open_lock:
            if self.record is not None:
                return
            resumed = self._resumed_from is not None
            prepare_run_dir(self.out_dir, resume=resumed, overwrite=self._overwrite)
            write_json_atomic(self.out_dir / "config.json", self.config.to_dict())
            if resumed:
                step = json.loads((self._resumed_from / "runner.json").read_text())["step"]
                truncate_after(self.out_dir, int(step))
            record = RunRecord(self.out_dir, trace_decimate=self.config.trace_decimate)
            tb = self.out_dir / "tb"
            self._segment = len(list(tb.glob("part*"))) if tb.exists() else 0
            self.model.set_logger(configure(str(tb / f"part{self._segment}"), ["tensorboard", "csv"]))
            if resumed:
                self.telemetry.extend_episodes(read_episodes_csv(self.out_dir / "episodes.csv")[-1000:])
            self.record = record

    # ------------------------------------------------------------------ construction
    def _sac_kwargs(self) -> dict[str, Any]:
        s, decay = self.config.sac, self.config.learn.lr_decay
        # SB3 evaluates the schedule at its progress remaining, 1 - num_timesteps / total_timesteps
        rate = LinearSchedule(s.learning_rate, s.learning_rate * (1.0 - decay), 1.0) if decay else s.learning_rate
        return dict(
            learning_rate=rate, buffer_size=s.buffer_size, learning_starts=s.learning_starts,
            batch_size=s.batch_size, tau=s.tau, gamma=s.gamma, train_freq=s.train_freq,
            gradient_steps=s.gradient_steps, ent_coef=s.ent_coef, target_entropy=s.target_entropy,
            policy_kwargs={"net_arch": list(s.net_arch)}, device=s.device,
        )

    def _new_model(self) -> SACCLF:
        cfg = self.config
        kwargs = self._sac_kwargs()
        policy: Any = "MlpPolicy"
        if observes_constraint(cfg):  # the update sees the filter (sacclf_core.training.projection)
            policy = FilterAwarePolicy
            kwargs["policy_kwargs"].update(proposal_penalty=cfg.learn.proposal_penalty,
                                           constraint_input=cfg.learn.constraint_input)
        return SACCLF(policy, self.vec_env, store_action=cfg.store_action, seed=cfg.seed, verbose=0,
                      reward_scale=cfg.learn.reward_scale, proposal_penalty=cfg.learn.proposal_penalty,
                      fast_update=cfg.sac.fast_update, **kwargs)

    def _warmup_sampler(self) -> Any:
        """The SACCLF warm-up sampler of ``learn.warmup`` (None: SB3's uniform draws)."""
        if self.config.learn.warmup != "feasible" or not self.config.use_filter:
            return None
        envs, tries = getattr(self.vec_env, "wrappers", [self.env]), self.config.learn.warmup_tries
        return lambda i, rng: envs[i].sample_feasible_action(rng, tries)

    # ------------------------------------------------------------------ control (any thread)
    def run(self) -> RunSummary:
        """Train to ``total_steps`` (or until :meth:`stop`) in the caller's thread.

        Raises:
            SacClfError: the run is already running or has finished; whatever training raised
                (after recording it as ``failed`` in ``events.jsonl``).
        """
        with self._lock:
            if self._state != "created":
                raise SacClfError(f"run() needs a new runner, this one is {self._state!r}")
            self._state = "running"
        self._open_or_fail()
        return self._run()

    def start(self) -> threading.Thread:
        """Run :meth:`run` in a daemon thread and return it; see :meth:`join`."""
        with self._lock:
            if self._state != "created":
                raise SacClfError(f"start() needs a new runner, this one is {self._state!r}")
            self._state = "running"
        self._open_or_fail()  # in the caller's thread: a run directory that cannot be prepared raises here
        self._thread = threading.Thread(target=self._run_quietly, name="sacclf-runner", daemon=True)
        self._thread.start()
        with self._lock:
            self._train_ident = self._train_ident or self._thread.ident
        return self._thread

    def join(self, timeout: float | None = None) -> bool:
        """Wait for a :meth:`start`-ed run; True once it has ended.

        Waits on an event rather than ``Thread.join``: a ``join`` interrupted by Ctrl-C can leave
        the thread marked as stopped while it still runs (CPython < 3.12).
        """
        if self._thread is None:
            return self._state in ("finished", "failed")
        return self._done.wait(timeout)

    def pause(self) -> None:
        """Hold the training loop before its next environment step."""
        with self._lock:
            if self._state == "running":
                self._state = "paused"
                self._run_event.clear()

    def resume(self) -> None:
        """Release a :meth:`pause`."""
        with self._lock:
            if self._state == "paused":
                self._state = "running"
            self._run_event.set()

    def stop(self) -> None:
        """End the run after the current environment step, with a checkpoint; returns at once."""
        with self._lock:
            if self._state in ("running", "paused"):
                self._state = "stopping"
            self._stop.set()
            self._run_event.set()

    def set_filter_params(self, **changes: Any) -> FilterParams:
        """Change filter parameters; they take effect on the next environment step.

        Args:
            **changes: fields of :class:`~sacclf_core.config.FilterParams` (``eta0=0.3``, ...).

        Returns:
            The full parameter set the next step uses.

        Raises:
            ConfigError: unknown field or value out of range; the run keeps its old parameters.
        """
        allowed = [f.name for f in dataclasses.fields(FilterParams)]
        unknown = sorted(set(changes) - set(allowed))
        if unknown:
            raise ConfigError(f"unknown filter parameter(s) {', '.join(unknown)}; allowed: {', '.join(allowed)}")
        with self._lock:
            base = self._pending if self._pending is not None else self.filter.params
            new = base.replace(**changes)  # validates; raises ConfigError
            if self._state in ("running", "paused", "stopping"):
                self._pending = new
                return new
            old = self.filter.params
            self.filter.params = new
        self._log_params(old, new)
        return new

    def kick(self, size: float, *, seed: int | None = None) -> dict[str, Any]:
        """Disturb the running episode: queue a jump of the plant state for the next step boundary.

        Satellite: an angular-velocity impulse of norm ``size`` rad/s in a random direction; NCT: a jump of the state
        (x1, x2) of norm ``size`` in a random direction; any system: a jump of norm ``size`` of its ``kick_states``
        entries (all of them by default, see :meth:`~sacclf_core.systems.base.ControlAffineSystem.kick_state`). The
        training thread adds it after the current environment step (after the next one if the episode just ended), so
        the next action sees the disturbed state, and logs it as a ``kick`` event in ``events.jsonl`` (step, episode,
        t, delta, V before and after).

        Args:
            size: norm of the jump, in (0, ``kick_max``] of the run's system (:data:`KICK_MAX`).
            seed: seed of the direction (default: a fresh random one).

        Returns:
            The queued request: ``{"size", "delta"}`` (``delta`` as a list).

        Raises:
            ConfigError: ``size`` is out of range, the run is not going (nothing is queued), or it
                steps several environments (``sac.n_envs > 1``: a kick acts on one plant).
        """
        from sacclf_core.validation import check_real

        system = refuse_kick(self)
        size = check_real(f"kick size [{system.kick_unit}]", size, low=0.0, high=float(system.kick_max),
                          low_open=True)
        rng = np.random.default_rng(seed)
        direction = rng.normal(size=len(system.kick_indices()))
        delta = (size * direction / np.linalg.norm(direction)).tolist()
        request = {"size": float(size), "delta": delta}
        with self._lock:
            if self._state not in ("running", "paused"):
                raise ConfigError(f"kick needs a running or paused run, this one is {self._state!r}")
            self._kick = request
        return dict(request)

    def save_checkpoint(self) -> Path:
        """Write a checkpoint now and return its directory.

        While a training thread is active (running or paused) the checkpoint is written by that
        thread between two steps, and this call waits for it; otherwise it is written directly.
        """
        with self._lock:
            active = self._state in ("running", "paused", "stopping") and self._train_ident is not None \
                and threading.get_ident() != self._train_ident
            if active:
                req = self._ckpt_request = threading.Event()
        if active:
            if not req.wait(timeout=120.0):
                raise SacClfError("the training thread did not write the requested checkpoint within 120 s")
            assert self._last_checkpoint is not None
            return self._last_checkpoint
        self._open()
        return self._write_checkpoint()

    def status(self) -> RunStatus:
        """A snapshot of the run's state and counters."""
        with self._lock:
            rate = 0.0
            if self._state == "running" and len(self._rate) >= 2:
                (t0, s0), (t1, s1) = self._rate[0], self._rate[-1]
                rate = (s1 - s0) / (t1 - t0) if t1 > t0 else 0.0
            n = max(self._step, 1)
            return RunStatus(
                state=self._state, step=self._step, total_steps=self.config.total_steps, episodes=self._episodes,
                steps_per_s=rate, last_cost=self._last_cost,
                violation_rate=self._violations / n if self._step else 0.0,
                params=self._pending if self._pending is not None else self.filter.params,
                error=self._error,
                out_dir=self.out_dir,
                slack_rate=self._slack_steps / n if self._step else 0.0,
                elapsed=time.monotonic() - self._t_start,
                use_filter=self.config.use_filter, filter_model=self.filter.model_in_use(),
            )

    @property
    def summary(self) -> RunSummary | None:
        """The summary once the run has ended."""
        return self._summary

    # ------------------------------------------------------------------ the loop
    def _open_or_fail(self) -> None:
        self._startup.mark("start")
        try:
            self._open()
        except BaseException as e:
            with self._lock:
                self._state = "failed"
                self._error = f"{type(e).__name__}: {e}"
            self._done.set()
            raise

    def _run_quietly(self) -> None:
        try:
            self._run()
        except Exception:  # recorded in status() and events.jsonl by _run
            log.exception("training run in %s failed", self.out_dir)
        finally:
            self._done.set()

    def _run(self) -> RunSummary:
        cfg = self.config
        self._train_ident = threading.get_ident()
        self.record.event("resume_run" if self._resumed_from else "start", self._step,
                          total_steps=cfg.total_steps, use_filter=cfg.use_filter, store_action=cfg.store_action,
                          checkpoint=str(self._resumed_from) if self._resumed_from else None,
                          **save_restore.resume_event_data(self))
        self._startup.certify(self, self._step)  # beside training: a certificate event when done (startup.py)
        self._t_start = time.monotonic()
        self._startup.mark("training")
        try:
            remaining = cfg.total_steps - self.model.num_timesteps
            if remaining > 0 and not self._stop.is_set():
                self.model.learn(total_timesteps=remaining, callback=run_loop(self), log_interval=1,
                                 reset_num_timesteps=False, progress_bar=False)
            else:  # nothing to train (or stopped before the start): the checkpoint written below is still the run's
                self._on_training_start()
            stopped = self._stop.is_set() and self._step < cfg.total_steps
            if not stopped:
                consider_last_policy(self)
                self._write_checkpoint()
                self.selection.finish_run(self.model.actor, self.record, self._step)
            evaluation = {}
            if cfg.final_eval and not stopped:
                from sacclf_core.training.evaluate import evaluate_run

                evaluation = evaluate_run(self.model, self.system, self.clf, cfg, episodes=cfg.eval_episodes,
                                          params=self.filter.params, mismatch=self.filter.mismatch)
        except BaseException as e:
            msg = f"{type(e).__name__}: {e}"
            with self._lock:
                self._state = "failed"
                self._error = msg
            self.record.event("error", self._step, error=msg)
            self._finish(stopped=True, evaluation={}, state="failed")
            raise
        return self._finish(stopped=stopped, evaluation=evaluation, state="finished")

    def restore_last_policy(self) -> None:
        """Give the model back the actor of the run's last step (after policy selection replaced it)."""
        self.selection.restore_last(self.model.actor)

    def _finish(self, *, stopped: bool, evaluation: dict[str, Any], state: str) -> RunSummary:
        wall = time.monotonic() - self._t_start
        n = max(self._step, 1)
        summary = RunSummary(
            out_dir=self.out_dir, state=state, stopped=stopped, steps=self._step, episodes=self._episodes,
            wall_time=wall, steps_per_s=(self._step - self._step_at_start) / wall if wall > 0 else 0.0,
            violation_rate=self._violations / n, slack_rate=self._slack_steps / n,
            checkpoint=self._last_checkpoint, evaluation=evaluation,
            selection=self.selection.to_dict() if self.selection.has_choice else None,
        )
        self._summary = summary
        write_json_atomic(self.out_dir / "summary.json", {"config": self.config.to_dict(), **summary.to_dict()})
        self._startup.wait_certificate()  # its event and certificate.json come before the end
        self.record.event("end", self._step, state=state, stopped=stopped, fallbacks=self.filter.fallbacks.as_dict())
        self.record.flush()
        self.model.logger.close()
        self.record.close()
        with self._lock:
            self._state = state
            self._run_event.set()
        return summary

    def _apply_pending(self) -> None:
        with self._lock:
            new, self._pending = self._pending, None
            if new is None:
                return
            old = self.filter.params
            self.filter.params = new
        self._log_params(old, new)

    def _log_params(self, old: FilterParams, new: FilterParams) -> None:
        self._open()
        o, n = old.to_dict(), new.to_dict()
        changed = {k: [o[k], n[k]] for k in n if o[k] != n[k]}
        self.record.event("set_filter_params", self._step, old=o, new=n, changed=changed)
        log.info("filter parameters changed after step %d: %s", self._step, changed)

    # ------------------------------------------------------------------ checkpoints (see save_restore.py)
    def _load_model(self) -> SACCLF:
        return save_restore.load_model(self)

    def _on_training_start(self) -> None:
        save_restore.restore_at_start(self)

    def _on_rollout_end(self) -> None:
        save_restore.after_rollout(self)

    def _write_checkpoint(self) -> Path:
        return save_restore.write_checkpoint(self)


__all__ = ["KICK_MAX", "STATES", "RunStatus", "RunSummary", "Runner"]
