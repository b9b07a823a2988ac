"""``sacclf simulate``: a baseline controller, or a run's policy, in closed loop: its costs and a plot.

The episodes are the evaluations' (:mod:`sacclf_core.costs`): on the environment
:func:`~sacclf_core.training.build.build_env` builds, episode i from ``reset(seed=7000000 + i)``, so
J, J_total and the return are those of training's final table, ``evaluate`` and the studies.

Examples::

    sacclf simulate --env satellite --controller lqr --plot out.png
    sacclf simulate --env nct --controller clf-qp --eta0 0.5 --plot nct.png
    sacclf simulate --env nct --controller random-filtered --bias both --omega-eta 1 --plot adapt.png
    sacclf simulate --env nct --controller optimal --seconds 10 --episodes 1
    sacclf simulate --run runs/nct --plot policy.png      # the run's (selected) policy through its filter
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from sacclf_core.commands.train import _positive_int
from sacclf_core.errors import ConfigError

#: the controllers; "policy" is a trained run's deterministic policy (``--run``)
CHOICES = ("lqr", "clf-qp", "random-filtered", "optimal", "policy")


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a real number, got {text!r}") from None


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "simulate", help="run LQR / CLF-QP / random-filtered / optimal, or a run's policy, in closed loop and plot it",
        description="Simulate a baseline controller, or a trained run's policy (--run), on the true plant (with the "
                    "chosen bias) from the shared start states (episode i from reset(seed=7000000 + i), as "
                    "training's final evaluation, evaluate, the dashboard and the studies), print the mean state "
                    "cost J, total cost J_total (state + control) and return (-J_total) over the episodes, and "
                    "optionally save a figure of the first episode's states, V(e), eta(t) and commands.",
    )
    p.add_argument("--env", default=None, metavar="SYSTEM",
                   help="system: nct, satellite or a user's System subclass as module:Class (default satellite, "
                        "or the run's with --run)")
    p.add_argument("--run", dest="run_dir", type=Path, metavar="RUN_DIR",
                   help="a run directory: its configuration, its latest checkpoint's filter and, with --controller "
                        "policy (the default then), its policy (the selected one where the run selected)")
    p.add_argument("--controller", choices=CHOICES, default=None,
                   help="lqr: u = sat(-K e), no filter; clf-qp: the filter on u_rl = 0; random-filtered: uniform "
                        "random proposals through the filter; optimal: the system's known optimal controller (NCT: "
                        "u* = -(cos 2x1 + 2) x2) through the filter; policy: the --run's deterministic policy "
                        "(default lqr, or policy with --run)")
    p.add_argument("--episodes", type=_positive_int, default=None,
                   help="episodes, from the shared start states (default: the configuration's eval_episodes, as "
                        "many as a run's final evaluation; 1 with --x0)")
    p.add_argument("--seconds", type=_float, default=None,
                   help="simulated time per episode in s (default: the episode's length, horizon x dt)")
    p.add_argument("--seed", type=int, default=None,
                   help="episode i starts from reset(seed=SEED + i); also the random proposals' seed "
                        "(default 7000000, the shared start states)")
    p.add_argument("--x0", type=_float, nargs="+", metavar="X", help="one episode from this physical state")
    p.add_argument("--bias", default=None, help="true-model bias preset of the plant (default none, or the run's)")
    p.add_argument("--clf", choices=["lqr", "unit"], default=None, help="CLF design (default lqr, or the run's)")
    p.add_argument("--eta0", type=_float, default=None, help="CLF decay rate eta0 in 1/s (default 0.1, or the run's)")
    p.add_argument("--omega-eta", type=_float, default=None, help="eta adaptation speed in 1/s (default 0)")
    p.add_argument("--beta", type=_float, default=None, help="vibration-dampening weight (default 0)")
    p.add_argument("--k-eps", type=_float, default=None, help="slack penalty K_eps (default 1e8)")
    p.add_argument("--backend", choices=["exact", "proxsuite"], default=None, help="QP solver (default exact)")
    p.add_argument("--condition", choices=["continuous", "sampled"], default=None,
                   help="CLF condition: continuous (the paper's Vdot <= -eta V) or sampled (decrease over the held "
                        "step); default the FilterParams default, or the run's")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--plot", type=Path, metavar="PNG", help="save the figure of the first episode here")
    p.set_defaults(run=run)


@dataclasses.dataclass
class _Setup:
    """What the episodes run: the configuration, plant, CLF, filter parameters and the controller."""

    config: Any
    system: Any
    clf: Any
    params: Any
    controller: str
    act: Any  # EnvController
    proposer: Any  # a baseline to reset before each episode, or None
    use_filter: bool
    constraint_obs: bool = False
    mismatch: Any = None


_FILTER_FLAGS = {"eta0": "eta0", "omega_eta": "omega_eta", "beta": "beta", "k_eps": "k_eps", "backend": "backend",
                 "condition": "condition"}


def _setup(args: argparse.Namespace) -> _Setup:
    from sacclf_core.config import RunConfig
    from sacclf_core.training.build import build_clf, build_system, observes_constraint

    loaded = None
    if args.run_dir is not None:
        from sacclf_core.training.evaluate import load_run

        loaded = load_run(args.run_dir)
        config = loaded.config
        if args.env is not None and args.env != config.env.name:
            raise ConfigError(f"--env {args.env} disagrees with the run's env.name={config.env.name!r}; drop --env")
    else:
        config = RunConfig.for_env(args.env or "satellite")
    controller = args.controller or ("policy" if loaded is not None else "lqr")
    if controller == "policy" and loaded is None:
        raise ConfigError("--controller policy needs --run RUN_DIR (the run whose policy to simulate)")
    env_cfg = config.env if args.bias is None else dataclasses.replace(config.env, bias=args.bias)
    clf_cfg = config.clf if args.clf is None else dataclasses.replace(config.clf, method=args.clf)
    config = dataclasses.replace(config, env=env_cfg, clf=clf_cfg)
    changes = {field: getattr(args, flag) for flag, field in _FILTER_FLAGS.items() if getattr(args, flag) is not None}
    params = (loaded.params if loaded is not None else config.filter).replace(**changes)
    system = build_system(config.env)
    clf = loaded.clf if loaded is not None and args.clf is None and args.bias is None else build_clf(system, config.clf)
    if controller == "policy":
        from sacclf_core.evaluation import policy_controller

        return _Setup(config, system, clf, params, controller, policy_controller(loaded.model), None,
                      use_filter=config.use_filter, constraint_obs=observes_constraint(config),
                      mismatch=loaded.mismatch)
    from sacclf_core import baselines
    from sacclf_core.evaluation import state_feedback_controller

    seed = _seed(args)
    proposers = {"lqr": lambda: baselines.LQRController(system, clf),
                 "clf-qp": lambda: baselines.ZeroController(system),
                 "optimal": lambda: baselines.OptimalController(system),
                 "random-filtered": lambda: baselines.RandomController(system, seed)}
    proposer = proposers[controller]()
    return _Setup(config, system, clf, params, controller, state_feedback_controller(proposer), proposer,
                  use_filter=controller != "lqr")


def _seed(args: argparse.Namespace) -> int:
    from sacclf_core.training.evaluate import SHARED_EVAL_SEED

    return SHARED_EVAL_SEED if args.seed is None else int(args.seed)


def _rollouts(args: argparse.Namespace, st: _Setup) -> tuple[list[Any], int]:
    """The episodes (:class:`~sacclf_core.evaluation.Rollout`) on the environment an evaluation
    builds, and the number of steps an episode may take."""
    import numpy as np

    from sacclf_core.evaluation import _model_state, _restore_model, rollout_env
    from sacclf_core.training.build import build_env

    env_cfg = st.config.env
    if args.seconds is not None:
        if not (math.isfinite(args.seconds) and args.seconds > 0):
            raise ConfigError(f"--seconds must be a positive number of seconds, got {args.seconds:g}")
        env_cfg = dataclasses.replace(env_cfg, horizon=max(1, round(args.seconds / env_cfg.dt)))
    x0 = None if args.x0 is None else np.asarray(args.x0, dtype=np.float64)
    if x0 is not None and x0.shape != (st.system.n,):
        raise ConfigError(f"--x0 needs {st.system.n} numbers for {st.config.env.name}, got {x0.size}")
    episodes = 1 if x0 is not None else (args.episodes or st.config.eval_episodes)
    seed = _seed(args)
    out = []
    env = start = None
    for i in range(episodes):
        # as the evaluations run them (training.evaluate.evaluate_controller): a policy's episodes side
        # by side, each on an environment of its own; a baseline's one after the other on one environment;
        # every episode from the learned model the first started with
        if env is None or st.proposer is None:
            env = build_env(st.system, st.clf, env_cfg, st.params, use_filter=st.use_filter,
                            constraint_obs=st.constraint_obs, mismatch=st.mismatch)
            start = _model_state(env) if start is None else start
        _restore_model(env, start)
        if st.proposer is not None:
            st.proposer.reset()
        out.append(rollout_env(st.act, env, seed=seed + i, clf=st.clf, name=st.controller, x0=x0))
    return out, int(env_cfg.horizon)


def episode_costs(ro: Any) -> dict[str, float]:
    """J, J_total and the return of one episode, summed step by step as the episode records sum them."""
    J = ret = 0.0
    for sc, cc in zip(ro.state_cost.tolist(), ro.control_cost.tolist(), strict=True):
        J += sc
        cost = sc + cc  # the environment's reward is -(state cost + control cost)
        ret += -cost if math.isfinite(cost) else -1e6
    return {"cost_J": J, "J_total": -ret, "return_": ret}


def summary(rollouts: list[Any]) -> dict[str, Any]:
    """Means over the episodes (NaN-aware, as :func:`~sacclf_core.evaluation.summarize`) and the episodes' own."""
    import numpy as np

    per = [episode_costs(ro) for ro in rollouts]
    keys = ("cost_J", "J_total", "return_")
    mean = {}
    for k in keys:
        vals = np.array([p[k] for p in per])
        mean[k] = float(np.nanmean(vals)) if np.any(np.isfinite(vals)) else math.nan
    return {**mean, "episodes": len(rollouts), "diverged": sum(ro.terminated for ro in rollouts),
            "per_episode": {k: [p[k] for p in per] for k in keys}}


