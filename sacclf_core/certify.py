r"""The certified region: the largest sublevel set {V(e) <= c*} on which some command in the actuator
box meets the filter's CLF condition at eta0 without slack, and what it says about the start states.

:func:`certify` bounds the condition on polar cells around x_d by branch and bound
(:mod:`sacclf_core.region`), beside a sampled estimate, and reports the share of the start states
inside, the worst start and the largest eta0 that holds every start; :func:`certify_config` for a
run's configuration (``sacclf check``). More: docs/safety-filter.md#the-certified-region.

Example:
    >>> from sacclf_core import make_system, design_clf, FilterParams
    >>> from sacclf_core.certify import certify
    >>> nct = make_system("nct")
    >>> certify(nct, design_clf(nct), FilterParams(eta0=0.1), starts=50, resolution=1 / 32).share_inside
    1.0
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from sacclf_core.clf import QuadraticCLF
from sacclf_core.config import CONDITIONS, FilterParams
from sacclf_core.errors import ConfigError
from sacclf_core.region import KAPPA, BranchAndBound, Cell, Polar, ScaledCondition
from sacclf_core.systems.base import ControlAffineSystem
from sacclf_core.validation import check_choice, check_int, check_real

#: what :attr:`Certificate.method` says
METHOD = ("branch and bound on polar cells of {{V <= c}}: on each cell a command policy held over the cell "
          "(LQR feedback, trim, saturated feedback or the centre's best command) is bounded by the "
          "quadratic interpolant of the condition at 1 + 2k + k(k-1)/2 points of the cell, with an "
          "allowance of {kappa:g} x its curvature terms; cells are halved until bounded or at the resolution")
#: the search's outer level, as a multiple of the largest V of the start states
LIMIT_FACTOR = 10.0
#: at most this many states of each kind of disagreement are listed
MAX_LISTED = 5
#: the seed of the first start state: the shared start states of the evaluations, ``sacclf evaluate``,
#: ``simulate`` and the studies (``sacclf_core.training.evaluate.SHARED_EVAL_SEED``)
START_SEED = 7_000_000
#: at most this many branch and bounds in the search for the eta0 that holds every start
MAX_BISECTIONS = 8


@dataclass(frozen=True)
class StartReport:
    """A start state against the region.

    Attributes:
        x: the state.
        V: V(e(x)).
        inside: V <= c*.
        margin: the condition's value at the best command found there, in V/s (<= 0: met).
    """

    x: tuple[float, ...]
    V: float
    inside: bool
    margin: float


@dataclass(frozen=True)
class Certificate:
    """What :func:`certify` found for one condition at one eta0.

    Attributes:
        system: the system's name.
        condition: ``"sampled"`` or ``"continuous"``.
        eta0: the decay rate certified, 1/s.
        dt: the sampled condition's step, s.
        c_star: the certified level: every state with V(e) <= c_star has a command in the box
            that meets the condition at eta0 (under the method's guarantee, docs/safety-filter.md).
        c_limit: the search's outer level; ``c_star == c_limit`` means the region reaches it.
        stopped_by: what ended the search: ``"limit"`` (c_limit reached), ``"resolution"`` (a
            cell at the resolution could not be bounded), ``"infeasible"`` (a state no command
            made feasible caps the level), ``"max_cells"`` (the budget).
        c_estimate: the sampled estimate: the least V of a sampled state where no command tried
            meets the condition (c_limit when none was found).
        method: the method, in words.
        resolution: ``finest``, the finest cell width allowed (relative: rho over the search
            radius ``radius`` = sqrt(c_limit), a face coordinate over 2), the allowance ``kappa``,
            ``cells`` bounded and the model ``evaluations``, ``max_cells``, the estimate's ``samples``.
        time_s: the certificate's run time (wall clock), cpu_s: its CPU time in this process;
            estimate_time_s, eta_time_s: the estimate's and the eta0 search's (wall clock).
        starts: how many start states were drawn (:func:`start_states`: episode i's start under
            ``reset(seed=seed + i)``, by default the shared start states of the evaluations).
        share_inside: the share of them with V <= c_star.
        c_infeasible: the least V of a state found (by the estimate or the search) where no command
            tried meets the condition (inf when none was found): no sublevel set beyond it is feasible.
        share_beyond: the share of the start states with V > c_infeasible: outside the region
            whatever the search's budget (their sublevel set holds that state).
        worst_start: the start of the largest V.
        eta0_all_starts: the largest eta0 (certified) at which the region holds every start's
            sublevel set, None when no eta0 > 0 does; eta0_all_starts_estimate: its sampled estimate.
        disagreements: states where the estimate and the certificate disagree: ``"uncertified"``
            (below the estimate, not certified: where the search stopped), ``"missed by the
            estimate"`` (infeasible states the search found below the estimate), ``"contradiction"``
            (a sampled state inside c_star that no command tried made feasible; expected never).
    """

    system: str
    condition: str
    eta0: float
    dt: float
    c_star: float
    c_limit: float
    stopped_by: str
    c_estimate: float
    method: str
    resolution: dict[str, Any]
    time_s: float
    cpu_s: float
    estimate_time_s: float
    eta_time_s: float
    starts: int
    share_inside: float
    c_infeasible: float
    share_beyond: float
    worst_start: StartReport
    eta0_all_starts: float | None
    eta0_all_starts_estimate: float | None
    disagreements: list[dict[str, Any]] = field(default_factory=list)

    @property
    def all_inside(self) -> bool:
        """Whether every start state lies in the region."""
        return self.share_inside >= 1.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready; the certified level under ``c_star``."""
        return _finite(asdict(self))

    def advice(self) -> list[str]:
        """What to change when starts lie outside the region (empty when none do)."""
        if self.all_inside:
            return []
        out = []
        if self.stopped_by == "max_cells" and self.share_beyond < 1.0 - self.share_inside:
            out.append(f"the search stopped at its budget of {self.resolution['max_cells']:,} cells: a larger "
                       f"--max-cells may certify more of the {1.0 - self.share_inside - self.share_beyond:.0%} of "
                       f"the starts not known to be outside")
        if self.eta0_all_starts is not None and self.eta0_all_starts < self.eta0:
            out.append(f"lower the decay rate: at eta0 <= {self.eta0_all_starts:.3g} 1/s the region holds every start "
                       f"(--set filter.eta0={_floor(self.eta0_all_starts)})")
        elif self.eta0_all_starts is None and self.eta0_all_starts_estimate is not None and \
                self.stopped_by == "max_cells":
            out.append(f"no eta0 was certified to hold every start within the budget; the estimate says eta0 <= "
                       f"{self.eta0_all_starts_estimate:.3g} 1/s may: raise --max-cells to certify it")
        elif self.eta0_all_starts is None:
            out.append("no eta0 > 0 makes the region hold every start: the box cannot make V decrease at the worst "
                       "start")
        out.append("or shrink the start region (sample_initial_state), widen the actuator box, or redesign the CLF "
                   "(clf.q_scale, clf.r_scale or the system's lqr_Q, lqr_R): weights whose decrease needs commands "
                   "beyond the box at the start states leave them outside")
        return out

    def lines(self) -> list[str]:
        """The certificate as a person reads it."""
        worst = self.worst_start
        level = f"{self.c_star:.4g}" + (" (the search limit; the region may be larger)"
                                         if self.stopped_by == "limit" else "")
        res = self.resolution
        eta = "none > 0" if self.eta0_all_starts is None else f"{self.eta0_all_starts:.3g} 1/s"
        eta_est = "none > 0" if self.eta0_all_starts_estimate is None else f"{self.eta0_all_starts_estimate:.3g}"
        out = [
            f"{self.system}, {self.condition} condition at eta0 = {self.eta0:g} 1/s (dt {self.dt:g} s)",
            f"  certified region      V(e) <= c* = {level}",
            f"    method              {self.method}",
            f"    resolution          cells down to {res['finest']:.3g} of the radius {res['radius']:.4g} and of a "
            f"face's width; {res['cells']:,} cells; stopped by {self.stopped_by}; {self.time_s:.2f} s "
            f"({self.cpu_s:.2f} s CPU)",
            f"  sampled estimate      V(e) <= {self.c_estimate:.4g} ({res['samples']:,} states, "
            f"{self.estimate_time_s:.2f} s)",
            f"  start states inside   {self.share_inside:.1%} of {self.starts:,}",
            f"  start states beyond   {self.share_beyond:.1%} have V above {self.c_infeasible:.4g}, a state where no "
            f"command tried meets the condition: outside whatever the budget",
            f"  worst start           x0 = {[round(v, 4) for v in worst.x]}, V = {worst.V:.4g} "
            f"({'inside' if worst.inside else 'outside'}; condition there {worst.margin:.3g} V/s)",
            f"  eta0 for every start  {eta} certified (estimate {eta_est}; {self.eta_time_s:.2f} s)",
        ]
        for d in self.disagreements:
            out.append(f"  disagreement          {d['kind']}: x = {[round(v, 4) for v in d['x']]}, V = {d['V']:.4g}, "
                       f"condition {d['margin']:.3g} V/s")
        return out


def _finite(v: Any) -> Any:
    """``v`` with non-finite floats as None and tuples as lists (strict JSON)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    return v


def _floor(v: float) -> str:
    """``v`` rounded down to 3 significant digits (a setting that stays within the bound)."""
    if v <= 0.0:
        return "0"
    scale = 10.0 ** (math.floor(math.log10(v)) - 2)
    return f"{math.floor(v / scale) * scale:.3g}"


def start_states(system: ControlAffineSystem, starts: int, seed: int = START_SEED) -> np.ndarray:
    """The system's start states of seeds ``seed``, ``seed + 1``, ...: the first draw of
    ``sample_initial_state`` from ``numpy.random.default_rng(seed + i)`` (an episode's start
    under ``env.reset(seed=seed + i)``), (starts, n)."""
    return np.array([system.sample_initial_state(np.random.default_rng(seed + i)) for i in range(starts)])


def certify(
    system: ControlAffineSystem,
    clf: QuadraticCLF,
    params: FilterParams | None = None,
    *,
    condition: str | None = None,
    dt: float | None = None,
    starts: int = 1000,
    c_limit: float | None = None,
    resolution: float = 1 / 256,
    max_cells: int = 20_000,
    samples: int = 2000,
    eta_tolerance: float = 0.01,
    eta_search: bool = True,
    seed: int = START_SEED,
) -> Certificate:
    """The certified region of ``system`` under ``clf`` at ``params.eta0``.

    Args:
        system: the nominal model (its box, trim input and input limits are the commands).
        clf: the CLF, V(e) = e'Pe.
        params: the filter's parameters: eta0, and the condition unless ``condition`` is given
            (default :class:`FilterParams`). The nominal model is certified: the learned model's
            margin and ``mismatch_bound`` tighten the condition beyond it.
        condition: ``"sampled"`` or ``"continuous"``; default ``params.condition``.
        dt: the sampled condition's step in s; default the system's.
        starts: start states drawn to measure the share inside. [1, 1e6].
        c_limit: the search's outer level of V; default ``LIMIT_FACTOR`` times the largest V of
            the start states.
        resolution: the finest cell width, relative (rho over the search radius, a face coordinate
            over 2). [1e-6, 0.5].
        max_cells: the budget of cells per search. [1, 1e8].
        samples: states of the sampled estimate. [0, 1e8].
        eta_tolerance: the eta0 search stops when its certified and estimated values are this
            close, 1/s. (0, 100].
        eta_search: search for the eta0 that holds every start (False: the sampled estimate alone).
        seed: the first start state's seed (default the shared ones'), also the estimate's.

    Raises:
        ConfigError: a system, CLF or parameter that cannot be certified (the message says which).
    """
    params, condition, dt = _checked(system, clf, params, condition, dt)
    starts, resolution, max_cells, samples, eta_tolerance = _options(starts, resolution, max_cells, samples,
                                                                     eta_tolerance)
    X0, V0, c_limit = _starts(system, clf, starts, seed, c_limit)
    cond = ScaledCondition(system, clf, dt, condition, params.eta0)
    rho_max = math.sqrt(c_limit)

    t0 = time.perf_counter()
    estimate = _estimate(cond, Polar(system, clf.P, rho_max), samples, seed)
    estimate_time = time.perf_counter() - t0

    t0, c0 = time.perf_counter(), time.process_time()
    level = BranchAndBound(cond, Polar(system, clf.P, rho_max), tau=cond.tau, resolution=resolution,
                           max_cells=max_cells)
    rho_star = level.level(rho_max)
    cert_time, cert_cpu = time.perf_counter() - t0, time.process_time() - c0
    c_star = min(rho_star**2, c_limit)

    t0 = time.perf_counter()
    v_max = float(np.max(V0))
    eta_cert, eta_est = _eta_all_starts(cond, Polar(system, clf.P, math.sqrt(v_max)), estimate, v_max,
                                        c_star >= v_max, resolution, max_cells, eta_tolerance if eta_search else None)
    eta_time = time.perf_counter() - t0

    search = level.search
    found = [p[1] for p in estimate.points if p[2] > cond.tau]
    found += [c.centre.V for c in search.infeasible if c.centre is not None]
    c_infeasible = float(min(found)) if found else math.inf
    res = {"finest": resolution, "radius": rho_max, "kappa": KAPPA, "cells": search.cells,
           "evaluations": search.evaluations, "max_cells": max_cells, "samples": estimate.count}
    return Certificate(
        system=system.name, condition=condition, eta0=float(params.eta0), dt=dt, c_star=c_star, c_limit=c_limit,
        stopped_by=search.reason, c_estimate=estimate.level, method=METHOD.format(kappa=KAPPA - 1.0), resolution=res,
        time_s=cert_time, cpu_s=cert_cpu, estimate_time_s=estimate_time, eta_time_s=eta_time, starts=starts,
        share_inside=float(np.mean(c_star >= V0)), c_infeasible=c_infeasible,
        share_beyond=float(np.mean(c_infeasible < V0)), worst_start=_worst(cond, X0, V0, c_star),
        eta0_all_starts=eta_cert, eta0_all_starts_estimate=eta_est,
        disagreements=_disagreements(cond, search.stopped, search.infeasible, estimate, c_star),
    )


def _options(starts: int, resolution: float, max_cells: int, samples: int,
             eta_tolerance: float) -> tuple[int, float, int, int, float]:
    """The search options of :func:`certify`, checked against their ranges."""
    return (check_int("starts", starts, low=1, high=1_000_000),
            check_real("resolution", resolution, low=1e-6, high=0.5),
            check_int("max_cells", max_cells, low=1, high=100_000_000),
            check_int("samples", samples, low=0, high=100_000_000),
            check_real("eta_tolerance", eta_tolerance, low=0.0, high=100.0, low_open=True))


def _starts(system: ControlAffineSystem, clf: QuadraticCLF, starts: int, seed: int,
            c_limit: float | None) -> tuple[np.ndarray, np.ndarray, float]:
    """The start states, their V and the search's outer level (default ``LIMIT_FACTOR`` x their largest V)."""
    X0 = start_states(system, starts, seed)
    V0 = np.array([clf.V(system.error(x)) for x in X0])
    if not np.all(np.isfinite(V0)):
        raise ConfigError(f"system {system.name!r}: V is not finite at a start state")
    if c_limit is None:
        c_limit = LIMIT_FACTOR * float(np.max(V0)) if float(np.max(V0)) > 0.0 else 1.0
    return X0, V0, check_real("c_limit", c_limit, low=0.0, low_open=True)


