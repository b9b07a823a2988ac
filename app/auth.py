"""Who may change a run: the dashboard's operator lock and the runs-directory path check.

The dashboard binds to 127.0.0.1 unless ``--host`` says otherwise. Three modes follow from the
address it listens on and whether an operator passcode is configured (``--passcode`` or the
``SACCLF_PASSCODE`` environment variable; the variable is the better choice, a flag shows in
``ps``):

=============  ==========  ===============================================================
listens on     passcode    who may change the run
=============  ==========  ===============================================================
loopback       none        everyone who can reach the page (only this machine): ``"open"``
any            set         browser tabs that entered the passcode: ``"passcode"``
beyond         none        browser tabs that entered the one-time passcode that
                           ``sacclf-dashboard`` generated at start-up and printed in its
                           log, as Jupyter does with its token: ``"passcode"``
any            (any)       nobody with ``--read-only`` (a public screen): ``"read-only"``
=============  ==========  ===============================================================

:func:`generate_passcode` makes the one-time passcode; ``AccessPolicy(host, passcode=None)``
beyond loopback without ``read_only`` is read-only as before, so that only the command line
decides to generate one.

The lock is per browser client (one viser websocket connection): a tab that unlocks does not
unlock the others, and a reloaded tab is a new client and starts locked. The check is made on
the server for every slider, dropdown, checkbox and button event, so a client that edits the
page or speaks the websocket protocol directly gains nothing. A locked client's change is undone
at once (viser has already shown it to every tab) and the client is told why.

The passcode is compared with :func:`hmac.compare_digest` on its UTF-8 bytes, never logged
(a generated one is printed once on the server's standard output, where the operator reads it),
never put into a GUI element, and the text box it is typed into belongs to that one client and is
cleared after every attempt. After :attr:`AccessPolicy.max_failures` wrong attempts in a row a
client must wait :attr:`AccessPolicy.lockout_s` seconds before the next one; since a reconnecting
tab is a new client, :data:`GLOBAL_FAILURES` wrong attempts from all clients within
``lockout_s`` make every client wait.

:func:`resolve_run_path` is the only way a path typed into the GUI reaches the worker: it
accepts run directories (and a run's latest checkpoint) inside the runs directory only, after
resolving ``..`` and symbolic links.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sacclf_core.errors import ConfigError, SacClfError

if TYPE_CHECKING:
    import viser

    from app.server import Dashboard

log = logging.getLogger(__name__)

#: environment variable holding the operator passcode.
PASSCODE_ENV = "SACCLF_PASSCODE"
PASSCODE_MIN, PASSCODE_MAX = 4, 256
#: wrong attempts from all clients together within ``lockout_s`` that lock out every client.
GLOBAL_FAILURES = 20
MODES = ("open", "passcode", "read-only")


class AccessDeniedError(SacClfError):
    """A client tried to change the run without operator rights."""


class PathRefusedError(ConfigError):
    """A run path given in the GUI is not a run inside the runs directory."""


def is_loopback(host: str) -> bool:
    """Whether listening on ``host`` reaches this machine only.

    ``"localhost"`` and every address in 127.0.0.0/8 or ``::1`` are loopback; ``""``, ``"0.0.0.0"``,
    ``"::"`` (all interfaces) and any other name or address are not.
    """
    name = host.strip().strip("[]")
    if name.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def check_passcode(value: str | None, source: str = "--passcode") -> str | None:
    """``value`` if it is a usable passcode, ``None`` if not given.

    Raises:
        ConfigError: empty, shorter than 4 or longer than 256 characters, or with control
            characters. The message names the length found, never the value.
    """
    if value is None:
        return None
    if not isinstance(value, str):
        raise ConfigError(f"{source} must be a string of {PASSCODE_MIN}-{PASSCODE_MAX} characters, "
                          f"got {type(value).__name__}")
    if not PASSCODE_MIN <= len(value) <= PASSCODE_MAX:
        raise ConfigError(f"{source} must be {PASSCODE_MIN}-{PASSCODE_MAX} characters long, "
                          f"got {len(value)} characters")
    if any(ord(c) < 32 or ord(c) == 127 for c in value):
        raise ConfigError(f"{source} must not contain control characters (the value is not shown)")
    return value


class AccessPolicy:
    """Decides, per client, whether GUI events may change the run.

    Args:
        host: the address the server listens on.
        passcode: the operator passcode, or ``None``.
        read_only: nobody may change the run, whatever the address and passcode (``--read-only``).
        max_failures: wrong attempts in a row before a client must wait. [1, 1000].
        lockout_s: the wait, s. [0, 3600].
        clock: monotonic time source, s (tests pass their own).

    Example:
        >>> policy = AccessPolicy(host="0.0.0.0", passcode="s3cret-code")
        >>> policy.mode, policy.may_control(7)
        ('passcode', False)
        >>> policy.unlock(7, "s3cret-code"), policy.may_control(7), policy.may_control(8)
        (True, True, False)
    """

    def __init__(
        self,
        *,
        host: str,
        passcode: str | None,
        read_only: bool = False,
        max_failures: int = 5,
        lockout_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.host = host
        self._secret = None if passcode is None else check_passcode(passcode).encode("utf-8")
        if isinstance(max_failures, bool) or not isinstance(max_failures, int) or not 1 <= max_failures <= 1000:
            raise ConfigError(f"max_failures must be an integer in [1, 1000], got {max_failures!r}")
        if not (isinstance(lockout_s, (int, float)) and math.isfinite(lockout_s) and 0 <= lockout_s <= 3600):
            raise ConfigError(f"lockout_s must be in [0, 3600] s, got {lockout_s!r}")
        self.max_failures = max_failures
        self.lockout_s = float(lockout_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._unlocked: set[int] = set()
        self._failures: dict[int, int] = {}
        self._blocked_until: dict[int, float] = {}
        self._recent_failures: list[float] = []  # times of wrong attempts from any client
        self._all_blocked_until = 0.0
        if read_only:
            self.mode = "read-only"
            self._secret = None
        elif self._secret is not None:
            self.mode = "passcode"
        elif is_loopback(host):
            self.mode = "open"
        else:
            self.mode = "read-only"
        #: read-only because ``read_only=True`` was asked for (not for want of a passcode)
        self.forced_read_only = bool(read_only)

    @property
    def read_only(self) -> bool:
        """Nobody can change the run (beyond loopback, no passcode)."""
        return self.mode == "read-only"

    def may_control(self, client_id: int | None) -> bool:
        """Whether an event from ``client_id`` may change the run (``None``: the server itself)."""
        if client_id is None or self.mode == "open":
            return True
        if self.mode == "read-only":
            return False
        with self._lock:
            return client_id in self._unlocked

    def unlock(self, client_id: int, attempt: str) -> bool:
        """Check ``attempt`` against the passcode for ``client_id``; True if it is now unlocked.

        Raises:
            AccessDeniedError: no passcode is configured, or the client must wait after too many
                wrong attempts (the message says how long).
        """
        if self._secret is None:
            raise AccessDeniedError("no operator passcode is configured on this server")
        now = self._clock()
        with self._lock:
            wait = max(self._blocked_until.get(client_id, 0.0), self._all_blocked_until) - now
            if wait > 0:
                raise AccessDeniedError(f"too many wrong passcodes; try again in {math.ceil(wait)} s")
            ok = hmac.compare_digest(attempt.encode("utf-8", "surrogatepass"), self._secret)
            if ok:
                self._unlocked.add(client_id)
                self._failures.pop(client_id, None)
                self._blocked_until.pop(client_id, None)
            else:
                n = self._failures.get(client_id, 0) + 1
                self._failures[client_id] = n
                if n >= self.max_failures:
                    self._failures[client_id] = 0
                    self._blocked_until[client_id] = now + self.lockout_s
                # a new connection is a new client: bound the attempts of all clients together too
                self._recent_failures = [t for t in self._recent_failures if t > now - self.lockout_s] + [now]
                if len(self._recent_failures) >= GLOBAL_FAILURES:
                    self._recent_failures = []
                    self._all_blocked_until = now + self.lockout_s
        log.info("operator unlock %s for client %d", "granted" if ok else "refused", client_id)
        return ok

    def lock(self, client_id: int) -> None:
        """Take operator rights back from ``client_id``."""
        with self._lock:
            self._unlocked.discard(client_id)

    def forget(self, client_id: int) -> None:
        """Drop all state of a disconnected client."""
        with self._lock:
            self._unlocked.discard(client_id)
            self._failures.pop(client_id, None)
            self._blocked_until.pop(client_id, None)

    def describe(self) -> str:
        """One line for the GUI saying who may change the run (never the passcode)."""
        if self.mode == "open":
            return "Controls open: this dashboard listens on loopback only."
        if self.mode == "read-only":
            if is_loopback(self.host) or self.forced_read_only:
                return ("**Read-only dashboard** (started with `--read-only`): nobody can change the run from a "
                        "browser.")
            return (f"**Read-only dashboard.** It listens on `{self.host}` and no operator passcode is "
                    f"configured, so nobody can change the run from a browser. Restart it with "
                    f"`{PASSCODE_ENV}` set (or `--passcode`) to allow an operator.")
        return ("**Viewing only until unlocked.** The controls change the run only from a tab that has "
                "entered the operator passcode (folder *Operator*).")


def generate_passcode() -> str:
    """A random one-time operator passcode (16 URL-safe characters, 96 bits)."""
    import secrets

    return secrets.token_urlsafe(12)


def check_setting(name: str, value: Any, envs: tuple[str, ...] | None = None) -> str | None:
    """``None`` if ``value`` is one the run-setting widget ``name`` offers, else the reason.

    ``envs``: the environment dropdown's options (default the built-in systems)."""
    from app.controls import CLF_OPTIONS, ENV_OPTIONS

    allowed: dict[str, tuple[Any, ...]] = {"env": ENV_OPTIONS if envs is None else tuple(envs), "clf": CLF_OPTIONS,
                                           "bias": (True, False)}
    if name not in allowed:
        return f"unknown run setting {name!r}; allowed: {', '.join(allowed)}"
    if isinstance(value, bool) != (name == "bias") or value not in allowed[name]:
        return f"{name} must be one of {', '.join(map(repr, allowed[name]))}, got {value!r}"
    return None


