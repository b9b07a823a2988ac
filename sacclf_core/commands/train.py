"""``sacclf train``: one SAC-CLF (or plain SAC) training run into a run directory.

Examples::

    sacclf train --env nct --steps 20000 --out runs/nct
    sacclf train --env satellite --steps 50000 --out runs/sat --set env.bias=both --set filter.omega_eta=1
    sacclf train --env nct --steps 20000 --out runs/nct-sac --no-filter
    sacclf train --resume runs/nct --steps 40000          # continue from the last checkpoint

Ctrl-C (SIGINT) or SIGTERM writes a checkpoint and exits with status 0.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from pathlib import Path
from typing import Any

from sacclf_core.errors import ConfigError


def _positive_int(text: str) -> int:
    try:
        v = int(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {v}")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2147483647], got {text!r}") from None
    if not 0 <= v <= 2**31 - 1:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2147483647], got {v}")
    return v


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "train", help="train SAC-CLF (or plain SAC) into a run directory",
        description="Train SAC-CLF (SAC through the CLF-QP safety filter) or plain SAC, writing a run directory "
                    "(config.json, episodes.csv, steps.jsonl, events.jsonl, TensorBoard, checkpoints, summary.json).",
    )
    p.add_argument("--env", metavar="SYSTEM",
                   help="system: nct, satellite, or a user's System subclass by import path, e.g. "
                        "mypkg.plants:Pendulum (required unless --config/--resume)")
    p.add_argument("--steps", type=_positive_int, help="total environment steps of the run")
    p.add_argument("--out", type=Path, help="run directory to create")
    p.add_argument("--config", type=Path, help="RunConfig JSON file (e.g. a run's config.json)")
    p.add_argument("--seed", type=_seed, help="seed of torch, numpy and the environment")
    p.add_argument("--no-filter", action="store_true", help="plain SAC: no CLF-QP filter")
    p.add_argument("--preset", choices=("default", "paper"), default="default",
                   help="'paper': the paper's QP and SAC as the paper ran it, every learning mechanism off "
                        "(applied before --set)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. filter.eta0=0.3 or sac.net_arch=64,64 (repeatable)")
    p.add_argument("--resume", type=Path, metavar="RUN_DIR", help="continue RUN_DIR from its last checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar, only the final summary line")
    p.set_defaults(run=run)


def resolve_config(args: argparse.Namespace) -> Any:
    """The RunConfig of ``sacclf train`` from its options (without --resume)."""
    from sacclf_core.config import RunConfig

    if args.config is not None:
        try:
            data = json.loads(Path(args.config).read_text())
        except OSError as e:
            raise ConfigError(f"--config: cannot read {args.config}: {e.strerror}") from None
        except json.JSONDecodeError as e:
            raise ConfigError(f"--config: {args.config} is not valid JSON: {e}") from None
        if isinstance(data, dict) and isinstance(data.get("env", {}), dict) and "horizon" not in data.get("env", {}):
            from sacclf_core.systems import system_class

            name = data.get("env", {}).get("name", "nct")
            # the system's own horizon, as --env gives (an unknown name fails here, naming env.name)
            data = {**data, "env": {**data.get("env", {}), "horizon": system_class(name, what="env.name")
                                    .default_horizon}}
        cfg = RunConfig.from_dict(data)
        if args.env is not None and args.env != cfg.env.name:
            raise ConfigError(f"--env {args.env} disagrees with env.name={cfg.env.name!r} in {args.config}; "
                              f"drop --env or edit the file")
    elif args.env is not None:
        cfg = RunConfig.for_env(args.env)
    else:
        raise ConfigError("--env is required (nct, satellite or module:Class) unless --config or --resume is given")
    if args.preset == "paper":
        from sacclf_core.config import PAPER_OVERRIDES

        cfg = cfg.with_overrides(PAPER_OVERRIDES)
    sets: list[str] = []
    if args.steps is not None:
        sets.append(f"total_steps={args.steps}")
    if args.seed is not None:
        sets.append(f"seed={args.seed}")
    if args.no_filter:
        sets.append("use_filter=false")
    return cfg.with_overrides([*sets, *args.overrides])


def run(args: argparse.Namespace) -> int:
    from sacclf_core.training import Runner

    if args.resume is not None:
        if args.config or args.env or args.overrides or args.no_filter or args.seed is not None:
            raise ConfigError("--resume continues the run's stored config; only --steps and --quiet may be added")
        if args.out is not None and Path(args.out) != Path(args.resume):
            raise ConfigError("--resume writes into RUN_DIR itself; leave out --out (or give the same directory)")
        from sacclf_core.config import RunConfig
        from sacclf_core.training.record import load_config_dict

        cfg = RunConfig.from_dict(load_config_dict(Path(args.resume)))
        if args.steps is not None:
            cfg = cfg.with_overrides([f"total_steps={args.steps}"])
        runner = Runner.from_checkpoint(args.resume, config=cfg)
    else:
        if args.out is None:
            raise ConfigError("--out DIR is required (the run directory to create)")
        runner = Runner(resolve_config(args), args.out, overwrite=args.overwrite)
    return _drive(runner, quiet=args.quiet)


def _drive(runner: Any, *, quiet: bool) -> int:
    """Run in a background thread and show progress.

    SIGINT (Ctrl-C) or SIGTERM stops the run after the current step with a checkpoint; the
    command then exits 0 and prints how to resume. The handler only records the signal (the
    loop below stops the runner), so it never waits on a lock the interrupted code holds; a
    second signal while the checkpoint is written is ignored.
    """
    import signal
    import threading

    received: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        received.append(signum)

    handlers = {}
    if threading.current_thread() is threading.main_thread():
        handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    runner.start()
    bar = None
    logs = contextlib.nullcontext()
    if not quiet:
        from tqdm import tqdm
        from tqdm.contrib.logging import logging_redirect_tqdm

        st = runner.status()
        bar = tqdm(total=st.total_steps, initial=st.step, unit="step", dynamic_ncols=True, file=sys.stderr,
                   desc="SAC-CLF" if st.use_filter else "SAC")
        logs = logging_redirect_tqdm()  # a log line (the selected policy, ...) above the bar, not inside it
    stopping = False
    try:
        with logs:
            while not runner.join(timeout=0.2):
                if received and not stopping:
                    stopping = True
                    _write(bar, f"{signal.Signals(received[0]).name}: stopping after this step and writing a "
                                f"checkpoint ...")
                    runner.stop()
                if bar is not None:
                    _update(bar, runner.status())
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)
        if bar is not None:
            _update(bar, runner.status())
            bar.close()
    st = runner.status()
    if st.state == "failed":
        print(f"sacclf train: error: {st.error} (see {st.out_dir / 'events.jsonl'})", file=sys.stderr)
        return 1
    summary = runner.summary
    if summary is not None and summary.stopped:
        where = "" if summary.checkpoint is None else f"checkpoint {summary.checkpoint}; "
        print(f"stopped at step {summary.steps}; {where}continue with: sacclf train --resume {st.out_dir}",
              flush=True)
        return 0
    _print_summary(runner)
    return 0


def _write(bar: Any, text: str) -> None:
    """A line on stderr, above the progress bar when there is one."""
    if bar is not None:
        bar.write(text, file=sys.stderr)
    else:
        print(text, file=sys.stderr, flush=True)


def _update(bar: Any, st: Any) -> None:
    bar.n = st.step
    cost = "-" if math.isnan(st.last_cost) else f"{st.last_cost:.3g}"
    bar.set_postfix_str(f"last episode's J {cost}, CLF violations {st.violation_rate:.1%}, "
                        f"slack {st.slack_rate:.1%}", refresh=False)
    bar.refresh()


def _print_summary(runner: Any) -> None:
    s = runner.summary
    if s is None:
        return
    print(f"run {s.out_dir}: {s.steps} steps, {s.episodes} episodes in {s.wall_time:.0f} s "
          f"({s.steps_per_s:.0f} steps/s); training violation rate {s.violation_rate:.2%}, "
          f"slack rate {s.slack_rate:.2%}")
    sel = s.selection
    if sel is not None and sel.get("step") is not None:
        print(f"final policy: the one of step {sel['step']:,}, selected for its mean return {sel['score']:.4g} over "
              f"{sel['evaluations']} evaluation(s) on the selection's own start states (learn.select_every)")
    print_evaluation(s.evaluation, title="final evaluation")


#: the evaluation table's columns: (metric key, column name, format); the costs' names are sacclf_core.costs'
COLUMNS = (("cost_J", "J", "{:.4g}"), ("J_total", "J_total", "{:.4g}"), ("return_", "return", "{:.4g}"),
           ("violation_rate", "violations", "{:.2%}"), ("slack_rate", "slack", "{:.2%}"),
           ("intervention_rate", "filter on", "{:.2%}"), ("smoothness", "mean |du|", "{:.3g}"),
           ("length", "steps", "{:.0f}"))
#: the rows' names: the controllers of :func:`sacclf_core.training.evaluate.evaluate_run`
ROWS = {"policy_filtered": "policy + filter", "policy_unfiltered": "policy alone", "lqr": "saturated LQR",
        "clf_qp": "filter alone"}
LEGEND = (
    "  violations, slack, filter on: shares of the steps whose measured V broke the CLF decay rate, where",
    "    the QP needed slack, and where the filter's CLF constraint was active",
    "  mean |du|: mean change of the command per step (physical units); steps: mean episode length",
    "  rows: the deterministic policy through the filter and without it, the CLF design's LQR gain saturated",
    "    to the box with no filter, and the filter on the equilibrium command (u_RL = 0 without a trim input)",
)


def print_evaluation(results: dict[str, dict[str, float]], *, title: str = "evaluation",
                     seed: int | None = None) -> None:
    """The evaluation table: one row per controller, the number of episodes and their start states
    above it, and a legend of the columns below it (the costs' names: :mod:`sacclf_core.costs`)."""
    from sacclf_core import costs
    from sacclf_core.training.evaluate import SHARED_EVAL_SEED

    if not results:
        return
    episodes = int(next(iter(results.values())).get("episodes") or 0)
    print(f"{title}: mean over {costs.starts(episodes, SHARED_EVAL_SEED if seed is None else seed)}, "
          f"for each controller")
    widths = [max(len(name), 8) + 2 for _, name, _ in COLUMNS]
    print(f"{'controller':<16}" + "".join(f"{name:>{w}}" for (_, name, _), w in zip(COLUMNS, widths, strict=True)))
    for key, m in results.items():
        cells = []
        for (c, _, fmt), w in zip(COLUMNS, widths, strict=True):
            v = costs.total_cost(m) if c == "J_total" else m.get(c, float("nan"))
            cells.append(f"{'nan' if v is None or (isinstance(v, float) and math.isnan(v)) else fmt.format(v):>{w}}")
        print(f"{ROWS.get(key, key):<16}" + "".join(cells))
    for line in (*costs.legend(), *LEGEND):
        print(line)


__all__ = ["COLUMNS", "ROWS", "print_evaluation", "register", "resolve_config", "run"]
