"""Grid and random sweeps over filter and SAC parameters, with seeds, on any run backend.

A sweep is a study whose variants are parameter points: every point and seed resolves to a
:class:`~sacclf_core.config.RunConfig` (profile sizes, ``--set`` overrides, then the point) and goes
through the studies' machinery unchanged; only the parameter figure is drawn here. Points come from
a grid (a Cartesian product), seeded random ranges, or both. The output layout:
docs/design-notes.md#sacclf_core.studies.sweep.

Example:
    >>> from sacclf_core.studies.sweep import SweepSpec, parse_grid
    >>> spec = SweepSpec(env="nct", grid=(parse_grid("filter.eta0=0.03,0.1,0.3"),
    ...                                   parse_grid("filter.beta=0,1")), seeds=3)
    >>> len(spec.points())
    6
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sacclf_core.errors import ConfigError
from sacclf_core.studies.backends import ClusterLostError, RunBackend
from sacclf_core.studies.executor import Outcome, RunsStopped, Task, execute
from sacclf_core.studies.spec import STUDY_RUN_SETTINGS, RunSpec, Study, check_envs, get_profile
from sacclf_core.studies.tasks import first_line, write_text_atomic
from sacclf_core.validation import check_choice, check_int

log = logging.getLogger(__name__)

SWEEP_NAME = "sweep"
SCALES = ("lin", "log", "int")
#: Keys a sweep may not set: the seed (use ``seeds``) and the run-record settings every study run shares.
RESERVED_KEYS = ("seed", *(s.partition("=")[0] for s in STUDY_RUN_SETTINGS))
MAX_POINTS = 10_000


def _split_top(text: str) -> list[str]:
    """Split on commas outside brackets: ``"[16,16],[32,32]"`` -> ``["[16,16]", "[32,32]"]``."""
    parts, depth, cur = [], 0, []
    for ch in text:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts]


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _check_key(key: str, what: str) -> str:
    key = key.strip()
    if not key:
        raise ConfigError(f"{what} needs a config key before '=', e.g. filter.eta0=..., got an empty key")
    if key in RESERVED_KEYS:
        raise ConfigError(f"{what} key must not be one of {', '.join(RESERVED_KEYS)} (seeds come from --seeds, "
                          f"the run-record settings are fixed for sweeps), got {key!r}")
    return key


@dataclass(frozen=True)
class GridAxis:
    """One grid dimension: a config key and its values (``filter.beta=0,1``)."""

    key: str
    values: tuple[Any, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "key", _check_key(self.key, "grid"))
        if not self.values:
            raise ConfigError(f"grid {self.key}: needs at least one value, got none")
        if len({json.dumps(v, sort_keys=True) for v in self.values}) != len(self.values):
            raise ConfigError(f"grid {self.key}: values must be distinct, got {list(self.values)}")


@dataclass(frozen=True)
class RangeAxis:
    """One random-search dimension: ``key`` drawn from ``[low, high]`` on ``scale``."""

    key: str
    low: float
    high: float
    scale: str = "lin"

    def __post_init__(self) -> None:
        object.__setattr__(self, "key", _check_key(self.key, "range"))
        check_choice(f"range {self.key} scale", self.scale, SCALES)
        for name in ("low", "high"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ConfigError(f"range {self.key}: {name} must be a finite number, got {v!r}")
        if not self.low < self.high:
            raise ConfigError(f"range {self.key}: low must be below high, got low={self.low!r}, high={self.high!r}")
        if self.scale == "log" and self.low <= 0:
            raise ConfigError(f"range {self.key}: a log scale needs low > 0, got low={self.low!r}")
        if self.scale == "int" and (self.low != int(self.low) or self.high != int(self.high)):
            raise ConfigError(f"range {self.key}: an int scale needs integer bounds, got {self.low!r}:{self.high!r}")

    def sample(self, rng: np.random.Generator) -> float | int:
        """One value: uniform, log-uniform or a uniform integer; floats to 4 significant digits."""
        if self.scale == "int":
            return int(rng.integers(int(self.low), int(self.high) + 1))
        if self.scale == "log":
            v = math.exp(rng.uniform(math.log(self.low), math.log(self.high)))
        else:
            v = rng.uniform(self.low, self.high)
        return float(f"{v:.4g}")


def parse_grid(text: str) -> GridAxis:
    """``"KEY=V1,V2,..."`` -> :class:`GridAxis`; values as JSON where they parse (``[16,16]`` is one value).

    Raises:
        ConfigError: no ``=``, empty key or value, repeated values, or a reserved key.
    """
    if "=" not in text:
        raise ConfigError(f"grid must look like KEY=V1,V2,... (e.g. filter.eta0=0.03,0.1,0.3), got {text!r}")
    key, _, rest = text.partition("=")
    items = _split_top(rest)
    if any(not i for i in items):
        raise ConfigError(f"grid {key.strip()}: empty value in {rest!r}; list values as V1,V2,...")
    return GridAxis(key, tuple(_value(i) for i in items))


def parse_range(text: str) -> RangeAxis:
    """``"KEY=LOW:HIGH[:lin|log|int]"`` -> :class:`RangeAxis`.

    Raises:
        ConfigError: malformed text, non-numeric bounds, low >= high, log with low <= 0.
    """
    key, sep, rest = text.partition("=")
    parts = rest.split(":")
    if not sep or len(parts) not in (2, 3):
        raise ConfigError(f"range must look like KEY=LOW:HIGH[:lin|log|int] (e.g. filter.eta0=0.01:1:log), "
                          f"got {text!r}")
    try:
        low, high = float(parts[0]), float(parts[1])
    except ValueError:
        raise ConfigError(f"range {key.strip()}: LOW and HIGH must be numbers, got {parts[0]!r} and "
                          f"{parts[1]!r}") from None
    return RangeAxis(key, low, high, parts[2] if len(parts) == 3 else "lin")


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "x".join(_fmt(x) for x in v)
    return json.dumps(v) if not isinstance(v, str) else v


def point_label(point: dict[str, Any]) -> str:
    """A point's row label: ``"filter.eta0=0.1, filter.beta=1"`` (``"base"`` for the empty point)."""
    return ", ".join(f"{k}={_fmt(v)}" for k, v in point.items()) or "base"


