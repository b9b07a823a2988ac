r"""The engine of the certified region (:mod:`sacclf_core.certify`): the CLF condition divided by V
on cells of polar coordinates around x_d, bounded on each cell and refined by branch and bound.

In whitened coordinates :math:`z = L^\top e` (:math:`P = L L^\top`, so :math:`V = |z|^2`) a
point is :math:`z = \rho\, y / |y|` with :math:`y` on a face of the cube :math:`[-1, 1]^k`; a cell
is a face and a box of :math:`(\rho, t)`, t the face's k - 1 free coordinates. On a cell the
scaled condition :math:`\phi` of one command policy (the witness, the same for the whole cell)
is bounded above by its quadratic interpolant through 1 + 2k + k(k-1)/2 points of the cell, with
the curvature terms doubled. The maths and the guarantee: docs/safety-filter.md (the certified region).
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sacclf_core.errors import SacClfError
from sacclf_core.region_condition import Point, Points, ScaledCondition
from sacclf_core.systems.base import ControlAffineSystem

#: the factor on the interpolant's curvature terms in a cell's bound
KAPPA = 2.0
#: feedback gains (multiples of the CLF's LQR gain K) tried as a cell's witness, u = u_eq - s K e
FEEDBACK_GAINS = (1.0, 3.0)
#: sharpness of the saturated witnesses u_j = u_eq_j - r_j tanh(sigma L_gV_j / (n_j sqrt(V)))
SATURATED_SHARPNESS = (4.0, 16.0, 64.0)
#: a cell's points closer to x_d than this fraction of the search radius are taken at it (phi is a
#: ratio of two quantities that vanish at x_d)
RHO_EPS = 1e-6


@dataclass(order=True)
class Cell:
    """A box of polar coordinates (rho, t) on one face of the cube, with what its bound found.

    Attributes:
        key: the branch and bound's priority (smallest first).
        face: index into :attr:`Polar.faces`.
        lo, hi: (k,) the box; coordinate 0 is rho, the others t in [-1, 1].
        ub: the bound of phi over the cell at its witness (inf: not bounded).
        phi_centre: phi at the centre with the best command there (NaN: not computed).
        contrib: (k,) each coordinate's share of the bound above phi at the centre.
        witness: ``"feedback x<s>"``, ``"constant"`` or ``""`` (none bounded the cell).
    """

    key: tuple[float, ...]
    face: int = field(compare=False)
    lo: np.ndarray = field(compare=False)
    hi: np.ndarray = field(compare=False)
    ub: float = field(default=math.inf, compare=False)
    phi_centre: float = field(default=math.nan, compare=False)
    contrib: np.ndarray | None = field(default=None, compare=False)
    witness: str = field(default="", compare=False)
    centre: Point | None = field(default=None, compare=False)
    best_u: np.ndarray | None = field(default=None, compare=False)


class Polar:
    """Polar coordinates of the whitened error: faces, points and the points a cell's bound uses."""

    def __init__(self, system: ControlAffineSystem, P: np.ndarray, rho_max: float) -> None:
        self.system, self.k, self.rho_max = system, system.k, rho_max
        #: P = L L', the whitened error z = L'e (V = |z|^2) and e = T z
        self.L = np.linalg.cholesky(P)
        self.T = np.linalg.inv(self.L.T)
        self.faces = [(axis, sign) for axis in range(self.k) for sign in (1.0, -1.0)]
        k = self.k
        offsets = [np.zeros(k)]
        for sign in (1.0, -1.0):
            offsets += [sign * np.eye(k)[i] for i in range(k)]
        pairs = list(itertools.combinations(range(k), 2))
        offsets += [np.eye(k)[i] + np.eye(k)[j] for i, j in pairs]
        #: the coordinate pairs (i, j) of the corner points c + h_i + h_j, as two index arrays
        self.pairs = (np.array([i for i, _ in pairs], dtype=np.intp), np.array([j for _, j in pairs], dtype=np.intp))
        #: the bound's points as multiples of the half-widths about the centre
        self.offsets = np.array(offsets)

    def errors(self, face: int, P: np.ndarray) -> np.ndarray:
        """The errors e at the rows of polar coordinates ``P`` (N, k) = (rho, t) on ``face``, (N, k)."""
        axis, sign = self.faces[face]
        Y = np.insert(np.asarray(P[:, 1:], dtype=np.float64), axis, sign, axis=1)
        rho = np.maximum(P[:, 0], RHO_EPS * self.rho_max)
        return (rho / np.linalg.norm(Y, axis=1))[:, None] * Y @ self.T.T

    def state(self, e: np.ndarray) -> np.ndarray | None:
        """The state of error ``e``, or None where no state has it (e.g. a quaternion vector part
        longer than 1)."""
        try:
            x = np.asarray(self.system.state_from_error(e), dtype=np.float64)
        except (SacClfError, ValueError, ArithmeticError):
            return None
        return x if math.isfinite(float(np.sum(x))) else None

    def initial_cells(self, rho_hi: float, breaks: tuple[float, ...] = (), slices: int = 4) -> list[Cell]:
        """The faces' cells: rho cut at ``breaks`` below ``rho_hi`` and in ``slices`` equal parts
        above them, t whole."""
        k, cells = self.k, []
        inner = sorted(b for b in breaks if 0.0 < b < rho_hi)
        start = inner[-1] if inner else 0.0
        edges = [0.0, *inner[:-1], *np.linspace(start, rho_hi, slices + 1).tolist()] if inner else \
            np.linspace(0.0, rho_hi, slices + 1).tolist()
        for face in range(len(self.faces)):
            for a, b in itertools.pairwise(edges):
                lo, hi = np.full(k, -1.0), np.full(k, 1.0)
                lo[0], hi[0] = a, b
                cells.append(Cell((a,), face, lo, hi))
        return cells

    def widths(self, cell: Cell) -> np.ndarray:
        """The cell's widths relative to the search: rho over rho_max, t over 2."""
        w = (cell.hi - cell.lo) / 2.0
        w[0] = (cell.hi[0] - cell.lo[0]) / self.rho_max
        return w


