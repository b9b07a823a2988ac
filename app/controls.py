"""The dashboard's GUI controls, status panel and list of parameter changes.

Every control is created on the server-wide GUI (``server.gui``), so every browser tab sees the
same widgets with the same values. Callbacks do nothing but hand the event to the
:class:`~app.server.Dashboard` controller, which validates on the server, holds the lock and
decides; this module only builds widgets and renders text.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import viser

from app.dispatch import OrderedEvents
from app.scene import static_path


@dataclass(frozen=True)
class SliderSpec:
    """A live filter parameter and its slider.

    Attributes:
        name: the ``FilterParams`` field.
        label: text on the slider (kept equal to ``name`` so it is easy to find).
        low, high, step: slider range and step; ``FilterParams`` validation still decides.
        hint: tooltip text.
    """

    name: str
    label: str
    low: float
    high: float
    step: float
    hint: str


SLIDERS = (
    SliderSpec("eta0", "eta0", 0.0, 2.0, 0.01,
               "Baseline CLF decay rate η0 [1/s]: the filter enforces dV/dt ≤ −η(t)·V. Must be > 0."),
    SliderSpec("omega_eta", "omega_eta", 0.0, 10.0, 0.1,
               "Adaptation speed ω_η [1/s] of η(t) = η0(1 + k_η); 0 keeps η = η0."),
    SliderSpec("beta", "beta", 0.0, 10.0, 0.1,
               "Vibration damping β: weight on ‖u − u_prev‖² in the QP; 0 turns it off."),
)

ENV_OPTIONS = ("satellite", "nct")
CLF_OPTIONS = ("lqr", "unit")
#: scene pace: the newest training state as it arrives, or the episode replayed at 1x
PACE_OPTIONS = ("training speed", "real time (1x)")
COMPARE_AUTO, COMPARE_NONE = "previous run", "none"


@dataclass(frozen=True)
class KickSpec:
    """The kick-size slider of one system: range, default and unit."""

    low: float
    high: float
    step: float
    default: float
    unit: str


KICKS = {"satellite": KickSpec(0.05, 2.0, 0.05, 0.5, "rad/s"), "nct": KickSpec(0.1, 4.0, 0.1, 1.5, "state units")}


def kick_spec(env: str) -> KickSpec:
    """The kick slider of ``env``: :data:`KICKS` for the built-in systems; for any other, from its
    ``kick_max`` and ``kick_unit`` (steps of 1/40 of the range, default a quarter of it)."""
    if env in KICKS:
        return KICKS[env]
    from sacclf_core.systems import system_class

    cls = system_class(env, what="env")
    high = float(cls.kick_max)
    return KickSpec(high / 40.0, high, high / 40.0, high / 4.0, str(cls.kick_unit))


def kick_label(env: str) -> str:
    return f"kick size [{kick_spec(env).unit}]"


def env_options(env: str | None = None) -> tuple[str, ...]:
    """The environment dropdown's options: the built-in systems, and ``env`` (a user's system the
    dashboard was started on) after them."""
    return ENV_OPTIONS if env is None or env in ENV_OPTIONS else (*ENV_OPTIONS, env)


def bias_presets(env: str) -> tuple[str, ...]:
    """The model-bias presets of ``env`` other than ``"none"``."""
    from sacclf_core.systems import system_class

    return tuple(b for b in system_class(env, what="env").bias_presets if b != "none")


class Controller(Protocol):
    """What the controls call (implemented by :class:`app.server.Dashboard`)."""

    def on_param(self, name: str, value: float, client: viser.ClientHandle | None) -> None: ...
    def on_setting(self, name: str, value: Any, client: viser.ClientHandle | None) -> None: ...
    def on_command(self, name: str, client: viser.ClientHandle | None) -> None: ...
    def on_kick(self, client: viser.ClientHandle | None) -> None: ...
    def on_view(self, name: str, value: Any, client: viser.ClientHandle | None) -> None: ...


class Controls:
    """Builds the control panel.

    Args:
        server: the viser server.
        controller: receives every user action.
        params: the initial ``FilterParams``.
        env, clf_method, bias: the initial run settings.
    """

    def __init__(self, server: viser.ViserServer, controller: Controller, params: Any, *, env: str,
                 clf_method: str, bias: bool, ghost: bool = False, pace: str = PACE_OPTIONS[0]) -> None:
        self.server = server
        gui = server.gui
        self.error_banner = gui.add_markdown("", visible=False)
        gui.add_markdown(
            "**SAC-CLF live training.** Soft Actor-Critic learns to control the plant; every command it "
            "proposes passes a CLF-QP safety filter before it is applied. The sliders change the "
            "running filter at once."
        )
        with gui.add_folder("Run"):
            self.env = gui.add_dropdown("environment", env_options(env), initial_value=env,
                                        hint="Switching starts a new run (the current one is checkpointed).")
            self.clf = gui.add_dropdown("CLF design", CLF_OPTIONS, initial_value=clf_method,
                                        hint="lqr: P from the Riccati equation; unit: P = I. Starts a new run.")
            self.bias = gui.add_checkbox("model bias", initial_value=bias,
                                         hint="The true plant differs from the filter's model (preset 'both': "
                                              "satellite inertia error + disturbance torque; NCT weak actuator + "
                                              "drift; another system: its first bias preset). Starts a new run.",
                                         disabled=not bias_presets(env))
            self.buttons = {
                "start": gui.add_button("Start", hint="Start a new run with the settings above."),
                "pause": gui.add_button("Pause"),
                "resume": gui.add_button("Resume"),
                "reset": gui.add_button("Reset", hint="Checkpoint and end this run, then start a fresh one."),
                "save": gui.add_button("Save checkpoint"),
            }
        with gui.add_folder("Safety filter (live)"):
            self.sliders: dict[str, Any] = {}
            for spec in SLIDERS:
                value = min(max(float(getattr(params, spec.name)), spec.low), spec.high)
                self.sliders[spec.name] = gui.add_slider(spec.label, spec.low, spec.high, spec.step, value,
                                                         hint=spec.hint)
            self.param_message = gui.add_markdown("")
        with gui.add_folder("Disturb the plant"):
            spec = kick_spec(env)
            self.kick_size = gui.add_slider(kick_label(env), spec.low, spec.high, spec.step, spec.default,
                                            hint="Satellite: angular-velocity impulse of this size in a random "
                                                 "direction. NCT: jump of the state (x1, x2) of this size. "
                                                 "Another system: a jump of its state of this size.")
            self.kick = gui.add_button("Kick", hint="Disturb the running episode once; marked on the charts and "
                                                    "logged in events.jsonl.")
            self.kick_message = gui.add_markdown("")
        with gui.add_folder("View"):
            self.ghost = gui.add_checkbox("LQR ghost", initial_value=ghost,
                                          hint="Beside the training satellite, the plant flown by saturated LQR from "
                                               "the same start (NCT: its trajectory in the phase plane).")
            self.pace = gui.add_dropdown("scene pace", PACE_OPTIONS, initial_value=pace,
                                         hint="training speed: the newest state as training makes it; real time: "
                                              "the episode replayed at 1x while training runs on.")
            self.compare = gui.add_dropdown("compare with", (COMPARE_AUTO, COMPARE_NONE), initial_value=COMPARE_AUTO,
                                            hint="Another run's learning curve on the same axes (from the runs "
                                                 "directory).")
        with gui.add_folder("Parameter changes this run"):
            self.changes = gui.add_markdown("none yet")
        with gui.add_folder("Status"):
            self.status = gui.add_markdown("starting…")
        with gui.add_folder("Help", expand_by_default=False):
            gui.add_markdown(static_path("help.md").read_text())

        # Browser events are handled one at a time in arrival order, each with its own value (see app.dispatch).
        self.events = OrderedEvents()
        for name, handle in self.sliders.items():
            self.events.connect(handle, lambda v, client, name=name: controller.on_param(name, float(v), client))
        self.events.connect(self.env, lambda v, client: controller.on_setting("env", v, client))
        self.events.connect(self.clf, lambda v, client: controller.on_setting("clf", v, client))
        self.events.connect(self.bias, lambda v, client: controller.on_setting("bias", bool(v), client))
        for name, button in self.buttons.items():
            self.events.connect(button, lambda _v, client, name=name: controller.on_command(name, client), button=True)
        self.events.connect(self.kick, lambda _v, client: controller.on_kick(client), button=True)
        for name, handle in (("ghost", self.ghost), ("pace", self.pace), ("compare", self.compare),
                             ("kick_size", self.kick_size)):
            self.events.connect(handle, lambda v, client, name=name: controller.on_view(name, v, client))
        self._last_status = ""
        self._last_changes = ""
        #: set by :class:`app.gate.OperatorGate` on a read-only dashboard: every button stays disabled.
        self.read_only = False

    # ------------------------------------------------------------------ rendering
    def show_buttons(self, state: str | None) -> None:
        """Enable the buttons that make sense in run state ``state``."""
        active = state in ("created", "starting", "running", "paused")
        enabled = {
            "start": not active,
            "pause": state == "running",
            "resume": state == "paused",
            "reset": True,
            "save": active,
        }
        if self.read_only:
            enabled = dict.fromkeys(enabled, False)
        for name, button in self.buttons.items():
            if button.disabled == enabled[name]:
                button.disabled = not enabled[name]
        kick = state in ("running", "paused") and not self.read_only
        if self.kick.disabled == kick:
            self.kick.disabled = not kick

    def show_status(self, text: str) -> None:
        if text != self._last_status:
            self._last_status = text
            self.status.content = text

    def show_changes(self, text: str) -> None:
        if text != self._last_changes:
            self._last_changes = text
            self.changes.content = text

    def show_error(self, message: str | None) -> None:
        if message:
            content = f"**Training stopped with an error:** `{message}`  \nPress **Start** to begin a new run."
            if self.error_banner.content != content:
                self.error_banner.content = content
            self.error_banner.visible = True
        elif self.error_banner.visible:
            self.error_banner.visible = False


def format_status(status: Any, *, worker: str, scene_hz: float, extra: list[tuple[str, str]] | None = None) -> str:
    """Markdown table of a ``RunStatus`` (or a placeholder when there is no run); ``extra`` rows go last."""
    if status is None:
        return "no run yet"
    p = status.params

    def num(v: Any, fmt: str) -> str:
        try:
            f = float(v)
        except (TypeError, ValueError):
            return "–"
        return format(f, fmt) if math.isfinite(f) else "–"

    rows = [
        ("state", f"**{status.state}**"),
        ("steps", f"{status.step:,} / {status.total_steps:,}"),
        ("steps/s", num(status.steps_per_s, ".1f")),
        ("episodes", f"{status.episodes:,}"),
        ("last cost J", num(status.last_cost, ".3g")),
        ("violation rate", num(status.violation_rate, ".2%")),
        ("eta0", num(p.eta0, ".4g") + " 1/s"),
        ("omega_eta", num(p.omega_eta, ".4g") + " 1/s"),
        ("beta", num(p.beta, ".4g")),
        ("CLF condition", _condition_label(p) if getattr(status, "use_filter", True) else NO_FILTER),
        ("filter model", _model_label(getattr(status, "filter_model", "nominal"), p)
         if getattr(status, "use_filter", True) else "–"),
        ("K_eps, QP", f"{num(p.k_eps, '.0e')}, {p.backend}"),
        ("worker", worker),
        ("scene", f"{scene_hz:.0f} new states/s"),
        ("run dir", f"`{status.out_dir}`"),
        *(extra or []),
    ]
    return "| | |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows)


NO_FILTER = "none (plain SAC, monitored)"


def _condition_label(p: object) -> str:
    """The CLF condition the filter enforces, as a person reads it."""
    condition = getattr(p, "condition", "continuous")
    if condition == "sampled":
        return f"sampled (V decreases over each step, {getattr(p, 'predictor', 'rk4')} prediction)"
    return "continuous (paper: Vdot <= -eta V at the step start)"


#: what each ``RunStatus.filter_model`` means, for a person
MODEL_LABELS = {
    "learned": "learned: the nominal model plus the fitted correction, margin {kappa:g} sigma",
    "nominal-only": "**nominal only**: the learned model has no data yet",
    "bound": "nominal model, margin of the mismatch bound {bound:g}",
    "nominal": "nominal (the plant is assumed to be the model)",
}


def _model_label(model: str, p: object) -> str:
    """The model the filter predicts with (``RunStatus.filter_model``), as a person reads it."""
    return MODEL_LABELS.get(model, model).format(kappa=getattr(p, "kappa", 0.0),
                                                 bound=getattr(p, "mismatch_bound", None) or 0.0)


def format_changes(changes: list[tuple[int, str, float, float, str]], limit: int = 12) -> str:
    """Markdown list of (step, name, old, new, who) changes, newest first."""
    if not changes:
        return "none yet"
    lines = [f"- step {step:,}: **{name}** {old:.4g} → {new:.4g} ({who})"
             for step, name, old, new, who in reversed(changes[-limit:])]
    more = len(changes) - limit
    if more > 0:
        lines.append(f"- … {more} earlier change(s) in the run's events.jsonl")
    return "\n".join(lines)
