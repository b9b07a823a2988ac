"""SAC-CLF training on stable-baselines3: the SACCLF algorithm, the runner, its run record.

This package is the only part of :mod:`sacclf_core` that imports torch and stable-baselines3.

Public contract (the dashboard and the studies rely on these names; extend, do not rename)::

    from sacclf_core.config import RunConfig, SacConfig   # frozen, validated, to_dict/from_dict, JSON round-trip
    cfg = RunConfig.for_env("nct", total_steps=20_000)  # env: EnvConfig, clf: ClfConfig, filter: FilterParams,
                                                        # sac: SacConfig, learn: LearnConfig, use_filter=True,
                                                        # store_action="both"|"applied"|"proposed", seed=0,
                                                        # total_steps,
                                                        # eval_interval, eval_episodes, checkpoint_interval,
                                                        # telemetry_decimate, trace_decimate, save_replay_buffer,
                                                        # final_eval
    cfg = cfg.with_overrides(["filter.eta0=0.3", "sac.learning_rate=1e-3"])   # ConfigError on bad key/value
    cfg = RunConfig.preset("paper", "nct")              # the paper's QP and SAC, every learning mechanism off

    from sacclf_core.training import Runner, RunStatus, RunSummary, SACCLF
    runner = Runner(cfg, out_dir, telemetry=None, resume=False, overwrite=False)   # writes nothing yet
    runner = Runner.from_checkpoint(out_dir, config=None, telemetry=None)   # = resume=True
    runner.run() -> RunSummary     # blocking, in the caller's thread
    runner.start()                 # run() in a background thread; runner.join(timeout) -> bool (ended)
    runner.pause(); runner.resume(); runner.stop()   # stop() ends at the next env step, writes a checkpoint
    runner.set_filter_params(**changes) -> FilterParams  # validated (FilterParams rules); ConfigError keeps
                                                         # the old params; takes effect on the next env step;
                                                         # appended to events.jsonl with step, old, new
    runner.save_checkpoint() -> Path
    runner.status() -> RunStatus   # state in {"created","running","paused","stopping","finished","failed"},
                                   # step, total_steps, episodes, steps_per_s, last_cost, violation_rate,
                                   # params (FilterParams), error (str|None), out_dir, slack_rate, elapsed,
                                   # use_filter; .eta_s (seconds left)
    runner.telemetry -> Telemetry
    runner.system / runner.clf     # the system and CLF of the run (the dashboard draws them)
    runner.filter                  # the live CLFQPFilter (SAC-CLF) or the monitoring one (plain SAC)
    runner.summary -> RunSummary | None   # once ended; also summary.json

    from sacclf_core.telemetry import Telemetry, StepRecord, EpisodeRecord
    tel.read_steps(cursor) -> (new_cursor, list[StepRecord])   # consumer in another thread, never blocks long
    tel.read_episodes(cursor) -> (new_cursor, list[EpisodeRecord]); tel.latest_step()
    # StepRecord: step, episode, t, x (n,), e (k,), V, eta, k_eta, u_rl (m,), u (m,), slack, intervened,
    #             violated, reward, V_next
    # EpisodeRecord: episode, step, cost_J (paper state cost), return_, length, violation_rate, slack_sum,
    #                intervention_rate, smoothness (mean |du|), total_variation, eta_min, eta_max,
    #                solve_time_mean, slack_rate, terminated, final_V

    from sacclf_core.training.evaluate import evaluate_run, evaluate_policy, evaluate_controller, summarize

Run directory (see :mod:`sacclf_core.training.record`): ``config.json``, ``episodes.csv``,
``steps.jsonl``, ``events.jsonl``, ``evaluations.jsonl``, ``tb/part<N>/`` (TensorBoard keys
``train/``, ``rollout/``, ``clf/``, ``control/``, ``eval/``), ``checkpoints/step_<S>/`` and
``checkpoints/latest.json``, ``summary.json``. A resume from a checkpoint continues the run exactly
(the records, the final parameters and the final evaluation are those of the uninterrupted run; see
:mod:`sacclf_core.training.resume_state`).
"""

from sacclf_core.safety.monitor import CLFMonitorWrapper
from sacclf_core.training.build import build_clf, build_env, build_system
from sacclf_core.training.runner import STATES, Runner, RunStatus, RunSummary
from sacclf_core.training.sacclf import SACCLF

__all__ = [
    "SACCLF",
    "STATES",
    "CLFMonitorWrapper",
    "RunStatus",
    "RunSummary",
    "Runner",
    "build_clf",
    "build_env",
    "build_system",
]
