r"""The filter's whole step compiled with numba, for the systems that give a compiled model: the
linearisation, the learned correction and its margin, both conditions' exact solves with the
chord iteration, the box check, one row (:func:`filter_one`) or a batch (:func:`filter_rows`), the
condition as a quadratic in u, the monitor's measurement and the learned model's update. Each
function mirrors the Python one it names, so that the two agree to rounding (tests/test_kernel.py
holds them to 1e-9); a row the kernel does not trust goes back to the Python path. Everything
numba compiles for the step is in this one file, because numba's cache keys a function by its
source file. The layouts of the constants and of an output row:
docs/design-notes.md#sacclf_core.safety.kernel.
"""

from __future__ import annotations

import math

import numpy as np

try:
    import numba

    _jit = numba.njit(cache=True, nogil=True)
    # The model, the linearisation, the continuous condition's solve and the row loops, whose every
    # divisor is nonzero by construction (the inertia J > 0, dt > 0, w = 1 + beta >= 1, a[i] != 0
    # tested, a norm tested > 0, c_prev > 0 >= c_t): there numba's "python" error model (a test
    # for zero and a ZeroDivisionError path at each division) never fires, so the "numpy" model
    # computes the same numbers, about 15 % faster a row. The sampled condition's dual keeps the
    # default, where a zero divisor raises as in the Python reference.
    _jit_nz = numba.njit(cache=True, nogil=True, error_model="numpy")
    AVAILABLE = True
except ImportError:  # pragma: no cover - numba is a dependency; without it the Python path runs
    def _jit(fn):  # type: ignore[no-redef]
        return fn

    _jit_nz = _jit

    AVAILABLE = False

#: compiled models (the ``kind`` of :class:`~sacclf_core.systems.base.CompiledModel`)
NCT, SATELLITE = 1, 2
MODELS = {"nct": NCT, "satellite": SATELLITE}
#: row statuses: done; left to the Python path
OK, PYTHON = 0, 1
#: the kernel hands a row to the Python path when a value it works with (the state, the proposal,
#: u_prev, V and its Lie derivatives, the sampled QP's data) is not finite or exceeds this in
#: magnitude: there the Python path's checks raise or sanitise, and its float operations can raise
#: OverflowError (its fallbacks) where numba's cannot.
LARGE = 1e100
#: the output row's scalar fields, then u (m), x_pred (n) and the learned correction's offset a + B u (k)
OUT_FIELDS = ("status", "iterations", "clipped", "slack", "multiplier", "V", "Lf", "vdot_pred", "vdot_rl",
              "v_next_pred", "eta", "margin", "model", "correction")
N_OUT = len(OUT_FIELDS)
HEAD = 8  # entries of C before lo
EPS = 2.220446049250313e-16  # sys.float_info.epsilon
SAMPLED_MAX_ITER = 8  # as sacclf_core.safety.condition (a test checks that they agree)


@_jit_nz
def _clip(v, a, b):
    """min(max(v, a), b) with Python's semantics (NaN passes through)."""
    t = a if a > v else v
    return b if b < t else t


# ----------------------------------------------------------------------------- compiled models
@_jit_nz
def _rhs(kind, mp, x, u, out):
    """f(x) + g(x) u of the model, as its ``nominal_floats``."""
    if kind == NCT:
        x1, x2 = x[0], x[1]
        c = math.cos(2.0 * x1) + 2.0
        out[0] = -x1 + x2
        out[1] = -0.5 * x1 - 0.5 * x2 * (1.0 - c * c) + c * u[0]
    else:
        q0, q1, q2, q3, wx, wy, wz = x[0], x[1], x[2], x[3], x[4], x[5], x[6]
        J0, J1, J2 = mp[0], mp[1], mp[2]
        h0, h1, h2 = J0 * wx, J1 * wy, J2 * wz
        out[0] = 0.5 * (q3 * wx + q1 * wz - q2 * wy)
        out[1] = 0.5 * (q3 * wy + q2 * wx - q0 * wz)
        out[2] = 0.5 * (q3 * wz + q0 * wy - q1 * wx)
        out[3] = -0.5 * (q0 * wx + q1 * wy + q2 * wz)
        out[4] = (u[0] - (wy * h2 - wz * h1)) / J0
        out[5] = (u[1] - (wz * h0 - wx * h2)) / J1
        out[6] = (u[2] - (wx * h1 - wy * h0)) / J2


@_jit_nz
def _input_matrix(kind, mp, x, g):
    """g(x), (n, m)."""
    g[:, :] = 0.0
    if kind == NCT:
        g[1, 0] = math.cos(2.0 * x[0]) + 2.0
    else:
        for i in range(3):
            g[4 + i, i] = 1.0 / mp[i]


@_jit_nz
def _error(kind, x, e, Je):
    """e(x) (k,) and de/dx (k, n), as the systems' ``error`` and ``error_jacobian``."""
    Je[:, :] = 0.0
    if kind == NCT:
        e[0], e[1] = x[0], x[1]
        Je[0, 0] = Je[1, 1] = 1.0
    else:
        s = 1.0 if x[3] >= 0.0 else -1.0
        for i in range(3):
            e[i] = s * x[i]
            e[3 + i] = x[4 + i]
            Je[i, i] = s
            Je[3 + i, 4 + i] = 1.0


@_jit_nz
def _normalize(kind, x):
    """The model's ``normalize_floats``, in place (the satellite's unit quaternion)."""
    if kind == SATELLITE:
        norm = math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2] + x[3] * x[3])
        if norm > 0.0 and math.isfinite(norm):
            for i in range(4):
                x[i] = x[i] / norm


@_jit_nz
def _step(kind, mp, x, u, dt, out, S):
    """One nominal RK4 step of ``dt`` with u held, then :func:`_normalize` (``rk4_floats``); S (5, n) scratch."""
    n = x.shape[0]
    k1, k2, k3, k4, y = S[0], S[1], S[2], S[3], S[4]
    h2, h6 = 0.5 * dt, dt / 6.0
    _rhs(kind, mp, x, u, k1)
    for i in range(n):
        y[i] = x[i] + h2 * k1[i]
    _rhs(kind, mp, y, u, k2)
    for i in range(n):
        y[i] = x[i] + h2 * k2[i]
    _rhs(kind, mp, y, u, k3)
    for i in range(n):
        y[i] = x[i] + dt * k3[i]
    _rhs(kind, mp, y, u, k4)
    for i in range(n):
        out[i] = x[i] + h6 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    _normalize(kind, out)


@_jit_nz
def _err_near(e_x, Je, x, x_new, out):
    """e(x) + de/dx (x_new - x), the error on x's branch."""
    k, n = Je.shape
    for i in range(k):
        s = 0.0
        for j in range(n):
            s += Je[i, j] * (x_new[j] - x[j])
        out[i] = e_x[i] + s


@_jit_nz
def _quad(P, e):
    """(e'P) e."""
    k = e.shape[0]
    q = 0.0
    for j in range(k):
        s = 0.0
        for i in range(k):
            s += e[i] * P[i, j]
        q += s * e[j]
    return q


# ----------------------------------------------------------------------------- small linear algebra
@_jit
def _cholesky(A, nA, L):
    """Lower Cholesky factor of A[:nA, :nA] into L (``_linalg.cholesky``); False if not positive definite."""
    for i in range(nA):
        for j in range(nA):
            L[i, j] = 0.0
    for i in range(nA):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    return True


@_jit
def _forward(L, nA, b, y):
    """Solve L y = b (first nA entries)."""
    for i in range(nA):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]


@_jit
def _cho_solve(L, nA, b, x):
    """Solve (L L') x = b."""
    _forward(L, nA, b, x)
    for i in range(nA - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, nA):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@_jit
def _jacobi_eigh(H, d, V, A):
    """Eigenvalues d and eigenvectors (columns of V) of symmetric H by cyclic Jacobi (``_linalg.jacobi_eigh``);
    A (n, n) scratch."""
    n = H.shape[0]
    A[:, :] = H
    for i in range(n):
        for j in range(n):
            V[i, j] = 1.0 if i == j else 0.0
    size2 = 0.0
    for i in range(n):
        for j in range(n):
            size2 += A[i, j] * A[i, j]
    for _ in range(50):
        off2 = 0.0
        for p in range(n):
            for q in range(p + 1, n):
                off2 += A[p, q] * A[p, q]
        if off2 <= 1e-30 * size2:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = A[p, q]
                if apq == 0.0:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                sn = t * c
                for r in range(n):
                    akp, akq = A[r, p], A[r, q]
                    A[r, p], A[r, q] = c * akp - sn * akq, sn * akp + c * akq
                for r in range(n):
                    apk, aqk = A[p, r], A[q, r]
                    A[p, r], A[q, r] = c * apk - sn * aqk, sn * apk + c * aqk
                A[p, q] = A[q, p] = 0.0
                for r in range(n):
                    vkp, vkq = V[r, p], V[r, q]
                    V[r, p], V[r, q] = c * vkp - sn * vkq, sn * vkp + c * vkq
    for i in range(n):
        d[i] = A[i, i]