@dataclass(frozen=True)
class SweepSpec:
    """What a sweep runs.

    Attributes:
        env: ``"nct"``, ``"satellite"`` or a user's system (registered name or import path).
        profile: run sizes, as for studies: ``"quick"`` or ``"paper"``.
        grid: grid dimensions (Cartesian product).
        ranges: random-search dimensions, drawn ``samples`` times.
        samples: random points (``0`` without ranges). [0, 10_000].
        sample_seed: seed of the generator that draws the random points.
        seeds: training seeds per point, ``0 .. seeds-1``. [1, 100].
        fixed: dotted ``key=value`` overrides applied to every run before the point's values.
        final_eval_episodes: episodes of each run's final evaluation; default the profile's.
    """

    env: str = "nct"
    profile: str = "quick"
    grid: tuple[GridAxis, ...] = ()
    ranges: tuple[RangeAxis, ...] = ()
    samples: int = 0
    sample_seed: int = 0
    seeds: int = 1
    fixed: tuple[str, ...] = ()
    final_eval_episodes: int | None = None
    _keys: tuple[str, ...] = field(default=(), init=False, repr=False)

    def __post_init__(self) -> None:
        check_envs((self.env,))
        get_profile(self.profile)
        check_int("samples", self.samples, low=0, high=MAX_POINTS)
        check_int("sample_seed", self.sample_seed, low=0, high=2**63 - 1)
        check_int("seeds", self.seeds, low=1, high=100)
        if self.final_eval_episodes is not None:
            check_int("final_eval_episodes", self.final_eval_episodes, low=1, high=1000)
        if self.ranges and self.samples == 0:
            raise ConfigError("ranges need a number of random points (--random N with N >= 1), got samples=0")
        if self.samples and not self.ranges:
            raise ConfigError(f"samples={self.samples} needs at least one range to draw from (--range KEY=LOW:HIGH)")
        keys = [a.key for a in self.grid] + [r.key for r in self.ranges]
        dup = sorted({k for k in keys if keys.count(k) > 1})
        if dup:
            raise ConfigError(f"each key may be swept once (grid or range), got {', '.join(dup)} more than once")
        for item in self.fixed:
            if "=" not in item:
                raise ConfigError(f"set must look like key=value (e.g. total_steps=200), got {item!r}")
            k = _check_key(item.partition("=")[0], "set")
            if k in keys:
                raise ConfigError(f"set {k}: the key is also swept; set it once")
        n = math.prod(len(a.values) for a in self.grid) * max(self.samples, 1)
        if n > MAX_POINTS:
            raise ConfigError(f"a sweep may have at most {MAX_POINTS} points, got {n}")
        object.__setattr__(self, "_keys", tuple(keys))

    @property
    def keys(self) -> tuple[str, ...]:
        """Swept keys, grid first."""
        return self._keys

    def points(self) -> list[dict[str, Any]]:
        """Every parameter point (ordered: random draw outer, grid inner), duplicates dropped."""
        rng = np.random.default_rng(self.sample_seed)
        draws = [{r.key: r.sample(rng) for r in self.ranges} for _ in range(self.samples)] or [{}]
        grid = [dict(zip([a.key for a in self.grid], combo, strict=True))
                for combo in itertools.product(*(a.values for a in self.grid))]
        out: dict[str, dict[str, Any]] = {}
        for d in draws:
            for g in grid:
                p = {**g, **d}
                out.setdefault(point_label(p), p)
        return list(out.values())

    def to_dict(self) -> dict[str, Any]:
        return {"env": self.env, "profile": self.profile, "seeds": self.seeds, "fixed": list(self.fixed),
                "grid": [{"key": a.key, "values": list(a.values)} for a in self.grid],
                "ranges": [{"key": r.key, "low": r.low, "high": r.high, "scale": r.scale} for r in self.ranges],
                "samples": self.samples, "sample_seed": self.sample_seed,
                "final_eval_episodes": self.final_eval_episodes}


