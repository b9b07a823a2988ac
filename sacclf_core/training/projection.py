r"""The filter inside SAC's update: a batched, differentiable projection on the CLF condition.

With ``learn.filter_aware`` the observation ends with the filter's CLF condition as a quadratic in
the normalised action, and the critics of :class:`FilterAwarePolicy` evaluate :math:`Q(s, \Pi_s(a))
- c_p \lVert a - \Pi_s(a) \rVert` at the action's projection on it (:func:`project`, a numba kernel
with a numpy reference; the backward pass is the implicit derivative). The environment's exact
filter stays the safety guarantee (the projection knows the box, not a system's input limits beyond
it, which that filter applies). The maths: docs/design-notes.md#sacclf_core.training.projection.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import torch as th
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.sac.policies import SACPolicy

from sacclf_core.safety.wrapper import constraint_size


class KeptProjections(Protocol):
    """What the critic asks of a replay buffer that keeps the projections of its stored actions
    (:class:`~sacclf_core.training.replay.ProjectedReplayBuffer`)."""

    def projection_of(self, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor] | None:
        """The kept projection and gap of ``actions`` if the buffer sampled them, else None."""


#: Newton steps on the projection's multiplier (exact in one for the continuous condition).
PROJECTION_STEPS = 8
#: Newton stops once q(b) <= this: from lambda = 0 the iterates approach the root from the side
#: where q > 0 (q(b(lambda)) is convex and falling in lambda), so without a tolerance every row
#: would spend all its steps; q is normalised to about a distance in the action box.
PHI_TOL = 1e-10
#: H counts as positive definite (the condition an ellipsoid) above this smallest eigenvalue or
#: Cholesky pivot; the set's size R then sets Newton's step (:func:`_newton_step`).
PD_TOL = 1e-9


def unpack(features: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B, m(m+1)/2 + m + 1) features -> H (B, m, m) symmetric, h (B, m), c (B, 1), float64."""
    F = np.asarray(features, dtype=np.float64)
    k = m * (m + 1) // 2
    rows, cols = np.triu_indices(m)
    H = np.zeros((*F.shape[:-1], m, m))
    H[..., rows, cols] = F[..., :k]
    H[..., cols, rows] = F[..., :k]
    return H, F[..., k:k + m], F[..., k + m:]


def _newton(w: np.ndarray, at: np.ndarray, ht: np.ndarray, c: np.ndarray, steps: int) -> np.ndarray:
    """lambda >= 0 at the root of phi(lambda) = q(b(lambda)) for a batch, in H's eigenbasis (float64).

    ``b(lambda) = (a - lambda h) / (1 + lambda w)`` componentwise; rows whose proposal meets the
    condition keep lambda = 0, the others take Newton steps until phi <= 0 or ``steps`` are spent
    (the batched form of :func:`project_np`'s loop)."""
    lam = np.zeros_like(c)
    convex = (w > PD_TOL).all(-1, keepdims=True)
    R = np.where(convex, (ht * ht / np.where(convex, w, 1.0)).sum(-1, keepdims=True) - c, -1.0)
    for _ in range(steps):
        d = 1.0 + lam * w
        r = at - lam * ht
        bt = r / d
        phi = (w * bt * bt).sum(-1, keepdims=True) + 2.0 * (ht * bt).sum(-1, keepdims=True) + c
        out = phi > PHI_TOL
        if not out.any():
            break
        dphi = np.minimum(2.0 * ((w * bt + ht) * (-(ht * d + r * w) / (d * d))).sum(-1, keepdims=True), -1e-12)
        lam = np.where(out, lam + _newton_step(phi, dphi, R), lam)
    return lam


def _newton_step(phi, dphi, R):
    """The step in lambda from phi > 0 and its slope dphi < 0: Newton's on 1/sqrt(phi + R) - 1/sqrt(R)
    where the condition is an ellipsoid (R > 0), on phi itself elsewhere.

    With z = -H^-1 h the centre, q(b) = (b - z)' H (b - z) - R with R = h' H^-1 h - c, and
    phi + R = |(I/H + lambda I)^-1 g|^2 for some g: the trust-region secular function, whose inverse
    square root is concave in lambda. Newton's method on it converges in a few steps from lambda = 0
    and never passes the root; on phi, a convex rational function, it needs many more when the
    root lies far beyond 1 / max(H)'s eigenvalues (a proposal far from a small set)."""
    f = phi + np.maximum(R, 0.0)
    return np.where(R > 0.0, 2.0 * f * (1.0 - np.sqrt(f / np.where(R > 0.0, R, 1.0))) / dphi, -phi / dphi)