@_jit
def _box_qp(Q, r, lo, hi, u_start, u, free, L, ws, Qf, rhs, sol, step):
    """``_linalg.box_qp_lists``: u, the free coordinates and the Cholesky factor of Q_FF (ws, Qf,
    rhs, sol, step: scratch).

    Returns (ok, n_free); not ok when Q_FF is not positive definite or 100 iterations end it."""
    m = r.shape[0]
    rmax = qmax = umax = 0.0
    for i in range(m):
        u[i] = _clip(u_start[i], lo[i], hi[i])
        ws[i] = -1 if (lo[i] >= hi[i] or u[i] <= lo[i]) else (1 if u[i] >= hi[i] else 0)
        rmax = max(rmax, abs(r[i]))
        umax = max(umax, abs(u[i]))
        for j in range(m):
            qmax = max(qmax, abs(Q[i, j]))
    gscale = 1e-13 * (1.0 + rmax + qmax * umax)
    for _ in range(100):
        nf = 0
        for i in range(m):
            if ws[i] == 0:
                free[nf] = i
                nf += 1
        if nf > 0:
            for a in range(nf):
                i = free[a]
                s = r[i]
                for j in range(m):
                    if ws[j] != 0:
                        s -= Q[i, j] * u[j]
                rhs[a] = s
                for b in range(nf):
                    Qf[a, b] = Q[i, free[b]]
            if not _cholesky(Qf, nf, L):
                return False, nf
            _cho_solve(L, nf, rhs, sol)
            alpha, block, lower = 1.0, -1, False
            for a in range(nf):
                i = free[a]
                p = sol[a] - u[i]
                step[a] = p
                if p < 0.0 and u[i] + p < lo[i]:
                    t = (lo[i] - u[i]) / p
                    if t < alpha:
                        alpha, block, lower = t, i, True
                elif p > 0.0 and u[i] + p > hi[i]:
                    t = (hi[i] - u[i]) / p
                    if t < alpha:
                        alpha, block, lower = t, i, False
            for a in range(nf):
                i = free[a]
                u[i] = _clip(u[i] + alpha * step[a], lo[i], hi[i])
            if block >= 0:
                ws[block] = -1 if lower else 1
                u[block] = lo[block] if lower else hi[block]
                continue
        j_min, mult_min = -1, 0.0
        for i in range(m):
            if ws[i] != 0 and lo[i] < hi[i]:
                grad = -r[i]
                for j in range(m):
                    grad += Q[i, j] * u[j]
                mult = grad if ws[i] < 0 else -grad
                if mult < mult_min:
                    j_min, mult_min = i, mult
        if j_min < 0 or mult_min >= -gscale:
            return True, nf
        ws[j_min] = 0
    return False, 0


# ----------------------------------------------------------------------------- the sampled QP's dual
@_jit
def _value(H, h, c, u):
    """q(u) = u'Hu + 2h'u + c (``_Inner.value``)."""
    m = u.shape[0]
    q = c
    for i in range(m):
        s = 2.0 * h[i]
        for j in range(m):
            s += H[i, j] * u[j]
        q += u[i] * s
    return q


@_jit
def _curvature(H, d, V, A):
    """What ``Curvature(H)`` holds: d (and V when H is not diagonal); returns (diagonal, pd, abs_sum)."""
    m = H.shape[0]
    diagonal = True
    abs_sum = 0.0
    for i in range(m):
        d[i] = H[i, i]
        for j in range(m):
            abs_sum += abs(H[i, j])
            if i != j and H[i, j] != 0.0:
                diagonal = False
    if not math.isfinite(abs_sum):
        return diagonal, False, abs_sum
    if not diagonal:
        _jacobi_eigh(H, d, V, A)
        for i in range(m):
            d[i] = 0.0 if d[i] < 0.0 else d[i]  # Python's max(d, 0.0)
    top, low = d[0], d[0]
    for i in range(1, m):
        top = d[i] if d[i] > top else top
        low = d[i] if d[i] < low else low
    return diagonal, top > 0.0 and low > 1e-12 * top, abs_sum


@_jit
def _inner(lam, ub, H, h, c, diagonal, lo, hi, w, last, u, Wm, Wmm, Wi):
    """u(lambda) into u (and last), as ``_Inner.__call__``; returns (ok, q(u), dq/dlambda).

    Scratch: rows 0-5 of Wm (m), 0-2 of Wmm (m, m), Wi (2, m)."""
    m = ub.shape[0]
    dq = 0.0
    if lam == 0.0:
        for i in range(m):
            u[i] = _clip(ub[i], lo[i], hi[i])
        for i in range(m):
            if u[i] == ub[i]:
                grad = h[i]
                for j in range(m):
                    grad += H[i, j] * u[j]
                dq -= 2.0 * grad * grad / w
    elif diagonal:
        for i in range(m):
            den = w + lam * H[i, i]
            u_free = (w * ub[i] - lam * h[i]) / den
            u[i] = _clip(u_free, lo[i], hi[i])
            if lo[i] < u_free < hi[i]:
                grad = H[i, i] * u[i] + h[i]
                dq -= 2.0 * grad * grad / den
    else:
        M, r, L, y = Wmm[0], Wm[0], Wmm[1], Wm[1]
        for i in range(m):
            r[i] = w * ub[i] - lam * h[i]
            for j in range(m):
                M[i, j] = lam * H[i, j]
            M[i, i] += w
        if not _cholesky(M, m, L):
            return False, 0.0, 0.0
        _cho_solve(L, m, r, u)
        inside = True
        for i in range(m):
            s = 0.0
            for j in range(m):
                s += H[i, j] * u[j]
            r[i] = s + h[i]  # Hu + h, reusing r
            inside = inside and lo[i] < u[i] < hi[i]
        _forward(L, m, r, y)
        for i in range(m):
            dq += y[i] * y[i]
        dq = -2.0 * dq
        if not inside:
            for i in range(m):
                r[i] = w * ub[i] - lam * h[i]
            free = Wi[1]
            ok, nf = _box_qp(M, r, lo, hi, last, u, free, L, Wi[0], Wmm[2], Wm[2], Wm[3], Wm[4])
            if not ok:
                return False, 0.0, 0.0
            dq = 0.0
            if nf > 0:
                g = Wm[5]
                for a in range(nf):
                    i = free[a]
                    s = 0.0
                    for j in range(m):
                        s += H[i, j] * u[j]
                    g[a] = s + h[i]
                _forward(L, nf, g, y)
                for a in range(nf):
                    dq += y[a] * y[a]
                dq = -2.0 * dq
    for i in range(m):
        last[i] = u[i]
    return True, _value(H, h, c, u), dq


@_jit
def _interior_root(lam, k_eps, tol, ub_e, h_e, d, V, diagonal, rho2, w, lo, hi, H, h, c, u, Wm):
    """``_Inner.interior_root``: the root where u(lambda) is off the box bounds, into u.

    Returns (status, found, lambda); status ``PYTHON`` where Python's ``**`` would overflow. Scratch:
    rows 6-8 of Wm."""
    m = ub_e.shape[0]
    if not rho2 > 0.0:
        return OK, False, lam
    zc, t2, z = Wm[6], Wm[7], Wm[8]
    for i in range(m):
        zc[i] = -h_e[i] / d[i]
        diff = ub_e[i] - zc[i]
        if not abs(diff) < LARGE:
            return PYTHON, False, lam
        t2[i] = d[i] * w * w * diff ** 2
    inv_rho = 1.0 / math.sqrt(rho2)
    converged = False
    for _ in range(60):
        s2 = ds2 = 0.0
        for i in range(m):
            r = 1.0 / (w + lam * d[i])
            s2 += t2[i] * r * r
            ds2 -= 2.0 * d[i] * t2[i] * r * r * r
        if abs(s2 - rho2) <= tol:
            converged = True
            break
        if not ds2 < 0.0:
            return OK, False, lam
        s = math.sqrt(s2)
        lam_new = lam + (1.0 / s - inv_rho) * 2.0 * s2 * s / ds2
        lam_new = lam_new if lam_new > 0.0 else 0.0
        if lam_new >= k_eps:
            return OK, False, lam
        if lam_new == lam:
            converged = True
            break
        lam = lam_new
    if not converged:
        return OK, False, lam
    for i in range(m):
        z[i] = zc[i] + w * (ub_e[i] - zc[i]) / (w + lam * d[i])
    for i in range(m):
        if diagonal:
            u[i] = z[i]
        else:
            s = 0.0
            for j in range(m):
                s += V[i, j] * z[j]
            u[i] = s
    for i in range(m):
        if not lo[i] < u[i] < hi[i]:
            return OK, False, lam
    return OK, abs(_value(H, h, c, u)) <= tol, lam


@_jit
def _newton(lam, q, dq, rho2):
    """``_Inner.newton``: the Newton step for the root of q(u(lambda)) (NaN when there is none)."""
    if not dq < 0.0:
        return math.nan
    if rho2 > 0.0 and q + rho2 > 0.0:
        s2 = q + rho2
        s = math.sqrt(s2)
        return lam + (1.0 / s - 1.0 / math.sqrt(rho2)) * 2.0 * s2 * s / dq
    return lam - q / dq


@_jit
def _bracketed_root(start, k_eps, tol, rho2, ub, H, h, c, diagonal, lo, hi, w, last, u, Wm, Wmm, Wi):
    """``_bracketed_root``: into u; returns (ok, slack, lambda). Scratch: rows 0-5 and 9 of Wm."""
    u_b = Wm[9]
    lam = start
    ok, q, dq = _inner(lam, ub, H, h, c, diagonal, lo, hi, w, last, u, Wm, Wmm, Wi)
    if not ok:
        return False, 0.0, 0.0
    a, b, lam_b, b_known = 0.0, k_eps, k_eps, False
    u_b[:] = u
    for _ in range(200):
        if math.isnan(q):
            return False, 0.0, 0.0
        if abs(q) <= tol:
            return True, 0.0, lam
        if q > 0.0:
            a = lam
        else:
            b, lam_b, b_known = lam, lam, True
            u_b[:] = u
        if b - a <= 4.0 * EPS * b:
            break
        cand = _newton(lam, q, dq, rho2)
        if not a < cand < b:
            if not b_known:
                ok, q_k, _ = _inner(k_eps, ub, H, h, c, diagonal, lo, hi, w, last, u_b, Wm, Wmm, Wi)
                if not ok or math.isnan(q_k):
                    return False, 0.0, 0.0
                if q_k > 0.0:
                    u[:] = u_b
                    return True, q_k, k_eps
                b_known = True
            lo_end = 1e-9 * b if 1e-9 * b > a else a
            cand = math.sqrt(lo_end * b) if b > 4.0 * a else 0.5 * (a + b)
        lam = cand
        ok, q, dq = _inner(lam, ub, H, h, c, diagonal, lo, hi, w, last, u, Wm, Wmm, Wi)
        if not ok:
            return False, 0.0, 0.0
    if not b_known:
        ok, q_k, _ = _inner(k_eps, ub, H, h, c, diagonal, lo, hi, w, last, u_b, Wm, Wmm, Wi)
        if not ok or math.isnan(q_k):
            return False, 0.0, 0.0
        if q_k > 0.0:
            u[:] = u_b
            return True, q_k, k_eps
    u[:] = u_b
    return True, 0.0, lam_b


