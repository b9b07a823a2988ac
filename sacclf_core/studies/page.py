"""The studies section of a results page (docs/RESULTS.md), written from the summaries alone.

:func:`write_page` replaces what lies between :data:`BEGIN` and :data:`END` in the page with the
section :func:`studies_section` writes: how the results were made (configurations, profile,
machine, measured wall time, the budget estimate and the learning curves behind the budgets),
the headline table, each study's figures and table, and one verdict per claim of the paper, per
configuration and per system, with the rule that decided it (:mod:`sacclf_core.studies.verdicts`).
Links are relative to the page, so the page cites only files of the repository.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sacclf_core.errors import ConfigError
from sacclf_core.studies import budget, report
from sacclf_core.studies import verdicts as rules
from sacclf_core.studies.executor import load_summary
from sacclf_core.studies.spec import CONFIGS, FAST_OMEGA, PAPER_OMEGA, Profile, adaptive_role, variant_label

BEGIN = "<!-- studies:begin (written by `sacclf study --page`; edit the code, not this block) -->"
END = "<!-- studies:end -->"
#: The level "steps to 1.2 J_LQR" counts to: the first evaluation at or below it.
LQR_FACTOR = 1.2

# --------------------------------------------------------------------------- numbers from summaries
def per_seed(runs: Sequence[dict[str, Any]], value: Callable[[dict[str, Any]], float | None]) -> dict[int, float]:
    """``{seed: value(summary)}`` of a variant's runs."""
    out = {}
    for s in runs:
        v = value(s)
        if v is not None:
            out[int(s["config"]["seed"])] = float(v)
    return out


def final_j(s: dict[str, Any]) -> float | None:
    return s["final"]["mean"].get("cost_J")


def intervention_rate(s: dict[str, Any]) -> float | None:
    """Share of the final evaluation's steps on which the filter's CLF constraint moved the command."""
    return s["final"]["mean"].get("intervention_rate")


def smoothness(s: dict[str, Any]) -> float | None:
    return s["final"]["mean"].get("smoothness")


def trace_variation(s: dict[str, Any]) -> tuple[float, float, float] | None:
    """On the first final-evaluation episode (the summary's trace): the mean abs step-to-step change
    of the proposals and of the applied commands (physical units), and the share of steps whose
    command the filter moved; None without a trace."""
    tr = s.get("trace") or {}
    u, u_rl = np.asarray(tr.get("u") or [], dtype=float), np.asarray(tr.get("u_rl") or [], dtype=float)
    if u.ndim != 2 or len(u) < 2 or u.shape != u_rl.shape:
        return None
    moved = np.any(np.abs(u - u_rl) > 1e-6 * np.maximum(1.0, np.abs(u_rl)), axis=1)
    return (float(np.abs(np.diff(u_rl, axis=0)).mean()), float(np.abs(np.diff(u, axis=0)).mean()),
            float(moved.mean()))


def violation_rate(s: dict[str, Any]) -> float:
    """Measured CLF violations over every training step from the first."""
    return s["counts"]["violations"] / max(s["counts"]["steps"], 1)


def steps_to(s: dict[str, Any], level: float) -> float:
    """The first evaluation step whose J is at or below ``level`` (``inf``: never)."""
    for st, j in zip(s["evals"]["step"], s["evals"]["cost_J"], strict=True):
        if st is not None and j is not None and j <= level:
            return float(st)
    return math.inf


def lqr_level(base: dict[str, list[dict[str, Any]]], episodes: int) -> float:
    """J_LQR on the first ``episodes`` shared start states (those of the evaluations during training)."""
    runs = base.get("LQR")
    if not runs:
        return math.nan
    return float(np.mean(runs[0]["final"]["per_episode"]["cost_J"][:episodes]))


def _j(base: dict[str, list[dict[str, Any]]], label: str) -> float:
    runs = base.get(label)
    return float(runs[0]["final"]["mean"]["cost_J"]) if runs else math.nan