def _solve_numpy(F: np.ndarray, a: np.ndarray, steps: int):
    """The batched projection in numpy float64, the reference and fallback of :func:`_solve_rows`.

    Returns the clipped result, its distance ``gap`` from the action, and what the backward pass
    needs: where the result is inside the box, the rows whose constraint is active (``keep``),
    on those M^-1, M^-1 n and M^-1 n / (n' M^-1 n) with M = I + lambda H and n = H b + h (zero
    elsewhere), and the unit vector u from the result to the action (zero where they meet)."""
    H, h, c = unpack(F, a.shape[-1])
    w, U = np.linalg.eigh(H)
    ht = np.einsum("bji,bj->bi", U, h)
    at = np.einsum("bji,bj->bi", U, a)
    lam = _newton(w, at, ht, c, steps)
    d = 1.0 + lam * w
    bt = (at - lam * ht) / d
    mnt = (w * bt + ht) / d
    b = np.where(lam > 0.0, np.einsum("bij,bj->bi", U, bt), a)  # an untouched row exactly (no rotation error)
    nmn = (mnt * mnt * d).sum(-1, keepdims=True)
    keep = (lam > 0.0) & (nmn > 0.0)
    minv = np.where(keep[:, :, None], np.einsum("bij,bj,bkj->bik", U, 1.0 / d, U), 0.0)
    mn = np.where(keep, np.einsum("bij,bj->bi", U, mnt), 0.0)
    out = np.clip(b, -1.0, 1.0)
    gap = np.linalg.norm(a - out, axis=-1, keepdims=True)
    u = (a - out) / np.where(gap > 0.0, gap, np.inf)
    return out, gap, np.abs(b) <= 1.0, keep, minv, mn, mn / np.where(keep, nmn, np.inf), u


