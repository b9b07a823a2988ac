"""The training worker the dashboard commands: a :class:`~sacclf_core.training.Runner` run in the
background, either in a thread of the server process or in a child process.

Both kinds share one interface (:class:`Worker`: start, pause, resume, stop, checkpoint, filter
parameters, status, telemetry). :class:`ThreadWorker` keeps the runner in the server process;
:class:`ProcessWorker` runs it in a spawned child over a pipe. :data:`DEFAULT_WORKER` is the thread
(measured in ``benchmarks/results/dashboard.md``). How each works: docs/design-notes.md#app.worker.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import signal
import threading
import time
import traceback
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from sacclf_core.errors import SacClfError

log = logging.getLogger(__name__)

WORKER_KINDS = ("process", "thread")
#: the worker kind ``sacclf-dashboard`` uses unless ``--worker`` says otherwise (see the benchmark).
DEFAULT_WORKER = "thread"

#: most records a ProcessWorker keeps between two reads.
STEP_BACKLOG = 20_000
EPISODE_BACKLOG = 10_000

#: ``factory(config, out_dir, resume=..., overwrite=...) -> runner``; a module-level callable so a
#: child process can import it.
RunnerFactory = Callable[..., Any]


class WorkerError(SacClfError):
    """The worker could not carry out a command (no run, the child process died, a timeout)."""


@dataclass(frozen=True)
class TelemetryBatch:
    """What :meth:`Worker.read` returns: records new since the previous read, oldest first.

    Attributes:
        steps: per-step records (``StepRecord``) of the current run.
        episodes: per-episode records (``EpisodeRecord``) of the current run.
        run_id: counts the runs this worker started; changes when a new run begins, so a reader
            knows to clear what it accumulated.
    """

    steps: list[Any]
    episodes: list[Any]
    run_id: int


def default_runner_factory(config: Any, out_dir: Path, *, resume: bool = False, overwrite: bool = False) -> Any:
    """Build the real :class:`~sacclf_core.training.Runner` (imports torch and SB3)."""
    from sacclf_core.training import Runner

    if resume:
        return Runner.from_checkpoint(out_dir, config=config)
    return Runner(config, out_dir, overwrite=overwrite)


class Worker(ABC):
    """The commands the dashboard gives to training. Every method is safe to call from any thread."""

    kind: str

    @abstractmethod
    def start_run(self, config: Any, out_dir: Path, *, resume: bool = False, overwrite: bool = False) -> None:
        """Start a new run (the previous one must have been stopped)."""

    @abstractmethod
    def pause(self) -> None:
        """Pause training between two environment steps."""

    @abstractmethod
    def resume(self) -> None:
        """Continue a paused run."""

    @abstractmethod
    def stop(self, *, timeout: float = 120.0) -> Path | None:
        """End the current run; the runner writes a checkpoint as it stops. Returns its path."""

    @abstractmethod
    def save_checkpoint(self) -> Path:
        """Write a checkpoint of the running run; returns its path."""

    @abstractmethod
    def set_filter_params(self, **changes: float) -> Any:
        """Change the running filter's parameters; returns the new ``FilterParams``.

        Raises:
            ConfigError: a value is invalid; the run keeps its old parameters.
            WorkerError: there is no run.
        """

    @abstractmethod
    def kick(self, size: float) -> dict[str, Any]:
        """Disturb the running episode once (see :meth:`sacclf_core.training.Runner.kick`).

        Raises:
            ConfigError: ``size`` is out of range or the run is not going; nothing changes.
            WorkerError: there is no run.
        """

    @abstractmethod
    def filter_params(self) -> Any:
        """The ``FilterParams`` the running filter holds now (what the last step used or the next uses)."""

    @abstractmethod
    def status(self) -> Any | None:
        """The current run's ``RunStatus`` (``None`` before the first run)."""

    @abstractmethod
    def read(self) -> TelemetryBatch:
        """The telemetry recorded since the previous call."""

    @abstractmethod
    def close(self) -> None:
        """Release the worker (a run still going is stopped, which checkpoints it)."""

    @property
    def has_run(self) -> bool:
        """Whether a run has been started (it may have finished or failed since)."""
        return self.status() is not None