def resolve_run_path(runs_dir: Path, text: str) -> Path:
    """The run directory that ``text`` names, if it lies inside ``runs_dir``.

    ``text`` is relative to ``runs_dir`` (or absolute). ``..`` and symbolic links are resolved
    first, so neither can lead out. A run's checkpoint directory (``<run>/checkpoints/step_N``)
    is accepted if it is the run's latest complete one (the only one a run resumes from) and
    maps to its run directory.

    Raises:
        PathRefusedError: empty, outside ``runs_dir``, missing, or not a run directory; the message
            names the path given and the runs directory.
    """
    from sacclf_core.training.record import latest_checkpoint

    root = Path(runs_dir).resolve()
    raw = (text or "").strip()
    where = f"a run directory inside the runs directory {root}"
    if not raw or "\x00" in raw:
        raise PathRefusedError(f"run path must be {where}, got {raw!r}")
    candidate = Path(raw).expanduser()
    if not candidate.is_absolute():
        candidate = root / candidate
    try:
        resolved = candidate.resolve(strict=True)
    except (OSError, RuntimeError):
        raise PathRefusedError(f"run path must be {where}; {raw!r} does not exist") from None
    if resolved == root or not resolved.is_relative_to(root):
        raise PathRefusedError(f"run path must be {where}, got {raw!r} (resolves to {resolved})")
    if not resolved.is_dir():
        raise PathRefusedError(f"run path must be {where}, got {raw!r}, which is not a directory")
    if (resolved / "config.json").is_file():
        return resolved
    run = resolved.parent.parent
    if resolved.parent.name == "checkpoints" and run.is_relative_to(root) and (run / "config.json").is_file():
        latest = latest_checkpoint(run)
        if latest is not None and latest.resolve() == resolved:
            return run
        raise PathRefusedError(f"run path {raw!r} is a checkpoint but not the run's latest complete one "
                          f"({None if latest is None else latest.name}); a run resumes from its latest")
    raise PathRefusedError(f"run path must be {where}, got {raw!r}, which holds no config.json")