@_jit
def _solve_sampled(ub, H, h, c, diagonal, pd, abs_sum, d, V, lo, hi, w, k_eps, lam0, u, Wm, Wmm, Wi):
    """``solve_sampled_exact`` (H's curvature given): u into ``u``; returns (status, slack, lambda).

    ``lam0`` < 0 means no guess. Scratch: rows 0-12 of Wm, 0-2 of Wmm, Wi."""
    m = ub.shape[0]
    if not math.isfinite(c) or not math.isfinite(abs_sum):
        return PYTHON, 0.0, 0.0
    for i in range(m):
        if not math.isfinite(h[i]):
            return PYTHON, 0.0, 0.0
    last, ub_e, h_e = Wm[10], Wm[11], Wm[12]
    for i in range(m):
        last[i] = _clip(ub[i], lo[i], hi[i])
        u[i] = last[i]
    if diagonal:
        ub_e[:] = ub
        h_e[:] = h
    else:
        for i in range(m):
            s = t = 0.0
            for j in range(m):
                s += V[j, i] * ub[j]
                t += V[j, i] * h[j]
            ub_e[i], h_e[i] = s, t
    rho2 = -1.0  # None
    if pd:
        rho2 = 0.0
        for i in range(m):
            rho2 += h_e[i] * h_e[i] / d[i]
        rho2 -= c
    if not _value(H, h, c, u) > 0.0:
        return OK, 0.0, 0.0
    span, hsum = 0.0, 0.0
    for i in range(m):
        span = max(span, max(abs(lo[i]), abs(hi[i])))
        hsum += abs(h[i])
    tol = 1e-13 * (abs(c) + 2.0 * hsum * span + abs_sum * span * span + 1e-300)
    if not math.isfinite(tol):
        return PYTHON, 0.0, 0.0
    has_start = 0.0 < lam0 < k_eps
    status, found, lam = _interior_root(lam0 if has_start else 0.0, k_eps, tol, ub_e, h_e, d, V, diagonal,
                                        rho2 if pd else -1.0, w, lo, hi, H, h, c, u, Wm)
    if status != OK:
        return status, 0.0, 0.0
    if found:
        return OK, 0.0, lam
    ok, slack, lam = _bracketed_root(lam0 if has_start else 0.0, k_eps, tol, rho2 if pd else -1.0, ub, H, h, c,
                                     diagonal, lo, hi, w, last, u, Wm, Wmm, Wi)
    return (OK if ok else PYTHON), slack, lam


# ----------------------------------------------------------------------------- the two conditions
@_jit_nz
def _solve_affine(ub, a, b, lo, hi, w, k_eps, u, bps):
    """``solve_exact`` (the continuous condition): u into ``u``; returns (slack, lambda). bps: (2m + 1) scratch."""
    m = ub.shape[0]
    s = 2.0 * w
    dot = 0.0
    for i in range(m):
        u[i] = _clip(ub[i], lo[i], hi[i])
        dot += a[i] * u[i]
    if b + dot <= 0.0:
        return 0.0, 0.0
    c0 = b + dot
    nb = 0
    for i in range(m):
        if a[i] != 0.0:
            t_lo = s * (ub[i] - lo[i]) / a[i]
            t_hi = s * (ub[i] - hi[i]) / a[i]
            if 0.0 < t_lo < k_eps:
                bps[nb] = t_lo
                nb += 1
            if 0.0 < t_hi < k_eps:
                bps[nb] = t_hi
                nb += 1
    for i in range(1, nb):  # insertion sort, ascending
        t = bps[i]
        j = i - 1
        while j >= 0 and bps[j] > t:
            bps[j + 1] = bps[j]
            j -= 1
        bps[j + 1] = t
    bps[nb] = k_eps
    lam_prev, c_prev, lam, found = 0.0, c0, k_eps, False
    for q in range(nb + 1):
        t = bps[q]
        c_t = b
        for i in range(m):
            c_t += a[i] * _clip(ub[i] - t * a[i] / s, lo[i], hi[i])
        if c_t <= 0.0:
            lam = lam_prev + c_prev * (t - lam_prev) / (c_prev - c_t)
            found = True
            break
        lam_prev, c_prev = t, c_t
    dot = 0.0
    for i in range(m):
        u[i] = _clip(ub[i] - lam * a[i] / s, lo[i], hi[i])
        dot += a[i] * u[i]
    if found:
        return 0.0, lam
    viol = b + dot
    return (viol if viol > 0.0 else 0.0), lam


@_jit_nz
def _add_offset(ca, cB, u, e):
    """e += a + B u (the learned correction at u)."""
    k, m = cB.shape
    for i in range(k):
        s = ca[i]
        for j in range(m):
            s += cB[i, j] * u[j]
        e[i] += s


@_jit_nz
def _robust(target, margin):
    """``mismatch.robust_target``: the target tightened by the margin."""
    if not margin > 0.0:
        return target
    r = math.sqrt(target if target > 0.0 else 0.0) - margin
    return r * r if r > 0.0 else -(r * r)


@_jit
def _settle(kind, mp, P, dt, x, e_x, Je, u, e_pred, PG, target, tol, lo, hi, u_s, x_s, e_s, grad, S, learned, ca,
            cB):
    """``SampledCondition._settle``: 0 iterate on, 1 keep u, 2 moved to u_s (x_s, e_s its prediction;
    ``learned``: corrected by a + B u)."""
    k, m = PG.shape
    excess = _quad(P, e_pred) - target
    g2 = 0.0
    for j in range(m):
        s = 0.0
        for i in range(k):
            s += e_pred[i] * PG[i, j]
        grad[j] = 2.0 * s if lo[j] < u[j] < hi[j] else 0.0
        g2 += grad[j] * grad[j]
    if not g2 > 0.0 or abs(excess) > tol * math.sqrt(g2):
        return 0
    if excess <= 0.0:
        return 1
    step = (1.0 + 1e-3) * excess / g2
    for j in range(m):
        u_s[j] = _clip(u[j] - step * grad[j], lo[j], hi[j])
    _step(kind, mp, x, u_s, dt, x_s, S)
    _err_near(e_x, Je, x, x_s, e_s)
    if learned:
        _add_offset(ca, cB, u_s, e_s)
    if _quad(P, e_s) > target:
        return 0
    return 2


@_jit
def _sensitivity(kind, mp, P, dt, fd, x, Je, u_ref, x_pred, G, PG, H, cols, u_j, x_j, S, learned, cB):
    """G = de_pred/du at u_ref by forward differences (``SampledCondition.predict_jacobian``), plus
    the learned correction's B where ``learned``, PG = P G and H = G'PG / dt into the arrays; False
    where H exceeds :data:`LARGE`."""
    k, n = Je.shape
    m = u_ref.shape[0]
    for j in range(m):
        u_j[:] = u_ref
        u_j[j] += fd[j]
        _step(kind, mp, x, u_j, dt, x_j, S)
        for i in range(n):
            cols[i, j] = (x_j[i] - x_pred[i]) / fd[j]
    for i in range(k):
        for j in range(m):
            s = 0.0
            for r in range(n):
                s += Je[i, r] * cols[r, j]
            G[i, j] = s + cB[i, j] if learned else s
    for i in range(k):
        for j in range(m):
            s = 0.0
            for r in range(k):
                s += P[i, r] * G[r, j]
            PG[i, j] = s
    for i in range(m):
        for j in range(m):
            s = 0.0
            for r in range(k):
                s += G[r, i] * PG[r, j]
            H[i, j] = s / dt
            if not abs(H[i, j]) < LARGE:
                return False
    return True


@_jit
def _sampled(kind, mp, P, dt, utol, fd, x, e_x, Je, V, eta, ub, w, k_eps, lo, hi, u, x_pred, W, learned, ca, cB,
             margin):
    """``SampledCondition._solve_rk4``: u and x_pred (the nominal prediction) into the arrays; returns
    (status, iterations, slack, lambda, v_next_pred). W: the workspace (:func:`workspace`);
    ``learned``: the prediction corrected by a + B u; ``margin``: the condition's tightening."""
    k = Je.shape[0]
    m = ub.shape[0]
    Sn, Sk, Sm, Smm, Si, Snm, Skm, _, _, _, _, _, _, _ = W
    S = Sn[0:5]
    target = _robust(math.exp(-eta * dt) * V, margin)
    u_ref, e_pred, e0 = Sm[16], Sk[1], Sk[2]
    for j in range(m):
        u_ref[j] = _clip(ub[j], lo[j], hi[j])
    _step(kind, mp, x, u_ref, dt, x_pred, S)
    _err_near(e_x, Je, x, x_pred, e_pred)
    if learned:
        _add_offset(ca, cB, u_ref, e_pred)
    v_ref = _quad(P, e_pred)
    if v_ref <= target:
        u[:] = u_ref
        return OK, 1, 0.0, 0.0, v_ref
    G, PG, H = Skm[0], Skm[1], Smm[4]
    if not _sensitivity(kind, mp, P, dt, fd, x, Je, u_ref, x_pred, G, PG, H, Snm[1], Sm[17], Sn[5], S, learned,
                        cB):
        return PYTHON, 0, 0.0, 0.0, 0.0
    d, V_eig = Sm[20], Smm[5]
    diagonal, pd, abs_sum = _curvature(H, d, V_eig, Smm[3])
    h, u_s, x_s, e_s = Sm[19], Sm[18], Sn[6], Sk[3]
    hint, slack, lam, iterations = -1.0, 0.0, 0.0, 0
    for it in range(1, SAMPLED_MAX_ITER + 1):
        iterations = it
        for i in range(k):
            s = 0.0
            for j in range(m):
                s += G[i, j] * u_ref[j]
            e0[i] = e_pred[i] - s
        for j in range(m):
            s = 0.0
            for i in range(k):
                s += e0[i] * PG[i, j]
            h[j] = s / dt
        c = (_quad(P, e0) - target) / dt
        if not abs(c) < LARGE:
            return PYTHON, 0, 0.0, 0.0, 0.0
        status, slack, lam = _solve_sampled(ub, H, h, c, diagonal, pd, abs_sum, d, V_eig, lo, hi, w, k_eps, hint, u,
                                            Sm, Smm, Si)
        if status != OK:
            return status, 0, 0.0, 0.0, 0.0
        _step(kind, mp, x, u, dt, x_pred, S)
        _err_near(e_x, Je, x, x_pred, e_pred)
        if learned:
            _add_offset(ca, cB, u, e_pred)
        moved = 0.0
        for j in range(m):
            moved = max(moved, abs(u[j] - u_ref[j]))
        if moved <= utol:
            break
        if 0.0 < lam < k_eps:
            settled = _settle(kind, mp, P, dt, x, e_x, Je, u, e_pred, PG, target, utol, lo, hi, u_s, x_s, e_s,
                              Sm[21], S, learned, ca, cB)
            if settled == 2:
                u[:] = u_s
                x_pred[:] = x_s
                e_pred[:] = e_s
            if settled != 0:
                break
        if lam > 0.0:
            hint = lam
        u_ref[:] = u
    return OK, iterations, slack, lam, _quad(P, e_pred)