def _assignments(point: dict[str, Any]) -> tuple[tuple[str, ...], bool]:
    """A point as override strings, with ``use_filter`` taken out (the run spec carries it)."""
    use_filter = True
    out = []
    for k, v in point.items():
        if k == "use_filter":
            if not isinstance(v, bool):
                raise ConfigError(f"use_filter must be true or false, got {v!r}")
            use_filter = v
        else:
            out.append(f"{k}={json.dumps(v)}")
    return tuple(out), use_filter


def build_sweep(spec: SweepSpec) -> tuple[Study, list[dict[str, Any]]]:
    """The sweep as a :class:`Study` (one variant per point) and its points, in the same order.

    Raises:
        ConfigError: a key that RunConfig does not have, or a value outside its range (the
            message names the assignment).
    """
    from sacclf_core.studies.spec import resolve

    profile = get_profile(spec.profile)
    fixed, fixed_filter = _assignments({k: _value(v) for k, _, v in (s.partition("=") for s in spec.fixed)})
    points = spec.points()
    runs: list[RunSpec] = []
    for p in points:
        overrides, use_filter = _assignments(p)
        for seed in range(spec.seeds):
            run = RunSpec(SWEEP_NAME, spec.env, point_label(p), seed, (*fixed, *overrides),
                          use_filter and fixed_filter)
            resolve(run, profile)  # a bad key or value fails here, before any run starts
            runs.append(run)
    title = f"Sweep on {spec.env} ({spec.profile} profile, {spec.seeds} seed(s) per point)"
    study = Study(SWEEP_NAME, title, tuple(runs), (), {spec.env: tuple(point_label(p) for p in points)})
    return study, points