class OperatorGate:
    """Applies an :class:`AccessPolicy` to a :class:`~app.server.Dashboard` and draws its GUI.

    A line at the top says who may change the run. Every tab gets its own (client-scoped)
    *Operator* folder when a passcode is configured (passcode box, Unlock / Lock) and its own
    *Load a run* box, which resumes a run directory from inside the runs directory. The dashboard
    calls :meth:`allow` at the top of each of its event handlers.

    Args:
        dashboard: the controller to guard.
        policy: who may change the run.
    """

    def __init__(self, dashboard: Dashboard, policy: AccessPolicy) -> None:
        self.dashboard = dashboard
        self.policy = policy
        self.refused = 0
        server = dashboard.server
        gui = server.gui
        self.banner = gui.add_markdown(policy.describe(), order=-1000.0)
        #: the last message of a GUI run load (also shown to the tab that asked).
        self.load_message = gui.add_markdown("", order=901.0)
        if policy.read_only:
            dashboard.controls.read_only = True
            self._disable_shared_controls()
        self._panels: dict[int, dict[str, Any]] = {}
        self._panels_lock = threading.Lock()
        server.on_client_connect(self._add_panel)
        server.on_client_disconnect(lambda client: self._drop_panel(client.client_id))
        dashboard.gate = self

    # ------------------------------------------------------------------ the check
    def allow(self, kind: str, name: str, client: viser.ClientHandle | None, value: Any = None) -> bool:
        """Whether an event may act; if not, undo what the client's widget shows and tell it.

        Args:
            kind: ``"param"`` (slider), ``"setting"`` (dropdown or checkbox) or ``"command"``.
            name: the parameter, setting or command name.
            client: the client that sent the event (``None``: the server itself).
            value: a setting's new value, checked against the options the widget offers (a
                client can send any string for a dropdown; an unknown environment would leave
                the dashboard unable to start any run).
        """
        client_id = None if client is None else client.client_id
        if not self.policy.may_control(client_id):
            return self._deny(kind, name, client)
        problem = check_setting(name, value, tuple(self.dashboard.controls.env.options)) if kind == "setting" \
            else None
        if problem is None:
            return True
        self._undo(kind, name)
        self.dashboard.controls.param_message.content = f"✗ {problem}"
        if client is not None:
            client.add_notification("Value refused", problem, auto_close_seconds=6.0, color="red")
        return False

    def _deny(self, kind: str, name: str, client: viser.ClientHandle | None) -> bool:
        client_id = None if client is None else client.client_id
        self.refused += 1
        log.info("refused %s %s from client %s: no operator rights", kind, name, client_id)
        self._undo(kind, name)
        if client is not None:
            why = ("this dashboard is read-only" if self.policy.read_only
                   else "enter the operator passcode in the Operator folder first")
            client.add_notification("Controls locked", f"{name} was not changed: {why}.",
                                    auto_close_seconds=5.0, color="yellow")
        return False

    def _undo(self, kind: str, name: str) -> None:
        d = self.dashboard
        if kind == "param" and name in d.controls.sliders:
            d.controls.sliders[name].value = float(getattr(d.params, name))
        elif kind == "setting":
            handle = {"env": d.controls.env, "clf": d.controls.clf, "bias": d.controls.bias}.get(name)
            if handle is not None:
                handle.value = d.settings[name]
        elif kind == "view":
            c = d.controls
            handle = {"ghost": c.ghost, "pace": c.pace, "compare": c.compare, "kick_size": c.kick_size}.get(name)
            if handle is not None and name in d.view:
                handle.value = d.view[name]

    def _disable_shared_controls(self) -> None:
        c = self.dashboard.controls
        for handle in (*c.sliders.values(), c.env, c.clf, c.bias, *c.buttons.values(), c.kick, c.kick_size,
                       c.ghost, c.pace, c.compare):
            handle.disabled = True

    # ------------------------------------------------------------------ loading a run
    def on_load(self, text: str, client: viser.ClientHandle | None) -> Path | None:
        """Resume the run directory ``text`` (inside the runs directory); returns it or ``None``."""
        if not self.allow("command", "load run", client):
            return None
        try:
            run_dir = resolve_run_path(self.dashboard.runs_dir, text)
            resume_run(self.dashboard, run_dir)
        except SacClfError as e:
            self.load_message.content = f"✗ {e}"
            if client is not None:
                client.add_notification("Run not loaded", str(e), auto_close_seconds=8.0, color="red")
            return None
        self.load_message.content = f"✓ resumed `{run_dir.name}`"
        return run_dir

    # ------------------------------------------------------------------ per-client operator panel
    def _add_panel(self, client: viser.ClientHandle) -> None:
        """Per-tab widgets: the Operator folder (passcode mode) and the run-loading box."""
        panel: dict[str, Any] = {}
        if self.policy.mode == "passcode":
            with client.gui.add_folder("Operator", order=-999.0):
                panel["status"] = client.gui.add_markdown("🔒 locked: changes from this tab are refused.")
                panel["code"] = client.gui.add_text("passcode", "",
                                                    hint="The operator passcode; cleared after each attempt.")
                panel["unlock"] = client.gui.add_button("Unlock")
                panel["lock"] = client.gui.add_button("Lock", visible=False)
            panel["unlock"].on_click(lambda event: self._on_unlock(client, panel))
            panel["lock"].on_click(lambda event: self._on_lock(client, panel))
        read_only = self.policy.read_only
        with client.gui.add_folder("Load a run", expand_by_default=False, order=900.0):
            panel["run_path"] = client.gui.add_text(
                "run directory", "", disabled=read_only,
                hint=f"A run directory inside {self.dashboard.runs_dir} (relative to it), e.g. "
                     f"dashboard-nct-20260101-120000-1. It continues from its latest checkpoint.")
            panel["load"] = client.gui.add_button("Resume this run", disabled=read_only)
        panel["load"].on_click(lambda event: self.on_load(str(panel["run_path"].value), client))
        with self._panels_lock:
            self._panels[client.client_id] = panel

    def _on_unlock(self, client: viser.ClientHandle, panel: dict[str, Any]) -> None:
        attempt = str(panel["code"].value)
        panel["code"].value = ""
        try:
            ok = self.policy.unlock(client.client_id, attempt)
        except AccessDeniedError as e:
            panel["status"].content = f"🔒 {e}"
            return
        del attempt
        if ok:
            panel["status"].content = "🔓 unlocked: this tab may change the run."
            panel["unlock"].visible = panel["code"].visible = False
            panel["lock"].visible = True
        else:
            panel["status"].content = "🔒 wrong passcode."

    def _on_lock(self, client: viser.ClientHandle, panel: dict[str, Any]) -> None:
        self.policy.lock(client.client_id)
        panel["status"].content = "🔒 locked: changes from this tab are refused."
        panel["unlock"].visible = panel["code"].visible = True
        panel["lock"].visible = False

    def _drop_panel(self, client_id: int) -> None:
        self.policy.forget(client_id)
        with self._panels_lock:
            self._panels.pop(client_id, None)

    def panel(self, client_id: int) -> dict[str, Any] | None:
        """The GUI handles of a client's Operator folder (for tests and the load benchmark)."""
        with self._panels_lock:
            return self._panels.get(client_id)