@_jit_nz
def _linearise(kind, mp, P, x, e, Je, Lg, W):
    """``Linearisation.at``: e, de/dx and L_gV into the arrays; returns (V, L_fV, whether a value
    is beyond :data:`LARGE` or not finite)."""
    k, n = Je.shape
    m = Lg.shape[0]
    Sn, Sk, Sm, _, _, Snm, _, _, _, _, _, _, _, _ = W
    f, g, zero, grad_e, grad_x = Sn[7], Snm[0], Sm[15], Sk[4], Sn[8]
    zero[:] = 0.0
    _error(kind, x, e, Je)
    _rhs(kind, mp, x, zero, f)
    _input_matrix(kind, mp, x, g)
    V = 0.0
    for i in range(k):
        s = 0.0
        for j in range(k):
            s += 2.0 * P[i, j] * e[j]
        grad_e[i] = s
        V += s * e[i]
    V = 0.5 * V
    Lf = 0.0
    for j in range(n):
        s = 0.0
        for i in range(k):
            s += grad_e[i] * Je[i, j]
        grad_x[j] = s
        Lf += s * f[j]
    big = not (abs(V) < LARGE and abs(Lf) < LARGE)
    for j in range(m):
        s = 0.0
        for i in range(n):
            s += grad_x[i] * g[i, j]
        Lg[j] = s
        big = big or not abs(s) < LARGE
    for i in range(n):
        big = big or not abs(x[i]) < LARGE
    return V, Lf, big


@_jit_nz
def _beyond(a):
    """Whether an entry of ``a`` is not finite or beyond :data:`LARGE` in magnitude."""
    out = False
    for i in range(a.shape[0]):  # a loop rather than any() over a generator, which numba does not compile
        out = out or not abs(a[i]) < LARGE
    return out


# ----------------------------------------------------------------------------- the learned mismatch model
#: The noise estimate's bins: decades of V, the first [1e-10, 1e-9) (and below), the last from 1e5.
MM_BINS = 16
MM_BIN_LOW = -10
#: an effective count of normalised innovations in a bin before it speaks for its decade of V
MM_BIN_MIN = 5.0
#: Layout of a mismatch model's state ``M`` (float64, :mod:`sacclf_core.safety.mismatch`): a header
#: [p, k, m, q, r, n_eff, n_sigma, updates, the MM_BINS bins' sums of z^2, their effective counts],
#: the q rows of G0 that are features, then W (k, p), the Cholesky factor L (p, p) of the
#: information matrix, the information matrix (p, p) and the moment matrix (p, k), each row-major.
MM_HEAD = 8 + 2 * MM_BINS
#: the floor added to V in the residual's scale s(x)^2 = V(e(x)) + MM_V0 (V's units)
MM_V0 = 1e-8
#: normalised innovations the noise estimate needs before the model acts (an effective count)
MM_MIN_SIGMA = 10.0


@_jit_nz
def _mm_parts(M):
    """The views of ``M``: (rows (q), W (k, p), L (p, p), information (p, p), moments (p, k))."""
    p, k, q = int(M[0]), int(M[1]), int(M[3])
    o = MM_HEAD
    rows = M[o:o + q]
    o += q
    W = M[o:o + k * p].reshape((k, p))
    o += k * p
    L = M[o:o + p * p].reshape((p, p))
    o += p * p
    Lam = M[o:o + p * p].reshape((p, p))
    o += p * p
    Mom = M[o:o + p * k].reshape((p, k))
    return rows, W, L, Lam, Mom


@_jit
def _mm_features(kind, mp, dt, fd, x, e, Je, rows, phi0, Phi1, u0, xb, xj, cols, S):
    """The built-in feature family at x: phi0 = [1, e, 0 (q)] and Phi1, zero but for its last q rows,
    G0[rows] with G0 = de/dx dF(x, 0)/du the nominal step's sensitivity to the command at u = 0 (by
    forward differences with steps ``fd``), so that psi(x, u) = phi0 + Phi1 u = [1, e, (G0 u)[rows]].
    Scratch: u0 (m), xb, xj (n), cols (n, m), S (5, n)."""
    k, n = Je.shape
    m = u0.shape[0]
    q = rows.shape[0]
    phi0[0] = 1.0
    for i in range(k):
        phi0[1 + i] = e[i]
    for a in range(q):
        phi0[1 + k + a] = 0.0
    Phi1[:, :] = 0.0
    u0[:] = 0.0
    _step(kind, mp, x, u0, dt, xb, S)
    for j in range(m):
        u0[:] = 0.0
        u0[j] = fd[j]
        _step(kind, mp, x, u0, dt, xj, S)
        for i in range(n):
            cols[i, j] = (xj[i] - xb[i]) / fd[j]
    for a in range(q):
        i = int(rows[a])
        for j in range(m):
            s = 0.0
            for r in range(n):
                s += Je[i, r] * cols[r, j]
            Phi1[1 + k + a, j] = s


@_jit
def _mm_correct(M, phi0, Phi1, V, umax, learn, kappa, bound_p, a, B, y, col):
    """The correction at x: its offset ``a`` (k) and input matrix ``B`` (k, m), so that the corrected
    prediction of e(x_next) is the nominal one plus a + B u, and the margin in sqrt(V) units.

    The learned model acts (``learn``) once its noise estimate has :data:`MM_MIN_SIGMA` samples. Its
    margin is kappa sigma(V) s(x) sqrt(1 + w^2): sigma(V)^2 the noise estimate at V = V(e(x))
    (:func:`_mm_sigma2`), s(x)^2 = V + :data:`MM_V0`, and w = |L^-1 psi(x, u)| bounded over the
    box (``umax``: the
    largest |u_j| in it) by the triangle inequality. With a bound (``bound_p`` >= 0, in sqrt(V)
    units), the nominal model and the bound are used where the learned margin is not smaller.

    Returns (margin, kind): kind 0 nominal model without margin, 1 learned model, 2 nominal model
    with the bound's margin. Scratch: y, col (p)."""
    p, k, m = int(M[0]), int(M[1]), int(M[2])
    for i in range(k):
        a[i] = 0.0
        for j in range(m):
            B[i, j] = 0.0
    learned = learn and M[6] >= MM_MIN_SIGMA
    m_l = math.inf
    if learned:
        _, W, L, _, _ = _mm_parts(M)
        _forward(L, p, phi0, y)
        s = 0.0
        for i in range(p):
            s += y[i] * y[i]
        w = math.sqrt(s)
        for j in range(m):
            for i in range(p):
                col[i] = Phi1[i, j]
            _forward(L, p, col, y)
            s = 0.0
            for i in range(p):
                s += y[i] * y[i]
            w += umax[j] * math.sqrt(s)
        m_l = kappa * math.sqrt(_mm_sigma2(M, V) * (V + MM_V0) * (1.0 + w * w))
    if bound_p >= 0.0 and not m_l < bound_p:
        return bound_p, 2
    if not learned:
        return 0.0, 0
    for i in range(k):
        s = 0.0
        for c in range(p):
            s += W[i, c] * phi0[c]
        a[i] = s
        for j in range(m):
            s = 0.0
            for c in range(p):
                s += W[i, c] * Phi1[c, j]
            B[i, j] = s
    return m_l, 1


@_jit
def _mm_update(M, psi, rho, V, lam, prior, P, y, col, sol):
    """One transition into the model: psi (p) its features, rho (k) the nominal model's one-step
    error of e(x_next), V = V(e(x)) and s2 = V + :data:`MM_V0` its scale s(x)^2. Information form
    with forgetting towards the prior,

        Lambda <- lam Lambda + (1 - lam) prior I + psi psi' / s2,   Mom <- lam Mom + psi rho' / s2,

    then W' = Lambda^-1 Mom (Cholesky). Once the model has seen p transitions, the normalised
    innovation z^2 = |nu|_P^2 / (s2 (1 + |L^-1 psi|^2)), nu = rho - W psi before the update, enters
    the noise estimate of V's decade (:func:`_mm_noise`). Returns |nu|_P^2 / s2.
    Scratch: y, col, sol (p)."""
    p, k = int(M[0]), int(M[1])
    s2 = V + MM_V0
    _, W, L, Lam, Mom = _mm_parts(M)
    nu2 = 0.0
    for i in range(k):
        s = 0.0
        for c in range(p):
            s += W[i, c] * psi[c]
        col[i] = rho[i] - s  # the innovation nu (col holds p >= k entries)
    for i in range(k):
        s = 0.0
        for j in range(k):
            s += P[i, j] * col[j]
        nu2 += col[i] * s
    _forward(L, p, psi, y)
    w2 = 0.0
    for i in range(p):
        w2 += y[i] * y[i]
    if M[5] >= p:  # the noise estimate starts once the fit is determined
        _mm_noise(M, nu2 / (s2 * (1.0 + w2)), V, lam)
    M[5] = lam * M[5] + 1.0
    for i in range(p):
        for j in range(p):
            Lam[i, j] = lam * Lam[i, j] + psi[i] * psi[j] / s2
        Lam[i, i] += (1.0 - lam) * prior
        for c in range(k):
            Mom[i, c] = lam * Mom[i, c] + psi[i] * rho[c] / s2
    if not _cholesky(Lam, p, L):  # not reached: the prior keeps it positive definite
        return math.nan
    for c in range(k):
        for i in range(p):
            col[i] = Mom[i, c]
        _cho_solve(L, p, col, sol)
        for i in range(p):
            W[c, i] = sol[i]
    M[7] += 1.0
    return nu2 / s2


