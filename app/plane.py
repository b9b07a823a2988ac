"""The middle panel of any plant without a 3-D model: its trajectory in the plane of two of its states.

The dashboard draws the satellite in 3-D and NCT on its phase plane; every other system, whatever
its number of states, gets this view: the episode's trajectory and the current state in the plane
of two states, centred on the target x_d and scaled so that the start states fill it, with the CLF
level set through the episode's first state, {V(e) = V0}, drawn as the outline of its shadow on
the plane (every state of the sublevel set {V(e) <= V0} lies over that ellipse's inside, so the
trajectory stays within it while V decreases), and a caption naming the two states.

Which two states: the system's optional class attribute ``plane_states = (i, j)`` (0-based
indices into the state), else the first two. The shadow uses the CLF in state coordinates at the
target, V = (x - x_d)' E'PE (x - x_d) with E the error Jacobian at x_d; where that form is
singular (fewer error states than states), no level set is drawn.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sacclf_core.errors import ConfigError


@dataclass(frozen=True)
class PlaneView:
    """What :class:`app.scene.Scene` needs to draw a plant on a plane.

    Attributes:
        states: the indices of the two states drawn (horizontal, vertical).
        labels: their labels.
        center: (2,) the target's coordinates in them; the plane shows ``(x - center) * scale``.
        scale: (2,) scene units per state unit.
        P: (2, 2) the shadow's matrix: the outline of {V(e) <= V0} on the plane is ``y' P y = V0``
            (y = x - x_d in the two states); None where it cannot be drawn.
        caption: the view's one-line caption.
    """

    states: tuple[int, int]
    labels: tuple[str, str]
    center: np.ndarray
    scale: np.ndarray
    P: np.ndarray | None
    caption: str


def plane_states(system: Any) -> tuple[int, int]:
    """The two states a system is drawn in: its ``plane_states`` (validated), else (0, 1).

    Raises:
        ConfigError: ``plane_states`` is not two different indices of the state.
    """
    n = int(system.n)
    chosen = getattr(system, "plane_states", None)
    if chosen is None:
        return (0, 1) if n >= 2 else (0, 0)
    try:
        i, j = (int(v) for v in chosen)
    except (TypeError, ValueError):
        raise ConfigError(f"{system.name}: plane_states must be two state indices, got {chosen!r}") from None
    if not (0 <= i < n and 0 <= j < n and i != j):
        raise ConfigError(f"{system.name}: plane_states must be two different indices in [0, {n - 1}], got {chosen!r}")
    return i, j


def state_metric(system: Any, P: np.ndarray) -> np.ndarray:
    """The CLF's quadratic form in state coordinates at the target: E'PE, E = de/dx at x_d (n, n)."""
    xd = np.asarray(system.x_desired, dtype=np.float64)
    E = np.asarray(system.error_jacobian(xd), dtype=np.float64).reshape(len(P), len(xd))
    return E.T @ np.asarray(P, dtype=np.float64) @ E


def shadow(W: np.ndarray, states: tuple[int, int]) -> np.ndarray | None:
    """The matrix of the shadow of {y' W y <= 1} on the plane of coordinates ``states``:
    ((W^-1)[states, states])^-1; None unless W is symmetric positive definite."""
    W = 0.5 * (np.asarray(W, dtype=np.float64) + np.asarray(W, dtype=np.float64).T)
    w = np.linalg.eigvalsh(W)
    if not (np.all(np.isfinite(w)) and w.min() > 1e-12 * max(w.max(), 1e-300)):
        return None
    idx = list(states)
    M = np.linalg.inv(np.linalg.inv(W)[np.ix_(idx, idx)])
    return 0.5 * (M + M.T)


def plane_view(system: Any, P: np.ndarray, labels: tuple[str, ...] | None = None, samples: int = 256) -> PlaneView:
    """The plane of ``system`` with the CLF ``P``: its two states, frame, shadow and caption.

    ``labels``: the states' labels (default the system's ``state_labels``, else x1 .. xn). The
    scale puts the farthest of ``samples`` start states (``sample_initial_state``, seed 0), and the
    shadow of the level set of nine in ten of them, within 2 scene units of the centre in each
    direction.
    """
    n = int(system.n)
    names = tuple(labels or getattr(system, "state_labels", None) or (f"x{i + 1}" for i in range(n)))
    i, j = plane_states(system)
    idx = [i, j]
    center = np.asarray(system.x_desired, dtype=np.float64)[idx]
    rng = np.random.default_rng(0)
    x0 = np.array([np.asarray(system.sample_initial_state(rng), dtype=np.float64) for _ in range(samples)])
    spread = np.max(np.abs(x0[:, idx] - center), axis=0)
    M = None
    if len(P) == n:  # an error state per state: V in state coordinates near the target
        W = state_metric(system, P)
        M = shadow(W, (i, j))
    if M is not None:  # the level sets of most starts fit too: the shadow's half-widths at their 90th percentile V
        dx = x0 - np.asarray(system.x_desired, dtype=np.float64)
        v90 = float(np.percentile(np.einsum("si,ij,sj->s", dx, W, dx), 90))
        spread = np.maximum(spread, np.sqrt(max(v90, 0.0) * np.diag(np.linalg.inv(M))))
    scale = 2.0 / np.where(spread > 1e-9, spread, 1.0)
    a, b = _short(names[i]), _short(names[j])
    caption = f"{a} × {b}" if n == 2 else f"{a} × {b} (2 of {n} states)"
    return PlaneView((i, j), (a, b), center, scale, M, caption)


#: the longest state label the plane shows whole: with the caption's other words, 60 characters,
#: which fit the 330 px wide middle of a 1280 px window (about 5 px a character)
MAX_LABEL = 20


def _short(label: Any) -> str:
    text = str(label)
    return text if len(text) <= MAX_LABEL else text[:MAX_LABEL - 1] + "…"


__all__ = ["MAX_LABEL", "PlaneView", "plane_states", "plane_view", "shadow", "state_metric"]
