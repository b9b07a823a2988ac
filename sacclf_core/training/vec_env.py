"""Several plants stepping together, their proposals filtered in one batched call (``sac.n_envs > 1``).

:class:`FilteredVecEnv` is SB3's ``DummyVecEnv`` over N ``CLFFilterWrapper`` environments, each
with its own plant and filter (its episode state); a step filters the N proposals in one
``filter_batch`` call on the first environment's filter (the run's live one) and gives, number
for number, what N ``CLFFilterWrapper.step`` calls give. :func:`run_vec_env` builds it,
:func:`crossed` fires interval jobs, :func:`check_n_envs` refuses what cannot take N > 1 yet. More:
docs/design-notes.md#sacclf_core.training.vec_env.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv

from sacclf_core.errors import ConfigError
from sacclf_core.safety.filter import CLFQPFilter
from sacclf_core.safety.report import violates
from sacclf_core.safety.wrapper import CLFFilterWrapper, step_report
from sacclf_core.training.build import build_env, observes_constraint

#: the largest ``sac.n_envs`` a run takes
MAX_ENVS = 64


def check_n_envs(config: Any, *, resume: bool = False, stored: Any = None) -> int:
    """``config.sac.n_envs`` when the run can use it; raises ConfigError naming what refuses N > 1.

    N > 1 needs the filter (the batched filter is what steps them together; plain SAC's monitor
    has no batched path yet), ``total_steps`` a multiple of N (SB3 counts N steps at a time), and
    a new run: a checkpoint holds one plant's state and random streams, so a run with N > 1 is not
    resumed yet (``stored``: the configuration of the run being resumed, checked too); its
    checkpoints hold the model, the replay buffer and the live filter all the same.
    """
    if stored is not None and stored.sac.n_envs != 1:
        check_n_envs(stored, resume=True)
    n = int(config.sac.n_envs)
    if n == 1:
        return n
    if config.total_steps % n:
        raise ConfigError(f"total_steps must be a multiple of sac.n_envs = {n} (SB3 takes {n} steps at a time), "
                          f"got {config.total_steps}")
    if not config.use_filter:
        raise ConfigError(f"sac.n_envs must be 1 for plain SAC (use_filter=false), got {n}: "
                          f"n_envs in [2, {MAX_ENVS}] steps the environments through the batched CLF-QP filter")
    if resume:
        raise ConfigError(f"resuming a run with sac.n_envs = {n} is not supported yet (sac.n_envs must be 1 to "
                          f"resume); its checkpoints hold the model and replay buffer for a new run to load")
    return n


def run_vec_env(runner: Any, stored: Any = None, *, resume: bool = False) -> DummyVecEnv:
    """The vector environment a runner trains on, and ``runner.n_envs`` set (:func:`check_n_envs`):
    SB3's ``DummyVecEnv`` over the runner's one environment, or a :class:`FilteredVecEnv` whose
    first environment is it (``runner.env``, whose filter is ``runner.filter``) and the others
    built alike."""
    cfg = runner.config
    runner.n_envs = n = check_n_envs(cfg, resume=resume, stored=stored)
    if n == 1:
        return DummyVecEnv([lambda: runner.env])
    more = [build_env(runner.system, runner.clf, cfg.env, cfg.filter, use_filter=True,
                      constraint_obs=observes_constraint(cfg)) for _ in range(n - 1)]
    for env in more:  # one learned model, the live filter's, learns from every plant's steps
        env.filter.mismatch = runner.filter.mismatch
    return FilteredVecEnv([runner.env, *more])


def refuse_kick(runner: Any) -> Any:
    """``runner.system`` for a kick, which acts on one plant: a ConfigError when the run has N > 1."""
    if runner.n_envs > 1:
        raise ConfigError(f"kick acts on one plant: it needs sac.n_envs = 1, this run has {runner.n_envs}")
    return runner.system


def crossed(step: int, interval: int, n: int) -> bool:
    """Whether the vector step that took ``num_timesteps`` from ``step - n`` to ``step`` passed a
    multiple of ``interval`` (for n = 1: ``step % interval == 0``); False for interval 0."""
    return bool(interval) and step // interval > (step - n) // interval


def observe_row(flt: CLFQPFilter, x: np.ndarray, u: np.ndarray, V: float, eta: float, x_pred: np.ndarray,
                k_eta: float, x_next: np.ndarray,
                offset: np.ndarray | None = None) -> tuple[float, float, bool, bool, float]:
    """``CLFQPFilter.observe`` for one batch row: (new k_eta, V_next, violated, rose, V at the nominal
    prediction).

    ``x_pred`` is the row's ``BatchResult.x_pred`` (NaN: predict again, as ``observe()`` does when
    ``filter()`` left no prediction); the parameters are the filter's current ones
    (:meth:`CLFQPFilter.adapt_after`, what ``observe()`` runs)."""
    got = flt.adapt_after(x, u, V, None if math.isnan(x_pred[0]) else x_pred, k_eta, x_next, offset=offset)
    return got.k_eta, got.V_next, violates(V, got.V_next, eta, flt.dt), got.V_next > V, got.V_pred


class FilteredVecEnv(DummyVecEnv):
    """N filtered plants, one batched filter call per step (see the module's doc).

    Args:
        envs: the N environments; the first one's filter is the live one.
    """

    def __init__(self, envs: list[CLFFilterWrapper]) -> None:
        if not envs or not all(isinstance(e, CLFFilterWrapper) for e in envs):
            raise TypeError("FilteredVecEnv needs a non-empty list of CLFFilterWrapper environments")
        self.wrappers = list(envs)
        super().__init__([lambda e=e: e for e in envs])  # type: ignore[misc]
        #: the live filter: its parameters are every environment's, its fallback counts the run's
        self.filter = envs[0].filter
        self.horizon = envs[0].base.horizon

    def step_wait(self) -> Any:  # SB3's VecEnvStepReturn
        live, wrappers = self.filter, self.wrappers
        p = live.params
        for w in wrappers[1:]:
            if w.filter.params is not p:
                w.filter.params = p
        A = np.clip(np.asarray(self.actions, dtype=np.float64), -1.0, 1.0)
        X = np.array([w.base.state for w in wrappers], dtype=np.float64)
        U_rl = np.array([w.base.physical_action(a) for w, a in zip(wrappers, A, strict=True)])
        res = live.filter_batch(X, U_rl, u_prev=np.array([w.filter.u_prev for w in wrappers]),
                                k_eta=np.array([w.filter.k_eta for w in wrappers]))
        for i, w in enumerate(wrappers):
            obs = self._step_one(i, w, A[i], X[i], res)
            self._save_obs(i, obs)
        return (self._obs_from_buf(), np.copy(self.buf_rews), np.copy(self.buf_dones), list(self.buf_infos))

    def _step_one(self, i: int, w: CLFFilterWrapper, a_rl: np.ndarray, x: np.ndarray, res: Any) -> Any:
        """Environment i's part of the step: ``CLFFilterWrapper.step`` after its filter call, and
        ``DummyVecEnv.step_wait``'s bookkeeping (the reset at the end of an episode)."""
        flt, base, r = w.filter, w.base, res.row(i)  # its solve time: the batch's share per row
        flt.u_prev = r.u
        a_applied = base.normalized_action(r.u)
        obs, reward, terminated, truncated, info = w.env.step(a_applied)
        V_next, violated, rose, V_pred = math.nan, True, True, math.nan
        if not terminated:
            offset = None if res.offset is None or math.isnan(res.offset[i, 0]) else res.offset[i]
            flt.k_eta, V_next, violated, rose, V_pred = observe_row(flt, x, r.u, r.V, r.eta, res.x_pred[i], r.k_eta,
                                                                    info["x"], offset)
        obs = w._observe(obs)
        info["filter"] = step_report(r, a_rl, a_applied, V_next=V_next, violated=bool(violated), rose=bool(rose),
                                     v_next_nominal=V_pred)
        self.buf_rews[i] = reward
        self.buf_dones[i] = terminated or truncated
        info["TimeLimit.truncated"] = truncated and not terminated
        if self.buf_dones[i]:
            info["terminal_observation"] = obs
            obs, self.reset_infos[i] = w.reset()
        self.buf_infos[i] = info
        return obs


__all__ = ["MAX_ENVS", "FilteredVecEnv", "check_n_envs", "crossed", "observe_row", "refuse_kick", "run_vec_env"]
