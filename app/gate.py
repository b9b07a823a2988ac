"""The GUI of the access policy: the operator gate every dashboard event handler asks first.

:class:`OperatorGate` applies an :class:`~app.access.AccessPolicy` to a
:class:`~app.server.Dashboard`: it undoes a refused change, tells the client why, and draws the
per-tab *Operator* and *Load a run* folders. The policy itself is in :mod:`app.access`, the
checks of what a client sends in :mod:`app.checks`.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.access import AccessDeniedError, AccessPolicy
from app.checks import check_setting, resolve_run_path
from sacclf_core.errors import SacClfError

if TYPE_CHECKING:
    import viser

    from app.server import Dashboard

log = logging.getLogger(__name__)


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
            self.dashboard.resume_run(run_dir)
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


__all__ = ["OperatorGate"]