def _solve_rows_py(F, a, steps, out, gap, inside, keep, minv, mn, mn_s, u):  # pragma: no cover - numba
    """One row at a time, what :func:`_solve_numpy` returns, without an eigendecomposition.

    Reads each row's H, h, c from its packed features; Newton's method on lambda with
    M = I + lambda H inverted by Gauss-Jordan elimination (m is a handful of inputs). Plain loops,
    for numba."""
    n_rows, m = a.shape
    H = np.empty((m, m))
    h = np.empty(m)
    M = np.empty((m, 2 * m))
    r = np.empty(m)
    n = np.empty(m)
    b = np.empty(m)
    for i in range(n_rows):
        idx = 0
        for j in range(m):
            for k in range(j, m):
                H[j, k] = H[k, j] = F[i, idx]
                idx += 1
        for j in range(m):
            h[j] = F[i, idx + j]
        c = F[i, idx + m] + 0.0
        q = c
        for j in range(m):
            b[j] = a[i, j]
            q += 2.0 * h[j] * a[i, j]
            for k in range(m):
                q += a[i, j] * H[j, k] * a[i, k]
        lam = 0.0
        nn = 0.0
        R = -1.0  # h' H^-1 h - c where H is positive definite (Cholesky H = L L', L in M's first columns)
        if q > 0.0:
            R = 0.0
            for j in range(m):
                s = H[j, j]
                for k in range(j):
                    s -= M[j, k] * M[j, k]
                if not s > PD_TOL:
                    R = -1.0
                    break
                M[j, j] = np.sqrt(s)
                for k2 in range(j + 1, m):
                    s2 = H[k2, j]
                    for k in range(j):
                        s2 -= M[k2, k] * M[j, k]
                    M[k2, j] = s2 / M[j, j]
            if R == 0.0:  # |L^-1 h|^2 - c
                for j in range(m):
                    s = h[j]
                    for k in range(j):
                        s -= M[j, k] * r[k]
                    r[j] = s / M[j, j]
                    R += r[j] * r[j]
                R -= c
        for it in range(steps + 1 if q > 0.0 else 0):
            for j in range(m):  # [I + lambda H | I] -> [I | M^-1]
                for k in range(m):
                    M[j, k] = lam * H[j, k] + (1.0 if j == k else 0.0)
                    M[j, m + k] = 1.0 if j == k else 0.0
            for j in range(m):
                p = j
                for k in range(j + 1, m):
                    if abs(M[k, j]) > abs(M[p, j]):
                        p = k
                if p != j:
                    for k in range(2 * m):
                        M[j, k], M[p, k] = M[p, k], M[j, k]
                piv = M[j, j]
                for k in range(2 * m):
                    M[j, k] /= piv
                for k2 in range(m):
                    if k2 != j:
                        f = M[k2, j]
                        for k in range(2 * m):
                            M[k2, k] -= f * M[j, k]
            for j in range(m):
                r[j] = a[i, j] - lam * h[j]
            phi = c
            for j in range(m):
                s = 0.0
                for k in range(m):
                    s += M[j, m + k] * r[k]
                b[j] = s
            for j in range(m):
                s = h[j]
                for k in range(m):
                    s += H[j, k] * b[k]
                n[j] = s
                phi += b[j] * (s + h[j])  # b'Hb + 2h'b = b'(Hb + h) + h'b
            nn = 0.0
            for j in range(m):
                s = 0.0
                for k in range(m):
                    s += M[j, m + k] * n[k]
                mn[i, j] = s
                nn += n[j] * s
            if it == steps or not phi > PHI_TOL:
                break
            dphi = min(-2.0 * nn, -1e-12)  # dphi/dlambda = 2 n' db/dlambda = -2 n' M^-1 n
            if R > 0.0:  # as _newton_step
                f = phi + R
                lam += 2.0 * f * (1.0 - np.sqrt(f / R)) / dphi
            else:
                lam -= phi / dphi
        keep[i] = lam > 0.0 and nn > 0.0
        dist = 0.0
        for j in range(m):
            inside[i, j] = abs(b[j]) <= 1.0
            b[j] = min(max(b[j], -1.0), 1.0)
            out[i, j] = b[j]
            r[j] = a[i, j] - b[j]
            dist += r[j] * r[j]
            mn_s[i, j] = mn[i, j] / nn if keep[i] else 0.0
            if not keep[i]:
                mn[i, j] = 0.0
            for k in range(m):
                minv[i, j, k] = M[j, m + k] if keep[i] else 0.0
        dist = np.sqrt(dist)
        gap[i, 0] = dist
        for j in range(m):
            u[i, j] = r[j] / dist if dist > 0.0 else 0.0


def _vjp_rows_py(g, g_gap, inside, keep, minv, mn, mn_s, u, out):  # pragma: no cover - numba
    """The backward pass row by row, for the result and its gap.

    With v = g - g_gap u masked by the box, the gradient is J v + g_gap u, where
    J v = M^-1 v - (v . M^-1 n) M^-1 n / (n' M^-1 n) on active rows and v elsewhere."""
    n_rows, m = g.shape
    v = np.empty(m)
    for i in range(n_rows):
        dot = 0.0
        for j in range(m):
            v[j] = g[i, j] - g_gap[i, 0] * u[i, j] if inside[i, j] else 0.0
            dot += v[j] * mn[i, j]
        for j in range(m):
            s = v[j]
            if keep[i]:
                s = -dot * mn_s[i, j]
                for k in range(m):
                    s += minv[i, j, k] * v[k]
            out[i, j] = s + g_gap[i, 0] * u[i, j]


def _vjp_numpy(g, g_gap, inside, keep, minv, mn, mn_s, u):
    v = (g - g_gap * u) * inside
    jv = np.einsum("bij,bj->bi", minv, v) - (v * mn).sum(-1, keepdims=True) * mn_s
    return np.where(keep, jv, v) + g_gap * u


try:
    import numba

    _solve_rows = numba.njit(cache=True, nogil=True)(_solve_rows_py)
    _vjp_rows = numba.njit(cache=True, nogil=True)(_vjp_rows_py)