def resume_run(dashboard: Dashboard, run_dir: Path) -> None:
    """Stop the dashboard's current run (with a checkpoint) and continue ``run_dir`` from its latest.

    The dashboard's settings, sliders and configuration become the resumed run's.

    Raises:
        SacClfError: the run cannot be resumed (no checkpoint, unreadable checkpoint, ...); the
            current run has then been stopped and nothing else is running.
    """
    from app.server import run_settings
    from app.worker import ACTIVE_STATES
    from sacclf_core.config import RunConfig
    from sacclf_core.training.record import load_config_dict

    config = RunConfig.from_dict(load_config_dict(run_dir))
    d = dashboard
    with d._run_lock:
        status = d.worker.status()
        if status is not None and status.state in ACTIVE_STATES:
            d.worker.stop()
        try:
            d.worker.start_run(config, run_dir, resume=True)
        except (SacClfError, OSError) as e:
            d._start_error = f"cannot resume {run_dir.name}: {e}"
            raise SacClfError(d._start_error) from e
        d.config, d.params = config, config.filter
        d.settings = run_settings(config)
        with d._data_lock:
            d.changes = []
            d._start_error = None
        if d.settings["env"] != d._shown_env:
            d._show_env(d.settings["env"])
        c = d.controls
        for name, slider in c.sliders.items():
            value = float(getattr(config.filter, name))
            if slider.min <= value <= slider.max:  # (a value off the slider stays as the run has it)
                slider.value = value
        c.env.value, c.clf.value, c.bias.value = d.settings["env"], d.settings["clf"], d.settings["bias"]
    log.info("resumed run %s from the GUI", run_dir)


__all__ = [
    "MODES",
    "PASSCODE_ENV",
    "AccessDeniedError",
    "AccessPolicy",
    "OperatorGate",
    "PathRefusedError",
    "check_passcode",
    "check_setting",
    "generate_passcode",
    "is_loopback",
    "resolve_run_path",
    "resume_run",
]