def quadratic_bound(values: np.ndarray, h: np.ndarray, pairs: tuple[np.ndarray, np.ndarray],
                    kappa: float = KAPPA) -> tuple[float, np.ndarray]:
    """An upper bound of a function over the box centre +- h from its values at the
    :attr:`Polar.offsets` points (``pairs``: :attr:`Polar.pairs`, the coordinate pairs of the corner points).

    The quadratic interpolant q(d) = f0 + g'd + d'Hd/2 through those points is bounded over the
    box coordinate by coordinate (the exact maximum of g_i d + H_ii d^2 / 2 on [-h_i, h_i]) and
    by |H_ij| h_i h_j for each cross term; the allowance (kappa - 1) sum_ij |H_ij| h_i h_j / 2 is
    added for the function's difference from its interpolant. The bound is never below a value seen.

    Returns:
        (bound, each coordinate's share of it above the centre's value).
    """
    k = len(h)
    pi, pj = pairs
    f0 = values[0]
    fp, fm = values[1:1 + k], values[1 + k:1 + 2 * k]
    g = (fp - fm) / (2.0 * h)
    d = (fp - 2.0 * f0 + fm) / (h * h)
    inner = (d < 0.0) & (np.abs(g) < -d * h)
    along = np.abs(g) * h + 0.5 * d * h * h
    if inner.any():
        along[inner] = g[inner] ** 2 / (-2.0 * d[inner])
    diag = np.abs(d) * h * h
    contrib = along + 0.5 * (kappa - 1.0) * diag
    if len(pi):
        Hh = np.abs(values[1 + 2 * k:] - fp[pi] - fp[pj] + f0)  # |H_ij| h_i h_j
        cross = np.bincount(pi, weights=Hh, minlength=k) + np.bincount(pj, weights=Hh, minlength=k)
        contrib += 0.5 * cross + 0.5 * (kappa - 1.0) * cross
    bound = f0 + float(np.sum(contrib))
    return max(bound, float(np.max(values))), contrib


@dataclass
class Search:
    """What a branch and bound did: cells bounded, model evaluations, the cells it stopped at."""

    cells: int = 0
    evaluations: int = 0
    stopped: list[Cell] = field(default_factory=list)
    infeasible: list[Cell] = field(default_factory=list)
    reason: str = ""
    finest: np.ndarray | None = None