@_jit_nz
def _mm_bin(V):
    """The noise bin of V: its decade, from :data:`MM_BIN_LOW`, clamped to the bins."""
    b = math.floor(math.log10(V)) - MM_BIN_LOW if V > 0.0 else 0
    return 0 if b < 0 else (MM_BINS - 1 if b >= MM_BINS else b)


@_jit_nz
def _mm_noise(M, z2, V, lam):
    """z^2 into the noise estimate: every bin's sums and counts forget by lam, V's bin takes z^2."""
    M[6] = lam * M[6] + 1.0
    for b in range(MM_BINS):
        M[8 + b] *= lam
        M[8 + MM_BINS + b] *= lam
    b = _mm_bin(V)
    M[8 + b] += z2
    M[8 + MM_BINS + b] += 1.0


@_jit_nz
def _mm_sigma2(M, V):
    """The noise estimate at V: the mean z^2 of V's decade, or where that bin has fewer than
    :data:`MM_BIN_MIN` samples, of the nearest bin that has them (the one above on a tie)."""
    b = _mm_bin(V)
    for d in range(MM_BINS):
        for c in (b + d, b - d):
            if 0 <= c < MM_BINS and M[8 + MM_BINS + c] >= MM_BIN_MIN:
                return M[8 + c] / M[8 + MM_BINS + c]
    return 0.0


@_jit_nz
def mm_sigma2(M, V):
    """:func:`_mm_sigma2` for Python."""
    return _mm_sigma2(M, V)


@_jit
def mismatch_correction(M, phi0, Phi1, V, umax, learn, kappa, bound_p, out):
    """:func:`_mm_correct` for the Python path: out = [margin, kind, a (k), B (k*m, row-major)]."""
    p, k, m = int(M[0]), int(M[1]), int(M[2])
    a = np.empty(k)
    B = np.empty((k, m))
    margin, kind = _mm_correct(M, phi0, Phi1, V, umax, learn, kappa, bound_p, a, B, np.empty(p), np.empty(p))
    out[0], out[1] = margin, kind
    out[2:2 + k] = a
    for i in range(k):
        for j in range(m):
            out[2 + k + i * m + j] = B[i, j]


@_jit
def mismatch_update(M, psi, rho, V, lam, prior, P):
    """:func:`_mm_update` for the Python path (features computed there); returns |nu|_P^2 / s^2."""
    p = int(M[0])
    return _mm_update(M, psi, rho, V, lam, prior, P, np.empty(p), np.empty(max(p, int(M[1]))), np.empty(p))


# ----------------------------------------------------------------------------- one row, many rows
@_jit_nz
def workspace(C):
    """The scratch arrays of :func:`_row` for the constants C, allocated once per call or batch:
    (S_n (10, n), S_k (6, k), S_m (24, m), S_mm (6, m, m), S_i (2, m) int, S_nm (2, n, m),
    S_km (2, k, m), de/dx (k, n), breakpoints (2m + 1), the learned model's S_p (4, 1 + 2k),
    Phi1 (1 + 2k, m), B (k, m), S_g (2, m) and the learned correction's last result (:func:`_model`,
    empty)) and P (k, k). Each function takes fixed rows of them."""
    n, m, k = int(C[1]), int(C[2]), int(C[3])
    o = HEAD + 5 * m
    P = np.empty((k, k))
    for i in range(k):
        for j in range(k):
            P[i, j] = C[o + i * k + j]
    pm = 1 + 2 * k
    return (np.empty((10, n)), np.empty((6, k)), np.empty((24, m)), np.empty((6, m, m)), np.zeros((2, m), np.int64),
            np.empty((2, n, m)), np.empty((2, k, m)), np.empty((k, n)), np.empty(2 * m + 1), np.empty((4, pm)),
            np.empty((pm, m)), np.empty((k, m)), np.empty((2, m)), np.zeros(MODEL_KEY + n + k + k * m)), P


#: the entries of the learned correction's last result (workspace W[13]) before its x: whether it
#: holds one, learn, kappa, bound_p, the model's three counters (M[5:8]; every update changes
#: M[7]), the margin and the kind; then x (n), a (k) and B (k, m)
MODEL_KEY = 9


@_jit_nz
def _model_cached(Z, M, x, learn, kappa, bound_p):
    """Whether Z holds the correction of the model M (at the same counters) at exactly x."""
    if Z[0] != 1.0 or Z[1] != (1.0 if learn else 0.0) or Z[2] != kappa or Z[3] != bound_p:
        return False
    if Z[4] != M[5] or Z[5] != M[6] or Z[6] != M[7]:
        return False
    same = True
    for i in range(x.shape[0]):
        same = same and Z[MODEL_KEY + i] == x[i]
    return same


@_jit_nz
def _model(C, M, W, x, e, Je, V, learn, kappa, bound_p):
    """The learned correction and the margin at x (e and de/dx from :func:`_linearise`): a into
    S_k[5], B into W[11]; returns (status, margin, kind) with kind as
    ``_mm_correct``'s. PYTHON: M is not of the built-in feature family for these constants.

    The result is kept in W[13], and a second call at the same x with the same model (its update
    counter unchanged) and settings copies it: a rollout step asks at its state for the condition's
    features and then for the filter's step (:func:`rollout`)."""
    k, m, n = int(C[3]), int(C[2]), x.shape[0]
    if int(M[1]) != k or int(M[2]) != m or int(M[4]) != 0 or int(M[0]) != 1 + k + int(M[3]):
        return PYTHON, 0.0, 0
    Sp, Phi1, cB, Sg, Z = W[9], W[10], W[11], W[12], W[13]
    ca = W[1][5]
    o = MODEL_KEY + n
    if _model_cached(Z, M, x, learn, kappa, bound_p):
        for i in range(k):
            ca[i] = Z[o + i]
            for j in range(m):
                cB[i, j] = Z[o + k + i * m + j]
        return OK, Z[7], int(Z[8])
    umax = Sg[0]
    for j in range(m):
        a_lo, a_hi = abs(C[HEAD + j]), abs(C[HEAD + m + j])
        umax[j] = a_hi if a_hi > a_lo else a_lo
    rows = M[MM_HEAD:MM_HEAD + int(M[3])]
    _features_at(C, x, e, Je, rows, Sp[0], Phi1, W)
    margin, kind = _mm_correct(M, Sp[0], Phi1, V, umax, learn, kappa, bound_p, ca, cB, Sp[1], Sp[2])
    Z[0], Z[1], Z[2], Z[3] = 1.0, 1.0 if learn else 0.0, kappa, bound_p
    Z[4], Z[5], Z[6], Z[7], Z[8] = M[5], M[6], M[7], margin, kind
    for i in range(n):
        Z[MODEL_KEY + i] = x[i]
    for i in range(k):
        Z[o + i] = ca[i]
        for j in range(m):
            Z[o + k + i * m + j] = cB[i, j]
    return OK, margin, kind


@_jit
def _features_at(C, x, e, Je, rows, phi0, Phi1, W):
    """:func:`_mm_features` with the constants' model, dt and difference steps (scratch from W)."""
    m, k, n_par = int(C[2]), int(C[3]), int(C[6])
    o = HEAD + 5 * m
    _mm_features(int(C[0]), C[o + k * k:o + k * k + n_par], C[4], C[HEAD + 4 * m:HEAD + 5 * m], x, e, Je, rows, phi0,
                 Phi1, W[2][22], W[0][5], W[0][6], W[5][1], W[0][0:5])


@_jit_nz
def _corrected(P, e, Lf, Lg, ca, cB, V, dt, margin, kind, Lg_c):
    """``Linearisation.corrected``: L_gV of the corrected model into Lg_c; returns (L_fV, tightening)."""
    k, m = cB.shape
    if kind == 0:
        for j in range(m):
            Lg_c[j] = Lg[j]
        return Lf, 0.0
    sa = 0.0
    for i in range(k):
        g = 0.0
        for r in range(k):
            g += 2.0 * P[i, r] * e[r]
        sa += g * ca[i]
    Lf_c = Lf + sa / dt
    for j in range(m):
        sb = 0.0
        for i in range(k):
            g = 0.0
            for r in range(k):
                g += 2.0 * P[i, r] * e[r]
            sb += g * cB[i, j]
        Lg_c[j] = Lg[j] + sb / dt
    return Lf_c, 2.0 * math.sqrt(V if V > 0.0 else 0.0) * margin / dt


