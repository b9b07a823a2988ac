"""How long a study plan takes, estimated from the wall times of runs already made.

Each planned training run is matched to reference summaries of runs that cost the same per step
(:data:`COST_FIELDS`), timed at the per-step wall time of the *quietest* of them, and the runs are
dealt to the workers in the executor's order. A run without a reference of the same cost signature
is matched on fewer fields, and the row says which differ. The reasoning:
docs/design-notes.md#sacclf_core.studies.budget.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: Fields that decide the per-step cost of a run, most important first (matching drops from the end).
COST_FIELDS = (
    ("env", "name"),
    ("use_filter",),
    ("filter", "condition"),
    ("sac", "net_arch"),
    ("sac", "gradient_steps"),
    ("learn", "filter_aware"),
    ("learn", "select_every"),
    ("store_action",),
    ("learn", "warmup"),
)


#: Budgets at which the reference curves of every configuration have flattened (the longest
#: reference runs); the page states what the profile would take there, to show what was cut.
UNCUT_STEPS = {"nct": 10_000, "satellite": 30_000}
#: A curve counts as flat at a budget when its mean J changes by less than this fraction from the
#: budget to the longest reference.
FLAT_RTOL = 0.10


def with_budgets(tasks: Sequence[Any], steps: dict[str, int]) -> list[Any]:
    """``tasks`` with the training runs' ``total_steps`` set to ``steps[system]`` (others unchanged)."""
    import dataclasses

    return [dataclasses.replace(t, config={**t.config, "total_steps": steps[t.config["env"]["name"]]})
            if t.kind == "train" and t.config["env"]["name"] in steps else t for t in tasks]


def _get(config: dict[str, Any], path: tuple[str, ...]) -> Any:
    node: Any = config
    for part in path:
        node = node.get(part) if isinstance(node, dict) else None
    if path == ("learn", "select_every"):  # a summary written before the field: no selection
        return bool(node)
    return json.dumps(node)


def cost_signature(config: dict[str, Any], depth: int = len(COST_FIELDS)) -> tuple[Any, ...]:
    """The first ``depth`` :data:`COST_FIELDS` of a resolved configuration (a ``to_dict``)."""
    return tuple(_get(config, f) for f in COST_FIELDS[:depth])


def run_class(config: dict[str, Any]) -> str:
    """``"paper"``, ``"ours"`` or ``"plain SAC"``: which configuration a resolved run belongs to."""
    if not config.get("use_filter", True):
        return "plain SAC"
    paper = config.get("filter", {}).get("condition") == "continuous" and config.get("store_action") == "applied"
    return "paper" if paper else "ours"


@dataclass(frozen=True)
class Reference:
    """The per-step wall time of a group of reference runs with one cost signature."""

    ms_per_step: float  # of the quietest run
    median_ms_per_step: float
    runs: int
    dropped: tuple[str, ...]  # cost fields in which the references differ from the planned run


def read_references(dirs: Sequence[Path]) -> list[dict[str, Any]]:
    """Training summaries with a wall time found in ``dirs`` (each a ``summaries`` directory)."""
    out = []
    for d in dirs:
        for path in sorted(Path(d).glob("*.json")):
            try:
                s = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                continue
            if s.get("kind") == "train" and s.get("task_wall_time_s") and s.get("config", {}).get("total_steps"):
                out.append(s)
    return out


