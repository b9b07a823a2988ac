"""``sacclf-dashboard``: start the dashboard server and SAC-CLF training on the satellite.

Example::

    sacclf-dashboard                        # http://127.0.0.1:8080, satellite, default run
    sacclf-dashboard --env nct --port 9000
    sacclf-dashboard --env examples.pendulum:Pendulum   # a user's System subclass by import path
    sacclf-dashboard --host 0.0.0.0         # listen beyond loopback (as the Docker image does): a
                                            # one-time operator passcode is printed at start-up
    sacclf-dashboard --host 0.0.0.0 --read-only   # a public screen: nobody can change the run

SIGINT (Ctrl-C) and SIGTERM stop the run, which writes a checkpoint into its run directory, and
the server exits with status 0. viser installs no signal handlers, so this module does.
``--port-file`` (``SACCLF_PORT_FILE``) gets the port really served, for the Docker HEALTHCHECK.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from sacclf_core.errors import SacClfError

if TYPE_CHECKING:
    from sacclf_core.config import RunConfig

DEFAULT_STEPS = 200_000
#: environment variable giving ``--port-file``'s default
PORT_FILE_ENV = "SACCLF_PORT_FILE"


def _port(text: str) -> int:
    """``--port``: an integer in [1, 65535] (viser would retry an impossible port forever)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer in [1, 65535], got {text!r}") from None
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be an integer in [1, 65535], got {v}")
    return v