@_jit_nz
def _row(C, P, W, x, u_rl, u_prev, k_eta, eta0, beta, k_eps, sampled, M, learn, kappa, bound_p, out):
    """One filter step into ``out`` (:data:`OUT_FIELDS`, u, x_pred, the correction's offset): what
    ``CLFQPFilter.filter`` computes between its input checks and its result. P and W from
    :func:`workspace`; M the learned model (``learn``: it may act; ``kappa``, ``bound_p`` its margin's)."""
    kind, n, m, k = int(C[0]), int(C[1]), int(C[2]), int(C[3])
    dt, utol, n_par = C[4], C[5], int(C[6])
    o = HEAD
    lo, hi, lo_ok, hi_ok, fd = C[o:o + m], C[o + m:o + 2 * m], C[o + 2 * m:o + 3 * m], C[o + 3 * m:o + 4 * m], \
        C[o + 4 * m:o + 5 * m]
    o += 5 * m
    mp = C[o + k * k:o + k * k + n_par]
    u, x_pred, offset = out[N_OUT:N_OUT + m], out[N_OUT + m:N_OUT + m + n], out[N_OUT + m + n:N_OUT + m + n + k]
    out[:N_OUT] = 0.0
    x_pred[:] = math.nan
    offset[:] = math.nan
    e, Je, Lg = W[1][0], W[7], W[2][13]
    V, Lf, big = _linearise(kind, mp, P, x, e, Je, Lg, W)
    if big or _beyond(u_rl) or _beyond(u_prev):
        out[0] = PYTHON
        return
    margin, corr = 0.0, 0
    if learn or bound_p >= 0.0:
        status, margin, corr = _model(C, M, W, x, e, Je, V, learn, kappa, bound_p)
        if status != OK:
            out[0] = status
            return
    ca, cB, Lg_c = W[1][5], W[11], W[12][1]
    Lf_c, tight = _corrected(P, e, Lf, Lg, ca, cB, V, dt, margin, corr, Lg_c)
    eta = eta0 * (1.0 + k_eta)
    w = 1.0 + beta
    ub = W[2][14]
    for j in range(m):
        ub[j] = (u_rl[j] + beta * u_prev[j]) / w if beta > 0.0 else u_rl[j]
    iterations, v_next = 1, math.nan
    if sampled:
        status, iterations, slack, lam, v_next = _sampled(kind, mp, P, dt, utol, fd, x, e, Je, V, eta, ub, w, k_eps,
                                                           lo, hi, u, x_pred, W, corr == 1, ca, cB, margin)
        if status != OK:
            out[0] = status
            return
    else:
        slack, lam = _solve_affine(ub, Lg_c, Lf_c + eta * V + tight, lo, hi, w, k_eps, u, W[8])
    # check_into_box
    if not (0.0 <= slack < math.inf and math.isfinite(lam)):
        out[0] = PYTHON
        return
    clipped = False
    for j in range(m):
        if not lo_ok[j] <= u[j] <= hi_ok[j]:
            out[0] = PYTHON
            return
        if not lo[j] <= u[j] <= hi[j]:
            clipped = True
    if clipped:
        for j in range(m):
            u[j] = min(max(u[j], lo[j]), hi[j])
        x_pred[:] = math.nan
    du = dr = 0.0
    for j in range(m):
        du += Lg_c[j] * u[j]
        dr += Lg_c[j] * u_rl[j]
    size = 0.0
    if corr == 1:
        offset[:] = 0.0
        _add_offset(ca, cB, u, offset)
        size = math.sqrt(_quad(P, offset))
    out[1], out[2], out[3], out[4], out[5] = iterations, 1.0 if clipped else 0.0, slack, lam, V
    out[6], out[7], out[8], out[9], out[10] = Lf_c, Lf_c + du, Lf_c + dr, v_next, eta
    out[11], out[12], out[13] = margin, corr, size


@_jit_nz
def filter_one(C, x, u_rl, u_prev, k_eta, eta0, beta, k_eps, sampled, M, learn, kappa, bound_p, out):
    """One step (:func:`_row`) into the row ``out``."""
    W, P = workspace(C)
    _row(C, P, W, x, u_rl, u_prev, k_eta, eta0, beta, k_eps, sampled, M, learn, kappa, bound_p, out)


@_jit_nz
def filter_rows(C, X, U_rl, U_prev, K_eta, eta0, beta, k_eps, sampled, M, learn, kappa, bound_p, COLS, U, X_pred,
                OFF):
    """:func:`_row` for each row of X (N, n), U_rl and U_prev (N, m), K_eta (N,), its output row
    spread over COLS (N_OUT, N), one contiguous row per scalar of :data:`OUT_FIELDS`, U (N, m), the
    commands, X_pred (N, n) and OFF (N, k), the learned correction's offsets: the batch's result
    arrays as they stand, with no copy or gather. Every row uses the one learned model M.

    A row whose k_eta is not finite is handed back too (``filter()``'s own k_eta is always finite;
    the batch's comes from the caller, and ``filter_batch`` raises for it). Returns how many rows
    were handed back (status not ``OK``)."""
    W, P = workspace(C)
    m, n, k = U.shape[1], X_pred.shape[1], OFF.shape[1]
    out = np.empty(N_OUT + m + n + k)
    back = 0
    for i in range(X.shape[0]):
        if math.isfinite(K_eta[i]):
            _row(C, P, W, X[i], U_rl[i], U_prev[i], K_eta[i], eta0, beta, k_eps, sampled, M, learn, kappa, bound_p,
                 out)
        else:
            out[0] = PYTHON
        back += out[0] != OK
        for j in range(N_OUT):
            COLS[j, i] = out[j]
        for j in range(m):
            U[i, j] = out[N_OUT + j]
        for j in range(n):
            X_pred[i, j] = out[N_OUT + m + j]
        for j in range(k):
            OFF[i, j] = out[N_OUT + m + n + j]
    return back


@_jit
def condition_model(C, x, u0, k_eta, eta0, sampled, M, learn, kappa, bound_p, out):
    """``CLFQPFilter.condition_model``: q(u) = u'Hu + 2h'u + c at ``x``, the sampled condition's built
    at ``u0`` (``SampledCondition.constraint``), into out = [status, c, h (m), H (m*m, row-major)]."""
    W, P = workspace(C)
    _condition_into(C, P, W, x, u0, k_eta, eta0, sampled, M, learn, kappa, bound_p, out)


@_jit
def _condition_into(C, P, W, x, u0, k_eta, eta0, sampled, M, learn, kappa, bound_p, out):
    """:func:`condition_model` with the workspace given."""
    kind, m, k = int(C[0]), int(C[2]), int(C[3])
    dt, n_par = C[4], int(C[6])
    o = HEAD + 5 * m
    mp, fd = C[o + k * k:o + k * k + n_par], C[HEAD + 4 * m:HEAD + 5 * m]
    Sn, Sk, Sm, _, _, Snm, Skm, Je, _, _, _, _, _, _ = W
    e, Lg = Sk[0], Sm[13]
    V, Lf, big = _linearise(kind, mp, P, x, e, Je, Lg, W)
    out[:] = 0.0
    if big or _beyond(u0):
        out[0] = PYTHON
        return
    margin, corr = 0.0, 0
    if learn or bound_p >= 0.0:
        status, margin, corr = _model(C, M, W, x, e, Je, V, learn, kappa, bound_p)
        if status != OK:
            out[0] = status
            return
    ca, cB, Lg_c = Sk[5], W[11], W[12][1]
    eta = eta0 * (1.0 + k_eta)
    h, H = out[2:2 + m], out[2 + m:2 + m + m * m].reshape((m, m))
    if not sampled:
        Lf_c, tight = _corrected(P, e, Lf, Lg, ca, cB, V, dt, margin, corr, Lg_c)
        for j in range(m):
            h[j] = 0.5 * Lg_c[j]
        out[1] = Lf_c + eta * V + tight
        return
    x_pred, e_pred, e0 = Sn[9], Sk[1], Sk[2]
    _step(kind, mp, x, u0, dt, x_pred, Sn[0:5])
    _err_near(e, Je, x, x_pred, e_pred)
    if corr == 1:
        _add_offset(ca, cB, u0, e_pred)
    G, PG = Skm[0], Skm[1]
    if not _sensitivity(kind, mp, P, dt, fd, x, Je, u0, x_pred, G, PG, H, Snm[1], Sm[17], Sn[5], Sn[0:5], corr == 1,
                        cB):
        out[0] = PYTHON
        return
    for i in range(k):
        s = 0.0
        for j in range(m):
            s += G[i, j] * u0[j]
        e0[i] = e_pred[i] - s
    for j in range(m):
        s = 0.0
        for i in range(k):
            s += e0[i] * PG[i, j]
        h[j] = s / dt
    out[1] = (_quad(P, e0) - _robust(math.exp(-eta * dt) * V, margin)) / dt


@_jit
def measure(C, x, u, k_eta, eta0, sampled, M, learn, kappa, bound_p, out):
    """``CLFQPFilter.measure`` (RK4 predictor): out = [status, V, vdot at u, q(u), v_next_pred]."""
    W, P = workspace(C)
    _measure_into(C, P, W, x, u, k_eta, eta0, sampled, M, learn, kappa, bound_p, out)


@_jit
def _measure_into(C, P, W, x, u, k_eta, eta0, sampled, M, learn, kappa, bound_p, out):
    """:func:`measure` with the workspace given."""
    kind, m, k = int(C[0]), int(C[2]), int(C[3])
    dt, n_par = C[4], int(C[6])
    o = HEAD + 5 * m
    mp = C[o + k * k:o + k * k + n_par]
    Sn, Sk, Sm, _, _, _, _, Je, _, _, _, _, _, _ = W
    e, Lg = Sk[0], Sm[13]
    V, Lf, big = _linearise(kind, mp, P, x, e, Je, Lg, W)
    out[:] = 0.0
    if big or _beyond(u):
        out[0] = PYTHON
        return
    margin, corr = 0.0, 0
    if learn or bound_p >= 0.0:
        status, margin, corr = _model(C, M, W, x, e, Je, V, learn, kappa, bound_p)
        if status != OK:
            out[0] = status
            return
    ca, cB, Lg_c = Sk[5], W[11], W[12][1]
    Lf_c, tight = _corrected(P, e, Lf, Lg, ca, cB, V, dt, margin, corr, Lg_c)
    eta = eta0 * (1.0 + k_eta)
    du = 0.0
    for j in range(m):
        du += Lg_c[j] * u[j]
    out[1], out[2] = V, Lf_c + du
    if not sampled:
        out[3], out[4] = Lf_c + du + eta * V + tight, math.nan
        return
    x_pred, e_pred = Sn[9], Sk[1]
    _step(kind, mp, x, u, dt, x_pred, Sn[0:5])
    _err_near(e, Je, x, x_pred, e_pred)
    if corr == 1:
        _add_offset(ca, cB, u, e_pred)
    v_pred = _quad(P, e_pred)
    out[3], out[4] = (v_pred - _robust(math.exp(-eta * dt) * V, margin)) / dt, v_pred


@_jit
def mismatch_observe(C, M, x, u, x_next, x_pred, lam, prior):
    """``MismatchModel.update`` for a compiled model: the transition x -> x_next under u into M, with
    ``x_pred`` the nominal prediction (NaN: predicted here). Returns |nu|_P^2 / s^2, or NaN where a
    value is not finite or beyond :data:`LARGE` (nothing fitted)."""
    W, P = workspace(C)
    return _observe_into(C, P, W, M, x, u, x_next, x_pred, lam, prior)