@dataclass
class SweepResult:
    """A sweep's outputs: table rows (one per point), files, and this invocation's outcomes."""

    rows: list[dict[str, Any]]
    points: list[dict[str, Any]]
    figures: list[Path]
    tables: list[Path]
    manifest: Path
    outcomes: list[Outcome]
    failed: list[tuple[Task, Outcome]]
    missing: int


def run_sweep(
    spec: SweepSpec,
    out_dir: Path,
    *,
    backend: RunBackend | None = None,
    retries: int = 1,
    run: bool = True,
    progress: Callable[[int, int, Task, Outcome], None] | None = None,
) -> SweepResult:
    """Run every point x seed of ``spec`` without a summary in ``out_dir``, then write table and figures.

    Args:
        spec: the sweep.
        out_dir: output directory; runs with a summary there are skipped (resume).
        backend: where runs execute; default a one-process :class:`~sacclf_core.studies.backends.LocalBackend`.
        retries: extra attempts of a failed run before it is reported as failed. [0, 10].
        run: ``False`` only redraws the table and figures from the summaries already there.
        progress: ``progress(done, total, task, outcome)`` after each run's last attempt.

    Raises:
        ConfigError: a bad key or value in the sweep, or bad retries.
    """
    from sacclf_core.studies import render_study, study_tasks

    out_dir = Path(out_dir)
    study, points = build_sweep(spec)
    profile = get_profile(spec.profile)
    if spec.final_eval_episodes is not None:
        profile = dataclasses.replace(profile, final_eval_episodes=spec.final_eval_episodes)
    tasks, keys = study_tasks(study, profile)
    t0 = time.perf_counter()
    outcomes: list[Outcome] = []
    if run:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        os.environ.setdefault("MKL_NUM_THREADS", "1")
        try:
            outcomes = execute(tasks, out_dir, backend=backend, retries=retries, progress=progress)
        except (RunsStopped, ClusterLostError) as e:  # the invocation is recorded, then the caller is told
            _write_manifest(out_dir, spec, points, keys, backend, e.outcomes, tasks, time.perf_counter() - t0, run,
                            stopped=str(e))
            raise
    wall = time.perf_counter() - t0
    res = render_study(study, keys, out_dir)
    by_key = {t.key: t for t in tasks}
    failed = [(by_key[o.key], o) for o in outcomes if o.status == "failed"]
    figures = list(res.figures)
    labels = [point_label(p) for p in points]
    rows_by_label = {r["variant"]: r for r in res.rows}
    if rows_by_label and spec.keys:
        figures.append(parameter_figure(points, [rows_by_label.get(lb) for lb in labels],
                                        out_dir / SWEEP_NAME / "sweep_params.png", title=study.title))
    manifest = _write_manifest(out_dir, spec, points, keys, backend, outcomes, tasks, wall, run)
    return SweepResult(rows=res.rows, points=points, figures=figures, tables=res.tables, manifest=manifest,
                       outcomes=outcomes, failed=failed, missing=res.missing)


