"""The paper's studies, headless: run once per configuration, in parallel, resumable; figures and
tables.

``clf-design`` (paper Table 1), ``adaptive`` (Table 2), ``smoothing`` (Table 3) and ``safety`` (the
headline claim), each in the ``paper`` and the ``ours`` configuration
(:mod:`sacclf_core.studies.spec`). :func:`run_studies` runs them into an output directory of per-run
summaries, figures and tables, and with ``page=`` writes the studies block of a Markdown page
(:mod:`sacclf_core.studies.page`). The studies and the output layout:
docs/design-notes.md#sacclf_core.studies.

Example:
    >>> from pathlib import Path
    >>> from sacclf_core.studies import run_studies
    >>> results = run_studies(["clf-design"], "quick", out_dir=Path("out"), workers=2)  # doctest: +SKIP
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sacclf_core.config import key_view
from sacclf_core.errors import ConfigError
from sacclf_core.studies.backends import ClusterLostError
from sacclf_core.studies.executor import Outcome, RunsStopped, Task, execute, load_summary
from sacclf_core.studies.spec import (
    CONFIGS,
    ENVS,
    PROFILES,
    STUDY_NAMES,
    Profile,
    RunSpec,
    Study,
    build_study,
    check_study_name,
    config_key,
    get_profile,
    resolve,
)
from sacclf_core.studies.tasks import unique_tasks

if TYPE_CHECKING:
    from sacclf_core.studies.backends import RunBackend

log = logging.getLogger(__name__)


@dataclass
class StudyResult:
    """Where a study's outputs went and what its table says."""

    name: str
    figures: list[Path] = field(default_factory=list)
    tables: list[Path] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)
    missing: int = 0  # runs without a summary (failed or not run)
    study: Study | None = None
    trained: dict[str, dict[str, list[dict[str, Any]]]] = field(default_factory=dict)  # env -> label -> summaries
    base: dict[str, dict[str, list[dict[str, Any]]]] = field(default_factory=dict)  # the untrained baselines


#: Scheduling offsets when several studies run together: a run of seed s of study S starts in
#: the order of s + TIERS[S]. Seed by seed, the safety claim and the CLF design (which share
#: their main run) lead, then the smoothing study (one more run per system), then the adaptive
#: study (eight more); so a study cut short by the clock has every study with whole seeds.
#: A study not listed (a sweep) counts as 0.
TIERS = {"safety": 0.0, "clf-design": 0.0, "smoothing": 0.25, "adaptive": 0.5}


def train_task(config: dict[str, Any], *, eval_episodes: int, name: str, order: tuple[float, ...]) -> Task:
    """The task that trains resolved ``config`` and evaluates it on ``eval_episodes`` shared starts.

    Its key is the hash of everything that decides the result, so that equal runs of any study,
    sweep or benchmark share one summary.
    """
    key = config_key({"config": key_view(config), "final_eval_episodes": eval_episodes, "kind": "train"})
    return Task(key=key, kind="train", config=config, eval_episodes=eval_episodes, name=name, order=order)


def baseline_task(config: dict[str, Any], controller: str, *, eval_episodes: int, name: str) -> Task:
    """The task that evaluates the untrained ``controller`` (``"lqr"``/``"clf-qp"``) under ``config``;
    keyed by the plant, CLF and filter only (training settings do not change a baseline), the
    filter's fields as run keys see them (a field added later is left out at its neutral value)."""
    key = config_key({"config": config["env"], "clf": config["clf"], "filter": key_view(config)["filter"],
                      "controller": controller, "final_eval_episodes": eval_episodes})
    return Task(key=key, kind="baseline", config=config, controller=controller, eval_episodes=eval_episodes,
                name=name, order=(-1.0, 0.0))