def _checked(system: Any, clf: Any, params: Any, condition: str | None,
             dt: float | None) -> tuple[FilterParams, str, float]:
    """The arguments of :func:`certify` checked: (params, condition, dt)."""
    if not isinstance(system, ControlAffineSystem):
        raise ConfigError(f"system must be a ControlAffineSystem (a System subclass), got {type(system).__name__}")
    if not isinstance(clf, QuadraticCLF):
        raise ConfigError(f"clf must be a QuadraticCLF (design_clf), got {type(clf).__name__}")
    P = np.asarray(clf.P, dtype=np.float64)
    if P.shape != (system.k, system.k):
        raise ConfigError(f"clf.P must have shape ({system.k}, {system.k}) for {system.name}, got {P.shape}")
    if not (np.all(np.isfinite(P)) and np.allclose(P, P.T) and np.linalg.eigvalsh(P).min() > 0.0):
        raise ConfigError("clf.P must be finite, symmetric and positive definite")
    if params is None:
        params = FilterParams()
    if not isinstance(params, FilterParams):
        raise ConfigError(f"params must be a FilterParams, got {type(params).__name__}")
    condition = check_choice("condition", params.condition if condition is None else condition, CONDITIONS)
    dt = check_real("dt", system.default_dt if dt is None else dt, low=0.0, high=1.0, low_open=True)
    return params, condition, dt