# --------------------------------------------------------------------------- the headline
def headline_rows(results: dict[str, Any], profile: Profile) -> list[dict[str, Any]]:
    """SAC-CLF (paper), SAC-CLF (ours) and plain SAC (ours) on each system, from the safety study."""
    res = results.get("safety")
    if res is None or res.study is None:
        return []
    rows = []
    for env, vs in res.trained.items():
        base = res.base.get(env, {})
        level = LQR_FACTOR * lqr_level(base, profile.eval_episodes)
        for role, config in (("SAC-CLF", "paper"), ("SAC-CLF", "ours"), ("plain SAC", "ours")):
            runs = vs.get(variant_label(role, config), [])
            if not runs:
                continue
            c = [s["counts"] for s in runs]
            rows.append({
                "env": env, "controller": variant_label(role, config), "seeds": len(runs),
                "steps_to": [steps_to(s, level) for s in runs],
                "viol_early": sum(x["early_violations"] for x in c) / max(sum(x["early_steps"] for x in c), 1),
                "viol": per_seed(runs, violation_rate),
                "slack": sum(x["slack_steps"] for x in c) / max(sum(x["steps"] for x in c), 1),
                "J": per_seed(runs, final_j), "J_LQR": _j(base, "LQR"), "level": level,
            })
    return rows


