"""How fast SAC learns through the CLF-QP filter: each learning mechanism on and off, over seeds.

``sacclf bench learning`` trains every variant below on both systems for ``--seeds`` seeds through
the studies' machinery (one summary per run in ``OUT/summaries``, resumable, local pool or Ray),
and writes ``benchmarks/results/learning.md`` with the table and ``learning_curves.png``.

Protocol (the same for every variant):

* the filter keeps the paper's Table 1 parameters (eta0 0.1, omega_eta 0, K_eps 1e8, beta 0);
* during training the deterministic policy is evaluated every ``EVAL_EVERY[env]`` steps on the
  first ``EVAL_EPISODES`` shared start states, through the filter (plain SAC: without it);
* at the end it is evaluated on ``FINAL_EPISODES`` shared start states; J is the state cost;
* J_LQR is saturated LQR on the same start states (the same 5 for the curves, the same 20 for
  the final figure); "steps to 1.2 J_LQR" is the first evaluation at or below 1.2 J_LQR.

Variants: ``ours`` is the project's default configuration; each ``- X`` row is ``ours`` with one
mechanism switched off (``+ X``: on where the default has it off); ``plain SAC`` is ``ours``
without the filter (every other improvement kept); ``paper`` is ``RunConfig.preset("paper")``
(the paper's QP and SAC as the paper ran it). ``--set KEY=V`` moves every row's starting point,
so that the same rows measure around another default.

Usage::

    python benchmarks/learning_bench.py --workers 2                 # the committed table
    python benchmarks/learning_bench.py --render-only               # redraw from the summaries
    python benchmarks/learning_bench.py --variants ours,plain --seeds 2 --steps satellite=10000 --out /tmp/l
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from sacclf_core.studies.page import steps_to
from sacclf_core.studies.verdicts import fmt_steps

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
DEFAULT_OUT = HERE / "results" / "learning"

ENVS = ("nct", "satellite")
STEPS = {"nct": 10_000, "satellite": 30_000}
EVAL_EVERY = {"nct": 500, "satellite": 500}
EVAL_EPISODES = 5
FINAL_EPISODES = 20
#: the step budgets the table quotes J at (the last one is each system's budget)
CHECKPOINTS = {"nct": (2_500, 5_000, 10_000), "satellite": (2_500, 5_000, 10_000, 30_000)}
#: NCT's J_total / J* is also quoted at this step (on the curves' start states)
NCT_STAR_AT = 5_000
#: the untrained controllers evaluated on the final starts; NCT's known optimum u* through the filter
#: shows how far below LQR a policy can get inside the CLF condition
BASELINES = {"nct": ("lqr", "clf-qp", "optimal"), "satellite": ("lqr", "clf-qp")}
TABLE1 = ("filter.eta0=0.1", "filter.omega_eta=0", "filter.k_eps=100000000.0", "filter.beta=0")


def variants() -> dict[str, tuple[tuple[str, ...], bool, tuple[str, ...]]]:
    """name -> (overrides on the defaults, use_filter, systems it applies to)."""
    from sacclf_core.config import PAPER_OVERRIDES, RunConfig

    both = ENVS
    aware = tuple(e for e in ENVS if RunConfig.for_env(e).learn.filter_aware)  # its default is on
    decays = tuple(e for e in ENVS if RunConfig.for_env(e).learn.lr_decay)
    last = "learn.select_every=0"  # every row but ours reports its last policy (training is the same)
    return {
        "ours": ((), True, both),
        "plain SAC": ((last,), False, both),
        "paper": (PAPER_OVERRIDES, True, both),
        "- policy selection": ((last,), True, both),
        "- filter-aware update": (("learn.filter_aware=false", last), True, aware),
        # the same, with the default's policy selection: what a run without the update (and its cost per step) reaches
        "- filter-aware update (selected)": (("learn.filter_aware=false",), True, aware),
        "+ filter-aware update": (("learn.filter_aware=true", last), True, tuple(e for e in ENVS if e not in aware)),
        "- proposal transition": (("store_action=applied", last), True, both),
        "- feasible warm-up": (("learn.warmup=uniform", last), True, both),
        "- constraint input": (("learn.constraint_input=false", last), True, aware),
        "- canonical quaternion": (("env.canonical_obs=false", last), True, ("satellite",)),
        "- lr decay": (("learn.lr_decay=0", last), True, decays),
        "+ lr decay": (("learn.lr_decay=1", last), True, tuple(e for e in ENVS if e not in decays)),
        "+ 2 gradient steps": (("sac.gradient_steps=2", last), True, both),
    }


#: the rows every seed runs; the ablation rows ("- X") run ``--ablation-seeds``
HEADLINE = ("ours", "plain SAC", "paper", "- policy selection")


def resolve(env: str, overrides: tuple[str, ...], use_filter: bool, seed: int, steps: int,
            base: tuple[str, ...] = ()) -> dict[str, Any]:
    """The configuration of one run: the system's defaults, ``base`` (``--set``), the variant's
    ``overrides``, then the table's filter and evaluation settings."""
    from sacclf_core.config import RunConfig
    from sacclf_core.studies.spec import STUDY_RUN_SETTINGS

    cfg = RunConfig.for_env(env).with_overrides([
        *base, *overrides, *TABLE1, *STUDY_RUN_SETTINGS, f"total_steps={steps}", f"eval_interval={EVAL_EVERY[env]}",
        f"eval_episodes={EVAL_EPISODES}", f"seed={seed}", f"use_filter={json.dumps(use_filter)}",
    ])
    return cfg.to_dict()