def _numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def parameter_figure(points: Sequence[dict[str, Any]], rows: Sequence[dict[str, Any] | None], path: Path, *,
                     title: str) -> Path:
    """Final cost J (mean +- std over seeds) and training violation rate against each numeric swept key.

    One column per numeric key; points that agree on every other key are joined by a line (up to
    ten such groups, else drawn as dots). Points without a table row (no summary yet) are left out.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in points[0] if _numeric([p[k] for p in points]) and len({p[k] for p in points}) > 1] \
        if points else []
    metrics = (("J_mean", "J_std", "final cost J"), ("viol_train", None, "CLF violation rate, training"))
    fig, axes = plt.subplots(len(metrics), max(len(keys), 1), figsize=(4.6 * max(len(keys), 1), 5.6),
                             squeeze=False)
    cmap = plt.get_cmap("tab10")
    for j, key in enumerate(keys):
        others = [k for k in points[0] if k != key]
        groups: dict[str, list[tuple[float, dict[str, Any]]]] = {}
        for p, r in zip(points, rows, strict=True):
            if r is not None:
                groups.setdefault(point_label({k: p[k] for k in others}), []).append((float(p[key]), r))
        joined = len(groups) <= 10
        for gi, (glabel, items) in enumerate(groups.items()):
            items.sort(key=lambda it: it[0])
            x = np.array([it[0] for it in items])
            for i, (m, s, ylabel) in enumerate(metrics):
                ax = axes[i][j]
                y = np.array([it[1][m] for it in items], dtype=float)
                err = np.array([it[1][s] for it in items], dtype=float) if s else None
                color = cmap(gi % 10) if joined else "C0"
                ax.errorbar(x, y, yerr=err, color=color, marker="o", ms=4, capsize=3, lw=1.2 if joined else 0,
                            label=(glabel if others else None) if joined and i == 0 else None)
                ax.set_ylabel(ylabel)
                ax.grid(alpha=0.3)
        xs = [float(p[key]) for p in points]
        for i in range(len(metrics)):
            ax = axes[i][j]
            if min(xs) > 0 and max(xs) / min(xs) >= 10:
                ax.set_xscale("log")
            if i == len(metrics) - 1:
                ax.set_xlabel(key)
            if i == 0 and joined and others:
                ax.legend(fontsize=7)
    if not keys:
        for ax in axes.ravel():
            ax.text(0.5, 0.5, "no numeric swept parameter", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _write_manifest(out_dir: Path, spec: SweepSpec, points: list[dict[str, Any]],
                    keys: dict[tuple[str, str], list[str]], backend: RunBackend | None, outcomes: list[Outcome],
                    tasks: list[Task], wall: float, ran: bool, stopped: str = "") -> Path:
    """Append this invocation to ``sweep/sweep.json``: where it ran, and what happened to each run.

    ``planned``: the sweep's runs; ``done`` / ``skipped``: counts; ``retries``: attempts run again
    after a failure or a lost worker, with the runs in ``retried`` (attempts and each retried
    error); ``restarted``: runs an earlier invocation left unfinished; ``failed``: runs that failed
    every attempt; ``stopped``: why the invocation ended early ("" when it did not).
    """
    path = out_dir / SWEEP_NAME / "sweep.json"
    history: list[dict[str, Any]] = []
    if path.is_file():
        try:
            history = json.loads(path.read_text()).get("invocations", [])
        except json.JSONDecodeError:
            history = []
    try:
        where = backend.describe() if backend is not None else {"backend": "local", "workers": 1}
    except RuntimeError:
        where = {"backend": getattr(backend, "name", "?")}
    names = {t.key: t.name for t in tasks}
    history.append({
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "ran": ran, "wall_time_s": round(wall, 1),
        **where, "planned": len(names),
        "done": sum(o.status == "done" for o in outcomes), "skipped": sum(o.status == "skipped" for o in outcomes),
        "retries": sum(len(o.retried) for o in outcomes),
        "retried": [{"key": o.key, "name": names.get(o.key, ""), "attempts": o.attempts, "status": o.status,
                     "errors": list(o.retried)} for o in outcomes if o.retried],
        "restarted": [{"key": o.key, "name": names.get(o.key, "")} for o in outcomes if o.restarted],
        "failed": [{"key": o.key, "name": names.get(o.key, ""), "attempts": o.attempts, "error": first_line(o.error)}
                   for o in outcomes if o.status == "failed"],
        "stopped": stopped,
    })
    data = {"spec": spec.to_dict(),
            "points": [{"label": point_label(p), "values": p, "keys": keys.get((spec.env, point_label(p)), [])}
                       for p in points],
            "invocations": history}
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(data, indent=1, default=str))
    return path


__all__ = ["GridAxis", "RangeAxis", "SweepResult", "SweepSpec", "build_sweep", "parameter_figure", "parse_grid",
           "parse_range", "point_label", "run_sweep"]
