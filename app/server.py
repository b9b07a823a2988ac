"""The dashboard: a viser server over a training worker, with one controller for every tab.

:class:`Dashboard` owns the shared state (run settings, filter parameters, the episode trace, the
parameter changes) and is the only place that commands the worker; run commands are serialised
by ``_run_lock``, the drawing buffers by ``_data_lock``. One update loop (``update_hz``, 25 Hz)
moves the scene, pushes charts and status. Parameter changes are validated by the runner, and a
refused slider snaps back after ``snap_back_s``. The threads, the learning curve, kicks and pace:
docs/design-notes.md#app.server.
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

import numpy as np
import viser

from app.controls import (
    COMPARE_AUTO,
    COMPARE_NONE,
    PACE_OPTIONS,
    SLIDERS,
    Controls,
    bias_presets,
    format_changes,
    format_status,
    kick_label,
    kick_spec,
)
from app.learning import (
    Ghost,
    RunFiles,
    certificate_row,
    learning_rows,
    list_runs,
    reference_costs,
    run_env,
    write_references,
)
from app.plane import plane_view
from app.plots import EpisodeHistory, EpisodeTrace, LearningView, LivePlots
from app.scene import Scene
from app.worker import ACTIVE_STATES, Worker, WorkerError
from sacclf_core.config import FilterParams, RunConfig
from sacclf_core.errors import SacClfError
from sacclf_core.systems import system_class

log = logging.getLogger(__name__)

#: bias preset used when "model bias" is switched on.
BIAS_ON = "both"
U_UNITS = {"satellite": "N·m", "nct": "–"}
#: steps between evaluations of the policy when the run's config sets none (``eval_interval = 0``).
DEFAULT_EVAL_EVERY = 2000


def run_settings(config: RunConfig) -> dict[str, Any]:
    """The settings the GUI shows for a config: env name, CLF method, bias on/off."""
    return {"env": config.env.name, "clf": config.clf.method, "bias": config.env.bias != "none"}


def apply_settings(config: RunConfig, *, env: str, clf: str, bias: bool, params: FilterParams) -> RunConfig:
    """``config`` with the GUI's settings and the current filter parameters.

    Switching the environment takes that system's own horizon and dt. Model bias on is the
    preset :data:`BIAS_ON` where the system has it, else its first preset other than ``"none"``
    (a system with none stays unbiased).
    """
    env_cfg = config.env
    if env != env_cfg.name:
        cls = system_class(env, what="env")
        env_cfg = dataclasses.replace(env_cfg, name=env, horizon=cls.default_horizon, dt=cls.default_dt)
    presets = bias_presets(env)
    on = BIAS_ON if BIAS_ON in presets else (presets[0] if presets else "none")
    env_cfg = dataclasses.replace(env_cfg, bias=on if bias else "none")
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
        runs_dir: where run directories are created (``dashboard-<env>-<time>-<n>``, the env's name
            without a colon: :func:`~sacclf_core.training.record.run_name`).
        update_hz: scene update rate, Hz (the satellite pose is pushed on every tick with new data).
        plot_every: push the charts every n-th scene tick.
        status_every: refresh the status panel every n-th scene tick.
        snap_back_s: delay before a refused slider value snaps back, s.
        eval_every: steps between the learning curve's evaluations for a run whose config has
            ``eval_interval = 0`` (``None``: :data:`DEFAULT_EVAL_EVERY`; 0: no evaluations).
        ghost: show the LQR ghost from the start.
        pace: initial scene pace, one of :data:`app.controls.PACE_OPTIONS`.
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
        eval_every: int | None = None,
        ghost: bool = False,
        pace: str = PACE_OPTIONS[0],
    ) -> None:
        self.server = server
        self.worker = worker
        self.config = config
        self.runs_dir = Path(runs_dir)
        self.update_hz = float(update_hz)
        self.plot_every = int(plot_every)
        self.status_every = int(status_every)
        self.snap_back_s = float(snap_back_s)
        self.eval_every = DEFAULT_EVAL_EVERY if eval_every is None else int(eval_every)
        if pace not in PACE_OPTIONS:
            raise SacClfError(f"pace must be one of {', '.join(map(repr, PACE_OPTIONS))}, got {pace!r}")
        self.view: dict[str, Any] = {"ghost": bool(ghost), "pace": pace, "compare": COMPARE_AUTO,
                                     "kick_size": kick_spec(config.env.name).default}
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
        #: who may change the run; set by :class:`app.gate.OperatorGate` (None: everyone).
        self.gate: Any = None
        self.learning = LearningView(env=config.env.name)
        self._files: RunFiles | None = None
        self._certificate: dict[str, Any] | None = None
        self._overlay: RunFiles | None = None
        self._ghost: Ghost | None = None
        self._ghost_episode: int | None = None
        self._replay: dict[str, Any] | None = None
        #: (step, seconds after the run started) of the first evaluation below the filter-alone line
        self.below_filter_alone: tuple[int, float] | None = None
        self._run_t0 = time.monotonic()

        server.gui.configure_theme(control_width="large", show_share_button=False, show_logo=False,
                                   brand_color=(40, 80, 170))
        server.gui.main_panel.dock_left()
        server.gui.main_panel.set_width(380)
        self.scene = Scene(server)
        self.controls = Controls(server, self, self.params, **{"env": self.settings["env"],
                                                               "clf_method": self.settings["clf"],
                                                               "bias": self.settings["bias"]},
                                 ghost=self.view["ghost"], pace=self.view["pace"])
        self.plot_panel = server.gui.add_panel()
        self.plot_tab = self.plot_panel.add_tab("Live plots", viser.Icon.CHART_LINE)
        self.plot_panel.dock_right()
        self.plot_panel.set_width(560)
        self.plots = LivePlots(server)
        self._show_env(self.settings["env"])
        self.scene.set_ghost(self.view["ghost"])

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
        """``dashboard-<system>-<UTC time>-<n>``, new; the system's name without a colon (:func:`run_name`)."""
        from sacclf_core.training.record import run_name

        stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
        while True:
            path = self.runs_dir / f"dashboard-{run_name(self.settings['env'])}-{stamp}-{next(self._counter)}"
            if not path.exists():
                return path

    def start_run(self) -> Path | None:
        """Start a new run with the current settings and parameters; returns its directory."""
        with self._run_lock:
            status = self.worker.status()
            if status is not None and status.state in ACTIVE_STATES:
                self.worker.stop()
            config = self.with_evaluations(apply_settings(self.config, params=self.params, **self.settings))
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

    def resume_run(self, run_dir: Path) -> None:
        """Stop the current run (with a checkpoint) and continue ``run_dir`` from its latest checkpoint.

        The dashboard's settings, sliders and configuration become the resumed run's.

        Raises:
            SacClfError: the run cannot be resumed (no checkpoint, unreadable checkpoint, ...); the
                current run has then been stopped and nothing else is running.
        """
        from sacclf_core.training.record import load_config_dict

        config = RunConfig.from_dict(load_config_dict(run_dir))
        with self._run_lock:
            status = self.worker.status()
            if status is not None and status.state in ACTIVE_STATES:
                self.worker.stop()
            try:
                self.worker.start_run(config, run_dir, resume=True)
            except (SacClfError, OSError) as e:
                self._start_error = f"cannot resume {run_dir.name}: {e}"
                raise SacClfError(self._start_error) from e
            self.config, self.params = config, config.filter
            self.settings = run_settings(config)
            with self._data_lock:
                self.changes = []
                self._start_error = None
            if self.settings["env"] != self._shown_env:
                self._show_env(self.settings["env"])
            c = self.controls
            for name, slider in c.sliders.items():
                value = float(getattr(config.filter, name))
                if slider.min <= value <= slider.max:  # (a value off the slider stays as the run has it)
                    slider.value = value
            c.env.value, c.clf.value, c.bias.value = self.settings["env"], self.settings["clf"], self.settings["bias"]
        log.info("resumed run %s from the GUI", run_dir)

    def with_evaluations(self, config: RunConfig) -> RunConfig:
        """``config`` with the dashboard's evaluation interval if it sets none."""
        if config.eval_interval == 0 and self.eval_every > 0:
            return config.replace(eval_interval=self.eval_every)
        return config

    def _show_env(self, env: str) -> None:
        system = system_class(env, what="env")()
        builtin = env in ("satellite", "nct")
        labels = None if builtin else tuple(getattr(system, "state_labels", None)
                                            or (f"x{i + 1}" for i in range(system.n)))
        if env == "satellite":
            self.scene.show_env(env)
        else:  # a phase plane: NCT's, or any other system's in two of its states (app.plane)
            from sacclf_core import design_clf

            P = design_clf(system, self.settings["clf"]).P
            if builtin:
                self.scene.show_env(env, P)
            else:
                plane = plane_view(system, P, labels)
                self.scene.show_env(env, plane.P, labels=plane.labels, center=plane.center, scale=plane.scale,
                                    states=plane.states, caption=plane.caption)
        self.plots.configure(system.m, U_UNITS.get(env, "–"), self.plot_tab, env,
                             episode_s=self.config.env.horizon * self.config.env.dt if self.config.env.name == env
                             else system.default_horizon * system.default_dt, state_labels=labels)
        self.controls.bias.disabled = not bias_presets(env)
        spec = kick_spec(env)
        slider = self.controls.kick_size
        slider.label, slider.min, slider.max, slider.step = kick_label(env), spec.low, spec.high, spec.step
        self.view["kick_size"] = spec.default
        slider.value = spec.default
        self._shown_env = env
        if self._certificate is not None and self._files is not None and self._files.env == env:
            self.scene.show_region(float(self._certificate["c_star"]))  # the view was drawn anew: its region too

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
            if name == "clf" and self.scene.view == "phase":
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

    def on_kick(self, client: viser.ClientHandle | None, size: float | None = None) -> dict[str, Any] | None:
        """The Kick button: disturb the running episode (``size`` default: the kick-size slider's)."""
        if self.gate is not None and not self.gate.allow("command", "kick", client):
            return None
        size = float(self.view["kick_size"] if size is None else size)
        with self._run_lock:
            try:
                request = self.worker.kick(size)
            except SacClfError as e:
                self.controls.kick_message.content = f"✗ kick refused: {e}"
                if client is not None:
                    client.add_notification("Kick refused", str(e), auto_close_seconds=6.0, color="red")
                return None
        status = self.worker.status()
        step = 0 if status is None else int(status.step)
        unit = kick_spec(self.settings["env"]).unit
        self.controls.kick_message.content = f"✓ kick of {size:g} {unit} sent (after step {step:,})"
        return request

    def on_view(self, name: str, value: Any, client: viser.ClientHandle | None) -> None:
        """A view control: ghost on/off, scene pace, the run to compare with, the kick size."""
        if self.gate is not None and not self.gate.allow("view", name, client, value):
            return
        with self._run_lock:
            if self.view.get(name) == value:
                return
            if name == "kick_size":
                spec = kick_spec(self.settings["env"])
                try:
                    size = float(value)
                    if not spec.low <= size <= spec.high:
                        raise ValueError
                except (TypeError, ValueError):
                    self.controls.kick_message.content = (
                        f"✗ kick size must be in [{spec.low:g}, {spec.high:g}] {spec.unit}, got {value!r}")
                    self.controls.kick_size.value = self.view["kick_size"]
                    return
                value = size
            elif name == "pace" and value not in PACE_OPTIONS:
                self.controls.pace.value = self.view["pace"]
                return
            self.view[name] = value
            handle = {"ghost": self.controls.ghost, "pace": self.controls.pace, "compare": self.controls.compare,
                      "kick_size": self.controls.kick_size}[name]
            if client is None and handle.value != value:  # a change made on the server: show it in the page
                handle.value = value
            with self._data_lock:
                if name == "ghost":
                    self.scene.set_ghost(bool(value))
                    self._ghost_episode = None  # fly it for the current episode
                    if value and self.view["pace"] != PACE_OPTIONS[0]:
                        self._fly_ghost()
                elif name == "pace":
                    self._replay = None
                elif name == "compare":
                    self._choose_overlay()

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
                self._replay = None
            if tick % self.status_every == 0 or self._files is None:
                self._poll_files(status)
            moved = bool(tel.steps)
            self.trace.extend(tel.steps)
            self.history.extend(tel.episodes)
            if (moved and self.view["ghost"] and self.view["pace"] == PACE_OPTIONS[0]
                    and self.trace.episode != self._ghost_episode):
                self._fly_ghost()  # (at real-time pace the replay flies it when it starts an episode)
            x, t, ep_x, v0 = self._scene_state(moved)
            with self.server.atomic():
                if x is not None:
                    self.scene.update(x, ep_x, v0)
                    if self.view["ghost"] and self._ghost is not None and t is not None:
                        self.scene.update_ghost(self._ghost.at(t), self._ghost.until(t))
                if tick % self.plot_every == 0:
                    before = (self.plots._sent.get("trace"), self.plots._sent.get("history"))
                    self.plots.update(self.trace, self.history, self.learning)
                    if before != (self.plots._sent.get("trace"), self.plots._sent.get("history")):
                        self.plot_updates += 1
                if tick % self.status_every == 0:
                    self._render_status(status)
        if x is not None:
            self.scene_updates += 1
            now = time.monotonic()
            self._tick_times.append(now)
            self._tick_times = [t for t in self._tick_times if t > now - 2.0]

    # ------------------------------------------------------------------ scene pace and ghost
    def _scene_state(self, moved: bool) -> tuple[Any, float | None, Any, float | None]:
        """(x, t, episode states so far, V0) the scene shows now; x is None when nothing moved."""
        nct = self.scene.view == "phase"  # the phase plane draws the episode's trajectory and level set
        if self.view["pace"] == PACE_OPTIONS[0]:
            if not moved:
                return None, None, None, None
            if not nct:
                return self.trace.latest_x, self.trace.latest_t, None, None
            a = self.trace.arrays()
            return self.trace.latest_x, self.trace.latest_t, a["x"], float(a["V"][0])
        # real time: replay an episode at 1x; when it is over, start on the newest one
        now = time.monotonic()
        r = self._replay
        if r is not None and r["episode"] == self.trace.episode and moved:
            a = self.trace.arrays()
            r["t"], r["x"] = a["t"], a["x"]
        if r is None or (now - r["wall0"] + r["t"][0] > r["t"][-1] and r["episode"] != self.trace.episode):
            if not len(self.trace):
                return None, None, None, None
            a = self.trace.arrays()
            r = self._replay = {"episode": self.trace.episode, "wall0": now, "t": a["t"], "x": a["x"],
                                "V0": float(a["V"][0])}
            if self.view["ghost"]:
                self._fly_ghost()
        t = min(now - r["wall0"] + float(r["t"][0]), float(r["t"][-1]))
        i = int(np.searchsorted(r["t"], t + 1e-9)) - 1
        i = max(0, min(i, len(r["t"]) - 1))
        if r.get("shown") == i:
            return None, None, None, None
        r["shown"] = i
        if not nct:
            return r["x"][i], float(r["t"][i]), None, None
        return r["x"][i], float(r["t"][i]), r["x"][: i + 1], r["V0"]

    def _fly_ghost(self) -> None:
        """Fly the LQR ghost from the first recorded state of the episode the scene shows."""
        if self._ghost is None or not len(self.trace):
            return
        r = self._replay
        if r is not None and self.view["pace"] != PACE_OPTIONS[0]:
            episode, t0, x0 = r["episode"], float(r["t"][0]), r["x"][0]
        else:
            a = self.trace.arrays()
            episode, t0, x0 = self.trace.episode, float(a["t"][0]), a["x"][0]
        self._ghost.fly(int(episode or 0), t0, x0)
        self._ghost_episode = episode
        if self._files is not None:
            for k in self._files.kicks:
                if k.get("episode") == episode and k.get("t") is not None:
                    self._ghost.kick(float(k["t"]), np.asarray(k["delta"], dtype=np.float64))

    # ------------------------------------------------------------------ the run directory
    def _poll_files(self, status: Any) -> None:
        """Follow the current run's evaluations and events; switch when the run changes."""
        if status is None:
            return
        out_dir = Path(status.out_dir)
        if self._files is None or self._files.run_dir != out_dir:
            self._new_run_files(out_dir)
        files = self._files
        assert files is not None
        n_kicks = len(files.kicks)
        changed = files.poll()
        if self._certificate is None:  # the run's certified region, once its certificate.json is there
            self._certificate = files.certificate()
            if self._certificate is not None:  # drawn on a phase plane (NCT's, a user's plant's); read out for all
                self.scene.show_region(float(self._certificate["c_star"]))
        if self._overlay is not None and self._overlay.poll(events=False):
            self._copy_overlay()
            changed = True
        for k in files.kicks[n_kicks:]:  # a kick in the episode the ghost flies: the ghost gets it too
            if self._ghost is not None and k.get("episode") == self._ghost_episode and k.get("t") is not None:
                self._ghost.kick(float(k["t"]), np.asarray(k["delta"], dtype=np.float64))
        if changed:
            lv = self.learning
            lv.eval_steps, lv.eval_values, lv.markers = files.eval_steps, files.eval_values, files.markers
            lv.version += 1
            self._check_below_filter_alone()

    def _new_run_files(self, out_dir: Path) -> None:
        from sacclf_core.training.record import load_config_dict

        try:
            config = RunConfig.from_dict(load_config_dict(out_dir))
        except SacClfError:
            config = self.config
        self._files = RunFiles(out_dir, config.env.name)
        self._certificate = None  # the run's certificate.json, once it is there
        self.scene.show_region(None)
        self.learning = LearningView(env=config.env.name)
        self.below_filter_alone = None
        self._run_t0 = time.monotonic()
        self._ghost = Ghost(config)
        self._ghost_episode = None
        self._choose_overlay()
        refs = self._files.references()
        if refs is not None:
            self.learning.refs = refs
        else:
            threading.Thread(target=self._compute_references, args=(config, self._files), daemon=True,
                             name="sacclf-references").start()

    def _compute_references(self, config: RunConfig, files: RunFiles) -> None:
        try:
            refs = reference_costs(config)
            write_references(files.run_dir, refs)
        except Exception:  # the curve still shows without its reference lines
            log.exception("could not compute the reference costs of %s", files.run_dir)
            return
        with self._data_lock:
            if self._files is files:
                self.learning.refs = refs
                self.learning.version += 1
                self._check_below_filter_alone()
        log.info("reference costs of %s: LQR %.4g, filter alone %.4g%s", files.run_dir.name, refs["lqr"],
                 refs["filter_alone"], "" if refs["J_star"] is None else f", J* {refs['J_star']:.4g}")

    def _check_below_filter_alone(self) -> None:
        refs, lv = self.learning.refs, self.learning
        if self.below_filter_alone is not None or not refs or refs.get("filter_alone") is None:
            return
        for step, value in zip(lv.eval_steps, lv.eval_values, strict=True):
            if value < refs["filter_alone"]:
                self.below_filter_alone = (int(step), time.monotonic() - self._run_t0)
                log.info("learning curve below the filter-alone line at step %d (%.4g < %.4g), %.0f s after the "
                         "run started", step, value, refs["filter_alone"], self.below_filter_alone[1])
                return

    def compare_options(self) -> tuple[str, ...]:
        """The choices of the "compare with" dropdown: auto, none, and the runs with evaluations."""
        current = None if self._files is None else self._files.run_dir.resolve()
        names = [d.name for d in list_runs(self.runs_dir, exclude=current)[:30]]
        return (COMPARE_AUTO, COMPARE_NONE, *names)

    def _choose_overlay(self) -> None:
        """Load the run the "compare with" dropdown names (auto: the newest other run of this system)."""
        choice = self.view["compare"]
        current = None if self._files is None else self._files.run_dir.resolve()
        env = self.learning.env
        target: Path | None = None
        if choice == COMPARE_AUTO:
            from sacclf_core.training.record import run_name

            for d in list_runs(self.runs_dir, exclude=current):
                if d.name.startswith((f"dashboard-{run_name(env)}-", f"dashboard-{env}-")) or run_env(d) == env:
                    target = d
                    break
        elif choice != COMPARE_NONE:
            candidate = self.runs_dir / str(choice)
            if candidate.is_dir() and candidate.resolve().is_relative_to(self.runs_dir.resolve()):
                target = candidate
        options = self.compare_options()
        if tuple(self.controls.compare.options) != options:
            self.controls.compare.options = options
        self._overlay = None if target is None else RunFiles(target, run_env(target) or env)
        if self._overlay is not None:
            self._overlay.poll(events=False)
        self._copy_overlay()

    def _copy_overlay(self) -> None:  # (call with _data_lock held)
        lv, ov = self.learning, self._overlay
        lv.overlay_label = "" if ov is None else ov.run_dir.name
        lv.overlay_steps = [] if ov is None else list(ov.eval_steps)
        lv.overlay_values = [] if ov is None else list(ov.eval_values)
        lv.version += 1

    def _learning_rows(self) -> list[tuple[str, str]]:
        lv, files = self.learning, self._files
        if files is None:
            return []
        rows = learning_rows(lv.env, lv.eval_values, files, lv.refs, self.below_filter_alone)
        region = certificate_row(self._certificate)
        return rows if region is None else [*rows, region]

    def scene_rate(self) -> float:
        """Scene pushes per second over the last two seconds."""
        times = self._tick_times
        return 0.0 if len(times) < 2 else (len(times) - 1) / max(times[-1] - times[0], 1e-9)

    def _render_status(self, status: Any) -> None:
        state = None if status is None else status.state
        self.controls.show_status(format_status(status, worker=self.worker.kind, scene_hz=self.scene_rate(),
                                                extra=self._learning_rows()))
        self.controls.show_changes(format_changes(self.changes))
        self.controls.show_buttons(state)
        error = self._start_error or (status.error if status is not None and state == "failed" else None)
        self.controls.show_error(error)


__all__ = ["BIAS_ON", "Dashboard", "apply_settings", "make_server", "run_settings"]
