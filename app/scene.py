"""The 3-D scene: the satellite at the training environment's attitude, or a phase plane.

The satellite view draws the bus, panels and body axes at the latest attitude over the faint target
frame (geometry from ``static/satellite.json``); NCT and every other system get the phase plane,
seen from above, with the episode's trajectory and the CLF level set: NCT in its two states, any
other system in two of its states with the level set's shadow (:mod:`app.plane`). The
optional ghost is the plant flown by saturated LQR (:class:`app.learning.Ghost`). Quaternions are
stored scalar last and converted for viser by :func:`to_wxyz`. More: docs/design-notes.md#app.scene.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import viser

#: where ``satellite.json`` and ``help.md`` live; ``SACCLF_STATIC_DIR`` overrides (the Docker image sets it).
STATIC_DIR = Path(os.environ.get("SACCLF_STATIC_DIR", Path(__file__).resolve().parent.parent / "static"))

SATELLITE_NODE = "/satellite"
GHOST_NODE = "/ghost/satellite"
TRAJECTORY_NODE = "/phase/trajectory"
GHOST_TRAJECTORY_NODE = "/phase/ghost_trajectory"
#: the certified region's outline on the phase plane (dashed)
REGION_NODE = "/phase/region"
#: where the ghost satellite sits, scene units: above the training one as the default camera sees it
GHOST_OFFSET = (-0.8, 1.05, 2.7)
#: the default camera (position, look-at), and the one that frames both satellites when the ghost is on
CAMERA = ((3.2, -4.2, 2.6), (0.0, 0.0, 0.0))
CAMERA_WITH_GHOST = ((4.0, -5.2, 5.2), (-0.4, 0.5, 1.35))
#: the phase plane's camera: from above, far enough that the axes and their labels fit a 330 px wide
#: canvas (the middle of a 1280 px window between the two panels)
PLANE_CAMERA = ((0.0, -0.6, 12.5), (0.0, 0.0, 0.0))
_PHASE_SCALE = 1.0  # scene units per state unit on the phase plane


def static_path(name: str) -> Path:
    """Path of a dashboard asset; raises ``FileNotFoundError`` naming the directory searched."""
    path = STATIC_DIR / name
    if not path.is_file():
        raise FileNotFoundError(f"dashboard asset {name!r} not found in {STATIC_DIR} (set SACCLF_STATIC_DIR)")
    return path


def to_wxyz(q_scalar_last: np.ndarray) -> np.ndarray:
    """``[q0, q1, q2, q3]`` (scalar last) -> ``[w, x, y, z]``, normalised; identity if not finite."""
    q = np.asarray(q_scalar_last, dtype=np.float64)
    wxyz = np.array([q[3], q[0], q[1], q[2]])
    norm = float(np.linalg.norm(wxyz))
    if not math.isfinite(norm) or norm == 0.0:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return wxyz / norm


def ellipse_points(P: np.ndarray, level: float, n: int = 128) -> np.ndarray:
    """Points of the ellipse ``e' P e = level`` for a (2, 2) SPD ``P``; returns (n, 2)."""
    w, vecs = np.linalg.eigh(np.asarray(P, dtype=np.float64))
    theta = np.linspace(0.0, 2.0 * math.pi, n)
    circle = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    radii = np.sqrt(max(level, 0.0) / w)
    return (circle * radii) @ vecs.T


