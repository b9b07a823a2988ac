"""The dashboard: a viser server over a training worker, with one controller for every tab.

:class:`Dashboard` owns the shared state (run settings, filter parameters, the episode trace,
the list of parameter changes) and is the only place that commands the worker. viser runs plain
``def`` callbacks in a thread pool, so two tabs may act at once: run commands and parameter
changes are serialised by ``_run_lock``, the buffers the update loop draws from by
``_data_lock``. The update loop (one thread, :attr:`Dashboard.update_hz`, 25 Hz by default)
drains the worker's telemetry, moves the scene every tick, pushes the charts every
``plot_every``-th tick and the status every ``status_every``-th tick, each batch inside
``server.atomic()``.

Parameter changes are validated on the server by the runner (``FilterParams`` rules, then the
slider's range); a refused value is reported to the tab that sent it and under the sliders, and
the slider snaps back to the value the filter runs with after ``snap_back_s`` (so that typing a
number digit by digit into the slider's box is not fought on every keystroke).
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import viser

from app.controls import SLIDERS, Controls, format_changes, format_status
from app.plots import EpisodeHistory, EpisodeTrace, LivePlots
from app.scene import Scene
from app.worker import ACTIVE_STATES, Worker, WorkerError
from sacclf_core.config import FilterParams, RunConfig
from sacclf_core.errors import SacClfError
from sacclf_core.systems import SYSTEMS

log = logging.getLogger(__name__)

#: bias preset used when "model bias" is switched on.
BIAS_ON = "both"
U_UNITS = {"satellite": "N·m", "nct": "–"}


def run_settings(config: RunConfig) -> dict[str, Any]:
    """The settings the GUI shows for a config: env name, CLF method, bias on/off."""
    return {"env": config.env.name, "clf": config.clf.method, "bias": config.env.bias != "none"}


def apply_settings(config: RunConfig, *, env: str, clf: str, bias: bool, params: FilterParams) -> RunConfig:
    """``config`` with the GUI's settings and the current filter parameters.

    Switching the environment takes that system's own horizon and dt.
    """
    env_cfg = config.env
    if env != env_cfg.name:
        env_cfg = dataclasses.replace(env_cfg, name=env, horizon=SYSTEMS[env].default_horizon,
                                      dt=SYSTEMS[env].default_dt)
    env_cfg = dataclasses.replace(env_cfg, bias=BIAS_ON if bias else "none")
    return dataclasses.replace(config, env=env_cfg, clf=dataclasses.replace(config.clf, method=clf), filter=params)


def make_server(host: str = "127.0.0.1", port: int = 8080) -> viser.ViserServer:
    """The viser server of a dashboard; if ``port`` is taken viser takes the next free one (see ``get_port()``)."""
    return viser.ViserServer(host=host, port=port, label="SAC-CLF dashboard", verbose=False)


class Dashboard:
    """Controller of one dashboard server.

    Args:
        server: the viser server to draw on.
        worker: the training worker (its runs are started here).
        config: the run configuration; the GUI's settings and sliders start from it.
        runs_dir: where run directories are created (``dashboard-<env>-<time>``).
        update_hz: scene update rate, Hz (the satellite pose is pushed on every tick with new data).
        plot_every: push the charts every n-th scene tick.
        status_every: refresh the status panel every n-th scene tick.
        snap_back_s: delay before a refused slider value snaps back, s.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        worker: Worker,
        config: RunConfig,
        runs_dir: Path,
        *,
        update_hz: float = 25.0,
        plot_every: int = 3,
        status_every: int = 5,
        snap_back_s: float = 0.6,
    ) -> None:
        self.server = server
        self.worker = worker
        self.config = config
        self.runs_dir = Path(runs_dir)
        self.update_hz = float(update_hz)
        self.plot_every = int(plot_every)
        self.status_every = int(status_every)
        self.snap_back_s = float(snap_back_s)
        self.settings = run_settings(config)
        self.params = config.filter
        self._run_lock = threading.RLock()
        self._data_lock = threading.Lock()
        self._stop = threading.Event()
        self._suspended = threading.Event()
        self._thread: threading.Thread | None = None
        self._snap_tokens: dict[str, int] = {}
        self._timers: list[threading.Timer] = []
        self._run_seen = -1
        self._shown_env: str | None = None
        self._start_error: str | None = None
        self._counter = itertools.count(1)
        self.trace = EpisodeTrace()
        self.history = EpisodeHistory()
        self.changes: list[tuple[int, str, float, float, str]] = []
        #: number of scene pushes that moved the satellite / phase-plane state (for tests and the benchmark).
        self.scene_updates = 0
        self.plot_updates = 0
        self._tick_times: list[float] = []
        #: who may change the run; set by :class:`app.auth.OperatorGate` (None: everyone).
        self.gate: Any = None

        server.gui.configure_theme(control_width="large", show_share_button=False, show_logo=False,
                                   brand_color=(40, 80, 170))
        server.gui.main_panel.dock_left()
        server.gui.main_panel.set_width(380)
        self.scene = Scene(server)
        self.controls = Controls(server, self, self.params, **{"env": self.settings["env"],
                                                               "clf_method": self.settings["clf"],
                                                               "bias": self.settings["bias"]})
        self.plot_panel = server.gui.add_panel()
        self.plot_tab = self.plot_panel.add_tab("Live plots", viser.Icon.CHART_LINE)
        self.plot_panel.dock_right()
        self.plot_panel.set_width(560)
        self.plots = LivePlots(server)
        self._show_env(self.settings["env"])

    # ------------------------------------------------------------------ lifecycle
    def start(self, *, start_training: bool = True) -> None:
        """Start the update loop and (by default) the first run."""
        if start_training:
            self.start_run()
        self._thread = threading.Thread(target=self._loop, name="sacclf-dashboard", daemon=True)
        self._thread.start()

    def suspend_updates(self, suspended: bool) -> None:
        """Stop (or restart) pushing scene, charts and status; training is not affected."""
        if suspended:
            self._suspended.set()
        else:
            self._suspended.clear()

    def shutdown(self, timeout: float = 120.0) -> Path | None:
        """Stop the update loop and the run (which checkpoints it); returns the checkpoint path."""
        self._stop.set()
        for timer in self._timers:
            timer.cancel()
        if self._thread is not None:
            self._thread.join(5.0)
        with self._run_lock:
            try:
                return self.worker.stop(timeout=timeout)
            except (WorkerError, SacClfError) as e:
                log.error("could not stop the run cleanly: %s", e)
                return None

    def _new_run_dir(self) -> Path:
        stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
        while True:
            path = self.runs_dir / f"dashboard-{self.settings['env']}-{stamp}-{next(self._counter)}"
            if not path.exists():
                return path

    def start_run(self) -> Path | None:
        """Start a new run with the current settings and parameters; returns its directory."""
        with self._run_lock:
            status = self.worker.status()
            if status is not None and status.state in ACTIVE_STATES:
                self.worker.stop()
            config = apply_settings(self.config, params=self.params, **self.settings)
            out_dir = self._new_run_dir()
            with self._data_lock:
                self.changes = []
                self._start_error = None
                self.trace.clear()
                self.history.clear()
                if self.settings["env"] != self._shown_env:
                    self._show_env(self.settings["env"])
            try:
                self.worker.start_run(config, out_dir)
            except (SacClfError, OSError) as e:
                self._start_error = f"{type(e).__name__}: {e}"
                log.error("could not start a run: %s", self._start_error)
                return None
            log.info("started a run in %s", out_dir)
            return out_dir

    def _show_env(self, env: str) -> None:
        system = SYSTEMS[env]()
        P = None
        if env == "nct":
            from sacclf_core import design_clf

            P = design_clf(system, self.settings["clf"]).P
        self.scene.show_env(env, P)
        self.plots.configure(system.m, U_UNITS[env], self.plot_tab)
        self._shown_env = env

    # ------------------------------------------------------------------ user actions (thread pool)
    def on_param(self, name: str, value: float, client: viser.ClientHandle | None) -> None:
        """A slider moved: validate on the server, apply to the running filter or refuse."""
        if self.gate is not None and not self.gate.allow("param", name, client):
            return
        with self._run_lock:
            old = float(getattr(self.params, name))
            if value == old:
                return
            self._snap_tokens[name] = self._snap_tokens.get(name, 0) + 1
            spec = next(s for s in SLIDERS if s.name == name)
            try:
                new = self.params.replace(**{name: value})  # validated; used by the next run
                # the slider's range is checked before the running filter is touched
                if not spec.low <= value <= spec.high:
                    raise SacClfError(f"{name} must be in [{spec.low:g}, {spec.high:g}] on this slider, got {value:g}")
                status = self.worker.status()
                if status is not None and status.state in ACTIVE_STATES:
                    new = self.worker.set_filter_params(**{name: value})
            except SacClfError as e:
                self._refuse(name, value, str(e), client)
                return
            self.params = new
            step = 0 if status is None else int(status.step)
            who = "server" if client is None else f"tab {client.client_id}"
            with self._data_lock:
                self.changes.append((step, name, old, float(getattr(new, name)), who))
            self.controls.param_message.content = (
                f"✓ {name} = {value:g} sent to the running filter (after step {step:,})")

    def _refuse(self, name: str, value: float, reason: str, client: viser.ClientHandle | None) -> None:
        current = float(getattr(self.params, name))
        text = f"✗ {name} = {value:g} refused: {reason}. Kept {name} = {current:g}."
        self.controls.param_message.content = text
        if client is not None:
            client.add_notification("Value refused", text, auto_close_seconds=6.0, color="red")
        token = self._snap_tokens[name]
        timer = threading.Timer(self.snap_back_s, self._snap_back, args=(name, token))
        timer.daemon = True
        self._timers = [t for t in self._timers if t.is_alive()] + [timer]
        timer.start()

    def _snap_back(self, name: str, token: int) -> None:
        with self._run_lock:
            if self._stop.is_set() or self._snap_tokens.get(name) != token:
                return  # a newer value arrived meanwhile
            self.controls.sliders[name].value = float(getattr(self.params, name))

    def on_setting(self, name: str, value: Any, client: viser.ClientHandle | None) -> None:
        """Environment, CLF design or model bias changed: start a new run with it."""
        if self.gate is not None and not self.gate.allow("setting", name, client, value):
            return
        with self._run_lock:
            if self.settings.get(name) == value:
                return
            self.settings[name] = value
            if name == "clf" and self.settings["env"] == "nct":
                self._shown_env = None  # redraw the level set with the new P
            self._notify_all("New run", f"{name} = {value}: the current run is checkpointed and a new one starts.")
            self.start_run()

    def on_command(self, name: str, client: viser.ClientHandle | None) -> None:
        """A button: start, pause, resume, reset, save."""
        if self.gate is not None and not self.gate.allow("command", name, client):
            return
        with self._run_lock:
            try:
                if name == "start":
                    status = self.worker.status()
                    if status is not None and status.state in ACTIVE_STATES:
                        raise WorkerError("a run is already going; press Reset to start over")
                    self.start_run()
                elif name == "pause":
                    self.worker.pause()
                elif name == "resume":
                    self.worker.resume()
                elif name == "reset":
                    self.start_run()
                elif name == "save":
                    path = self.worker.save_checkpoint()
                    if client is not None:
                        client.add_notification("Checkpoint saved", str(path), auto_close_seconds=5.0)
                else:
                    raise WorkerError(f"unknown command {name!r}")
            except SacClfError as e:
                if client is not None:
                    client.add_notification(f"{name} failed", str(e), auto_close_seconds=6.0, color="red")
                self.controls.param_message.content = f"✗ {name}: {e}"

    def _notify_all(self, title: str, body: str) -> None:
        for client in self.server.get_clients().values():
            client.add_notification(title, body, auto_close_seconds=4.0)

    # ------------------------------------------------------------------ the update loop
    def _loop(self) -> None:
        period = 1.0 / self.update_hz
        next_t = time.monotonic()
        for tick in itertools.count():
            if self._stop.is_set():
                return
            try:
                if not self._suspended.is_set():
                    self._tick(tick)
            except Exception:  # the loop must outlive a bad frame
                log.exception("dashboard update failed")
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:
                next_t = time.monotonic()
            elif delay > 0:
                self._stop.wait(delay)

    def _tick(self, tick: int) -> None:
        tel = self.worker.read()
        status = self.worker.status()
        with self._data_lock:
            if tel.run_id != self._run_seen:
                self.trace.clear()
                self.history.clear()
                self._run_seen = tel.run_id
            moved = bool(tel.steps)
            self.trace.extend(tel.steps)
            self.history.extend(tel.episodes)
            x = self.trace.latest_x
            ep_x = v0 = None
            if moved and self._shown_env == "nct":
                arrays = self.trace.arrays()
                ep_x, v0 = arrays["x"], float(arrays["V"][0])
            with self.server.atomic():
                if moved:
                    self.scene.update(x, ep_x, v0)
                if tick % self.plot_every == 0:
                    before = (self.plots._sent.get("trace"), self.plots._sent.get("history"))
                    self.plots.update(self.trace, self.history)
                    if before != (self.plots._sent.get("trace"), self.plots._sent.get("history")):
                        self.plot_updates += 1
                if tick % self.status_every == 0:
                    self._render_status(status)
        if moved:
            self.scene_updates += 1
            now = time.monotonic()
            self._tick_times.append(now)
            self._tick_times = [t for t in self._tick_times if t > now - 2.0]

    def scene_rate(self) -> float:
        """Scene pushes per second over the last two seconds."""
        times = self._tick_times
        return 0.0 if len(times) < 2 else (len(times) - 1) / max(times[-1] - times[0], 1e-9)

    def _render_status(self, status: Any) -> None:
        state = None if status is None else status.state
        self.controls.show_status(format_status(status, worker=self.worker.kind, scene_hz=self.scene_rate()))
        self.controls.show_changes(format_changes(self.changes))
        self.controls.show_buttons(state)
        error = self._start_error or (status.error if status is not None and state == "failed" else None)
        self.controls.show_error(error)


__all__ = ["BIAS_ON", "Dashboard", "apply_settings", "make_server", "run_settings"]