except ImportError:  # pragma: no cover - numba is a dependency; this keeps a broken install usable
    _solve_rows = _vjp_rows = None


def _solve(F: np.ndarray, a: np.ndarray, steps: int, compiled: bool | None = None):
    """:func:`_solve_numpy`'s results, by the compiled kernel where numba is present; the result and
    its gap in the actions' dtype."""
    if compiled is False or _solve_rows is None:
        out, gap, *rest = _solve_numpy(F, np.asarray(a, dtype=np.float64), steps)
        return (out.astype(a.dtype), gap.astype(a.dtype), *rest)
    n_rows, m = a.shape
    res = (np.empty((n_rows, m), dtype=a.dtype), np.empty((n_rows, 1), dtype=a.dtype),
           np.empty((n_rows, m), dtype=np.bool_), np.empty((n_rows, 1), dtype=np.bool_),
           np.empty((n_rows, m, m)), np.empty((n_rows, m)), np.empty((n_rows, m)), np.empty((n_rows, m)))
    _solve_rows(np.ascontiguousarray(F), np.ascontiguousarray(a, dtype=np.float64), steps, res[0], res[1], res[2],
                res[3][:, 0], *res[4:])
    return res


def _vjp(g: np.ndarray, g_gap: np.ndarray, saved: tuple, compiled: bool | None = None) -> np.ndarray:
    """The actions' gradient from those of the result (g) and of its gap, as float64."""
    if compiled is False or _vjp_rows is None:
        return _vjp_numpy(g, g_gap, *saved)
    out = np.empty(g.shape)
    _vjp_rows(np.ascontiguousarray(g, dtype=np.float64), np.ascontiguousarray(g_gap, dtype=np.float64),
              saved[0], saved[1][:, 0], *saved[2:], out)
    return out


def warm_up() -> None:
    """Compile (or load from numba's cache) the projection kernels now rather than in a first update.

    Only the float32 variant SB3's networks use; other dtypes compile on first use."""
    _, _, *saved = _solve(np.array([[1.0, 1.0, 1.0]], dtype=np.float32), np.zeros((1, 1), dtype=np.float32), 1)
    _vjp(np.ones((1, 1), dtype=np.float32), np.ones((1, 1), dtype=np.float32), tuple(saved))


def _solve_tensors(features: th.Tensor, actions: th.Tensor, steps: int) -> tuple[th.Tensor, th.Tensor, tuple]:
    """:func:`_solve` on tensors: the result and its gap on the actions' device, and what the
    backward pass needs."""
    out, gap, *saved = _solve(features.detach().cpu().numpy(), actions.detach().cpu().numpy(), steps)
    return th.from_numpy(out).to(actions.device), th.from_numpy(gap).to(actions.device), tuple(saved)


class _Projection(th.autograd.Function):
    """:func:`project_with_gap` as one autograd node: float64 forward (:func:`_solve`), the implicit
    derivative backward.

    On the active rows b = M^-1 (a - lambda h) with M = I + lambda H and q(b) = 0, so with the
    normal n = H b + h the Jacobian is db/da = M^-1 - M^-1 n n' M^-1 / (n' M^-1 n) (symmetric);
    elsewhere it is I. The box clip passes the gradient where b is inside [-1, 1]; the gap
    |a - b| adds u' (I - db/da) with u its unit direction. The features are read from
    observations and get no gradient.
    """

    @staticmethod
    def forward(ctx: Any, features: th.Tensor, actions: th.Tensor, steps: int) -> tuple[th.Tensor, th.Tensor]:
        out, gap, ctx.saved = _solve_tensors(features, actions, steps)
        return out, gap

    @staticmethod
    def backward(ctx: Any, grad: th.Tensor, grad_gap: th.Tensor):  # type: ignore[override]
        g = _vjp(grad.detach().cpu().numpy(), grad_gap.detach().cpu().numpy(), ctx.saved)
        return None, th.from_numpy(g).to(dtype=grad.dtype, device=grad.device), None