def plan(names: list[str], seeds: int, steps: dict[str, int], extra: dict[str, tuple[str, ...]],
         ablation_seeds: int | None = None, envs: tuple[str, ...] = ENVS,
         ablation_steps: dict[str, int] | None = None,
         variant_steps: dict[tuple[str, str], int] | None = None,
         base: tuple[str, ...] = ()) -> tuple[list, dict]:
    """The tasks, and (env, variant) -> their keys; ``extra``: more variants given on the command line;
    ``base``: assignments every run starts from (``--set``), before its variant's own.

    The ablation rows (not in :data:`HEADLINE`) run ``ablation_seeds`` seeds for
    ``ablation_steps[env]`` steps where given; ``variant_steps[(name, env)]`` overrides both."""
    from sacclf_core.studies import baseline_task, train_task

    table = variants()
    table.update({k: (v, True, ENVS) for k, v in extra.items()})
    tasks, keys = [], {}
    for env in envs:
        for name in names:
            overrides, use_filter, systems = table[name]
            if env not in systems:
                continue
            headline = name in HEADLINE
            n_seeds = seeds if headline or ablation_seeds is None else min(seeds, ablation_seeds)
            budget = steps[env] if headline or not ablation_steps else ablation_steps.get(env, steps[env])
            budget = (variant_steps or {}).get((name, env), budget)
            for seed in range(n_seeds):
                task = train_task(resolve(env, overrides, use_filter, seed, budget, base), eval_episodes=FINAL_EPISODES,
                                  name=f"{env}/{name}/seed{seed}", order=(seed, ENVS.index(env)))
                tasks.append(task)
                keys.setdefault((env, name), []).append(task.key)
        reference = resolve(env, (), True, 0, steps[env], base)
        for ctrl in BASELINES[env]:
            task = baseline_task(reference, ctrl, eval_episodes=FINAL_EPISODES, name=f"{env}/{ctrl}")
            tasks.append(task)
            keys[(env, ctrl)] = [task.key]
    return tasks, keys