def study_tasks(study: Study, profile: Profile) -> tuple[list[Task], dict[tuple[str, str], list[str]]]:
    """The tasks of ``study`` and, per (env, variant), the keys of its runs."""
    tasks: list[Task] = []
    keys: dict[tuple[str, str], list[str]] = {}
    for spec in study.runs:
        tier = TIERS.get(study.name, 0.0)
        task = train_task(resolve(spec, profile).to_dict(), eval_episodes=profile.final_eval_episodes,
                          name=f"{spec.env}/{spec.variant}/seed{spec.seed}", order=(spec.seed + tier, tier))
        tasks.append(task)
        keys.setdefault((spec.env, spec.variant), []).append(task.key)
    for b in study.baselines:
        cfg = resolve(RunSpec(study.name, b.env, b.variant, 0, b.overrides, config=b.config), profile).to_dict()
        task = baseline_task(cfg, b.controller, eval_episodes=profile.final_eval_episodes, name=f"{b.env}/{b.variant}")
        tasks.append(task)
        keys.setdefault((b.env, b.variant), []).append(task.key)
    return tasks, keys


def run_studies(
    names: Sequence[str],
    profile: str | Profile,
    *,
    out_dir: Path,
    seeds: int | None = None,
    workers: int | None = None,
    run: bool = True,
    progress: Callable[[int, int, Task, Outcome], None] | None = None,
    backend: RunBackend | None = None,
    retries: int = 0,
    envs: Sequence[str] | None = None,
    page: Path | None = None,
    references: Sequence[Path] = (),
    command: str = "",
) -> dict[str, StudyResult]:
    """Run the named studies (``"all"`` for every one) and write their figures and tables.

    Args:
        names: study names, or ``["all"]``.
        profile: ``"quick"``, ``"paper"`` or a :class:`Profile`.
        out_dir: output directory (created); finished runs found there are not run again.
        seeds: seeds per variant; default the profile's.
        workers: worker processes; default 1, or for a redraw (``run=False``) the count of the last
            invocation that ran tasks in ``out_dir`` (:func:`resolve_workers`), which the page describes.
        run: ``False`` only redraws figures and tables from the summaries already there.
        progress: called after each task (see :func:`~sacclf_core.studies.executor.execute`).
        backend: where the runs execute (:mod:`sacclf_core.studies.backends`); default a local
            process pool with ``workers`` processes.
        retries: extra attempts of a failed run before it is reported as failed.
        envs: the systems to run the studies on; default both built-in ones (a user's system by
            its registered name or import path; it runs the NCT profile sizes).
        page: a Markdown page whose studies block (:mod:`sacclf_core.studies.page`) is rewritten
            from the summaries: configurations, budgets, headline, figures, tables, verdicts.
        references: ``summaries`` directories of earlier runs, for the page's budget estimate.
        command: the command line the page quotes as the way its results were made.

    Raises:
        ConfigError: unknown study, system or profile, bad seeds or workers, a page without a
            studies block.
    """
    chosen = _chosen(names)
    prof = profile if isinstance(profile, Profile) else get_profile(profile)
    n_seeds = prof.seeds if seeds is None else seeds
    workers = resolve_workers(out_dir, workers, run=run)
    if not isinstance(workers, int) or isinstance(workers, bool) or not 1 <= workers <= 64:
        raise ConfigError(f"workers must be an integer in [1, 64], got {workers!r}")
    out_dir = Path(out_dir)
    if page is not None:
        from sacclf_core.studies.page import check_page

        check_page(page)  # before any run, not after hours of them
    env_names = ENVS if envs is None else tuple(envs)
    studies = {n: build_study(n, n_seeds, env_names) for n in chosen}
    planned = {n: study_tasks(st, prof) for n, st in studies.items()}
    all_tasks = [t for tasks, _ in planned.values() for t in tasks]
    t0 = time.perf_counter()
    outcomes: list[Outcome] = []
    if run:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        os.environ.setdefault("MKL_NUM_THREADS", "1")
        try:
            outcomes = execute(all_tasks, out_dir, workers=workers, progress=progress, backend=backend,
                               retries=retries)
        except (RunsStopped, ClusterLostError) as e:  # recorded, then the caller is told
            _write_manifest(out_dir, prof, n_seeds, chosen, workers, time.perf_counter() - t0, e.outcomes, run,
                            stopped=str(e))
            raise
    wall = time.perf_counter() - t0
    results = {n: render_study(st, planned[n][1], out_dir) for n, st in studies.items()}
    if run:  # a redraw changes no result: the manifest keeps the invocations that ran
        _write_manifest(out_dir, prof, n_seeds, chosen, workers, wall, outcomes, run)
    if page is not None:
        from sacclf_core.studies.page import studies_section, write_page


        write_page(page, studies_section(results, profile=prof, out_dir=out_dir, page=Path(page),
                                         tasks=unique_tasks(all_tasks), references=references, workers=workers,
                                         command=command))
    return results