@dataclass(frozen=True)
class Witness:
    """A command policy held over a cell.

    Attributes:
        name: ``"feedback x<s>"``, ``"saturated feedback x<s>"``, ``"trim"``, ``"saturated <sigma>"``
            or ``"centre's best"``.
        policy: the commands at points.
        M: for the LQR feedback, the quadratic form its phi starts with at x_d (:meth:`BranchAndBound.leading_form`):
            the cell's bound is then ``top`` (the largest (s'Ms - tau) / D(s) over all unit directions
            s) plus the bound of (phi - s'Ms) / D, which vanishes at x_d; None for the others.
        top: see M.
    """

    name: str
    policy: Callable[[Points], np.ndarray]
    M: np.ndarray | None = None
    top: float = 0.0


class BranchAndBound:
    r"""Bound the condition on polar cells and refine them until {rho <= rho*} is covered (:meth:`level`).

    On a cell the function bounded is :math:`r = (\phi - \tau) / D(s)` for a witness's command, met
    where :math:`r \le 0`: :math:`\tau` the threshold at the eta0 searched and
    :math:`D(s) = \tau - s^\top M s > 0` along the unit whitened direction s, with M the quadratic
    form phi of the LQR feedback starts with at x_d (:meth:`leading_form`), so that r tends to -1
    at x_d in every direction and large cells near x_d are bounded at once. Where that feedback does
    not meet the condition near x_d, D = 1.
    """

    def __init__(self, cond: ScaledCondition, polar: Polar, *, tau: float, resolution: float, max_cells: int) -> None:
        self.cond, self.polar, self.tau = cond, polar, tau
        self.resolution, self.max_cells = resolution, max_cells
        self._norms = np.linalg.norm(cond.K @ polar.T, axis=1)  # u - u_eq = -s K e = -s (K T) z
        room = np.maximum(np.minimum(cond.hi - cond.u_eq, cond.u_eq - cond.lo), 0.0)
        self._room, self._safe = room, np.where(room > 0.0, room, 1.0)
        forms = {s: self.leading_form(s) for s in FEEDBACK_GAINS}
        M, lam = min(forms.values(), key=lambda f: f[1])
        #: the normaliser's quadratic form (None: D = 1)
        self.M = M if lam < tau else None
        low = self._low_gain(lam)
        if low is not None:
            forms[low] = self.leading_form(low)
        #: gain -> (M, the largest (s'Ms - tau) / D(s) on the sphere): the feedbacks u_eq - s K e tried
        self.forms = {s: (Ms, self._relative_max(Ms, lam_s)) for s, (Ms, lam_s) in sorted(forms.items())}
        #: gain -> the radius within which u_eq - s K e stays in the box
        self.rho_feedback = {s: self.feedback_radius(s) for s in self.forms}
        #: the saturated witnesses' scale of L_gV / sqrt(V) at x_d, per input
        self._lg_norm = np.maximum(2.0 * np.linalg.norm(polar.L.T @ cond.B, axis=0), 1e-12)
        self.search = Search()

    def feedback_radius(self, s: float) -> float:
        """The radius rho within which u_eq - s K e stays in the box in every direction."""
        with np.errstate(divide="ignore"):
            return float(np.min(np.where(self._norms > 0, self._room / (s * self._norms), np.inf)))

    def _relative_max(self, Ms: np.ndarray, lam: float) -> float:
        """max over unit s of (s'Ms - tau) / D(s): a generalised eigenvalue (lam - tau where D = 1)."""
        if self.M is None:
            return lam - self.tau
        k = Ms.shape[0]
        Dm = self.tau * np.eye(k) - self.M
        Lc = np.linalg.cholesky(0.5 * (Dm + Dm.T))
        W = np.linalg.solve(Lc, np.linalg.solve(Lc, Ms - self.tau * np.eye(k)).T)
        return float(np.linalg.eigvalsh(0.5 * (W + W.T)).max())

    def _low_gain(self, lam_best: float) -> float | None:
        """The least gain s in (0, 1) whose feedback still meets the condition near x_d halfway
        between the threshold and the best gain's (its box radius is the largest), or None."""
        if not lam_best < self.tau:
            return None
        target = 0.5 * (self.tau + lam_best)
        if self.leading_form(1.0)[1] > target:
            return None
        lo, hi = 0.0, 1.0
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if self.leading_form(mid)[1] <= target else (mid, hi)
        return hi if hi < 1.0 else None

    def leading_form(self, s: float) -> tuple[np.ndarray, float]:
        """(M, lambda_max(M)): phi of the feedback u_eq - s K e at x_d along a unit whitened direction
        d is d'Md, from the linearisation (A, B). Continuous: M = T'(A_c'P + P A_c)T, A_c = A - s B K;
        sampled: M = T'F'PFT with F = R(hA) - h S(hA) s B K the RK4 step of the linearisation with
        the command held (R, S the RK4 polynomials)."""
        cond, T = self.cond, self.polar.T
        A, B, K, P, h = cond.A, cond.B, cond.K, cond.P, cond.dt
        if cond.condition == "continuous":
            Ac = A - s * B @ K
            M = T.T @ (Ac.T @ P + P @ Ac) @ T
        else:
            X, eye = h * A, np.eye(A.shape[0])
            X2 = X @ X
            R = eye + X + X2 / 2.0 + X2 @ X / 6.0 + X2 @ X2 / 24.0
            S = eye + X / 2.0 + X2 / 6.0 + X2 @ X / 24.0
            F = R - h * S @ (s * B @ K)
            M = T.T @ F.T @ P @ F @ T
        M = 0.5 * (M + M.T)
        return M, float(np.linalg.eigvalsh(M).max())

    # ----------------------------------------------------------------- one cell
    def witnesses(self, cell: Cell, first: str) -> list[Witness]:
        """The command policies tried on ``cell``, ``first`` (the one that bounded its parent) first:
        the LQR feedback u_eq - s K e where it stays in the box over the cell and its smooth
        saturation u_eq - r tanh(s K e / r) elsewhere (r the box's half-range about u_eq), the trim
        u_eq, the saturated commands along -L_gV, and the best command at the centre held over the cell."""
        cond, room, safe, norm = self.cond, self._room, self._safe, self._lg_norm
        u_eq, Kt = cond.u_eq, cond.K.T
        out: list[Witness] = []
        for s, (Ms, top) in self.forms.items():
            if cell.hi[0] <= self.rho_feedback[s]:
                out.append(Witness(f"feedback x{s:.3g}", lambda p, s=s: u_eq - s * (p.e @ Kt), Ms, top))
            else:
                out.append(Witness(f"saturated feedback x{s:.3g}",
                                   lambda p, s=s: u_eq - room * np.tanh(s * (p.e @ Kt) / safe)))
        out.append(Witness("trim", lambda p: np.broadcast_to(u_eq, p.Lg.shape)))
        for sigma in SATURATED_SHARPNESS:
            out.append(Witness(f"saturated {sigma:g}", lambda p, sigma=sigma: u_eq - room * np.tanh(
                sigma * p.Lg / (norm * np.sqrt(p.V)[:, None]))))
        if cell.centre is not None:
            out.append(Witness("centre's best", lambda p: np.broadcast_to(self._centre_best(cell), p.Lg.shape)))
        out.sort(key=lambda w: w.name != first)  # stable: the parent's witness first
        return out

    def _points(self, cell: Cell) -> tuple[Points | None, Point | None, np.ndarray]:
        """The CLF at the cell's bound points (None when one has no state), at its centre, and the
        normaliser D at each point."""
        polar, cond = self.polar, self.cond
        c, h = (cell.lo + cell.hi) / 2.0, (cell.hi - cell.lo) / 2.0
        E = polar.errors(cell.face, c + polar.offsets * h)
        pts = [None if (x := polar.state(e)) is None else cond.at(x) for e in E]
        if self.M is None:
            D = np.ones(len(pts))
        else:
            Z = E @ polar.L
            D = self.tau - np.einsum("ij,jk,ik->i", Z, self.M, Z) / np.einsum("ij,ij->i", Z, Z)
        return (None if any(p is None for p in pts) else Points.of(pts)), pts[0], D  # type: ignore[arg-type]

    def bound(self, cell: Cell) -> Cell:
        """Bound r on ``cell`` (in place) with each witness in turn until one bounds it by 0; the
        least bound is kept. Where none does, the best command's phi at the centre is computed."""
        pts, cell.centre, D = self._points(cell)
        h = (cell.hi - cell.lo) / 2.0
        self.search.cells += 1
        first, cell.witness = cell.witness, ""
        for w in self.witnesses(cell, first) if pts is not None else []:
            U = w.policy(pts)
            if pts.limits[0] is not None and not self.cond.admits_all(pts, U):
                continue
            values = self.cond.values(pts, U)
            self.search.evaluations += len(values)
            if not np.all(np.isfinite(values)):
                continue
            if w.M is None:
                ub, contrib = quadratic_bound((values - self.tau) / D, h, self.polar.pairs)
            else:  # phi = s'Ms + (phi - s'Ms): the first part's largest r over every direction, exactly
                Z = pts.e @ self.polar.L
                lead = np.einsum("ij,jk,ik->i", Z, w.M, Z) / np.einsum("ij,ij->i", Z, Z)
                ub, contrib = quadratic_bound((values - lead) / D, h, self.polar.pairs)
                ub = max(ub + w.top, float(np.max((values - self.tau) / D)))
            if ub < cell.ub:
                cell.ub, cell.contrib, cell.witness = ub, contrib, w.name
            if cell.ub <= 0.0:
                return cell
        if cell.centre is not None:
            self._centre_best(cell)
        return cell

    def _centre_best(self, cell: Cell) -> np.ndarray:
        """The best command at the cell's centre (computed once), and its phi in ``phi_centre``."""
        if cell.best_u is None:
            cell.best_u, cell.phi_centre = self.cond.best(cell.centre)  # type: ignore[arg-type]
        return cell.best_u

    def split(self, cell: Cell) -> list[Cell] | None:
        """The two halves of ``cell`` across the coordinate with the largest share of its bound
        among those wider than the resolution; None when every coordinate is at the resolution."""
        w = self.polar.widths(cell)
        share = np.ones(len(w)) if cell.contrib is None or not np.all(np.isfinite(cell.contrib)) else cell.contrib
        open_ = w > self.resolution
        if not np.any(open_):
            return None
        i = int(np.argmax(np.where(open_, share + 1e-300 * w, -np.inf)))
        mid = 0.5 * (cell.lo[i] + cell.hi[i])
        out = []
        for a, b in ((cell.lo[i], mid), (mid, cell.hi[i])):
            lo, hi = cell.lo.copy(), cell.hi.copy()
            lo[i], hi[i] = a, b
            out.append(Cell(cell.key, cell.face, lo, hi, witness=cell.witness))
        return out

    # ----------------------------------------------------------------- the search
    def level(self, rho_max: float) -> float:
        """The largest rho <= rho_max such that the cells covering {rho' < rho} are bounded by 0.

        The cells are taken in the order of their smallest rho; a cell that is not bounded is
        halved, and the search stops at the first that can be neither bounded nor halved (at the
        resolution, or at ``max_cells``), or where every state below the next cell is covered.
        A cell centre where no command tried meets the condition caps the search at its rho.
        """
        search = self.search
        heap = self.polar.initial_cells(rho_max, tuple(self.rho_feedback.values()))
        counter = itertools.count()
        for cell in heap:
            cell.key = (cell.lo[0], -float(np.prod(cell.hi - cell.lo)), next(counter))
        heapq.heapify(heap)
        cap = rho_max
        while heap:
            cell = heapq.heappop(heap)
            if cell.lo[0] >= cap:
                break
            self.bound(cell)
            if cell.ub <= 0.0:
                continue
            if cell.centre is not None and cell.phi_centre > self.tau:
                search.infeasible.append(cell)
                cap = min(cap, math.sqrt(cell.centre.V))
            children = self.split(cell) if search.cells < self.max_cells else None
            if children is None:
                search.stopped.append(cell)
                search.reason = "resolution" if search.cells < self.max_cells else "max_cells"
                search.finest = self.polar.widths(cell)
                return float(cell.lo[0])
            for child in children:
                child.key = (child.lo[0], -float(np.prod(child.hi - child.lo)), next(counter))
                heapq.heappush(heap, child)
        search.reason = "limit" if cap >= rho_max else "infeasible"
        return cap


__all__ = ["FEEDBACK_GAINS", "KAPPA", "BranchAndBound", "Cell", "Point", "Polar", "ScaledCondition", "Witness",
           "quadratic_bound"]