# ---------------------------------------------------------------------------------------- thread
class ThreadWorker(Worker):
    """Training in a thread of this process (the runner's own)."""

    kind = "thread"

    def __init__(self, runner_factory: RunnerFactory = default_runner_factory) -> None:
        self._factory = runner_factory
        self._lock = threading.RLock()
        self._runner: Any | None = None
        self._step_cursor = 0
        self._episode_cursor = 0
        self._run_id = 0
        self._thread: threading.Thread | None = None

    @property
    def training_thread_id(self) -> int | None:
        """Native id of the current run's training thread (for CPU accounting)."""
        return None if self._thread is None else self._thread.native_id

    @property
    def runner(self) -> Any | None:
        """The current runner, for callers in this process (tests, the benchmark)."""
        return self._runner

    def start_run(self, config: Any, out_dir: Path, *, resume: bool = False, overwrite: bool = False) -> None:
        with self._lock:
            if self._runner is not None and _is_active(self._runner.status()):
                raise WorkerError("a run is still going; stop it before starting another")
            runner = self._factory(config, Path(out_dir), resume=resume, overwrite=overwrite)
            self._runner = runner
            self._step_cursor = 0
            self._episode_cursor = 0
            self._run_id += 1
            self._thread = runner.start()

    def _current(self) -> Any:
        if self._runner is None:
            raise WorkerError("no run has been started")
        return self._runner

    def pause(self) -> None:
        with self._lock:
            self._current().pause()

    def resume(self) -> None:
        with self._lock:
            self._current().resume()

    def stop(self, *, timeout: float = 120.0) -> Path | None:
        with self._lock:
            if self._runner is None:
                return None
            return _stop_runner(self._runner, timeout=timeout)

    def save_checkpoint(self) -> Path:
        with self._lock:
            return Path(self._current().save_checkpoint())

    def set_filter_params(self, **changes: float) -> Any:
        with self._lock:
            return self._current().set_filter_params(**changes)

    def kick(self, size: float) -> dict[str, Any]:
        with self._lock:
            return self._current().kick(size)

    def filter_params(self) -> Any:
        return self._current().filter.params

    def status(self) -> Any | None:
        runner = self._runner
        return None if runner is None else runner.status()

    def read(self) -> TelemetryBatch:
        with self._lock:
            runner = self._runner
            if runner is None:
                return TelemetryBatch([], [], self._run_id)
            self._step_cursor, steps = runner.telemetry.read_steps(self._step_cursor)
            self._episode_cursor, episodes = runner.telemetry.read_episodes(self._episode_cursor)
            return TelemetryBatch(list(steps), list(episodes), self._run_id)

    def close(self) -> None:
        with self._lock:
            if self._runner is not None and _is_active(self._runner.status()):
                _stop_runner(self._runner, timeout=120.0)


#: runner states in which a run is going (``sacclf_core.training.STATES``).
ACTIVE_STATES = ("created", "running", "paused", "stopping")


def _is_active(status: Any) -> bool:
    return status is not None and status.state in ACTIVE_STATES


def _stop_runner(runner: Any, *, timeout: float) -> Path | None:
    """Stop a runner (it writes a checkpoint as it stops) and wait for it; returns the checkpoint."""
    if _is_active(runner.status()):
        runner.stop()
    if not runner.join(timeout):
        raise WorkerError(f"the training run did not stop within {timeout} s")
    summary = runner.summary
    return None if summary is None or summary.checkpoint is None else Path(summary.checkpoint)