def _chosen(names: Sequence[str]) -> list[str]:
    """The study names of ``names`` (``"all"`` expanded), each once, in order.

    Raises:
        ConfigError: an unknown name.
    """
    chosen: list[str] = []
    for n in names:
        chosen += [s for s in check_study_name(n) if s not in chosen]
    return chosen


def _group(study: Study, keys: dict[tuple[str, str], list[str]], out_dir: Path) -> tuple[dict, dict, int]:
    trained: dict[str, dict[str, list[dict[str, Any]]]] = {}
    base: dict[str, dict[str, list[dict[str, Any]]]] = {}
    missing = 0
    baseline_labels = {(b.env, b.variant) for b in study.baselines}
    for env, labels in study.variants.items():
        for label in labels:
            sums = []
            for k in keys.get((env, label), []):
                s = load_summary(out_dir, k)
                if s is None:
                    missing += 1
                else:
                    sums.append(_refresh_counts(out_dir, s))
            if sums:
                target = base if (env, label) in baseline_labels else trained
                target.setdefault(env, {})[label] = sums
    return trained, base, missing


def _refresh_counts(out_dir: Path, summary: dict[str, Any]) -> dict[str, Any]:
    """Recount a training summary's step counts from its run record when they predate a field."""
    counts = summary.get("counts")
    steps = out_dir / "runs" / str(summary.get("key")) / "steps.jsonl"
    if counts is None or ("rose" in counts and "train_trace" in summary) or not steps.is_file():
        return summary
    from sacclf_core.studies.executor import write_summary
    from sacclf_core.studies.runs import step_counts, training_trace

    summary["counts"] = step_counts(steps)
    summary["train_trace"] = training_trace(steps, int(summary["config"]["total_steps"]) // 2)
    write_summary(out_dir, summary["key"], summary)
    return summary


def render_study(study: Study, keys: dict[tuple[str, str], list[str]], out_dir: Path) -> StudyResult:
    """Figures and tables of one study from the summaries in ``out_dir``."""
    from sacclf_core.studies import figures, report
    from sacclf_core.studies.analysis import table_row

    res = StudyResult(study.name, study=study)
    trained, base, res.missing = _group(study, keys, out_dir)
    res.trained, res.base = trained, base
    if res.missing:
        log.warning("study %s: %d run(s) have no summary yet; tables and figures show the rest",
                    study.name, res.missing)
    d = out_dir / study.name
    for env, labels in study.variants.items():
        for label in labels:
            runs = trained.get(env, {}).get(label) or base.get(env, {}).get(label)
            if runs:
                res.rows.append(table_row(env, label, runs))
    if not trained:
        return res
    safety = study.name == "safety"
    rows = {"safety": ("cost", "eval", "viol", "cumviol"), "adaptive": ("cost", "eval", "viol", "eta"),
            "smoothing": ("cost", "eval", "smooth")}.get(study.name, ("cost", "eval", "viol"))
    if not study.roles:  # a sweep: its points, in one figure
        res.figures.append(figures.learning_curves(trained, d / f"{study.name}_curves.png", title=study.title,
                                                   rows=rows))
    plain = {lab for lab, (_, role) in study.roles.items() if role == "plain SAC"}  # beside each configuration
    for config in CONFIGS if study.roles else ():
        if not _of_config(study, trained, {config}):  # plain SAC alone is no configuration's figure
            continue
        res.figures.append(figures.learning_curves(
            _of_config(study, trained, {config}, also=plain), d / f"{study.name}_{config}_curves.png",
            title=f"{study.title}: {config} configuration", rows=rows,
            baselines=_of_config(study, base, {config, ""}) if safety else None,
            levels=_lqr_levels(trained, base) if safety else None))
    if study.name == "smoothing":
        res.figures.append(figures.command_traces(trained, d / "smoothing_traces.png",
                                                  title="Applied commands of the final policies (first evaluation "
                                                        "episode)"))
        if any(s.get("train_trace") for vs in trained.values() for runs in vs.values() for s in runs):
            res.figures.append(figures.command_traces(
                trained, d / "smoothing_train_traces.png", trace_key="train_trace",
                title="Applied commands during training (stochastic policy, the episode at mid-run)"))
    if safety:
        if any(r["env"] == "nct" and r["J_ratio_mean"] == r["J_ratio_mean"] for r in res.rows):
            res.figures.append(figures.ratio_bars(res.rows, d / "safety_optimality_gap.png",
                                                  title="NCT: cost relative to the known optimum V*(x0)"))
        res.figures.append(figures.command_traces({**{e: {**trained.get(e, {}), **base.get(e, {})}
                                                      for e in study.variants}},
                                                  d / "safety_traces.png",
                                                  title="Applied commands (first evaluation episode)"))
    res.tables.append(report.write_csv(res.rows, d / f"{study.name}_table.csv"))
    res.tables.append(report.write_markdown(res.rows, d / f"{study.name}_table.md", title=study.title,
                                            with_ratio=safety, with_early=safety))
    return res


def _lqr_levels(trained: dict[str, dict[str, list[dict[str, Any]]]], base: dict[str, dict[str, list[dict[str, Any]]]]
                ) -> dict[str, tuple[str, float]]:
    """Per system, 1.2 J_LQR on the start states of the evaluations during training (the first
    ``eval_episodes`` shared ones): the level of "steps to 1.2 J_LQR"."""
    from sacclf_core.studies.page import LQR_FACTOR, lqr_level

    out = {}
    for env, vs in trained.items():
        episodes = int(next(iter(vs.values()))[0]["config"]["eval_episodes"])
        level = LQR_FACTOR * lqr_level(base.get(env, {}), episodes)
        if np.isfinite(level):
            out[env] = (f"{LQR_FACTOR:g} J_LQR on these starts", level)
    return out


def _of_config(study: Study, groups: dict[str, dict[str, list[dict[str, Any]]]], configs: set[str],
               also: set[str] = frozenset()) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """``groups`` with only the variants of ``configs`` (``""``: the controllers of no configuration)
    and the labels ``also``."""
    out = {env: {lab: runs for lab, runs in vs.items()
                 if study.roles.get(lab, ("", ""))[0] in configs or lab in also}
           for env, vs in groups.items()}
    return {env: vs for env, vs in out.items() if vs}


def resolve_workers(out_dir: Path, workers: int | None, *, run: bool) -> int:
    """``workers`` when given; else, for a redraw (``run`` False), the worker count of the last
    invocation that ran tasks in ``out_dir`` (its manifest), so that a redrawn page describes the
    runs; else 1."""
    if workers is not None or run:
        return 1 if workers is None else workers
    try:
        history = json.loads((Path(out_dir) / "manifest.json").read_text()).get("invocations", [])
    except (OSError, json.JSONDecodeError):
        return 1
    ran = [i for i in history if i.get("ran") and i.get("done") and isinstance(i.get("workers"), int)]
    return ran[-1]["workers"] if ran else 1


def _write_manifest(out_dir: Path, prof: Profile, seeds: int, names: list[str], workers: int, wall: float,
                    outcomes: list[Outcome], ran: bool, stopped: str = "") -> None:
    path = out_dir / "manifest.json"
    old: dict[str, Any] = {}
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError:
            old = {}
    history = old.get("invocations", [])
    history.append({
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "studies": names, "seeds": seeds, "workers": workers, "ran": ran, "wall_time_s": round(wall, 1),
        "done": sum(o.status == "done" for o in outcomes), "skipped": sum(o.status == "skipped" for o in outcomes),
        "failed": sum(o.status == "failed" for o in outcomes),
        "retries": sum(len(o.retried) for o in outcomes), "restarted": sum(o.restarted for o in outcomes),
        "stopped": stopped,
    })
    data = {
        "profile": {k: (list(v) if isinstance(v, tuple) else v) for k, v in prof.__dict__.items()},
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": os.cpu_count(), "processor": platform.processor() or platform.machine()},
        "invocations": history,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1))


__all__ = ["PROFILES", "STUDY_NAMES", "StudyResult", "baseline_task", "render_study", "run_studies", "study_tasks",
           "train_task"]