def _eval_every(text: str) -> int:
    """``--eval-every``: an integer in [0, 10**9]."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 1000000000], got {text!r}") from None
    if not 0 <= v <= 10**9:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 1000000000], got {v}")
    return v


def check_host(host: str) -> str:
    """``host`` if this machine can listen on it (viser would retry a bad address forever).

    Raises:
        ConfigError: the name does not resolve or no socket can be bound to it.
    """
    import socket

    from sacclf_core.errors import ConfigError

    try:
        infos = socket.getaddrinfo(host or None, 0, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        family, kind, proto, _, addr = infos[0]
        with socket.socket(family, kind, proto) as probe:
            probe.bind(addr)
    except (OSError, UnicodeError) as e:
        raise ConfigError(f"--host must be an address of this machine (e.g. 127.0.0.1 or 0.0.0.0), got {host!r}: "
                          f"{e}") from None
    return host


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sacclf-dashboard",
                                description="Live SAC-CLF training dashboard (viser) over a background worker.")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1: this machine only; 0.0.0.0 for everyone)")
    p.add_argument("--port", type=_port, default=8080,
                   help="port to listen on; if taken, the next free one is used and printed (default 8080)")
    p.add_argument("--env", default=None, metavar="SYSTEM",
                   help="system of the first run: satellite, nct or a user's System subclass as module:Class "
                        "(default satellite, or the config file's)")
    p.add_argument("--config", type=Path, default=None, help="RunConfig JSON file (e.g. a run's config.json)")
    p.add_argument("--runs-dir", type=Path, default=Path("runs"), help="where run directories go (default runs/)")
    p.add_argument("--steps", type=int, default=None,
                   help=f"training steps per run (default {DEFAULT_STEPS:,}, or the config file's)")
    p.add_argument("--worker", choices=("thread", "process"), default=None,
                   help="run training in a thread of the server or in a child process (default: thread, the "
                        "one that measured better, see benchmarks/results/dashboard.md)")
    p.add_argument("--no-start", action="store_true", help="serve the dashboard without starting a run")
    p.add_argument("--passcode", default=None, metavar="CODE",
                   help="operator passcode: only browser tabs that enter it may change the run (prefer the "
                        "SACCLF_PASSCODE environment variable, a flag shows in ps). Without one, a dashboard "
                        "listening beyond loopback is read-only")
    p.add_argument("--read-only", action="store_true",
                   help="nobody can change the run from a browser (a public screen), whatever the address and "
                        "passcode")
    p.add_argument("--eval-every", type=_eval_every, default=None, metavar="STEPS",
                   help="steps between the learning curve's evaluations of the deterministic policy when the "
                        "config sets no eval_interval (default 2000; 0: none)")
    p.add_argument("--ghost", action="store_true", help="show the LQR ghost from the start")
    p.add_argument("--real-time", action="store_true",
                   help="start with the scene replaying episodes at 1x instead of at training speed")
    p.add_argument("--port-file", type=Path, default=_env_path(PORT_FILE_ENV), metavar="PATH",
                   help="write the port really served (JSON) to this file once listening, remove it on exit "
                        f"(default ${PORT_FILE_ENV}, if set)")
    p.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
    return p


def _env_path(name: str) -> Path | None:
    import os

    value = os.environ.get(name)
    return Path(value) if value else None


def load_config(path: Path | None, env: str | None, steps: int | None) -> RunConfig:
    """The first run's config: the file's (if any) with ``--env`` and ``--steps`` applied."""
    from app.server import apply_settings, run_settings
    from sacclf_core.config import RunConfig
    from sacclf_core.errors import ConfigError

    if path is None:
        config = RunConfig.for_env(env or "satellite", total_steps=DEFAULT_STEPS if steps is None else steps)
    else:
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"--config {path}: cannot read a JSON RunConfig: {e}") from e
        config = RunConfig.from_dict(data)
        if env is not None:
            settings = run_settings(config) | {"env": env}
            config = apply_settings(config, params=config.filter, **settings)
        if steps is not None:
            config = config.replace(total_steps=steps)
    return config


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sacclf-dashboard`` and ``python -m app``; returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        config = load_config(args.config, args.env, args.steps)
        passcode = _passcode(args.passcode)
        check_host(args.host)
        return serve(config, host=args.host, port=args.port, runs_dir=args.runs_dir, worker_kind=args.worker,
                     start_training=not args.no_start, passcode=passcode, read_only=args.read_only,
                     eval_every=args.eval_every, ghost=args.ghost, real_time=args.real_time,
                     port_file=args.port_file)
    except SacClfError as e:
        print(f"sacclf-dashboard: error: {e}", file=sys.stderr)
        return 2


def _passcode(flag: str | None) -> str | None:
    """The operator passcode from ``--passcode`` or, failing that, ``SACCLF_PASSCODE`` (validated)."""
    import os

    from app.access import PASSCODE_ENV, check_passcode

    if flag is not None:
        return check_passcode(flag, "--passcode")
    return check_passcode(os.environ.get(PASSCODE_ENV) or None, PASSCODE_ENV)


def serve(config: RunConfig, *, host: str, port: int, runs_dir: Path, worker_kind: str | None,
          start_training: bool = True, passcode: str | None = None, read_only: bool = False,
          eval_every: int | None = None, ghost: bool = False, real_time: bool = False,
          port_file: Path | None = None) -> int:
    """Run the dashboard until SIGINT or SIGTERM; checkpoint the run and return 0.

    Listening beyond loopback with no passcode and without ``read_only``, it generates a
    one-time operator passcode and prints it (once, on standard output). With ``port_file``, the
    port served is written there once listening (see :func:`write_port_file`) and the file is
    removed on the way out.
    """
    from app.access import generate_passcode, is_loopback
    from app.controls import PACE_OPTIONS
    from app.server import Dashboard, make_server
    from app.worker import DEFAULT_WORKER, make_worker

    stop = threading.Event()
    received: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        received.append(signum)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    worker = make_worker(worker_kind or DEFAULT_WORKER)
    server = make_server(host, port)
    try:
        dashboard = Dashboard(server, worker, config, runs_dir, eval_every=eval_every, ghost=ghost,
                              pace=PACE_OPTIONS[1] if real_time else PACE_OPTIONS[0])
        from app.access import AccessPolicy
        from app.gate import OperatorGate

        generated = passcode is None and not read_only and not is_loopback(host)
        if generated:
            passcode = generate_passcode()
        policy = AccessPolicy(host=host, passcode=passcode, read_only=read_only)
        OperatorGate(dashboard, policy)
        print(f"sacclf-dashboard: controls {policy.mode}"
              + (" (--read-only)" if read_only else " (no passcode configured)" if policy.read_only else ""),
              flush=True)
        if generated:
            print(f"sacclf-dashboard: operator passcode (generated for this start only): {passcode}\n"
                  "sacclf-dashboard: enter it in a tab's Operator folder to change the run; other tabs stay "
                  "read-only. Set SACCLF_PASSCODE to choose one, or pass --read-only for a public screen.",
                  flush=True)
        bound = server.get_port()
        shown = "127.0.0.1" if host in ("0.0.0.0", "::", "") else host
        print(f"SAC-CLF dashboard: http://{shown}:{bound}  (listening on {host}:{bound}; Ctrl-C to stop)",
              flush=True)
        if port_file is not None:
            write_port_file(port_file, shown, bound)
        dashboard.start(start_training=start_training)
        while not stop.wait(0.5):
            pass
        name = signal.Signals(received[0]).name if received else "stop"
        print(f"sacclf-dashboard: {name}: stopping the run and writing a checkpoint…", flush=True)
        checkpoint = dashboard.shutdown()
        if checkpoint is not None:
            print(f"sacclf-dashboard: checkpoint written to {checkpoint}", flush=True)
    finally:
        if port_file is not None:
            port_file.unlink(missing_ok=True)
        server.stop()
        worker.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0


def write_port_file(path: Path, host: str, port: int) -> None:
    """Write ``{"host", "port", "url", "pid"}`` to ``path`` atomically (a reader never sees half a file)."""
    import os

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"host": host, "port": port, "url": f"http://{host}:{port}", "pid": os.getpid()}))
    tmp.replace(path)


if __name__ == "__main__":
    sys.exit(main())