# ----------------------------------------------------------------------------- reduction
def curve(summary: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    ev = summary["evals"]
    return np.asarray(ev["step"], dtype=float), np.asarray([np.nan if v is None else v for v in ev["cost_J"]])


def j_at(summary: dict[str, Any], step: int) -> float:
    s, j = curve(summary)
    hit = np.flatnonzero(s == step)
    return float(j[hit[0]]) if hit.size else math.nan


def final_j(summary: dict[str, Any], final: str = "final") -> float:
    """Mean J of the final evaluation: of the run's final policy, or (``final_last``) of its last one."""
    return float(np.mean([v for v in summary[final]["per_episode"]["cost_J"] if v is not None]))


def total_ratio(summary: dict[str, Any], final: str = "final") -> float:
    """NCT: mean total cost (state + control) over mean J* = V*(x0), on the final evaluation's starts."""
    pe = summary[final]["per_episode"]
    return float(np.mean(pe["J_total"]) / np.mean(pe["J_star"]))


def total_ratio_at(summary: dict[str, Any], step: int, j_star5: float) -> float:
    """NCT: the evaluation's mean total cost at ``step`` over mean J* on the same (curve) starts."""
    ev = summary["evals"]
    hit = [i for i, s in enumerate(ev["step"]) if s == step]
    return float(ev["J_total"][hit[0]]) / j_star5 if hit and ev.get("J_total") else math.nan


def baseline_j(summary: dict[str, Any], episodes: int | None = None) -> float:
    vals = summary["final"]["per_episode"]["cost_J"]
    return float(np.mean(vals[:episodes] if episodes else vals))


def table_row(env: str, name: str, sums: list[dict[str, Any]], final: str, lqr: dict[str, Any], j_lqr: float,
              j_lqr5: float, j_cq: float, steps: dict[str, int],
              optimal: dict[str, Any] | None = None) -> dict[str, Any]:
    """One row of the table: ``sums`` (one summary per seed) with the final J of ``final``; ``optimal``:
    the summary of the system's known optimal controller through the filter, if it has one."""
    finals = [final_j(s, final) for s in sums]
    counts = [s["counts"] for s in sums]
    row = {
        "variant": name, "seeds": len(sums), "budget": int(sums[0]["config"]["total_steps"]),
        "final": finals, "J_LQR": j_lqr, "J_LQR5": j_lqr5,
        "J_clfqp": j_cq,
        "at": {c: [j_at(s, c) for s in sums] for c in CHECKPOINTS[env] if c <= steps[env]},
        "to_1.2": [steps_to(s, 1.2 * j_lqr5) for s in sums],
        "le_lqr": sum(f <= j_lqr for f in finals),
        "violations": sum(c["violations"] for c in counts) / max(sum(c["steps"] for c in counts), 1),
        "slack": sum(c["slack_steps"] for c in counts) / max(sum(c["steps"] for c in counts), 1),
        "early_violations": sum(c["early_violations"] for c in counts),
        "early_steps": sum(c["early_steps"] for c in counts),
        "sps": float(np.median([s["steps_per_s"] for s in sums])),
        "curves": [curve(s) for s in sums],
        "load": [s.get("loadavg", {}).get("start") for s in sums],
    }
    if env == "nct":  # J* = V*(x0) is the optimum of the total cost (state + control)
        j_star5 = float(np.mean(lqr["final"]["per_episode"]["J_star"][:EVAL_EPISODES]))
        row["ratio_star"] = [total_ratio(s, final) for s in sums]
        row["ratio_star_at"] = [total_ratio_at(s, NCT_STAR_AT, j_star5) for s in sums]
        row["lqr_star"] = total_ratio(lqr)
        if optimal is not None:
            row["optimal_star"] = total_ratio(optimal)
            row["optimal_moved"] = float(np.mean(optimal["final"]["per_episode"]["intervention_rate"]))
    selected = [s["selection"]["step"] for s in sums if s.get("selection") and final == "final"]
    if selected:
        row["selected_steps"] = selected
    return row


def reduce(out: Path, names: list[str], keys: dict, steps: dict[str, int]) -> dict[str, Any]:
    from sacclf_core.studies.executor import load_summary

    rows: dict[str, list[dict[str, Any]]] = {}
    for env in ENVS:
        if (env, "lqr") not in keys:
            continue
        lqr, cq = (load_summary(out, keys[(env, c)][0]) for c in ("lqr", "clf-qp"))
        if lqr is None or cq is None:
            continue
        j_lqr, j_lqr5, j_cq = baseline_j(lqr), baseline_j(lqr, EVAL_EPISODES), baseline_j(cq)
        optimal = load_summary(out, keys[(env, "optimal")][0]) if (env, "optimal") in keys else None
        env_rows = []
        for name in names:
            sums = [s for k in keys.get((env, name), []) if (s := load_summary(out, k)) is not None]
            if not sums:
                continue
            # a run with policy selection also reports its last policy (same training, same starts)
            for final, label in (("final", name), ("final_last", f"{name}, last policy")):
                if all(final in s for s in sums):
                    env_rows.append(table_row(env, label, sums, final, lqr, j_lqr, j_lqr5, j_cq, steps, optimal))
        rows[env] = env_rows
    return rows


def ms(values: list[float]) -> str:
    v = np.asarray(values, dtype=float)
    if not np.any(np.isfinite(v)):
        return "-"
    return f"{np.nanmean(v):.3g} ± {np.nanstd(v):.2g}"


def render(rows: dict[str, Any], out_md: Path, fig: Path, argv: list[str], log: list[dict[str, Any]],
           base: tuple[str, ...] = ()) -> None:
    lines = [
        "# Learning through the filter: each mechanism on and off",
        "",
        f"`python benchmarks/learning_bench.py {shlex.join(a for a in argv if a != '--render-only')}`",
        "(`sacclf bench learning` runs the same script). Summaries: "
        f"`{DEFAULT_OUT.relative_to(HERE.parent)}/summaries/`; redraw with `--render-only`.",
        "",
        "Filter: eta0 0.1, omega_eta 0, K_eps 1e8, beta 0 (paper Table 1) in every run. J: the state cost of "
        f"the deterministic policy through the filter (plain SAC: without it); curves on {EVAL_EPISODES} shared "
        f"start states, final J on {FINAL_EPISODES}. J_LQR: saturated LQR on the same starts. "
        "'steps to 1.2 J_LQR': first evaluation at or below it, median (range) over seeds. "
        "The ablation rows ('- X': the default with one mechanism off) run `--ablation-seeds` seeds. "
        "Steps/s are of runs sharing the machine (indicative; `sacclf bench train` measures speed). "
        "Violations and slack: measured over every training step from the first, warm-up included. "
        "NCT's J* = V*(x0) is the optimum of the total cost (state plus control), so J_total / J* uses the "
        "total cost of the same episodes.",
        "",
    ]
    if base:
        lines += [f"Every row starts from {', '.join(f'`{b}`' for b in base)} (`--set`) before its own changes; "
                  "'ours' is that starting point.", ""]
    if log:
        lines += ["Invocations that trained (from `invocations.jsonl` beside the summaries):", ""]
        lines += [f"- {e['start']} to {e['end']} UTC: {e['ran']} tasks run ({e['skipped']} already done) in "
                  f"{e['wall_s'] / 60:.0f} min on {e['workers']} workers, load average {e['load'][0]:.1f} at the "
                  f"start and {e['load'][1]:.1f} at the end" + (f"; {e['stopped']}" if e.get("stopped") else "")
                  for e in log]
        lines.append("")
    for env, env_rows in rows.items():
        if not env_rows:
            continue
        r0 = env_rows[0]
        cps = list(r0["at"])
        lines += [f"## {env}", "",
                  f"J_LQR = {r0['J_LQR']:.3g} ({FINAL_EPISODES} starts), {r0['J_LQR5']:.3g} ({EVAL_EPISODES} starts); "
                  f"CLF-QP on a zero proposal: {r0['J_clfqp']:.3g}."
                  + (f" LQR J/J* = {r0['lqr_star']:.3f}." if env == "nct" else "")
                  + (f" The optimal controller u* = -(cos 2x1 + 2) x2 through the filter: J_total / J* = "
                     f"{r0['optimal_star']:.3f}, {100 * r0['optimal_moved']:.1f} % of its commands moved by the "
                     "filter (the target J_total / J* <= 1.10 lies inside the CLF condition)."
                     if "optimal_star" in r0 else ""), ""]
        head = ["variant", "seeds", "steps", *[f"J @ {c / 1000:g}k" for c in cps], "final J", "final J / J_LQR",
                "seeds <= J_LQR"]
        if env == "nct":
            head += [f"J_total / J* @ {NCT_STAR_AT / 1000:g}k", "J_total / J* (final)"]
        head += ["steps to 1.2 J_LQR", "violations", "slack", "steps/s (median)"]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in env_rows:
            cells = [r["variant"], str(r["seeds"]), f"{r['budget']:,}", *[ms(r["at"][c]) for c in cps], ms(r["final"]),
                     ms([f / r["J_LQR"] for f in r["final"]]), f"{r['le_lqr']}/{r['seeds']}"]
            if env == "nct":
                cells += [ms(x) + f" ({sum(v <= 1.10 for v in x)}/{r['seeds']} <= 1.10)"
                          for x in (r["ratio_star_at"], r["ratio_star"])]
            cells += [fmt_steps(r["to_1.2"]), f"{100 * r['violations']:.2f} %", f"{100 * r['slack']:.2f} %",
                      f"{r['sps']:.0f}"]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
        lines += [f"- {r['variant']}: final policy from step " + ", ".join(f"{s:,}" for s in r["selected_steps"])
                  + " (seeds in order; the best of its selection evaluations)." for r in env_rows
                  if r.get("selected_steps")]
        lines.append("")
    lines += [f"![learning curves]({fig.name})", ""]
    out_md.write_text("\n".join(lines))
    draw(rows, fig)


def draw(rows: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(rows), figsize=(6.5 * len(rows), 4.2), squeeze=False)
    show = {"ours": "C0", "plain SAC": "C3", "paper": "C2"}
    for ax, (env, env_rows) in zip(axes[0], rows.items(), strict=False):
        for r in env_rows:
            if r["variant"] not in show:
                continue
            steps = r["curves"][0][0]
            ys = np.array([c[1] for c in r["curves"] if len(c[1]) == len(steps)])
            mean, std = np.nanmean(ys, axis=0), np.nanstd(ys, axis=0)
            ax.plot(steps, mean, color=show[r["variant"]], label=f"{r['variant']} ({len(ys)} seeds)")
            ax.fill_between(steps, np.maximum(mean - std, 1e-3), mean + std, color=show[r["variant"]], alpha=0.2)
        if env_rows:
            r0 = env_rows[0]
            ax.axhline(r0["J_LQR5"], color="k", ls="--", lw=1, label="saturated LQR")
            ax.axhline(1.2 * r0["J_LQR5"], color="k", ls=":", lw=1, label="1.2 J_LQR")
        ax.set_yscale("log")
        ax.set_xlabel("training steps")
        ax.set_ylabel(f"J (state cost, {EVAL_EPISODES} shared starts)")
        ax.set_title(env)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--ablation-seeds", type=int, default=None,
                   help="seeds of the ablation rows ('- X'); default --seeds")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--variants", default=",".join(variants()), help="comma list of variant names")
    p.add_argument("--extra", action="append", default=[], metavar="NAME=KEY=V;KEY=V",
                   help="a further SAC-CLF variant: its name and ';'-separated overrides")
    p.add_argument("--set", action="append", default=[], dest="base", metavar="KEY=V",
                   help="an assignment every run starts from, before its variant's own "
                        "(e.g. learn.proposal_penalty=10 to measure around another default)")
    p.add_argument("--steps", action="append", default=[], metavar="ENV=N", help="step budget per system")
    p.add_argument("--ablation-steps", action="append", default=[], metavar="ENV=N",
                   help="step budget of the ablation rows per system; default --steps")
    p.add_argument("--variant-steps", action="append", default=[], metavar="NAME:ENV=N",
                   help="step budget of one variant on one system, e.g. 'paper:satellite=10000'")
    p.add_argument("--envs", default=",".join(ENVS), help="comma list of the systems to run")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="summaries and run records")
    p.add_argument("--results", type=Path, default=RESULTS / "learning.md", help="the table to write")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--render-only", action="store_true")
    a = p.parse_args(argv)
    steps, ablation_steps = dict(STEPS), {}
    for items, into in ((a.steps, steps), (a.ablation_steps, ablation_steps)):
        for item in items:
            env, _, n = item.partition("=")
            into[env] = int(n)
    extra = {}
    for item in a.extra:
        name, _, ov = item.partition("=")
        extra[name] = tuple(x for x in ov.split(";") if x)
    names = [n for n in a.variants.split(",") if n]
    unknown = [n for n in names if n not in variants() and n not in extra]
    if unknown:
        p.error(f"unknown variant(s) {unknown}; known: {list(variants())}")
    names += [n for n in extra if n not in names]
    variant_steps = {}
    for item in a.variant_steps:
        name, _, rest = item.rpartition(":")
        env, _, n = rest.partition("=")
        variant_steps[(name, env)] = int(n)
    envs = tuple(e for e in a.envs.split(",") if e)
    if unknown_envs := [e for e in envs if e not in ENVS]:
        p.error(f"unknown system(s) {unknown_envs} in --envs; known: {list(ENVS)}")
    from sacclf_core.config import ConfigError, RunConfig

    try:
        for env in envs:
            RunConfig.for_env(env).with_overrides(a.base)
    except ConfigError as exc:
        p.error(f"--set: {exc}")
    tasks, keys = plan(names, a.seeds, steps, extra, a.ablation_seeds, envs, ablation_steps, variant_steps,
                       tuple(a.base))
    log_path = a.out / "invocations.jsonl"
    if not a.render_only:
        import datetime
        import os

        from sacclf_core.studies.backends import make_backend
        from sacclf_core.studies.executor import execute

        t0, load0 = time.perf_counter(), os.getloadavg()[0]
        start = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M")

        def progress(done: int, total: int, task: Any, outcome: Any) -> None:
            print(f"[{done}/{total}] {task.name}: {outcome.status} ({outcome.wall_time:.0f} s)", flush=True)

        backend = make_backend(a.backend, workers=a.workers)
        outcomes = execute(tasks, a.out, workers=a.workers, progress=progress, backend=backend, retries=1)
        skipped = sum(o.status == "skipped" for o in outcomes)  # finished before; progress sees only the run ones
        if len(outcomes) > skipped:
            entry = {"start": start, "end": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M"),
                     "wall_s": time.perf_counter() - t0, "ran": len(outcomes) - skipped, "skipped": skipped,
                     "workers": a.workers, "load": [load0, os.getloadavg()[0]]}
            a.out.mkdir(parents=True, exist_ok=True)
            with log_path.open("a") as f:
                f.write(json.dumps(entry) + "\n")
    log = [json.loads(line) for line in log_path.read_text().splitlines()] if log_path.exists() else []
    rows = reduce(a.out, names, keys, steps)
    a.results.parent.mkdir(parents=True, exist_ok=True)
    render(rows, a.results, a.results.with_name(a.results.stem + "_curves.png"), argv, log, tuple(a.base))
    print(a.results.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