def project_with_gap(features: th.Tensor, actions: th.Tensor,
                     steps: int = PROJECTION_STEPS) -> tuple[th.Tensor, th.Tensor]:
    """:func:`project`'s result and its distance from the actions, (B, m) and (B, 1), both
    differentiable with respect to the actions.

    Where no gradient can flow (actions without one, or gradients off: SAC's target critic) the
    same numbers are computed without the autograd node and the state its backward pass keeps."""
    if th.is_grad_enabled() and actions.requires_grad:
        return _Projection.apply(features, actions, steps + 1)
    out, gap, _ = _solve_tensors(features, actions, steps + 1)
    return out, gap


def project(features: th.Tensor, actions: th.Tensor, steps: int = PROJECTION_STEPS) -> th.Tensor:
    """:math:`\\Pi_s(a)` for a batch: features (B, m(m+1)/2 + m + 1) as :func:`unpack` reads them,
    actions (B, m) -> (B, m).

    The closest point of {q <= 0} is b(lambda) = (I + lambda H)^-1 (a - lambda h) at the root of
    phi(lambda) = q(b(lambda)); lambda is found by Newton's method (at most ``steps`` + 1 steps,
    in float64), and the result is clipped to the box. Its gradient with respect to the actions
    is the implicit derivative at the root (:class:`_Projection`); the features get none.
    """
    return project_with_gap(features, actions, steps)[0]


def project_np(features: np.ndarray, action: np.ndarray, steps: int = PROJECTION_STEPS) -> np.ndarray:
    """:func:`project` for one state from its features, in numpy float64 (the tests' reference)."""
    H, h, c = unpack(features, len(action))
    c = float(c[0])
    a = np.asarray(action, dtype=np.float64)
    w, U = np.linalg.eigh(H)
    at, ht, lam = U.T @ a, U.T @ h, 0.0
    R = float(ht @ (ht / w) - c) if (w > PD_TOL).all() else -1.0
    for _ in range(steps + 1):  # as project(): its steps, then the step that carries the gradient
        d = 1.0 + lam * w
        bt = (at - lam * ht) / d
        phi = float(w @ bt**2 + 2.0 * ht @ bt + c)
        if phi <= PHI_TOL:
            break
        dphi = min(float(2.0 * (w * bt + ht) @ (-(ht * d + (at - lam * ht) * w) / d**2)), -1e-12)
        lam += float(_newton_step(np.array(phi), np.array(dphi), np.array(R)))
    return np.clip(U @ ((at - lam * ht) / (1.0 + lam * w)), -1.0, 1.0)