def polyline_segments(points: np.ndarray, z: float = 0.0) -> np.ndarray:
    """(N, 2) plane points -> (N - 1, 2, 3) line segments at height ``z``; (1, 2, 3) if N < 2."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 2)
    if len(pts) < 2:
        pts = np.zeros((2, 2), dtype=np.float32) if len(pts) == 0 else np.repeat(pts, 2, axis=0)
    xyz = np.concatenate([pts, np.full((len(pts), 1), z, dtype=np.float32)], axis=1)
    return np.stack([xyz[:-1], xyz[1:]], axis=1)


@dataclass(frozen=True)
class Geometry:
    """Satellite drawing parameters read from ``static/satellite.json``."""

    parts: tuple[tuple[str, tuple[float, float, float], tuple[float, float, float], tuple[int, int, int]], ...]
    body_axes_length: float
    target_axes_length: float

    @classmethod
    def load(cls, path: Path | None = None) -> Geometry:
        data: dict[str, Any] = json.loads((path or static_path("satellite.json")).read_text())
        parts: list[tuple[str, tuple[float, float, float], tuple[float, float, float], tuple[int, int, int]]] = []
        bus = data["bus"]
        parts.append(("bus", (0.0, 0.0, 0.0), tuple(bus["size"]), tuple(bus["color"])))
        for i, boom in enumerate(data.get("booms", [])):
            parts.append((f"boom{i}", tuple(boom["center"]), tuple(boom["size"]), tuple(boom["color"])))
        for i, panel in enumerate(data["panels"]):
            parts.append((f"panel{i}", tuple(panel["center"]), tuple(panel["size"]), tuple(panel["color"])))
        return cls(tuple(parts), float(data["body_axes_length"]), float(data["target_axes_length"]))  # type: ignore[arg-type]


class Scene:
    """Owns the scene nodes; :meth:`show_env` picks the view, :meth:`update` moves it.

    Args:
        server: the viser server whose (shared) scene is drawn.
        geometry: satellite drawing parameters; default ``static/satellite.json``.
    """

    def __init__(self, server: viser.ViserServer, geometry: Geometry | None = None) -> None:
        self.server = server
        self.geometry = geometry or Geometry.load()
        self.env: str | None = None
        #: what the scene draws: "satellite", "phase" (a two-state system) or "none"
        self.view = "satellite"
        self._center = np.zeros(2)
        self._scale = np.ones(2)
        self._states = (0, 1)
        self._P: np.ndarray | None = np.eye(2)
        self._v0 = float("nan")
        self.ghost_on = False
        scene = server.scene
        scene.set_up_direction("+z")
        server.initial_camera.position, server.initial_camera.look_at = CAMERA  # panels from above and the side
        self._build_satellite(scene)
        self._build_phase_plane(scene)

    # ------------------------------------------------------------------ construction
    def _build_satellite(self, scene: viser.SceneApi) -> None:
        g = self.geometry
        L = g.target_axes_length
        target = np.array([[[0, 0, 0], [L, 0, 0]], [[0, 0, 0], [0, L, 0]], [[0, 0, 0], [0, 0, L]]], dtype=np.float32)
        faint = np.array([[[250, 190, 190]] * 2, [[190, 240, 190]] * 2, [[190, 200, 250]] * 2], dtype=np.uint8)
        self.target = scene.add_line_segments("/target", target, faint, thickness=0.012)
        self.target_label = scene.add_label("/target/label", "target attitude (faint)", position=(0.0, 0.0, L + 0.1),
                                            font_screen_scale=0.8)
        self.satellite = scene.add_frame(SATELLITE_NODE, show_axes=False)
        for name, center, size, color in g.parts:
            # No shadows: a shadow-map pass doubles the cost of every frame in a software-rendered browser.
            scene.add_box(f"{SATELLITE_NODE}/{name}", color=color, dimensions=size, position=center,
                          cast_shadow=False, receive_shadow=False)
        scene.add_frame(f"{SATELLITE_NODE}/body_axes", axes_length=g.body_axes_length, axes_radius=0.02)
        self.satellite_label = scene.add_label(f"{SATELLITE_NODE}/label", "satellite body axes",
                                               position=(g.body_axes_length, 0.0, 0.0), font_screen_scale=0.8)
        self.grid = scene.add_grid("/grid", width=6.0, height=6.0, position=(0.0, 0.0, -1.5), cell_size=0.5,
                                   shadow_opacity=0.0)
        # the ghost: same geometry, translucent, beside the training satellite
        self.ghost_root = scene.add_frame("/ghost", show_axes=False, position=GHOST_OFFSET, visible=False)
        scene.add_line_segments("/ghost/target", target, faint, thickness=0.012)
        self.ghost = scene.add_frame(GHOST_NODE, show_axes=False)
        for name, center, size, color in g.parts:
            pale = tuple(int(0.55 * c + 0.45 * 235) for c in color)
            scene.add_box(f"{GHOST_NODE}/{name}", color=pale, dimensions=size, position=center, opacity=0.55,
                          cast_shadow=False, receive_shadow=False)
        scene.add_frame(f"{GHOST_NODE}/body_axes", axes_length=g.body_axes_length, axes_radius=0.012)
        scene.add_label("/ghost/label", "ghost: saturated LQR, same start", position=(0.0, 0.0, L + 0.1),
                        font_screen_scale=0.8)

    def _build_phase_plane(self, scene: viser.SceneApi) -> None:
        self.phase = scene.add_frame("/phase", show_axes=False, visible=False)
        axes = np.array([[[-3, 0, 0], [3, 0, 0]], [[0, -3, 0], [0, 3, 0]]], dtype=np.float32) * _PHASE_SCALE
        px = {"thickness_units": "screen"}  # seen from above at any distance: line widths in pixels
        scene.add_line_segments("/phase/axes", axes, (150, 150, 150), thickness=1.5, **px)
        self._axis_labels(("x1", "x2"))
        self.no_model = scene.add_label("/no_model", "", position=(0.0, 0.0, 0.0), visible=False)
        self.level_set = scene.add_line_segments("/phase/level_set", polyline_segments(ellipse_points(np.eye(2), 1.0)),
                                                 (230, 120, 30), thickness=2.5, **px)
        self.level_label = scene.add_label("/phase/level_label", "V(e) = V0", position=(1.0, 0.0, 0.0))
        self.caption = scene.add_label("/phase/caption", "", position=(0.0, 3.4 * _PHASE_SCALE, 0.0),
                                       anchor="bottom-center")
        self.region = scene.add_line_segments(REGION_NODE, polyline_segments(ellipse_points(np.eye(2), 1.0))[::2],
                                              (120, 60, 170), thickness=2.0, visible=False, **px)
        # below the ellipse: the caption stands above the plane
        self.region_label = scene.add_label(f"{REGION_NODE}_label", "certified V(e) ≤ c*", position=(0.0, 0.0, 0.0),
                                            anchor="top-center", visible=False)
        self.trajectory = scene.add_line_segments(TRAJECTORY_NODE, polyline_segments(np.zeros((2, 2))),
                                                  (30, 90, 200), thickness=3.0, **px)
        self.state_marker = scene.add_icosphere("/phase/state", radius=0.09, color=(200, 30, 30))
        self.ghost_trajectory = scene.add_line_segments(GHOST_TRAJECTORY_NODE, polyline_segments(np.zeros((2, 2))),
                                                        (40, 160, 60), thickness=2.5, visible=False, **px)
        self.ghost_marker = scene.add_icosphere("/phase/ghost_state", radius=0.075, color=(40, 160, 60),
                                                visible=False)
        self.ghost_label = scene.add_label("/phase/ghost_state/label", "LQR ghost", position=(0.08, 0.08, 0.0),
                                           visible=False)

    def _axis_labels(self, labels: tuple[str, str]) -> None:
        """(Re)draw the phase plane's axis labels (viser labels cannot change their text): the
        horizontal one above the axis's right end, the vertical one beside its top, inside the plane."""
        scene = self.server.scene
        scene.add_label("/phase/x1", labels[0], position=(3.0 * _PHASE_SCALE, 0.08, 0.0), anchor="bottom-right")
        scene.add_label("/phase/x2", labels[1], position=(0.08, 3.0 * _PHASE_SCALE, 0.0), anchor="top-left")

    def _plane(self, x: np.ndarray) -> np.ndarray:
        """Phase-plane coordinates (scene units) of states ``x`` (..., n)."""
        x = np.asarray(x, dtype=np.float64)[..., list(self._states)]
        return (x - self._center) * self._scale * _PHASE_SCALE

    def _frame(self, camera: tuple[tuple[float, float, float], tuple[float, float, float]]) -> None:
        """Point the initial camera, and every connected tab's, at ``(position, look_at)``."""
        position, look_at = camera
        self.server.initial_camera.position, self.server.initial_camera.look_at = position, look_at
        for client in self.server.get_clients().values():
            client.camera.position, client.camera.look_at = position, look_at

    # ------------------------------------------------------------------ updates
    def show_env(self, env: str, P: np.ndarray | None = None, *, view: str | None = None,
                 labels: tuple[str, str] = ("x1", "x2"), center: Any = None, scale: Any = None,
                 note: str = "", states: tuple[int, int] = (0, 1), caption: str = "") -> None:
        """Show the view of ``env``.

        Args:
            env: the system's name.
            P: the (2, 2) matrix of a phase-plane view's level set ``y' P y = V0`` (the CLF's, or its
                shadow on the plane: :mod:`app.plane`); None: no level set.
            view: ``"satellite"``, ``"phase"`` or ``"none"``; default the satellite's for
                ``"satellite"``, else the phase plane.
            labels: the phase plane's axis labels.
            center, scale: the phase plane shows ``(x - center) * scale`` (default 0 and 1).
            note: the text shown instead of a scene when ``view="none"``.
            states: the indices of the two states the phase plane shows.
            caption: the phase plane's caption, above it.
        """
        self.env = env
        self.view = view or ("satellite" if env == "satellite" else "phase")
        sat = self.view == "satellite"
        for node in (self.satellite, self.target, self.grid):
            node.visible = sat
        self.phase.visible = self.view == "phase"
        self.no_model.visible = self.view == "none"
        if self.view == "none":
            self.no_model = self.server.scene.add_label("/no_model", note, position=(0.0, 0.0, 0.0))
        if self.view == "phase":
            self._center = np.zeros(2) if center is None else np.asarray(center, dtype=np.float64)[:2]
            self._scale = np.ones(2) if scale is None else np.asarray(scale, dtype=np.float64)[:2]
            self._states = (int(states[0]), int(states[1]))
            self._axis_labels(labels)
            self._P = None if P is None else np.asarray(P, dtype=np.float64)
            self.level_set.visible = self.level_label.visible = self._P is not None
            self.show_region(None)
            self.caption = self.server.scene.add_label("/phase/caption", caption,
                                                       position=(0.0, 3.4 * _PHASE_SCALE, 0.0), anchor="bottom-center")
            self._frame(PLANE_CAMERA)
        self._v0 = float("nan")
        if sat:
            self.server.scene.set_up_direction("+z")
            self._frame(CAMERA_WITH_GHOST if self.ghost_on else CAMERA)
        self.set_ghost(self.ghost_on)

    def show_region(self, level: float | None) -> None:
        """Draw the certified region {V(e) <= level} (:mod:`sacclf_core.certify`'s c*) on the phase
        plane as a dashed outline, in the same frame as the level set (its shadow on the plane of
        two of more states), or hide it (None, or no phase plane or level set)."""
        on = (level is not None and math.isfinite(level) and level > 0 and self.view == "phase"
              and self._P is not None)
        self.region.visible = self.region_label.visible = on
        if on:
            pts = ellipse_points(self._P, float(level), n=97) * self._scale * _PHASE_SCALE
            self.region.points = polyline_segments(pts, z=0.005)[::2]
            low = pts[int(np.argmin(pts[:, 1]))]
            self.region_label.position = (float(low[0]), float(low[1]) - 0.05, 0.0)

    def set_ghost(self, on: bool) -> None:
        """Show or hide the ghost of the current view."""
        changed = self.ghost_on != bool(on)
        self.ghost_on = bool(on)
        sat = self.view == "satellite"
        self.ghost_root.visible = self.ghost_on and sat
        if changed and sat:  # frame both satellites (or the training one alone again)
            self._frame(CAMERA_WITH_GHOST if self.ghost_on else CAMERA)
        for node in (self.ghost_trajectory, self.ghost_marker, self.ghost_label):
            node.visible = self.ghost_on and self.view == "phase"

    def update_ghost(self, x: np.ndarray | None, path: np.ndarray | None) -> None:
        """Move the ghost to state ``x`` (n,); ``path`` (T, n): its states so far (NCT trajectory)."""
        if x is None or not self.ghost_on or self.view == "none":
            return
        if self.view == "satellite":
            self.ghost.wxyz = to_wxyz(x[:4])
            return
        if path is not None and len(path) > 0:
            self.ghost_trajectory.points = polyline_segments(self._plane(path), z=0.008)
        p = self._plane(x)
        self.ghost_marker.position = (float(p[0]), float(p[1]), 0.02)

    def update(self, x_latest: np.ndarray | None, episode_x: np.ndarray | None, v0: float | None) -> None:
        """Move the scene to the latest state.

        Args:
            x_latest: (n,) the newest training state (satellite: quaternion scalar last, rates).
            episode_x: (T, n) the current episode's states so far (NCT trajectory).
            v0: V at the episode's first state (the NCT level set's level).
        """
        if x_latest is None or self.view == "none":
            return
        if self.view == "satellite":
            self.satellite.wxyz = to_wxyz(x_latest[:4])
            return
        if episode_x is not None and len(episode_x) > 0:
            self.trajectory.points = polyline_segments(self._plane(episode_x), z=0.01)
        p = self._plane(x_latest)
        self.state_marker.position = (float(p[0]), float(p[1]), 0.02)
        if v0 is not None and math.isfinite(v0) and v0 != self._v0 and self._P is not None:
            self._v0 = v0
            pts = ellipse_points(self._P, v0) * self._scale * _PHASE_SCALE  # e = x - center on the plane
            self.level_set.points = polyline_segments(pts)
            self.level_label.position = (float(pts[0, 0]) + 0.1, float(pts[0, 1]), 0.0)