@dataclass
class _Estimate:
    """The sampled estimate: states drawn in the ball, the best command's phi at each."""

    count: int = 0
    level: float = math.inf
    points: list[tuple[np.ndarray, float, float, float]] = field(default_factory=list)  # x, V, phi, margin


def _estimate(cond: ScaledCondition, polar: Polar, samples: int, seed: int) -> _Estimate:
    """``samples`` states in {V <= rho_max^2}: uniform directions in whitened coordinates, the
    radius uniform for half of them and uniform in volume for the other half."""
    rng = np.random.default_rng(seed)
    k, out = polar.k, _Estimate(level=polar.rho_max**2)
    for i in range(samples):
        d = rng.normal(size=k)
        u = rng.uniform()
        rho = polar.rho_max * (u if i % 2 == 0 else u ** (1.0 / k))
        try:
            x = np.asarray(polar.system.state_from_error(polar.T @ (rho * d / np.linalg.norm(d))), dtype=np.float64)
            pt = cond.at(x)
            _, phi = cond.best(pt)
        except (ConfigError, ValueError, ArithmeticError):
            continue
        if not math.isfinite(phi):
            continue
        out.count += 1
        out.points.append((x, pt.V, phi, cond.margin(pt, phi)))
        if phi > cond.tau:
            out.level = min(out.level, pt.V)
    return out


