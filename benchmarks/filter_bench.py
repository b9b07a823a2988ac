"""CLF-QP solvers side by side: latency, failures and distance from the exact solution.

All solvers get the same random instances of the filter's QP (see ``sacclf_core.safety.affine``)

    min_{u in box, eps >= 0}  w ||u - u_bar||^2 + K_eps eps   s.t.  a'u + b <= eps,   K_eps = 1e8,

with 3 inputs (satellite-like box [-0.5, 0.5]^3 scaled per axis) and 1 input (NCT-like
[-10, 10]), weight w = 1 + beta with beta = 0 ("beta off") or beta in [0.1, 20] ("beta on"), and
b chosen so that some box point satisfies the CLF inequality ("feasible") or none does
("infeasible"). The solvers:

* ``exact``: :func:`sacclf_core.safety.affine.solve_exact` (closed form);
* ``proxsuite posed``: :func:`sacclf_core.safety.affine.solve_proxsuite` (projection posed to converge);
* ``proxsuite@1e8``, ``osqp@1e8``, ``clarabel@1e8``: the QP above handed to the solver as it
  stands (variables [u, eps], linear penalty 1e8 on eps) through ``qpsolvers.solve_problem``, at
  tolerances 1e-8 (proxsuite eps_abs; OSQP eps_abs/eps_rel; Clarabel its defaults, which are
  1e-8) and otherwise the solvers' defaults. ProxQP at its default max_iter (10,000) can spend ~50 s
  on one instance, so that row covers only ``--slow-instances`` instances per case; a second row,
  ``proxsuite@1e8, max_iter 1000``, covers all of them.

A call fails when the solver raises, reports no solution or returns non-finite values. Latency is
wall time around the call (including qpsolvers' overhead), so every number is a side-by-side
measurement from one run on one machine; the ratios are what carries over to other machines.
The last tables time a whole ``CLFQPFilter.filter()`` call (input checks, Lie derivatives, QP,
result) on random states and proposals of the satellite and NCT, by the compiled kernel
(``sacclf_core/safety/kernel.py``, the default) and by the Python path (``compiled=False``) side by
side, calls interleaved; and ``CLFQPFilter.filter_batch`` on batches of 1,024 rows, in results
per second on one core.

Usage::

    python benchmarks/filter_bench.py                   # ~1-2 min on 2 cores
    python benchmarks/filter_bench.py --instances 25    # quicker
    sacclf bench filter
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "filter.md"
K_EPS = 1e8


@dataclass
class Instance:
    u_bar: np.ndarray
    a: np.ndarray
    b: float
    lo: np.ndarray
    hi: np.ndarray
    weight: float
    group: str


@dataclass
class Stats:
    name: str
    times: list[float] = field(default_factory=list)
    failures: int = 0
    calls: int = 0
    max_diff: float = 0.0
    off: int = 0  # solutions farther than 1e-6 from the exact one

    def median(self) -> float:
        return float(np.median(self.times)) if self.times else math.nan

    def p95(self) -> float:
        return float(np.percentile(self.times, 95)) if self.times else math.nan


def make_instances(rng: np.random.Generator, per_group: int) -> list[Instance]:
    out = []
    for m in (3, 1):
        for beta_on in (False, True):
            for feasible in (True, False):
                group = f"m={m}, beta {'on' if beta_on else 'off'}, {'feasible' if feasible else 'infeasible'}"
                for _ in range(per_group):
                    u_max = 0.5 if m == 3 else 10.0
                    hi = u_max * rng.uniform(0.5, 1.5, size=m)
                    lo = -u_max * rng.uniform(0.5, 1.5, size=m)
                    u_bar = rng.uniform(lo, hi)  # proposals and u_prev lie in the box
                    a = rng.normal(size=m) * 10.0 ** rng.uniform(-2, 2)
                    a_min = float(np.sum(np.minimum(a * lo, a * hi)))
                    scale = float(np.abs(a) @ np.maximum(hi, -lo))
                    margin = -(rng.uniform(0, 1) ** 2) * 2 * scale if feasible else rng.uniform(1e-3, 1.0) * scale
                    weight = 1.0 + (rng.uniform(0.1, 20.0) if beta_on else 0.0)
                    out.append(Instance(u_bar, a, -a_min + margin, lo, hi, weight, group))
    return out


def naive_solver(solver: str, **extra: float) -> Callable[[Instance], np.ndarray | None]:
    """The QP as it stands, variables [u, eps], penalty K_eps = 1e8 on eps."""
    import qpsolvers

    opts = {
        "proxqp": {"eps_abs": 1e-8, "eps_rel": 0.0},
        "osqp": {"eps_abs": 1e-8, "eps_rel": 1e-8},
        "clarabel": {},
    }[solver] | extra
    sparse = solver != "proxqp"

    def solve(inst: Instance) -> np.ndarray | None:
        m = inst.a.size
        P = np.zeros((m + 1, m + 1))
        P[:m, :m] = 2.0 * inst.weight * np.eye(m)
        q = np.concatenate([-2.0 * inst.weight * inst.u_bar, [K_EPS]])
        G = np.concatenate([inst.a, [-1.0]])[None, :]
        h = np.array([-inst.b])
        lb = np.concatenate([inst.lo, [0.0]])
        ub = np.concatenate([inst.hi, [np.inf]])
        if sparse:
            P, G = sp.csc_matrix(P), sp.csc_matrix(G)
        sol = qpsolvers.solve_problem(qpsolvers.Problem(P, q, G, h, None, None, lb, ub), solver=solver, **opts)
        if not sol.found or sol.x is None or not np.all(np.isfinite(sol.x)):
            return None
        return np.asarray(sol.x[:m])

    return solve


def bench_solvers(
    instances: list[Instance], exact_repeats: int, slow_instances: int
) -> tuple[dict[str, Stats], dict[str, dict[str, Stats]]]:
    from sacclf_core.errors import SolverError
    from sacclf_core.safety.affine import solve_exact, solve_proxsuite

    def exact(inst: Instance) -> np.ndarray:
        return solve_exact(inst.u_bar, inst.a, inst.b, inst.lo, inst.hi, weight=inst.weight, k_eps=K_EPS).u

    def posed(inst: Instance) -> np.ndarray | None:
        try:
            return solve_proxsuite(inst.u_bar, inst.a, inst.b, inst.lo, inst.hi, weight=inst.weight, k_eps=K_EPS).u
        except SolverError:
            return None

    # name -> (solve, timed calls per instance, instances per case or None for all). ProxQP at its
    # default max_iter = 10,000 spends up to ~50 s on some infeasible 3-input instances, so it runs on the
    # first ``slow_instances`` of each case; the max_iter = 1000 row runs on all of them.
    solvers: dict[str, tuple[Callable[[Instance], np.ndarray | None], int, int | None]] = {
        "exact": (exact, exact_repeats, None),
        "proxsuite posed": (posed, 3, None),
        "proxsuite@1e8": (naive_solver("proxqp"), 1, slow_instances),
        "proxsuite@1e8, max_iter 1000": (naive_solver("proxqp", max_iter=1000), 1, None),
        "osqp@1e8": (naive_solver("osqp"), 1, None),
        "clarabel@1e8": (naive_solver("clarabel"), 1, None),
    }
    reference = [exact(inst) for inst in instances]
    total = {name: Stats(name) for name in solvers}
    groups: dict[str, dict[str, Stats]] = {}
    clock = time.perf_counter
    # Interleave solvers instance by instance so that load changes on the machine hit all of them.
    seen: dict[str, int] = {}
    for inst, u_ref in zip(instances, reference, strict=True):
        per = groups.setdefault(inst.group, {name: Stats(name) for name in solvers})
        index = seen[inst.group] = seen.get(inst.group, -1) + 1
        for name, (fn, repeats, limit) in solvers.items():
            if limit is not None and index >= limit:
                continue
            for _ in range(repeats):
                t0 = clock()
                try:
                    u = fn(inst)
                except Exception:  # a failing third-party solver counts as a failure
                    u = None
                dt = clock() - t0
                for st in (total[name], per[name]):
                    st.times.append(dt)
                    st.calls += 1
                    if u is None:
                        st.failures += 1
                    else:
                        d = float(np.max(np.abs(u - u_ref)))
                        st.max_diff = max(st.max_diff, d)
                        st.off += d > 1e-6
    return total, groups


@dataclass
class FilterCase:
    """One system, condition and beta: the whole filter() call by both paths, and the batch."""

    name: str
    condition: str
    beta: float
    compiled: Stats
    python: Stats
    batch_times: list[float] = field(default_factory=list)
    batch: int = 1024

    def rate(self) -> float:
        """filter_batch results per second (median over the repeats)."""
        return self.batch / float(np.median(self.batch_times)) if self.batch_times else math.nan


def first_construction() -> float:
    """Seconds the first CLFQPFilter of this process takes to build (its kernel compiled or loaded)."""
    from sacclf_core import CLFQPFilter, design_clf, make_system

    sys_ = make_system("nct")
    clf = design_clf(sys_)
    t0 = time.perf_counter()
    CLFQPFilter(sys_, clf)
    return time.perf_counter() - t0


def bench_filter(name: str, condition: str, beta: float, calls: int, batch_repeats: int,
                 rng: np.random.Generator) -> FilterCase:
    """filter() by the kernel and by the Python path on the same random calls, interleaved; then
    filter_batch on ``batch_repeats`` batches of 1,024 rows (u_prev and k_eta random per row)."""
    from sacclf_core import CLFQPFilter, FilterParams, design_clf, make_system

    sys_ = make_system(name)
    clf = design_clf(sys_)
    params = FilterParams(eta0=0.1, condition=condition, beta=beta)
    fast, ref = CLFQPFilter(sys_, clf, params), CLFQPFilter(sys_, clf, params, compiled=False)
    xs = [sys_.sample_initial_state(rng) for _ in range(calls)]
    us = [rng.uniform(sys_.action_low, sys_.action_high) for _ in range(calls)]
    label = f"{name}, {condition}, beta {beta:g}"
    case = FilterCase(name, condition, beta, Stats(label + ", compiled"), Stats(label + ", python"))
    for x, u in zip(xs[:50], us[:50], strict=True):  # warm-up
        fast.filter(x, u)
        ref.filter(x, u)
    clock = time.perf_counter
    for x, u in zip(xs, us, strict=True):
        for flt, st in ((fast, case.compiled), (ref, case.python)):
            t0 = clock()
            flt.filter(x, u)
            st.times.append(clock() - t0)
            st.calls += 1
    N = case.batch
    X = np.array([sys_.sample_initial_state(rng) for _ in range(N)])
    U = rng.uniform(sys_.action_low, sys_.action_high, size=(N, sys_.m))
    U_prev = rng.uniform(sys_.action_low, sys_.action_high, size=(N, sys_.m))
    K = rng.uniform(-0.5, 1.0, size=N)
    fast.filter_batch(X, U, u_prev=U_prev, k_eta=K)
    for _ in range(batch_repeats):
        t0 = clock()
        fast.filter_batch(X, U, u_prev=U_prev, k_eta=K)
        case.batch_times.append(clock() - t0)
    return case


@dataclass
class ModelCase:
    """One system and condition: the filter with the nominal model, with the learned model fitted on
    the nominal plant (a correction of ~0: the model's arithmetic with the nominal model's QP work)
    and fitted on the biased plant (acting), on the same calls."""

    name: str
    condition: str
    stats: dict[str, Stats] = field(default_factory=dict)  # "<model>" and "<model> step" -> times
    batch: dict[str, list[float]] = field(default_factory=dict)
    rows: int = 1024


MODEL_ROWS = ("nominal", "learned, nominal plant", "learned, biased plant")


def trained_filter(name: str, params: Any, bias: str = "both", episodes: int = 3) -> Any:
    """A filter whose learned model has fitted ``episodes`` episodes of random proposals on the
    plant with ``bias`` (``"both"``: its correction and margin act)."""
    from sacclf_core import CLFQPFilter, design_clf, make_system
    from sacclf_core.envs import ControlEnv

    plant = make_system(name, bias=bias)
    flt = CLFQPFilter(plant, design_clf(plant), params)
    env = ControlEnv(plant, dt=0.05, horizon=plant.default_horizon)
    rng = np.random.default_rng(99)
    for ep in range(episodes):
        _, info = env.reset(seed=ep)
        flt.reset()
        x, done = info["x"], False
        while not done:
            res = flt.filter(x, rng.uniform(plant.action_low, plant.action_high))
            _, _, terminated, truncated, info = env.step(env.normalized_action(res.u))
            flt.observe(info["x"])
            x, done = info["x"], terminated or truncated
    return flt


def bench_model(name: str, condition: str, calls: int, batch_repeats: int, rng: np.random.Generator) -> ModelCase:
    """The compiled filter with each of :data:`MODEL_ROWS` on the same random states and proposals,
    interleaved: a filter() call, a filter() plus observe() step (the model's fit), and filter_batch
    of 1,024 rows. Times are this thread's CPU time."""
    from sacclf_core import CLFQPFilter, FilterParams

    params = FilterParams(eta0=0.1, condition=condition)
    acting = trained_filter(name, params)
    plant = acting.system
    flts = {"nominal": CLFQPFilter(plant, acting.clf, params.replace(model="nominal")),
            "learned, nominal plant": trained_filter(name, params, bias="none"), "learned, biased plant": acting}
    assert all(f.mismatch.active for k, f in flts.items() if k != "nominal")
    xs = [plant.sample_initial_state(rng) for _ in range(calls)]
    us = [rng.uniform(plant.action_low, plant.action_high) for _ in range(calls)]
    case = ModelCase(name, condition)
    for k in flts:
        case.stats[k], case.stats[k + " step"], case.batch[k] = Stats(k), Stats(k + " step"), []
    clock = time.thread_time  # this thread's CPU time: what the models cost, whatever else runs
    for x, u in zip(xs[:50], us[:50], strict=True):  # warm-up
        for flt in flts.values():
            flt.observe(flt.system.step(x, flt.filter(x, u).u, 0.05))
    for x, u in zip(xs, us, strict=True):
        for k, flt in flts.items():
            t0 = clock()
            res = flt.filter(x, u)
            t1 = clock()
            x_next = flt.system.step(x, res.u, 0.05)  # where its plant goes under the applied command (not timed)
            t2 = clock()
            flt.observe(x_next)
            t3 = clock()
            for key, t in ((k, t1 - t0), (k + " step", t1 - t0 + t3 - t2)):
                case.stats[key].times.append(t)
                case.stats[key].calls += 1
    X = np.array([plant.sample_initial_state(rng) for _ in range(case.rows)])
    U = rng.uniform(plant.action_low, plant.action_high, size=(case.rows, plant.m))
    for flt in flts.values():
        flt.filter_batch(X, U)
    for _ in range(batch_repeats):
        for k, flt in flts.items():
            t0 = clock()
            flt.filter_batch(X, U)
            case.batch[k].append(clock() - t0)
    return case


def model_table(cases: list[ModelCase]) -> list[str]:
    """The learned model's cost against the nominal model's: compiled filter(), filter() + observe(),
    filter_batch."""
    lines = ["", "## With the learned mismatch model: compiled, one at a time and batched", "",
             "The compiled filter with the nominal model (`filter.model=nominal`, what every call cost before "
             "the learned model), with the learned model fitted on 3 episodes of random proposals on the nominal "
             "plant (its correction and margin are ~0, so the calls do the nominal model's QP work plus all of "
             "the model's arithmetic: its overhead), and fitted on the plant with the `both` bias (the correction "
             "and margin act, and the calls also do the interventions they ask for). The same random states and "
             "proposals for all three, interleaved, eta0 0.1. *step*: filter() and then observe() with the next "
             "state (the learned model fits the transition there). Batched: filter_batch of 1,024 rows, per row. "
             "Medians of the calling thread's CPU time (`time.thread_time`), which the load of other processes "
             "does not inflate; the ratios are to the nominal model on the same calls.", "",
             "| system, condition | model | filter() [us] | ratio | filter() + observe() [us] | ratio | "
             "filter_batch [us per row] | ratio |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for c in cases:
        base = c.stats["nominal"].median(), c.stats["nominal step"].median(), float(np.median(c.batch["nominal"]))
        for k in MODEL_ROWS:
            one, step = c.stats[k].median(), c.stats[k + " step"].median()
            row = float(np.median(c.batch[k]))
            lines.append(f"| {c.name}, {c.condition} | {k} | {_us(one)} | {one / base[0]:.2f}x | {_us(step)} | "
                         f"{step / base[1]:.2f}x | {1e6 * row / c.rows:.2f} | {row / base[2]:.2f}x |")
    return lines


def _us(t: float) -> str:
    if math.isnan(t):
        return "-"
    us = t * 1e6
    return f"{us:.1f}" if us < 1000 else f"{us:,.0f}"


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import clarabel
    import osqp
    import proxsuite
    import qpsolvers

    versions = (f"numpy {np.__version__}, qpsolvers {qpsolvers.__version__}, proxsuite {proxsuite.__version__}, "
                f"osqp {getattr(osqp, '__version__', '?')}, clarabel {getattr(clarabel, '__version__', '?')}")
    return (f"{cpu}, {os.cpu_count()} logical cores, {platform.system()} {platform.release()}; "
            f"Python {platform.python_version()}; {versions}")


def filter_tables(filt: list[FilterCase], first: float) -> list[str]:
    """The whole-call table (compiled and Python side by side) and the batched table."""
    lines = ["", "## A whole `CLFQPFilter.filter()` call (eta0 = 0.1, exact backend): compiled and Python", "",
             "Random states (`sample_initial_state`) and uniform proposals, the same calls to both paths, "
             "interleaved. *compiled*: the default, the step in `sacclf_core/safety/kernel.py`; *python*: "
             "`CLFQPFilter(..., compiled=False)`, the reference (and the path of user systems). *continuous* is "
             "the paper's QP (Vdot <= -eta V); *sampled* (the `FilterParams` default) linearises the RK4 step and "
             "solves a quadratic constraint, 1-3 times a step. beta 1: the smoothing towards u_prev is on "
             "(u_prev = the last call's command).", "",
             "| system, condition, beta | calls | compiled median [us] | compiled p95 [us] | python median [us] | "
             "python p95 [us] | python / compiled |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for c in filt:
        lines.append(f"| {c.name}, {c.condition}, {c.beta:g} | {c.compiled.calls} | {_us(c.compiled.median())} | "
                     f"{_us(c.compiled.p95())} | {_us(c.python.median())} | {_us(c.python.p95())} | "
                     f"{c.python.median() / c.compiled.median():.1f}x |")
    lines += ["", f"The first `CLFQPFilter` of this process took {first:.2f} s to build: its kernel loaded from "
              "numba's on-disk cache (a machine without the cache compiles it there once, see README).", "",
              "## `CLFQPFilter.filter_batch`: 1,024 rows a call, one core", "",
              "Random states, proposals, u_prev and k_eta per row; median over the repeats. *one at a time*: "
              "1 / the median compiled `filter()` call above.", "",
              "| system, condition, beta | results / s | us per row | one at a time [results / s] |",
              "| --- | ---: | ---: | ---: |"]
    for c in filt:
        lines.append(f"| {c.name}, {c.condition}, {c.beta:g} | {c.rate():,.0f} | {1e6 / c.rate():.2f} | "
                     f"{1.0 / c.compiled.median():,.0f} |")
    return lines


def report(total: dict[str, Stats], groups: dict[str, dict[str, Stats]], filt: list[FilterCase], first: float,
           args: argparse.Namespace, n_instances: int, wall: float, load: str) -> str:
    exact_med = total["exact"].median()
    lines = [
        "# CLF-QP filter benchmark",
        "",
        f"Command: `sacclf bench filter --instances {args.instances} --exact-repeats {args.exact_repeats} "
        f"--slow-instances {args.slow_instances} "
        f"--filter-calls {args.filter_calls} --batch-repeats {args.batch_repeats} --seed {args.seed}` "
        "(equivalently `python benchmarks/filter_bench.py`); "
        f"{n_instances} instances, {wall:.0f} s wall.",
        "",
        f"Machine: {machine()}. Load average when the run started: {load}. The ratios, measured "
        "side by side with the solvers interleaved instance by instance, are what carries over.",
        "",
        "K_eps = 1e8 throughout. *@1e8* = the QP handed to the solver as it stands (variables [u, eps], linear "
        "penalty 1e8 on eps) through `qpsolvers.solve_problem`; *proxsuite posed* = `solve_proxsuite`, the "
        "projection posed so that it converges. Failure = the solver raised, found no solution or returned "
        "non-finite values. Max diff = largest |u - u_exact| (inf-norm) over the instances it solved.",
        "",
        "## All instances",
        "",
        "| solver | calls | median [us] | p95 [us] | median / exact | failures | off by > 1e-6 | max diff |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for st in total.values():
        solved = st.calls - st.failures
        if st.calls == 0:
            lines.append(f"| {st.name} | 0 | - | - | - | not run | - | - |")
            continue
        lines.append(
            f"| {st.name} | {st.calls} | {_us(st.median())} | {_us(st.p95())} | {st.median() / exact_med:,.0f}x | "
            f"{st.failures} ({100 * st.failures / st.calls:.1f} %) | {st.off} of {solved} | {st.max_diff:.2g} |"
        )
    lines += ["", "## By case (median [us], failures, max diff)", ""]
    names = list(total)
    lines.append("| case | " + " | ".join(names) + " |")
    lines.append("| --- |" + " ---: |" * len(names))
    for group, per in groups.items():
        cells = [f"{_us(per[n].median())}; {per[n].failures} fail; {per[n].max_diff:.1g}" if per[n].calls else "-"
                 for n in names]
        lines.append(f"| {group} | " + " | ".join(cells) + " |")
    lines += filter_tables(filt, first)
    sat3 = {g: per for g, per in groups.items() if g.startswith("m=3")}
    ex3 = float(np.median([t for per in sat3.values() for t in per["exact"].times]))
    fail3 = sum(per["exact"].failures for per in sat3.values())

    def vs(name: str) -> str:
        times = [t for per in sat3.values() for t in per[name].times]
        fails = sum(per[name].failures for per in sat3.values())
        if not times:
            return f"{name}: not run"
        return (f"{float(np.median(times)) / ex3:,.0f}x faster than {name} (which failed on {fails} of "
                f"{len(times)} 3-input instances)")
    def med(name: str, condition: str, beta: float | None = None) -> str:
        cs = [c for c in filt if c.name == name and c.condition == condition and (beta is None or c.beta == beta)]
        return ", ".join(f"{_us(c.compiled.median())} us (beta {c.beta:g})" for c in cs)

    def rate(condition: str) -> str:
        return ", ".join(f"{c.name} {c.rate():,.0f}/s (beta {c.beta:g})" for c in filt if c.condition == condition)

    lines += [
        "",
        "## Against the targets",
        "",
        f"- exact solve median (3 torques): {_us(ex3)} us (target <= 20 us);",
        f"- whole compiled filter() median, sampled condition: satellite {med('satellite', 'sampled')}; NCT "
        f"{med('nct', 'sampled')} (target <= 30 us);",
        f"- whole compiled filter() median, continuous condition: satellite {med('satellite', 'continuous')}; NCT "
        f"{med('nct', 'continuous')} (target <= 15 us);",
        f"- filter_batch at 1,024 rows, continuous: {rate('continuous')} (target >= 1,000,000/s); sampled: "
        f"{rate('sampled')} (target >= 200,000/s);",
        f"- exact: {vs('proxsuite@1e8')}, {vs('proxsuite@1e8, max_iter 1000')} (target >= 1000x); "
        f"exact failures: {fail3}.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    # OSQP warns on every inaccurate exit; the table counts those (qpsolvers' "found" decides).
    warnings.filterwarnings("ignore", message="OSQP exited with status")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", type=int, default=50, help="instances per case; 8 cases (default 50)")
    ap.add_argument("--exact-repeats", type=int, default=20, help="timed calls of the exact solver per instance")
    ap.add_argument("--slow-instances", type=int, default=3,
                    help="instances per case for ProxQP at its default max_iter (default 3; up to ~50 s a call; "
                         "0 skips that row)")
    ap.add_argument("--filter-calls", type=int, default=3000,
                    help="timed filter() calls per system, condition and beta and path (sampled: a tenth)")
    ap.add_argument("--batch-repeats", type=int, default=30, help="timed filter_batch calls of 1,024 rows per case")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"markdown report (default {DEFAULT_OUT})")
    args = ap.parse_args(argv)
    if (args.instances < 1 or args.exact_repeats < 1 or args.filter_calls < 1 or args.slow_instances < 0
            or args.batch_repeats < 1):
        ap.error("--instances, --exact-repeats, --filter-calls and --batch-repeats must be >= 1, --slow-instances >= 0")
    rng = np.random.default_rng(args.seed)
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    t0 = time.perf_counter()
    first = first_construction()
    instances = make_instances(rng, args.instances)
    total, groups = bench_solvers(instances, args.exact_repeats, min(args.slow_instances, args.instances))
    calls = {"continuous": args.filter_calls, "sampled": max(1, args.filter_calls // 10)}  # python sampled: slow
    filt = [bench_filter(name, cond, beta, calls[cond], args.batch_repeats, rng)
            for name in ("satellite", "nct") for cond in calls for beta in (0.0, 1.0)]
    models = [bench_model(name, cond, args.filter_calls, args.batch_repeats, rng)
              for name in ("satellite", "nct") for cond in ("sampled", "continuous")]
    text = report(total, groups, filt, first, args, len(instances), time.perf_counter() - t0, load)
    text = text.replace("\n## Against the targets", "\n".join(model_table(models)) + "\n\n## Against the targets", 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    print(f"written to {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