def run(args: argparse.Namespace) -> int:
    st = _setup(args)
    rollouts, horizon = _rollouts(args, st)
    res = summary(rollouts)
    seed = _seed(args)
    env, bias = st.config.env.name, st.config.env.bias
    if args.json:
        run_dir = None if args.run_dir is None else str(args.run_dir)
        print(json.dumps({"env": env, "controller": st.controller, "bias": bias, "run": run_dir,
                          "seed": None if args.x0 else seed, "x0": args.x0, "dt": st.config.env.dt, "horizon": horizon,
                          "params": st.params.to_dict() if st.use_filter else None, "results": res}, indent=2))
    else:
        _print(args, st, rollouts, res, horizon=horizon, seed=seed)
    if args.plot is not None:
        filt = (f", {st.params.condition} CLF condition, eta0 = {st.params.eta0:g} 1/s, omega_eta = "
                f"{st.params.omega_eta:g} 1/s, beta = {st.params.beta:g}") if st.use_filter else ""
        first = f"x0 = {args.x0}" if args.x0 else f"episode 1 of {len(rollouts)}, reset(seed={seed})"
        save_plot(rollouts[0], args.plot, title=f"{env}: {st.controller}, bias {bias}{filt} ({first})",
                  system=st.system)
        if not args.json:
            print(f"  figure of the first episode: {args.plot}")
    return 0


def _print(args: argparse.Namespace, st: _Setup, rollouts: list[Any], res: dict[str, Any], *, horizon: int,
           seed: int) -> None:
    import numpy as np

    from sacclf_core import costs

    env = st.config.env.name
    where = f"1 episode from x0 = {args.x0}" if args.x0 else costs.starts(len(rollouts), seed)
    print(f"{env} / {st.controller} / bias {st.config.env.bias}: {where}, at most {horizon} steps of "
          f"{st.config.env.dt:g} s each")
    width = max(len(name) for _, name, _ in costs.COSTS)
    for key, name, text in costs.COSTS:
        print(f"  {name:<{width}} = {res[key]:<12.6g} {text}")
    print(f"  mean over the episodes; diverged: {res['diverged']} of {res['episodes']}")
    ro = rollouts[0]
    print(f"  first episode: {ro.steps} steps, V(e) {ro.V[0]:.4g} -> {ro.V[-1]:.4g}")
    if st.use_filter:
        print(f"  eta: {np.nanmin(ro.eta):.4g} .. {np.nanmax(ro.eta):.4g} 1/s;   steps with slack > 0: "
              f"{int(np.sum(ro.slack > 0))} of {ro.steps}")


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