def _eta_all_starts(cond: ScaledCondition, polar: Polar, estimate: _Estimate, v_max: float, holds: bool,
                    resolution: float, max_cells: int, tol: float | None) -> tuple[float | None, float | None]:
    """(certified, estimated) largest eta0 at which every state with V <= v_max meets the condition.

    The estimate is the least eta0 a sampled state of V <= v_max allows with the best command found
    there. The certified value is found by bisection between a certified eta0 (the configured one
    when ``holds``: its region reaches v_max) and the estimate (or the configured eta0), each trial a
    branch and bound of {V <= v_max} at that eta0; it stops when the interval is ``tol`` wide. With
    ``tol`` None there is no search: (the configured eta0 when ``holds`` else None, the estimate).
    """
    rho = polar.rho_max
    if not rho > 0.0:
        return None, None
    etas = [cond.eta_of(phi) for _, V, phi, _ in estimate.points if v_max >= V]
    est = min(etas) if etas else math.inf
    lo, hi = (cond.eta0, est) if holds else (0.0, min(cond.eta0, est))
    for _ in range(MAX_BISECTIONS if tol is not None else 0):
        if not (hi - lo > tol and math.isfinite(hi)):  # type: ignore[operator]
            break
        mid = 0.5 * (lo + hi)
        bb = BranchAndBound(cond, polar, tau=cond.threshold(mid), resolution=resolution, max_cells=max_cells)
        if bb.level(rho) >= rho:
            lo = mid
        else:
            hi = mid
    return (lo if lo > 0.0 else None), (est if est > 0.0 and math.isfinite(est) else None)