class ProjectedCritic(ContinuousCritic):
    """SB3's twin critic evaluated at the projected action, minus the proposal penalty.

    The last m(m+1)/2 + m + 1 observation entries are the condition's quadratic model; the
    networks see the whole observation. With :attr:`replay` set, the critic loss's call on a
    sampled minibatch takes the projections the buffer kept (the same numbers).
    """

    def __init__(self, *args: Any, penalty: float = 1.0, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.penalty = float(penalty)
        self.m = int(self.action_space.shape[0])
        #: the replay buffer holds only applied actions (``store_action="applied"``): the critic
        #: loss's call on them (actions without gradient while gradients are on) skips the
        #: projection, which leaves an applied action where it is up to the model's error.
        self.replay_feasible = False
        #: the replay buffer whose kept projections serve its samples' actions (set by SACCLF)
        self.replay: KeptProjections | None = None

    def project(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return project(obs[..., -constraint_size(self.m):], actions)

    def q_input(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor | None]:
        """The actions the Q-networks evaluate for ``actions`` and the penalty taken off each Q
        (None: no penalty): the projections and ``penalty`` times their gap, or the actions
        themselves where the replay holds only applied actions (see :attr:`replay_feasible`).

        :meth:`forward` is ``q_input`` then SB3's critic; the fused update
        (:mod:`sacclf_core.training.fast_update`) calls it before its batched twin critic."""
        if self.replay_feasible and th.is_grad_enabled() and not actions.requires_grad:
            return actions, None
        kept = self.replay.projection_of(actions) if self.replay is not None else None
        applied, gap = kept if kept is not None else project_with_gap(obs[..., -constraint_size(self.m):], actions)
        return applied, (None if self.penalty == 0.0 else self.penalty * gap)

    def q_input_vjp(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor | None, Any]:
        """:meth:`q_input` for actions that carry a gradient (the actor loss's), without autograd:
        the projections, the penalty and ``vjp(grad_applied, grad_penalty or None)``, the gradient
        of the first ``len(grad_applied)`` actions, the numbers of :class:`_Projection`'s backward
        pass (the fused update's; rows without a gradient, e.g. the target's, may follow)."""
        np_of = (lambda t: t.numpy()) if actions.device.type == "cpu" else (lambda t: t.cpu().numpy())
        out, gap_np, *saved = _solve(np_of(obs[..., -constraint_size(self.m):]), np_of(actions), PROJECTION_STEPS + 1)
        applied, gap = th.from_numpy(out).to(actions.device), th.from_numpy(gap_np).to(actions.device)

        def vjp(grad: th.Tensor, grad_penalty: th.Tensor | None) -> th.Tensor:
            rows = grad.shape[0]
            grad_gap = np.zeros((rows, 1)) if grad_penalty is None else np_of(grad_penalty * self.penalty)
            return th.from_numpy(_vjp(np_of(grad), grad_gap, tuple(a[:rows] for a in saved))).to(actions)
        return applied, (None if self.penalty == 0.0 else self.penalty * gap), vjp

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        applied, penalty = self.q_input(obs, actions)
        qs = super().forward(obs, applied)
        return qs if penalty is None else tuple(q - penalty for q in qs)

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return self.forward(obs, actions)[0]


class PlantObservation(BaseFeaturesExtractor):
    """The networks' input without the observation's last ``drop`` entries (the condition's
    features, ``learn.constraint_input=false``): the plant's observation, flattened.

    Each row's features are that row's own entries, so a batch gives every row what it gives the
    row alone (``rowwise``; :class:`~sacclf_core.evaluation.PolicyController` relies on it)."""

    rowwise = True

    def __init__(self, observation_space: Any, drop: int) -> None:
        size = get_flattened_obs_dim(observation_space)
        if not 0 < int(drop) < size:
            raise ValueError(f"drop must be in (0, {size}) for an observation of {size} entries, got {drop}")
        super().__init__(observation_space, size - int(drop))
        self.drop = int(drop)
        self.flatten = th.nn.Flatten()

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.flatten(observations)[:, :-self.drop]


class FilterAwarePolicy(SACPolicy):
    """SB3's SAC policy whose critics (and target critics) are :class:`ProjectedCritic`.

    Args:
        observation_space, action_space, lr_schedule, *args: as for
            :class:`stable_baselines3.sac.policies.SACPolicy`.
        proposal_penalty: c of :class:`ProjectedCritic`. [0, inf).
        constraint_input: the networks take the condition's entries as inputs too; False: the
            plant's observation only (:class:`PlantObservation`, ``learn.constraint_input``).
        **kwargs: as for :class:`~stable_baselines3.sac.policies.SACPolicy`.
    """

    def __init__(self, observation_space: Any, action_space: Any, lr_schedule: Any, *args: Any,
                 proposal_penalty: float = 1.0, constraint_input: bool = True, **kwargs: Any) -> None:
        self.proposal_penalty = float(proposal_penalty)
        self.constraint_input = bool(constraint_input)
        if not self.constraint_input:
            kwargs.update(features_extractor_class=PlantObservation,
                          features_extractor_kwargs={"drop": constraint_size(int(action_space.shape[0]))})
        warm_up()  # compile the kernel (or load numba's cache) at set-up, not in the first update
        super().__init__(observation_space, action_space, lr_schedule, *args, **kwargs)

    def make_critic(self, features_extractor: Any = None) -> ProjectedCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return ProjectedCritic(penalty=self.proposal_penalty, **critic_kwargs).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "proposal_penalty": self.proposal_penalty,
                "constraint_input": self.constraint_input}


__all__ = [
    "PHI_TOL", "PROJECTION_STEPS", "FilterAwarePolicy", "PlantObservation", "ProjectedCritic", "project", "project_np",
    "project_with_gap", "unpack", "warm_up",
]