def match(config: dict[str, Any], references: Sequence[dict[str, Any]]) -> Reference | None:
    """The per-step time of the references that cost like ``config`` (see the module docstring)."""
    for depth in range(len(COST_FIELDS), 0, -1):
        sig = cost_signature(config, depth)
        found = [s for s in references if cost_signature(s["config"], depth) == sig]
        if found:
            times = sorted(1000.0 * s["task_wall_time_s"] / int(s["config"]["total_steps"]) for s in found)
            dropped = tuple(".".join(f) for f in COST_FIELDS[depth:]
                            if any(_get(s["config"], f) != _get(config, f) for s in found))
            return Reference(times[0], times[len(times) // 2], len(times), dropped)
    return None


#: Fields of a run's configuration that change neither its training nor the numbers of its
#: evaluations during training: the seed, the budget, bookkeeping, and policy selection (which
#: picks the final policy only).
NOT_LEARNING = frozenset({
    ("seed",), ("total_steps",), ("eval_interval",), ("eval_episodes",), ("checkpoint_interval",),
    ("telemetry_decimate",), ("trace_decimate",), ("save_replay_buffer",), ("final_eval",),
    ("learn", "select_every"), ("learn", "select_episodes"), ("sac", "torch_threads"), ("sac", "device"),
})


def learning_signature(config: dict[str, Any]) -> tuple[Any, ...]:
    """Everything of a configuration dict (a summary's, or a task's) that decides what a run learns
    and what its curve shows: the fields outside :data:`NOT_LEARNING`, with fields a summary leaves
    out at their neutral value (:data:`~sacclf_core.config.NEUTRAL_LATE_FIELDS`) filled in, and the
    fields that act on nothing at the value they are keyed at
    (:func:`~sacclf_core.config.inert_fields_keyed`)."""
    from sacclf_core.config import NEUTRAL_LATE_FIELDS, inert_fields_keyed

    full = {k: dict(v) if isinstance(v, dict) else v for k, v in inert_fields_keyed(config).items()}
    for (section, name), neutral in NEUTRAL_LATE_FIELDS.items():
        if isinstance(full.get(section), dict):
            full[section].setdefault(name, neutral)
    fields = [((k, n), x) for k, v in full.items() if isinstance(v, dict) for n, x in v.items()]
    fields += [((k,), v) for k, v in full.items() if not isinstance(v, dict)]
    return tuple(sorted((path, json.dumps(x, sort_keys=True)) for path, x in fields if path not in NOT_LEARNING))


def curve_at(config: dict[str, Any], references: Sequence[dict[str, Any]], steps: Sequence[int]
             ) -> tuple[int, list[float]]:
    """Mean evaluation J at each of ``steps`` over the references that learn as ``config`` does
    (:func:`learning_signature`: the same configuration but for seed, budget, bookkeeping and policy
    selection), NaN where none evaluated there, and how many references that is."""
    want = learning_signature(config)
    found = [s for s in references if s.get("evals") and learning_signature(s["config"]) == want]
    out = []
    for step in steps:
        vals = [j for s in found for st, j in zip(s["evals"]["step"], s["evals"]["cost_J"], strict=True)
                if st is not None and int(st) == step and j is not None]
        out.append(sum(vals) / len(vals) if vals else math.nan)
    return len(found), out


def makespan(durations: Sequence[float], workers: int) -> float:
    """Wall time of ``durations`` run in this order, each on the first worker to be free."""
    free = [0.0] * workers
    for d in durations:
        i = min(range(workers), key=free.__getitem__)
        free[i] += d
    return max(free, default=0.0)


def estimate(tasks: Sequence[Any], references: Sequence[dict[str, Any]], workers: int) -> dict[str, Any]:
    """The estimated wall time of the training tasks ``tasks`` (unique, in run order) on ``workers``.

    Returns:
        ``{"rows": [...], "worker_s", "wall_s", "workers", "runs", "unmatched"}``; one row per
        (system, configuration, steps per run) with its planned runs, the reference per-step
        times and the worker-seconds.
    """
    train = sorted((t for t in tasks if t.kind == "train"), key=lambda t: t.order)
    rows: dict[tuple[str, str, int], dict[str, Any]] = {}
    durations = []
    unmatched = 0
    for t in train:
        steps = int(t.config["total_steps"])
        ref = match(t.config, references)
        key = (t.config["env"]["name"], run_class(t.config), steps)
        row = rows.setdefault(key, {"env": key[0], "config": key[1], "steps": steps, "runs": 0, "worker_s": 0.0,
                                    "refs": {}})
        row["runs"] += 1
        if ref is None:
            unmatched += 1
            durations.append(0.0)
            continue
        d = ref.ms_per_step * steps / 1000.0
        row["worker_s"] += d
        row["refs"][ref] = row["refs"].get(ref, 0) + 1
        durations.append(d)
    return {"rows": list(rows.values()), "worker_s": sum(durations), "wall_s": makespan(durations, workers),
            "workers": workers, "runs": len(train), "unmatched": unmatched}


def format_estimate(est: dict[str, Any]) -> list[str]:
    """Markdown lines: the estimate's table and its total."""
    lines = ["| system | configuration | steps per run | runs | ms per step, quietest reference (median; "
             "references) | worker-hours |", "|---|---|---|---|---|---|"]
    for r in est["rows"]:
        refs = "; ".join(f"{ref.ms_per_step:.1f} ({ref.median_ms_per_step:.1f}; {ref.runs} runs"
                         + (f", differing in {', '.join(ref.dropped)}" if ref.dropped else "") + f") x {n}"
                         for ref, n in r["refs"].items()) or "no reference"
        lines.append(f"| {r['env']} | {r['config']} | {r['steps']:,} | {r['runs']} | {refs} | "
                     f"{r['worker_s'] / 3600:.2f} |")
    h = est["wall_s"] / 3600
    lines += ["", f"Estimate: {est['runs']} training runs, {est['worker_s'] / 3600:.2f} worker-hours, "
                  f"**{h:.2f} h ({math.ceil(est['wall_s'] / 60)} min) on {est['workers']} quiet workers**"
                  + (f"; {est['unmatched']} run(s) without any reference are counted as 0 s" if est["unmatched"]
                     else "") + "."]
    return lines


__all__ = [
    "COST_FIELDS",
    "FLAT_RTOL",
    "UNCUT_STEPS",
    "Reference",
    "cost_signature",
    "estimate",
    "format_estimate",
    "makespan",
    "match",
    "read_references",
    "run_class",
    "with_budgets",
]