def _worst(cond: ScaledCondition, X0: np.ndarray, V0: np.ndarray, c_star: float) -> StartReport:
    """The start of the largest V, with the condition at the best command found there."""
    i = int(np.argmax(V0))
    pt = cond.at(X0[i])
    _, phi = cond.best(pt) if pt.V > 0.0 else (None, -math.inf)
    margin = cond.margin(pt, phi) if pt.V > 0.0 else 0.0
    return StartReport(tuple(float(v) for v in X0[i]), float(V0[i]), bool(V0[i] <= c_star), float(margin))


def _disagreements(cond: ScaledCondition, stopped: list[Cell], infeasible: list[Cell], estimate: _Estimate,
                   c_star: float) -> list[dict[str, Any]]:
    """The states where the estimate and the certificate disagree (see :attr:`Certificate.disagreements`)."""
    out: list[dict[str, Any]] = []

    def add(kind: str, x: np.ndarray, V: float, margin: float) -> None:
        out.append({"kind": kind, "x": [float(v) for v in x], "V": float(V), "margin": float(margin)})

    for cell in stopped[:MAX_LISTED]:
        pt = cell.centre
        if pt is not None and estimate.level >= pt.V and cell.phi_centre <= cond.tau:
            add("uncertified", pt.x, pt.V, cond.margin(pt, cell.phi_centre))
    for cell in sorted(infeasible, key=lambda c: c.centre.V if c.centre else math.inf)[:MAX_LISTED]:
        pt = cell.centre
        if pt is not None and estimate.level > pt.V:
            add("missed by the estimate", pt.x, pt.V, cond.margin(pt, cell.phi_centre))
    inside = [p for p in estimate.points if p[1] <= c_star and p[2] > cond.tau]
    for x, V, _, margin in inside[:MAX_LISTED]:
        add("contradiction", x, V, margin)
    return out


def certify_config(config: Any, *, conditions: tuple[str, ...] | None = None, **options: Any) -> dict[str, Certificate]:
    """The certificates of a run's configuration (a :class:`~sacclf_core.config.RunConfig`): its
    system (nominal model), CLF design, filter parameters and step, for each of ``conditions``
    (default the configured one), keyed by condition. ``options`` go to :func:`certify`."""
    from sacclf_core.clf import design_clf
    from sacclf_core.systems import make_system

    system = make_system(config.env.name, bias=config.env.bias)
    clf = design_clf(system, config.clf.method, Q=config.clf.q_scale, R=config.clf.r_scale)
    names = (config.filter.condition,) if conditions is None else conditions
    return {c: certify(system, clf, config.filter, condition=c, dt=config.env.dt, **options) for c in names}


__all__ = ["LIMIT_FACTOR", "METHOD", "START_SEED", "Certificate", "StartReport", "certify", "certify_config",
           "start_states"]