@_jit
def _observe_into(C, P, W, M, x, u, x_next, x_pred, lam, prior):
    """:func:`mismatch_observe` with the workspace given."""
    kind, n, m, k = int(C[0]), int(C[1]), int(C[2]), int(C[3])
    dt, n_par = C[4], int(C[6])
    o = HEAD + 5 * m
    mp = C[o + k * k:o + k * k + n_par]
    Sn, Sk, Sm, _, _, _, _, Je, _, Sp, Phi1, _, _, _ = W
    e, Lg = Sk[0], Sm[13]
    V, _, big = _linearise(kind, mp, P, x, e, Je, Lg, W)
    if big or _beyond(u) or _beyond(x_next) or int(M[4]) != 0 or int(M[0]) != 1 + k + int(M[3]):
        return math.nan
    xp = Sn[9]
    if math.isnan(x_pred[0]):
        _step(kind, mp, x, u, dt, xp, Sn[0:5])
    else:
        xp[:] = x_pred
    rho = Sk[3]
    for i in range(k):
        s = 0.0
        for j in range(n):
            s += Je[i, j] * (x_next[j] - xp[j])
        rho[i] = s
    if _beyond(rho):
        return math.nan
    rows = M[MM_HEAD:MM_HEAD + int(M[3])]
    _features_at(C, x, e, Je, rows, Sp[0], Phi1, W)
    psi = Sp[3]
    for c in range(int(M[0])):
        s = Sp[0][c]
        for j in range(m):
            s += Phi1[c, j] * u[j]
        psi[c] = s
    return _mm_update(M, psi, rho, V, lam, prior, P, Sp[0], Sp[1], Sp[2])


# ----------------------------------------------------------------------------- a whole evaluation
#: entries of the true plant's parameters ``tp`` (``ControlEnv`` integrates ``true_dynamics``):
#: NCT [biased, weak actuator, actuator gain, drift, drift coefficient]; the satellite [biased,
#: torque, its disturbance (3), inertia, the true inertia (3)]; a flag is 1.0 where the bias has the term
PLANT_SIZE = {NCT: 5, SATELLITE: 9}
#: the episode row of :func:`rollout`: its status, then the sums ``EpisodeAccumulator`` keeps
EPISODE_FIELDS = ("status", "length", "cost_J", "return_", "violations", "slack_sum", "slack_steps",
                  "interventions", "du_sum", "eta_min", "eta_max", "final_V", "terminated")
N_EPISODE = len(EPISODE_FIELDS)
#: ``rollout``'s float settings, in order
ROLLOUT_FLOATS = ("eta0", "beta", "k_eps", "kappa", "bound_p", "omega_eta", "eps", "k_eta_min", "k_eta_max",
                  "lam", "prior", "rtol", "atol")
#: ``rollout``'s integer settings, in order: the filter or the monitor, the sampled condition, the
#: learned model may act, it fits the steps, the canonical observation, the condition's features in
#: it, the horizon, RK4 substeps, the observation entries the actor drops at its end, and the
#: policy: the MLP actor (0) or the state feedback u = sat(-K e(x)) (1)
ROLLOUT_INTS = ("filtered", "sampled", "learn", "fit", "canonical", "features", "horizon", "substeps", "drop",
                "linear")
#: the actor's activations (:func:`_actor`)
ACT_NONE, ACT_RELU, ACT_TANH = 0, 1, 2


@_jit_nz
def _plant_rhs(kind, mp, tp, x, u, out):
    """``true_dynamics``: the model's f + g u plus the plant's bias d(x, u), in its operations' order."""
    _rhs(kind, mp, x, u, out)
    if tp[0] == 0.0:
        return
    if kind == NCT:
        d1 = 0.0
        if tp[1] != 0.0:
            d1 += (tp[2] - 1.0) * ((math.cos(2.0 * x[0]) + 2.0) * u[0])
        if tp[3] != 0.0:
            d1 += tp[4] * x[1]
        out[1] += d1
        return
    wx, wy, wz = x[4], x[5], x[6]
    J0, J1, J2 = mp[0], mp[1], mp[2]
    T0, T1, T2 = u[0], u[1], u[2]
    if tp[1] != 0.0:
        T0, T1, T2 = T0 + tp[2], T1 + tp[3], T2 + tp[4]
    A0, A1, A2 = (tp[6], tp[7], tp[8]) if tp[5] != 0.0 else (J0, J1, J2)
    a0, a1, a2 = A0 * wx, A1 * wy, A2 * wz
    h0, h1, h2 = J0 * wx, J1 * wy, J2 * wz
    out[4] += (T0 - (wy * a2 - wz * a1)) / A0 - (u[0] - (wy * h2 - wz * h1)) * (1.0 / J0)
    out[5] += (T1 - (wz * a0 - wx * a2)) / A1 - (u[1] - (wz * h0 - wx * h2)) * (1.0 / J1)
    out[6] += (T2 - (wx * a1 - wy * a0)) / A2 - (u[2] - (wx * h1 - wy * h0)) * (1.0 / J2)


@_jit_nz
def _state_cost(kind, x):
    """The systems' ``state_cost``, r_e(x)."""
    if kind == NCT:
        return x[0] * x[0] + x[1] * x[1]
    return x[0] * x[0] + x[1] * x[1] + x[2] * x[2] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6]


@_jit_nz
def _diverged(kind, x):
    """The systems' ``is_diverged``."""
    big = 0.0
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return True
        if kind == NCT or i >= 4:
            big = max(big, abs(x[i]))
    return big > 20.0


@_jit_nz
def _stage(x, h, k, y):
    """y = x + h k, an RK4 stage's point."""
    for i in range(x.shape[0]):
        y[i] = x[i] + h * k[i]


@_jit_nz
def _plant_step(kind, mp, tp, x, u, dt, substeps, S):
    """``ControlEnv._integrate``: RK4 on the true plant with the state cost's integral, x in place;
    returns the cost. S (5, n) scratch."""
    n = x.shape[0]
    k1, k2, k3, k4, y = S[0], S[1], S[2], S[3], S[4]
    h = dt / substeps
    h2, h6 = 0.5 * h, h / 6.0
    c = 0.0
    for _ in range(substeps):
        _plant_rhs(kind, mp, tp, x, u, k1)
        r1 = _state_cost(kind, x)
        _stage(x, h2, k1, y)
        _plant_rhs(kind, mp, tp, y, u, k2)
        r2 = _state_cost(kind, y)
        _stage(x, h2, k2, y)
        _plant_rhs(kind, mp, tp, y, u, k3)
        r3 = _state_cost(kind, y)
        _stage(x, h, k3, y)
        _plant_rhs(kind, mp, tp, y, u, k4)
        r4 = _state_cost(kind, y)
        for i in range(n):
            x[i] = x[i] + h6 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        c += h6 * (r1 + 2.0 * r2 + 2.0 * r3 + r4)
        _normalize(kind, x)
    return c


@_jit_nz
def _observation(kind, x, canonical, e, Je, obs):
    """``ControlEnv._obs``: [x (its canonical form), e(x)], clipped to +-100, as float32 into obs."""
    n, k = x.shape[0], e.shape[0]
    finite = True
    for i in range(n):
        finite = finite and math.isfinite(x[i])
    if finite:
        _error(kind, x, e, Je)
    else:
        e[:] = 0.0
    flip = canonical and finite and kind == SATELLITE and x[3] < 0.0
    for i in range(n + k):
        v = (-x[i] if flip and i < 4 else x[i]) if i < n else e[i - n]
        if math.isnan(v):
            v = 0.0
        obs[i] = np.float32(min(max(v, -100.0), 100.0))


@_jit
def _features(C, P, W, x, center, D, k_eta, eta0, sampled, M, learn, kappa, bound_p, cm, obs, start):
    """``constraint_features``: the condition at x as a quadratic in the normalised action, scaled to
    unit coefficients, into obs[start:] (float32). Returns the status (PYTHON: the Python path's)."""
    m = center.shape[0]
    size = m * (m + 1) // 2 + m + 1
    for i in range(size):
        obs[start + i] = np.float32(0.0)
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            obs[start + size - 1] = np.float32(1.0)
            return OK
    _condition_into(C, P, W, x, center, k_eta, eta0, sampled, M, learn, kappa, bound_p, cm)
    if cm[0] != OK:
        return PYTHON
    h, H = cm[2:2 + m], cm[2 + m:2 + m + m * m]
    c, ss, hh = 0.0, 0.0, 0.0
    o = start
    for i in range(m):
        hc = 0.0
        for j in range(m):
            hc += H[i * m + j] * center[j]
        hi = D[i] * (hc + h[i])
        c += center[i] * (hc + 2.0 * h[i])
        hh += hi * hi
        obs[start + size - 1 - m + i] = np.float32(hi)
        for j in range(m):
            Hs = H[i * m + j] * (D[i] * D[j])
            ss += Hs * Hs
            if j >= i:
                obs[o] = np.float32(Hs)
                o += 1
    c += cm[1]  # center' (H center + 2 h) + c0
    scale = math.sqrt(ss + 4.0 * hh + c * c)
    if not (scale > 1e-300 and math.isfinite(scale)):
        for i in range(size):
            obs[start + i] = np.float32(0.0)
        obs[start + size - 1] = np.float32(1.0 if c > 0.0 else -1.0)
        return OK
    obs[start + size - 1] = np.float32(c)
    s32 = np.float32(scale)
    for i in range(size):
        obs[start + i] = obs[start + i] / s32
    return OK


@_jit_nz
def _actor(NW, LT, obs, n_in, A, B):
    """The deterministic SAC actor, tanh of its MLP's mean, in float32: layer l of LT is [inputs,
    outputs, weights' offset in NW (transposed: (in, out), row-major), bias offset, activation].
    Output j sums its inputs in their order; the loop over outputs is innermost, which vectorises."""
    for i in range(n_in):
        A[i] = obs[i]
    src, dst = A, B
    zero = np.float32(0.0)
    for layer in range(LT.shape[0]):
        d_in, d_out, ow, ob, act = LT[layer, 0], LT[layer, 1], LT[layer, 2], LT[layer, 3], LT[layer, 4]
        for j in range(d_out):
            dst[j] = zero
        for i in range(d_in):
            xi = src[i]
            row = ow + i * d_out
            for j in range(d_out):
                dst[j] += xi * NW[row + j]
        for j in range(d_out):
            s = dst[j] + NW[ob + j]
            if act == ACT_RELU:
                s = s if s > zero or math.isnan(s) else zero
            elif act == ACT_TANH:
                s = np.tanh(s)
            dst[j] = s
        src, dst = dst, src
    return src