# --------------------------------------------------------------------------------------- process
class ProcessWorker(Worker):
    """Training in a child process; see the module docstring.

    Args:
        runner_factory: module-level callable building the runner in the child.
        forward_period: how often the child sends new telemetry and the status, in s.
        command_timeout: how long a command waits for the child's answer, in s.
    """

    kind = "process"

    def __init__(
        self,
        runner_factory: RunnerFactory = default_runner_factory,
        *,
        forward_period: float = 0.025,
        command_timeout: float = 120.0,
    ) -> None:
        self._factory = runner_factory
        self._forward_period = forward_period
        self._timeout = command_timeout
        self._ctx = mp.get_context("spawn")
        self._cmd_lock = threading.Lock()
        self._data_lock = threading.Lock()
        self._proc: Any = None
        self._cmd: Connection | None = None
        self._data: Connection | None = None
        self._reader: threading.Thread | None = None
        self._steps: list[Any] = []
        self._episodes: list[Any] = []
        self._status: Any | None = None
        self._run_id = 0
        self._dead_message: str | None = None

    # ------------------------------------------------------------------ child management
    def _ensure_child(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            return
        cmd_parent, cmd_child = self._ctx.Pipe()
        data_parent, data_child = self._ctx.Pipe(duplex=False)
        proc = self._ctx.Process(
            target=_child_main, args=(cmd_child, data_child, self._factory, self._forward_period),
            name="sacclf-training", daemon=True,
        )
        proc.start()
        cmd_child.close()
        data_child.close()
        self._proc, self._cmd, self._data = proc, cmd_parent, data_parent
        self._dead_message = None
        self._reader = threading.Thread(target=self._read_loop, args=(data_parent,), name="sacclf-telemetry",
                                        daemon=True)
        self._reader.start()

    def _read_loop(self, conn: Connection) -> None:
        while True:
            try:
                run_id, steps, episodes, status = conn.recv()
            except (EOFError, OSError):
                break
            with self._data_lock:
                if run_id < self._run_id:
                    continue  # the tail of a previous run
                self._adopt(run_id)
                self._steps.extend(steps)
                self._episodes.extend(episodes)
                # bounded when nobody reads (the same capacity as the runner's own stream)
                del self._steps[:-STEP_BACKLOG], self._episodes[:-EPISODE_BACKLOG]
                self._status = status
        proc = self._proc
        if proc is not None:
            proc.join(1.0)
            code = proc.exitcode
            if code not in (0, None):
                self._dead_message = f"the training process exited with code {code}"
                log.error(self._dead_message)

    def _call(self, *command: Any) -> Any:
        with self._cmd_lock:
            if self._proc is None or not self._proc.is_alive() or self._cmd is None:
                raise WorkerError(self._dead_message or "the training process is not running")
            try:
                self._cmd.send(command)
                if not self._cmd.poll(self._timeout):
                    raise WorkerError(f"the training process did not answer {command[0]!r} within {self._timeout} s")
                ok, value = self._cmd.recv()
            except (EOFError, OSError, BrokenPipeError) as e:
                raise WorkerError(f"lost the training process during {command[0]!r}: {e}") from e
        if not ok:
            raise value
        return value

    # ------------------------------------------------------------------ commands
    def start_run(self, config: Any, out_dir: Path, *, resume: bool = False, overwrite: bool = False) -> None:
        self._ensure_child()
        with self._data_lock:
            run_id = self._run_id + 1
        self._call("start", run_id, config, str(out_dir), resume, overwrite)  # raises if refused
        status = self._call("status")
        with self._data_lock:
            self._adopt(run_id)
            self._status = status

    def _adopt(self, run_id: int) -> None:
        """Switch to a newer run's telemetry (call with ``_data_lock`` held)."""
        if run_id > self._run_id:
            self._run_id = run_id
            self._steps, self._episodes, self._status = [], [], None

    def pause(self) -> None:
        self._call("pause")

    def resume(self) -> None:
        self._call("resume")

    def stop(self, *, timeout: float = 120.0) -> Path | None:
        if self._proc is None or not self._proc.is_alive():
            return None
        path = self._call("stop", timeout)
        status = self._call("status")
        with self._data_lock:
            self._status = status
        return None if path is None else Path(path)

    def save_checkpoint(self) -> Path:
        return Path(self._call("save"))

    def set_filter_params(self, **changes: float) -> Any:
        params = self._call("set", changes)
        with self._data_lock:
            if self._status is not None:
                self._status = _replace_params(self._status, params)
        return params

    def kick(self, size: float) -> dict[str, Any]:
        return self._call("kick", size)

    def filter_params(self) -> Any:
        return self._call("filter")

    def status(self) -> Any | None:
        with self._data_lock:
            status = self._status
        if status is not None and self._dead_message is not None and _is_active(status):
            status = _replace_state(status, "failed", self._dead_message)
        return status

    def read(self) -> TelemetryBatch:
        with self._data_lock:
            steps, self._steps = self._steps, []
            episodes, self._episodes = self._episodes, []
            return TelemetryBatch(steps, episodes, self._run_id)

    def close(self) -> None:
        proc = self._proc
        if proc is None:
            return
        if proc.is_alive():
            with contextlib.suppress(WorkerError, SacClfError):
                self._call("quit")
            proc.join(30.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(5.0)
        for conn in (self._cmd, self._data):
            if conn is not None:
                conn.close()
        self._proc = None

    def fetch_status(self) -> Any | None:
        """The status asked of the child now (not the last forwarded one)."""
        return self._call("status")

    def set_forwarding(self, on: bool) -> None:
        """Turn the child's telemetry forwarding on or off (the benchmark's headless windows)."""
        self._call("forward", bool(on))

    @property
    def pid(self) -> int | None:
        """Process id of the training process (``None`` when it is not running)."""
        return None if self._proc is None else self._proc.pid


def _replace_params(status: Any, params: Any) -> Any:
    try:
        import dataclasses

        return dataclasses.replace(status, params=params)
    except TypeError:
        return status


def _replace_state(status: Any, state: str, error: str) -> Any:
    try:
        import dataclasses

        return dataclasses.replace(status, state=state, error=error)
    except TypeError:
        return status


def _child_main(cmd: Connection, data: Connection, factory: RunnerFactory, forward_period: float) -> None:
    """Body of the training process: answer commands, forward telemetry."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s [training process]: %(message)s")
    state: dict[str, Any] = {"runner": None, "run_id": 0, "factory": factory, "forward": True}
    lock = threading.Lock()
    done = threading.Event()

    def forward() -> None:
        cursors = [0, 0]
        current = None
        while not done.wait(forward_period):
            with lock:
                runner, run_id = state["runner"], state["run_id"]
                if runner is None or not state["forward"]:
                    continue
                if runner is not current:
                    current, cursors = runner, [0, 0]
                cursors[0], steps = runner.telemetry.read_steps(cursors[0])
                cursors[1], episodes = runner.telemetry.read_episodes(cursors[1])
                status = runner.status()
            try:
                data.send((run_id, list(steps), list(episodes), status))
            except (OSError, BrokenPipeError):
                return

    forwarder = threading.Thread(target=forward, name="sacclf-forward", daemon=True)
    forwarder.start()
    try:
        while True:
            try:
                command = cmd.recv()
            except (EOFError, OSError):
                break
            name, args = command[0], command[1:]
            if name == "quit":
                with lock:
                    runner = state["runner"]
                if runner is not None and _is_active(runner.status()):
                    _stop_runner(runner, timeout=120.0)
                cmd.send((True, None))
                break
            try:
                value = _child_command(state, lock, name, args)
                cmd.send((True, value))
            except Exception as e:  # the parent re-raises it; keep the child serving
                if not isinstance(e, SacClfError):
                    log.debug("command %s failed:\n%s", name, traceback.format_exc())
                cmd.send((False, e if _picklable(e) else WorkerError(f"{type(e).__name__}: {e}")))
    finally:
        done.set()
        forwarder.join(2.0)


def _child_command(state: dict[str, Any], lock: threading.Lock, name: str, args: tuple[Any, ...]) -> Any:
    runner = state["runner"]
    if name == "start":
        run_id, config, out_dir, resume, overwrite = args
        if runner is not None and _is_active(runner.status()):
            raise WorkerError("a run is still going; stop it before starting another")
        new = state["factory"](config, Path(out_dir), resume=resume, overwrite=overwrite)
        with lock:
            state["runner"], state["run_id"] = new, run_id
        new.start()
        return None
    if name == "status":
        return None if runner is None else runner.status()
    if name == "forward":
        with lock:
            state["forward"] = bool(args[0])
        return None
    if runner is None:
        raise WorkerError("no run has been started")
    if name == "pause":
        return runner.pause()
    if name == "resume":
        return runner.resume()
    if name == "stop":
        (timeout,) = args
        path = _stop_runner(runner, timeout=timeout)
        return None if path is None else str(path)
    if name == "save":
        return str(runner.save_checkpoint())
    if name == "filter":
        return runner.filter.params
    if name == "kick":
        return runner.kick(*args)
    if name == "set":
        (changes,) = args
        return runner.set_filter_params(**changes)
    raise WorkerError(f"unknown command {name!r}")


def _picklable(e: BaseException) -> bool:
    import pickle

    try:
        pickle.loads(pickle.dumps(e))
    except Exception:
        return False
    return True


def make_worker(kind: str = DEFAULT_WORKER, runner_factory: RunnerFactory = default_runner_factory) -> Worker:
    """A worker of the given kind (``"process"`` or ``"thread"``).

    Raises:
        ConfigError: unknown kind.
    """
    from sacclf_core.validation import check_choice

    check_choice("worker", kind, WORKER_KINDS)
    if kind == "thread":
        return ThreadWorker(runner_factory)
    return ProcessWorker(runner_factory)


def wait_for(predicate: Callable[[], bool], timeout: float, period: float = 0.02) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` s pass; returns its last value."""
    end = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(period)