def headline_lines(rows: Sequence[dict[str, Any]]) -> list[str]:
    lines = ["| system | controller | seeds | steps to 1.2 J_LQR, median (range) | violations, first 1,000 steps "
             "| violations, whole run | QP needed slack | final J (mean ± std) | final J / J_LQR |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        m = rules.mean_std(r["J"])[0]
        ratio = m / r["J_LQR"] if r["J_LQR"] > 0 else math.nan
        lines.append(f"| {r['env']} | {r['controller']} | {r['seeds']} | {rules.fmt_steps(r['steps_to'])} | "
                     f"{100 * r['viol_early']:.2f} % | {100 * rules.mean_std(r['viol'])[0]:.2f} % | "
                     f"{100 * r['slack']:.2f} % | {rules.fmt_ms(r['J'])} | {ratio:.3g} |")
    return lines


# --------------------------------------------------------------------------- verdicts
def _runs(res: Any, env: str, config: str, role: str) -> list[dict[str, Any]]:
    return res.trained.get(env, {}).get(variant_label(role, config), [])


def _row(res: Any, env: str, label: str) -> dict[str, Any] | None:
    return next((r for r in res.rows if r["env"] == env and r["variant"] == label), None)


Verdict = dict[str, str]


def _verdict(claim: str, config: str, env: str, j: rules.Judgement, context: str = "") -> list[Verdict]:
    if j.verdict == rules.NO_DATA:
        return []
    return [{"claim": claim, "config": config, "env": env, "verdict": j.verdict, "rule": j.rule,
             "numbers": j.numbers, "context": context}]


def _clf_design(res: Any, safety: Any, config: str) -> list[Verdict]:
    out = []
    for env in res.trained:
        a, b = (per_seed(_runs(res, env, config, r), final_j) for r in ("LQR CLF", "unit CLF"))
        alone = _j(safety.base.get(env, {}), variant_label("CLF-QP (zero ref.)", config)) if safety else math.nan
        ctx = f"filter alone on a zero reference: J {alone:.3g}" if math.isfinite(alone) else ""
        if math.isfinite(alone) and min(rules.mean_std(a)[0], rules.mean_std(b)[0]) > alone:
            ctx += "; neither CLF's policies get below the filter alone: SAC has not learned a controller here"
        if env == "nct":
            out += _verdict("CLF design, NCT: the LQR CLF and the unit CLF give similar costs", config, env,
                            rules.similar(a, b), ctx)
        else:
            out += _verdict(f"CLF design, {env}: the LQR CLF gives notably lower costs", config, env,
                            rules.lower(a, b), ctx)
    return out


def _adaptive(res: Any, config: str) -> list[Verdict]:
    out = []
    for env in res.trained:
        for omega in (PAPER_OMEGA, FAST_OMEGA):
            js, eta = [], []
            for level in ("strict", "slight"):
                a = per_seed(_runs(res, env, config, adaptive_role(level, omega)), final_j)
                b = per_seed(_runs(res, env, config, adaptive_role(level, 0.0)), final_j)
                js.append(rules.lower_and_tighter(a, b) if env == "nct" else rules.steadier(a, b))
                r = _row(res, env, variant_label(adaptive_role(level, omega), config))
                moved = [rules.mean_std(per_seed(_runs(res, env, config, adaptive_role(level, w)),
                                                 intervention_rate))[0] for w in (omega, 0.0)]
                if r and math.isfinite(r["eta_max"]):
                    eta.append(f"{level}: eta {r['eta_min']:.3g}-{r['eta_max']:.3g} 1/s"
                               + (f", final commands moved by the CLF constraint {100 * moved[0]:.0f} % (adaptive) "
                                  f"vs {100 * moved[1]:.0f} % (constant)" if all(map(math.isfinite, moved)) else ""))
            viol = [rules.mean_std(per_seed(_runs(res, env, config, adaptive_role("strict", w)), violation_rate))[0]
                    for w in (omega, 0.0)]
            if all(map(math.isfinite, viol)):
                eta.append(f"strict: CLF violations on {100 * viol[0]:.2f} % of training steps (adaptive) vs "
                           f"{100 * viol[1]:.2f} % (constant)")
            runs = _runs(res, env, config, adaptive_role("strict", omega))
            if runs:
                c = runs[0]["config"]
                episode = float(c["env"]["horizon"]) * float(c["env"]["dt"])
                eta.append(f"adaptation time constant 1/omega_eta = {1 / omega:g} s against {episode:g} s episodes "
                           "(k_eta restarts each episode)")
            claim = ("markedly lower mean cost and a smaller spread" if env == "nct"
                     else "a smaller cost reduction and a better stability (smaller spread)")
            out += _verdict(f"Adaptive constraints (omega_eta = {omega:g} 1/s), {env}: {claim}", config, env,
                            rules.combine(js, ["strict", "slight"]), "; ".join(eta))
    return out


def _smoothing(res: Any, config: str) -> list[Verdict]:
    out = []
    for env in res.trained:
        roles = ("with dampening", "without dampening")
        a, b = (per_seed(_runs(res, env, config, r), smoothness) for r in roles)
        ra, rb = (_row(res, env, variant_label(r, config)) for r in roles)
        ctx = (f"during training (exploring policy) mean abs(du) {ra['smoothness_train']:.3g} with vs "
               f"{rb['smoothness_train']:.3g} without" if ra and rb else "")
        traces = [[t for r in _runs(res, env, config, role) if (t := trace_variation(r)) is not None] for role in roles]
        if all(traces):
            (p_a, u_a, m_a), (p_b, u_b, m_b) = (np.mean(t, axis=0) for t in traces)
            ctx += (f"; first final episode, mean over seeds: the proposals' mean abs(du) {p_a:.3g} with vs "
                    f"{p_b:.3g} without, the commands' {u_a:.3g} vs {u_b:.3g}, commands moved by the filter on "
                    f"{100 * m_a:.0f} % vs {100 * m_b:.0f} % of steps")
        out += _verdict(f"Vibration dampening reduces the command oscillations, {env}", config, env,
                        rules.lower(a, b, what="final mean abs(du)"), ctx)
    return out


def _safety(results: dict[str, Any], profile: Profile, config: str) -> list[Verdict]:
    heads = {(r["env"], r["controller"]): r for r in headline_rows(results, profile)}
    out = []
    for env in results["safety"].trained:
        me, plain = heads.get((env, variant_label("SAC-CLF", config))), heads.get((env, "plain SAC (ours)"))
        if me is None:
            continue
        ctx = f"first 1,000 steps {100 * me['viol_early']:.2f} %; QP needed slack on {100 * me['slack']:.2f} % of steps"
        if config == "paper" and me["slack"] < rules.SAFE_RATE and rules.mean_std(me["viol"])[0] > rules.SAFE_RATE:
            ctx += ("; so the QP met its condition on almost every step and the measured V still broke the rate: "
                    "the continuous condition does not hold V's decrease over the held step (section "
                    "'Continuous versus sampled-data CLF condition')")
        out += _verdict(f"SAC-CLF is safe during learning, {env}", config, env,
                        rules.safe(me["viol"], plain["viol"] if plain else {}), ctx)
        if plain is None:
            continue
        ctx = f"J_LQR {me['J_LQR']:.3g}; level 1.2 J_LQR on the curves' starts {me['level']:.3g}"
        never = [r["controller"] for r in (me, plain) if not any(map(math.isfinite, r["steps_to"]))]
        if never:
            budget_steps = int(results["safety"].trained[env][me["controller"]][0]["config"]["total_steps"])
            ctx += f"; no seed of {' and '.join(never)} reached the level in {budget_steps:,} steps"
        out += _verdict(f"SAC-CLF is sample-efficient and outperforms plain SAC (ours), {env}", config, env,
                        rules.efficient(me["steps_to"], me["J"], plain["steps_to"], plain["J"]), ctx)
    return out


def verdict_rows(results: dict[str, Any], profile: Profile) -> list[Verdict]:
    """One verdict per claim of the paper, configuration and system, from the studies that ran; the
    configurations of a claim side by side."""
    out: list[Verdict] = []
    safety = results.get("safety")
    for config in CONFIGS:
        if "clf-design" in results:
            out += _clf_design(results["clf-design"], safety, config)
        if "adaptive" in results:
            out += _adaptive(results["adaptive"], config)
        if "smoothing" in results:
            out += _smoothing(results["smoothing"], config)
        if safety is not None:
            out += _safety(results, profile, config)
    claims = list(dict.fromkeys(r["claim"] for r in out))
    return sorted(out, key=lambda r: claims.index(r["claim"]))


def verdict_lines(rows: Sequence[dict[str, str]]) -> list[str]:
    lines = ["Runs are paired by seed; std is over seeds. Each verdict is decided by the rule beside it, from the "
             "numbers beside it; the measured context is what explains a verdict that is not *reproduced*.", "",
             "| paper's claim | configuration | verdict | the numbers that decide it | rule | measured context |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['claim']} | {r['config']} | **{r['verdict']}** | {r['numbers']} | {r['rule']} | "
                     f"{r['context']} |")
    return lines


# --------------------------------------------------------------------------- how the results were made
def _rel(path: Path, page_dir: Path) -> str:
    return Path(os.path.relpath(path.resolve(), page_dir.resolve())).as_posix()


def _manifest(out_dir: Path) -> dict[str, Any]:
    try:
        return json.loads((out_dir / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _span(invocation: dict[str, Any]) -> str:
    """``"2026-12-18 16:35-17:04"``: when an invocation ran (its manifest time is when it ended)."""
    end = dt.datetime.strptime(invocation["time_utc"], "%Y-%m-%dT%H:%M:%SZ")
    start = end - dt.timedelta(seconds=float(invocation["wall_time_s"]))
    if start.date() == end.date():
        return f"{start:%Y-%m-%d %H:%M}-{end:%H:%M}"
    return f"{start:%Y-%m-%d %H:%M} to {end:%Y-%m-%d %H:%M}"


def run_time_lines(results: dict[str, Any], out_dir: Path) -> list[str]:
    """The measured wall time of the invocations that ran, and the machine's load during the runs."""
    man = _manifest(out_dir)
    ran = [i for i in man.get("invocations", []) if i.get("ran") and i.get("done")]
    sums = {s["key"]: s for res in results.values() for g in (res.trained,) for vs in g.values()
            for runs in vs.values() for s in runs}
    loads = [v for s in sums.values() for v in (s.get("loadavg") or {}).values() if v is not None]
    machine = man.get("machine", {})
    lines = [f"**Machine.** {machine.get('cpus', '?')} CPUs ({machine.get('processor', '?')}), "
             f"{machine.get('platform', '?')}, Python {machine.get('python', '?')}."]
    if ran:
        total = sum(i["wall_time_s"] for i in ran)
        workers = sorted({i["workers"] for i in ran})
        spans = ", ".join(_span(i) for i in ran)
        lines.append(f"**Measured wall time**: {total / 3600:.2f} h over {len(ran)} invocation(s) that trained "
                     f"({spans} UTC, {'/'.join(map(str, workers))} worker(s)), "
                     f"{sum(i['done'] for i in ran)} tasks run.")
    else:
        lines.append("**Measured wall time**: no invocation that trained is recorded in the manifest.")
    if loads:
        lines.append(f"The 1-minute load average at the start and end of the runs (each summary's `loadavg`) "
                     f"ranged from {min(loads):.1f} to {max(loads):.1f}.")
    return [" ".join(lines)]


def budget_lines(tasks: Sequence[Any], profile: Profile, references: Sequence[Path], page_dir: Path,
                 workers: int) -> list[str]:
    """The estimate of the profile's wall time and the learning curves of the references at its budgets."""
    refs = budget.read_references(references)
    if not refs:
        return ["No reference summaries were given (`--references`), so no estimate is shown."]
    where = ", ".join(f"`{_rel(p, page_dir)}`" for p in references)
    est = budget.estimate(tasks, refs, workers)
    lines = [f"**Budget estimate** (from earlier runs, not this one: {len(refs)} reference runs from {where}, "
             "the per-step wall time of the quietest reference of the same cost; `sacclf_core/studies/budget.py`):",
             "", *budget.format_estimate(est), ""]
    cols = sorted({2_500, 10_000, 30_000, *profile.total_steps.values()})
    lines += [f"**The learning curves at the budgets** (mean evaluation J of the references with the same "
              f"configuration, on the same {profile.eval_episodes} shared start states, at the step shown; empty: "
              "no reference ran that far):", "",
              "| system | configuration | references | " + " | ".join(f"J @ {c:,}" for c in cols)
              + " | change from the budget to the longest reference |", "|---|---|---|" + "---|" * (len(cols) + 1)]
    seen = set()
    not_flat = []
    for t in sorted((t for t in tasks if t.kind == "train"), key=lambda t: t.order):
        key = (t.config["env"]["name"], budget.run_class(t.config))
        if key in seen or t.config["env"]["bias"] != "none" or t.config["clf"]["method"] != "lqr" \
                or t.config["filter"]["beta"] or t.config["filter"]["omega_eta"]:
            continue
        seen.add(key)
        n, js = budget.curve_at(t.config, refs, cols)
        at = js[cols.index(int(t.config["total_steps"]))]
        last = next((j for j in reversed(js) if math.isfinite(j)), math.nan)
        change = f"{100 * (last - at) / at:+.0f} %" if math.isfinite(at) and math.isfinite(last) else ""
        if math.isfinite(at) and math.isfinite(last) and abs(last - at) > budget.FLAT_RTOL * at:
            not_flat.append(f"{key[1]} on {key[0]} ({at:.3g} -> {last:.3g})")
        lines.append(f"| {key[0]} | {key[1]} | {n} | " + " | ".join("" if not math.isfinite(j) else f"{j:.3g}"
                                                                   for j in js) + f" | {change} |")
    uncut = budget.estimate(budget.with_budgets(tasks, budget.UNCUT_STEPS), refs, workers)
    steps = ", ".join(f"{e} {n:,}" for e, n in budget.UNCUT_STEPS.items())
    lines += ["", f"At {steps} steps, the longest reference runs, the same plan would take an estimated "
                  f"{uncut['wall_s'] / 3600:.2f} h on {workers} workers."]
    if not_flat:
        lines.append(f"At this profile's budgets the curves of {'; '.join(not_flat)} are not flat (they change by "
                     f"more than {budget.FLAT_RTOL:.0%} up to the longest reference): for them the budget was cut, "
                     "and their final numbers are not those of a policy that has stopped changing.")
    return lines


def profile_lines(profile: Profile) -> list[str]:
    from sacclf_core.config import PAPER_OVERRIDES

    steps = ", ".join(f"{env} {n:,}" for env, n in profile.total_steps.items())
    return [
        "| setting | value |", "|---|---|",
        f"| training steps per run | {steps} |",
        f"| seeds | {profile.seeds} of every trained variant in each configuration |",
        f"| evaluation during training | every {', '.join(f'{e} {n:,}' for e, n in profile.eval_interval.items())} "
        f"steps, {profile.eval_episodes} episodes from the shared start states |",
        f"| final evaluation | {profile.final_eval_episodes} episodes from the shared start states |",
        "| `paper` configuration | `RunConfig.preset(\"paper\")`: " + ", ".join(f"`{o}`" for o in PAPER_OVERRIDES)
        + " |",
        "| `ours` configuration | `RunConfig.for_env`: the project's defaults (`filter.condition=sampled`, policy "
        "selection, proposal transitions, feasible warm-up, filter-aware update on the satellite) |",
        "| filter (both) | the paper's Tables 1-3 (docs/ARCHITECTURE.md decision 4), K_eps = 1e8; adaptive study "
        f"at omega_eta = {PAPER_OMEGA:g} (the paper's) and {FAST_OMEGA:g} 1/s |",
    ]


# --------------------------------------------------------------------------- the section
def completion(results: dict[str, Any]) -> str:
    """How many seeds of each study's trained variants have a summary: ``"clf-design 5 of 5 seeds; ..."``."""
    parts = []
    for name, res in results.items():
        if res.study is None or not res.study.runs:
            continue
        planned = Counter((r.env, r.variant) for r in res.study.runs)
        done = [len(res.trained.get(env, {}).get(label, [])) for env, label in planned]
        span = f"{min(done)}" if min(done) == max(done) else f"{min(done)}-{max(done)}"
        parts.append(f"`{name}` {span} of {max(planned.values())}")
    return ("Seeds finished per trained variant: " + "; ".join(parts) + ".") if parts else ""


def studies_section(results: dict[str, Any], *, profile: Profile, out_dir: Path, page: Path, tasks: Sequence[Any],
                    references: Sequence[Path] = (), workers: int = 2, command: str = "") -> str:
    """The Markdown of the studies section (between :data:`BEGIN` and :data:`END`)."""
    page_dir = page.parent
    missing = sum(load_summary(out_dir, t.key) is None for t in tasks)
    n_train = sum(t.kind == "train" for t in tasks)
    lines = [BEGIN, "## The paper's studies: the paper's configuration beside ours", "",
             "Every number, figure and verdict of this section is written by code from the per-run summaries "
             f"under [`{_rel(out_dir / 'summaries', page_dir)}/`]({_rel(out_dir / 'summaries', page_dir)}/) "
             "(`--render-only` writes it again from them alone). Every trained variant runs in two "
             "configurations: **paper**, the paper's hyper-parameters and its continuous CLF condition on the "
             "nominal model with the learning defaults of the time of the paper, and **ours**, the project's "
             "defaults: the sampled CLF condition on the nominal model corrected by the learned mismatch model "
             "(`filter.model=learned`), and the learning improvements. The adaptive study, about model bias, runs "
             "a third: **nominal**, ours with the nominal model alone (`filter.model=nominal`), the filter of "
             "`ours` before the learned model existed.", "",
             f"**Status: {'complete' if not missing else f'{missing} of {len(tasks)} tasks missing'}.** "
             f"{n_train} distinct training runs and {len(tasks) - n_train} untrained baselines planned (runs shared "
             f"between studies counted once). {completion(results)}", "",
             "### How these results were made", "", "```bash", command or "sacclf study all --profile paper",
             "```", "", *profile_lines(profile), "", *run_time_lines(results, out_dir), "",
             *budget_lines(tasks, profile, references, page_dir, workers), "",
             "**What is measured** (definitions in `sacclf_core/studies/analysis.py`): *J* is the paper's state cost "
             "of the final deterministic policy through its filter (plain SAC: without), mean over the shared "
             "final-evaluation episodes; a *violation* is a step with V(e_k+1) > V(e_k) exp(-eta dt) + 1e-3 "
             "V(e_k) + 1e-8 (docs/ARCHITECTURE.md, decision 7), counted on every training step from the first; "
             "plain SAC's steps are measured with the same CLF. *Steps to 1.2 J_LQR*: the first evaluation during "
             "training at or below 1.2 times the saturated LQR's J on the same start states.", "",
             "### Headline: sample efficiency and safety during learning", "",
             *headline_lines(headline_rows(results, profile)), "",
             "Steps to 1.2 J_LQR: median (range) over seeds, *never* for a seed that did not get there within its "
             "budget. Violations of the first 1,000 steps are pooled over the seeds, those of the whole run are the "
             "mean of the seeds' rates. For plain SAC, which has no filter, *QP needed slack* is the share of its own "
             "commands that break the CLF condition the filter would have enforced.",
             ""]
    for name, res in results.items():
        if res.study is None:
            continue
        lines += [f"### {res.study.title}", ""]
        lines += [f"![{name}]({_rel(f, page_dir)})" for f in res.figures]
        lines += ["", *report.table_lines(res.rows, with_ratio=name == "safety", with_early=name == "safety"), ""]
        lines += [f"Every number: [`{_rel(t, page_dir)}`]({_rel(t, page_dir)})." for t in res.tables
                  if t.suffix == ".csv"]
        lines.append("")
    lines += ["### Verdicts", "", *verdict_lines(verdict_rows(results, profile)), "", END]
    return "\n".join(lines)


def check_page(page: Path) -> tuple[str, int, int]:
    """The text of ``page`` and the span of its studies block.

    Raises:
        ConfigError: the page does not exist or lacks the markers.
    """
    page = Path(page)
    if not page.is_file():
        raise ConfigError(f"page must be an existing Markdown file with a studies block, got {str(page)!r}")
    text = page.read_text()
    start = text.find("<!-- studies:begin")
    end = text.find(END, max(start, 0))
    if start < 0 or end < 0:
        raise ConfigError(f"page {str(page)!r} has no '<!-- studies:begin ... -->' ... '{END}' block to replace")
    return text, start, end + len(END)


def write_page(page: Path, section: str) -> Path:
    """Replace the block between :data:`BEGIN` and :data:`END` of ``page`` with ``section``.

    Raises:
        ConfigError: the page does not exist or lacks the markers.
    """
    text, start, end = check_page(page)
    Path(page).write_text(text[:start] + section + text[end:])
    return Path(page)


__all__ = ["BEGIN", "END", "check_page", "headline_rows", "studies_section", "verdict_rows", "write_page"]