@_jit_nz
def _normalised(u, lo, hi):
    """``envs.unscale_action`` of one entry: the physical command u as a normalised action, clipped."""
    return min(max(2.0 * (u - lo) / (hi - lo) - 1.0, -1.0), 1.0)


@_jit_nz
def _physical(a, lo, hi):
    """``envs.scale_action`` of one entry, after the clip the wrapper and the env make: the
    normalised action a in physical units."""
    return lo + (min(max(a, -1.0), 1.0) + 1.0) * 0.5 * (hi - lo)


@_jit_nz
def _proposal(kind, linear, K, NW, LT, obs, n_in, A, B, a_low, a_high, lo, hi, x, e, Je, u_rl):
    """The policy's proposal in physical units into u_rl: the state feedback's normalised action
    (``state_feedback_controller``) or the actor's through SB3's unscale_action (float32), then the
    wrapper's clip and scale."""
    k, m = e.shape[0], u_rl.shape[0]
    if linear:
        _error(kind, x, e, Je)
        for j in range(m):
            s = 0.0
            for i in range(k):
                s += -K[j, i] * e[i]
            u_rl[j] = _normalised(min(max(s, lo[j]), hi[j]), lo[j], hi[j])
    else:
        a = _actor(NW, LT, obs, n_in, A, B)
        for j in range(m):
            u_rl[j] = float(a_low[j] + np.float32(0.5) * (a[j] + np.float32(1.0)) * (a_high[j] - a_low[j]))
    for j in range(m):
        u_rl[j] = _physical(u_rl[j], lo[j], hi[j])


@_jit_nz
def _applied(lo, hi, u, u_app):
    """The command the plant gets for the filter's u: ``normalized_action``, the env's scale and clip."""
    for j in range(u.shape[0]):
        u_app[j] = min(max(_physical(_normalised(u[j], lo[j], hi[j]), lo[j], hi[j]), lo[j]), hi[j])


@_jit_nz
def _control_cost(u, u_ref, R, dt):
    """(u - u_ref)' R (u - u_ref) dt, summed as numpy's ``du @ R @ du``."""
    m = u.shape[0]
    c = 0.0
    for j in range(m):
        s = 0.0
        for i in range(m):
            s += (u[i] - u_ref[i]) * R[i, j]
        c += s * (u[j] - u_ref[j])
    return c * dt


@_jit
def _learn_after(C, P, W, kind, mp, dt, out, x0, u, x, V, k_eta, sampled, fit, M, F, xp, e, e_x, Je):
    """``CLFQPFilter.observe`` after a filtered step x0 -> x under u (``out`` the filter's row): the
    learned model's fit and k_eta's law; returns V(x) and the new k_eta."""
    n, m, k = x.shape[0], u.shape[0], e.shape[0]
    eta0, omega, eps, k_min, k_max, lam, prior = F[0], F[5], F[6], F[7], F[8], F[9], F[10]
    clipped, v_next, corr = out[2] != 0.0, out[9], out[12]
    _error(kind, x, e, Je)
    V_next = _quad(P, e)
    if clipped or not sampled:
        _step(kind, mp, x0, u, dt, xp, W[0][0:5])
    else:
        for i in range(n):
            xp[i] = out[N_OUT + m + i]
    _error(kind, xp, e, Je)
    V_model = _quad(P, e)
    if corr == 1.0:
        if clipped or not sampled or not math.isfinite(v_next):
            _error(kind, x0, e_x, Je)
            _err_near(e_x, Je, x0, xp, e)
            for i in range(k):
                e[i] += out[N_OUT + m + n + i]
            V_model = _quad(P, e)
        else:
            V_model = v_next
    if fit:
        _observe_into(C, P, W, M, x0, u, x, xp, lam, prior)
    if omega > 0.0:
        target = (V_next - V_model) / dt / (eta0 * V + eps)
        if math.isfinite(target):
            k_eta = k_eta + (1.0 - math.exp(-omega * dt)) * (target - k_eta)
    return V_next, min(max(k_eta, k_min), k_max)


@_jit_nz
def _tally(row, steps, state_cost, cost, violated, slack, intervened, eta, V_next, u, u_last):
    """``EpisodeAccumulator.add``: one step into the episode row."""
    row[1] += 1.0
    row[2] += state_cost
    row[3] += -cost if math.isfinite(cost) else -1e6
    row[4] += 1.0 if violated else 0.0
    row[5] += slack
    row[6] += 1.0 if slack > 0.0 else 0.0
    row[7] += 1.0 if intervened else 0.0
    if steps > 1:
        for j in range(u.shape[0]):
            row[8] += abs(u[j] - u_last[j])
    u_last[:] = u
    row[9], row[10], row[11] = min(row[9], eta), max(row[10], eta), V_next


@_jit
def rollout(C, M0, X0, tp, F, I, u_prev0, u_ref, R, center, D, NW, LT, a_low, a_high, K, OUT):
    """Every episode of an evaluation from start states X0 (E, n), a deterministic MLP actor (NW,
    LT, :func:`_actor`) or the state feedback u = sat(-K e(x)) (K (m, k); ``LQRController`` and,
    with K = 0, ``ZeroController``) acting through the filter (``I[0]``) or under the monitor, as
    ``rollout_episodes`` steps ``CLFFilterWrapper`` / ``CLFMonitorWrapper`` on a ``ControlEnv``:
    the episode row of each into OUT (E, :data:`N_EPISODE`). Each episode starts from the learned
    model M0 (copied) and u_prev0, k_eta 0. An episode whose step the kernel hands back (status
    PYTHON) stops there, for the caller to run it on the Python path. F, I: :data:`ROLLOUT_FLOATS`,
    :data:`ROLLOUT_INTS`."""
    W, P = workspace(C)
    kind, n, m, k = int(C[0]), int(C[1]), int(C[2]), int(C[3])
    dt, n_par = C[4], int(C[6])
    mp = C[HEAD + 5 * m + k * k:HEAD + 5 * m + k * k + n_par]
    lo, hi = C[HEAD:HEAD + m], C[HEAD + m:HEAD + 2 * m]
    eta0, beta, k_eps, kappa, bound_p, rtol, atol = F[0], F[1], F[2], F[3], F[4], F[11], F[12]
    filtered, sampled, learn, fit = I[0] != 0, I[1] != 0, I[2] != 0, I[3] != 0
    canonical, features, horizon, substeps, drop, linear = I[4] != 0, I[5] != 0, I[6], I[7], I[8], I[9] != 0
    n_obs = n + k + (m * (m + 1) // 2 + m + 1 if features else 0)
    width = max(n_obs, np.max(LT[:, 1]))
    obs, A, B = np.empty(n_obs, np.float32), np.empty(width, np.float32), np.empty(width, np.float32)
    out, cm, meas = np.empty(N_OUT + m + n + k), np.empty(2 + m + m * m), np.empty(5)
    x, x0, xp, e, e_x, Je = np.empty(n), np.empty(n), np.empty(n), np.empty(k), np.empty(k), np.empty((k, n))
    u_rl, u_prev, u_rep, u_app, u_last = np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    S, M = np.empty((5, n)), np.empty_like(M0)
    for ep in range(X0.shape[0]):
        row = OUT[ep]
        row[:] = 0.0
        row[9], row[10], row[11] = math.inf, -math.inf, math.nan
        M[:] = M0
        W[13][0] = 0.0  # the correction kept from the last episode's model
        x[:] = X0[ep]
        u_prev[:] = u_prev0
        k_eta, status, steps = 0.0, OK, 0
        while status == OK:
            if not linear:
                _observation(kind, x, canonical, e, Je, obs)
            if features:
                status = _features(C, P, W, x, center, D, k_eta, eta0, sampled, M, learn, kappa, bound_p, cm, obs,
                                   n + k)
                if status != OK:
                    break
            _proposal(kind, linear, K, NW, LT, obs, n_obs - drop, A, B, a_low, a_high, lo, hi, x, e, Je, u_rl)
            if filtered:  # CLFFilterWrapper.step
                _row(C, P, W, x, u_rl, u_prev, k_eta, eta0, beta, k_eps, sampled, M, learn, kappa, bound_p, out)
                if out[0] != OK:
                    status = PYTHON
                    break
                slack, intervened, V, eta = out[3], out[4] > 0.0, out[5], out[10]
                u_rep[:] = out[N_OUT:N_OUT + m]
                u_prev[:] = u_rep
                _applied(lo, hi, u_rep, u_app)
            else:  # CLFMonitorWrapper.step
                _measure_into(C, P, W, x, u_rl, k_eta, eta0, sampled, M, learn, kappa, bound_p, meas)
                if meas[0] != OK:
                    status = PYTHON
                    break
                V, slack, eta, intervened = meas[1], max(0.0, meas[3]), eta0 * (1.0 + k_eta), False
                u_rep[:] = u_rl
                for j in range(m):
                    u_app[j] = min(max(u_rl[j], lo[j]), hi[j])
            x0[:] = x
            state_cost = _plant_step(kind, mp, tp, x, u_app, dt, substeps, S)
            cost = state_cost + _control_cost(u_app, u_ref, R, dt)
            steps += 1
            terminated = _diverged(kind, x)
            V_next, violated = math.nan, True
            if not terminated:
                if filtered:
                    V_next, k_eta = _learn_after(C, P, W, kind, mp, dt, out, x0, u_rep, x, V, k_eta, sampled, fit, M,
                                                 F, xp, e, e_x, Je)
                else:
                    _error(kind, x, e, Je)
                    V_next = _quad(P, e)
                violated = V_next > V * math.exp(-eta * dt) + rtol * V + atol
            _tally(row, steps, state_cost, cost, violated, slack, intervened, eta, V_next, u_rep, u_last)
            if terminated or steps >= horizon:
                row[12] = 1.0 if terminated else 0.0
                break
        row[0] = status
