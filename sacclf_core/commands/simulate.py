"""``sacclf simulate``: run a baseline controller in closed loop, print its cost, plot it.

Examples::

    sacclf simulate --env satellite --controller lqr --seconds 30 --plot out.png
    sacclf simulate --env nct --controller clf-qp --eta0 0.5 --plot nct.png
    sacclf simulate --env nct --controller random-filtered --bias both --omega-eta 1 --plot adapt.png
    sacclf simulate --env nct --controller optimal --seconds 10
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from sacclf_core.errors import ConfigError


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a real number, got {text!r}") from None


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "simulate", help="run LQR / CLF-QP / random-filtered / optimal in closed loop and plot it",
        description="Simulate a baseline controller on the true plant (with the chosen bias), print the cost J "
                    "and optionally save a figure of the states, V(e), eta(t) and the commands.",
    )
    p.add_argument("--env", default="satellite", metavar="SYSTEM",
                   help="system: nct, satellite or a user's System subclass as module:Class (default satellite)")
    p.add_argument("--controller", choices=["lqr", "clf-qp", "random-filtered", "optimal"], default="lqr",
                   help="lqr: u = sat(-K e); clf-qp: the filter on u_rl = 0; random-filtered: uniform random "
                        "proposals through the filter; optimal: the system's known optimal controller (NCT: "
                        "u* = -(cos 2x1 + 2) x2) through the filter (default lqr)")
    p.add_argument("--seconds", type=_float, default=30.0, help="simulated time in s (default 30)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial state and random proposals (default 0)")
    p.add_argument("--x0", type=_float, nargs="+", metavar="X", help="initial physical state instead of a random one")
    p.add_argument("--bias", default="none", help="true-model bias preset of the plant (default none)")
    p.add_argument("--clf", choices=["lqr", "unit"], default="lqr", help="CLF design (default lqr)")
    p.add_argument("--eta0", type=_float, default=0.1, help="CLF decay rate eta0 in 1/s (default 0.1)")
    p.add_argument("--omega-eta", type=_float, default=0.0, help="eta adaptation speed in 1/s (default 0)")
    p.add_argument("--beta", type=_float, default=0.0, help="vibration-dampening weight (default 0)")
    p.add_argument("--k-eps", type=_float, default=1e8, help="slack penalty K_eps (default 1e8)")
    p.add_argument("--backend", choices=["exact", "proxsuite"], default="exact", help="QP solver (default exact)")
    p.add_argument("--condition", choices=["continuous", "sampled"], default=None,
                   help="CLF condition: continuous (the paper's Vdot <= -eta V) or sampled (decrease over the held "
                        "step); default the FilterParams default")
    p.add_argument("--plot", type=Path, metavar="PNG", help="save the figure here")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sacclf_core.baselines import make_controller
    from sacclf_core.clf import design_clf
    from sacclf_core.config import FilterParams
    from sacclf_core.envs import ControlEnv
    from sacclf_core.evaluation import rollout

    extra = {} if args.condition is None else {"condition": args.condition}
    params = FilterParams(eta0=args.eta0, omega_eta=args.omega_eta, beta=args.beta, k_eps=args.k_eps,
                          backend=args.backend, **extra)
    env = ControlEnv(args.env, bias=args.bias)
    system = env.system
    clf = design_clf(system, args.clf)
    x0 = None if args.x0 is None else np.asarray(args.x0, dtype=np.float64)
    if x0 is not None and x0.shape != (system.n,):
        raise ConfigError(f"--x0 needs {system.n} numbers for {args.env}, got {x0.size}")
    controller = make_controller(args.controller, system, clf, params, dt=env.dt, seed=args.seed)
    ro = rollout(env, controller, seconds=args.seconds, seed=args.seed, clf=clf, x0=x0)
    filtered = args.controller != "lqr"
    print(f"{args.env} / {args.controller} / bias {args.bias}: {ro.steps} steps of {ro.dt:g} s"
          + (" (diverged)" if ro.terminated else ""))
    print(f"  J_state = {ro.J_state:.6g}   (integral of the state cost r_e(x))")
    print(f"  J       = {ro.J:.6g}   (integral of r_e(x) + u'Ru)")
    print(f"  V(e): {ro.V[0]:.4g} -> {ro.V[-1]:.4g}")
    if filtered:
        print(f"  eta: {np.min(ro.eta):.4g} .. {np.max(ro.eta):.4g} 1/s;   steps with slack > 0: "
              f"{int(np.sum(ro.slack > 0))} of {ro.steps}")
    if args.plot is not None:
        filt = (f", {params.condition} CLF condition, eta0 = {args.eta0:g} 1/s, omega_eta = {args.omega_eta:g} 1/s, "
                f"beta = {args.beta:g}") if filtered else ""
        save_plot(ro, args.plot, title=f"{args.env}: {args.controller}, bias {args.bias}{filt}", system=system)
        print(f"  figure: {args.plot}")
    return 0


_LABELS = {
    "nct": (["$x_1$", "$x_2$"], ["u"]),
    "satellite": (["$q_0$", "$q_1$", "$q_2$", "$q_3$", r"$\omega_x$", r"$\omega_y$", r"$\omega_z$"],
                  [r"$\tau_x$", r"$\tau_y$", r"$\tau_z$"]),
}


def _labels(ro: Any, system: Any) -> tuple[list[str], list[str]]:
    """State and input labels of a rollout: the built-in systems', else the system's ``state_labels``
    and ``action_labels`` (``x1 .. xn``, ``u1 .. um`` without them)."""
    if ro.env in _LABELS:
        return _LABELS[ro.env]
    n, m = ro.x.shape[1], ro.u.shape[1]
    xl = list(getattr(system, "state_labels", None) or [f"x{i + 1}" for i in range(n)])
    ul = list(getattr(system, "action_labels", None) or (["u"] if m == 1 else [f"u{j + 1}" for j in range(m)]))
    return xl, ul


def save_plot(ro: Any, path: Path, *, title: str, system: Any = None) -> None:
    """A 4-panel figure of a :class:`~sacclf_core.evaluation.Rollout`: states, V(e), eta, u
    (``system``: where the labels of a system other than the built-in ones come from)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    xl, ul = _labels(ro, system)
    fig, axes = plt.subplots(4, 1, figsize=(10, 11), sharex=True, constrained_layout=True)
    fig.suptitle(title, fontsize=11)
    outside = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "fontsize": 8, "borderaxespad": 0.0}

    ax = axes[0]
    if ro.env == "satellite":
        for i in range(3):
            ax.plot(ro.t, ro.x[:, i], label=xl[i] + " (vector part)")
        ax.set_ylabel("quaternion vector part [-]")
        twin = ax.twinx()
        for i in range(4, 7):
            twin.plot(ro.t, ro.x[:, i], linestyle="--", linewidth=0.9, label=xl[i] + " [rad/s]", color=f"C{i}")
        twin.set_ylabel("body rate [rad/s] (dashed)")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = twin.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, loc="upper left", bbox_to_anchor=(1.13, 1.0), fontsize=8, borderaxespad=0.0)
        ax.set_title("attitude error (scalar part q3 = sqrt(1 - |q_v|^2) not shown) and body rates")
    else:
        for i in range(ro.x.shape[1]):
            ax.plot(ro.t, ro.x[:, i], label=xl[i])
        ax.set_ylabel("state [-]")
        ax.legend(**outside)
        ax.set_title("state")

    ax = axes[1]
    ax.semilogy(ro.t, np.maximum(ro.V, 1e-300), label="V(e) = e'Pe")
    if not math.isnan(ro.eta0):
        decay = np.concatenate([[0.0], np.cumsum(ro.eta * ro.dt)])
        ax.semilogy(ro.t, ro.V[0] * np.exp(-decay), "k--",
                    label="$V_0\\,\\exp(-\\int\\eta\\,dt)$\n(rate the QP enforces)")
        ax.semilogy(ro.t, ro.V[0] * np.exp(-ro.eta0 * ro.t), "k:", label="$V_0\\,\\exp(-\\eta_0 t)$")
    ax.set_ylabel("V(e) [-]")
    positive = ro.V[ro.V > 0]
    if positive.size:
        ax.set_ylim(bottom=max(float(positive.min()), float(ro.V[0]) * 1e-12) / 2)
    ax.legend(**outside)
    ax.set_title("control Lyapunov function (log scale)")

    ax = axes[2]
    tu = ro.t[:-1]
    if not math.isnan(ro.eta0):
        ax.step(tu, ro.eta, where="post", label="$\\eta(t)$")
        ax.axhline(ro.eta0, color="k", linestyle=":", label="$\\eta_0$")
        slack = ro.slack > 0
        if np.any(slack):
            ax.plot(tu[slack], ro.eta[slack], "rx", markersize=4, label="QP needed slack")
        ax.legend(**outside)
    else:
        ax.text(0.5, 0.5, "no CLF-QP filter in the loop (LQR)", ha="center", va="center", transform=ax.transAxes)
    ax.set_ylabel("$\\eta$ [1/s]")
    ax.set_title("CLF decay rate")

    ax = axes[3]
    show_proposed = ro.controller not in ("lqr", "clf-qp")
    for j in range(ro.u.shape[1]):
        if show_proposed:
            ax.plot(tu, ro.u_rl[:, j], ".", color=f"C{j}", alpha=0.35, markersize=2.5, label=f"{ul[j]} proposed")
        ax.step(tu, ro.u[:, j], where="post", color=f"C{j}", linewidth=0.9, label=f"{ul[j]} applied")
    ax.set_ylabel({"satellite": "torque [N m]", "nct": "u [-]"}.get(ro.env, "u [input units]"))
    ax.set_xlabel("time [s]")
    ax.legend(**outside)
    ax.set_title("commands" + (" (dots: proposals before the filter)" if show_proposed else ""))
    for ax in axes:
        ax.grid(True, alpha=0.3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
