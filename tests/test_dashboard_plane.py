"""The middle panel of a plant without a 3-D model (app.plane): two of its states, the level set's
shadow on their plane, a frame the start states fill, a caption that fits, and the scene it sets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _support import free_port

from app.plane import MAX_LABEL, plane_states, plane_view, shadow, state_metric
from app.scene import PLANE_CAMERA, Scene
from app.server import make_server
from sacclf_core import design_clf
from sacclf_core.errors import ConfigError
from sacclf_core.systems import make_system


def _user_plants() -> dict:
    """The browser test's plants of a user (its module's source, ``MODULE``), defined here."""
    from test_dashboard_user_system import MODULE

    space: dict = {}
    exec(compile(MODULE, "dashplants", "exec"), space)
    return space


#: three integrators in a row, the last one driven, around x_d = (1, 0, 0)
Chain = _user_plants()["Chain"]


class ChainOnItsRates(Chain):
    plane_states = (2, 1)
    state_labels = ("position", "velocity", "an acceleration label far too long to show")


def test_the_plane_is_the_first_two_states_or_the_systems_choice() -> None:
    assert plane_states(Chain()) == (0, 1)
    assert plane_states(ChainOnItsRates()) == (2, 1)
    for bad in ((0, 0), (0, 3), (1,), "xy"):
        plant = Chain()
        plant.plane_states = bad
        with pytest.raises(ConfigError, match="plane_states must be two"):
            plane_states(plant)


def test_the_shadow_is_the_projection_of_the_sublevel_set() -> None:
    """Every point of {y' W y <= 1} projects inside the shadow ellipse, and its outline is reached:
    in each direction d of the plane, max d.p over the ellipsoid is sqrt(d' M^-1 d)."""
    rng = np.random.default_rng(4)
    A = rng.normal(size=(4, 4))
    W = A @ A.T + 0.5 * np.eye(4)
    M = shadow(W, (1, 3))
    L = np.linalg.cholesky(np.linalg.inv(W))  # y = L z, |z| = 1: the ellipsoid's surface
    z = rng.normal(size=(20000, 4))
    y = (z / np.linalg.norm(z, axis=1, keepdims=True)) @ L.T
    p = y[:, [1, 3]]
    assert np.all(np.einsum("si,ij,sj->s", p, M, p) <= 1.0 + 1e-9)
    for theta in np.linspace(0, math.pi, 7):
        d = np.array([math.cos(theta), math.sin(theta)])
        assert np.max(p @ d) == pytest.approx(math.sqrt(d @ np.linalg.inv(M) @ d), rel=0.02)
    assert shadow(np.diag([1.0, 0.0, 2.0]), (0, 2)) is None  # singular: nothing to draw


def test_a_three_state_plant_gets_its_plane_frame_and_caption() -> None:
    plant = Chain()
    clf = design_clf(plant)
    view = plane_view(plant, clf.P)
    assert view.states == (0, 1) and view.labels == ("position", "velocity")
    assert view.caption == "position × velocity (2 of 3 states)"
    np.testing.assert_allclose(view.center, [1.0, 0.0])
    np.testing.assert_allclose(view.P, shadow(state_metric(plant, clf.P), (0, 1)))
    rng = np.random.default_rng(0)
    x0 = np.array([plant.sample_initial_state(rng) for _ in range(256)])
    on_plane = (x0[:, :2] - view.center) * view.scale
    assert np.max(np.abs(on_plane)) <= 2.0 + 1e-9  # the starts fill the plane within 2 units
    V = np.array([clf.V(plant.error(x)) for x in x0])
    half = np.sqrt(np.percentile(V, 90) * np.diag(np.linalg.inv(view.P))) * view.scale
    assert np.all(half <= 2.0 + 1e-9)  # and so do nine in ten of their level sets' shadows

    long = plane_view(ChainOnItsRates(), clf.P)
    assert long.states == (2, 1) and len(long.labels[0]) == MAX_LABEL and long.labels[0].endswith("…")
    assert len(long.caption) <= 2 * MAX_LABEL + 20


def test_no_level_set_where_the_clf_has_fewer_error_states_than_states() -> None:
    sat = make_system("satellite")  # 7 states (a unit quaternion), 6 error states
    assert plane_view(sat, design_clf(sat).P).P is None


def test_the_scene_shows_the_plane_from_above_with_its_caption_and_level_set() -> None:
    server = make_server("127.0.0.1", free_port())
    try:
        scene = Scene(server)
        plant = Chain()
        view = plane_view(plant, design_clf(plant).P)
        scene.show_env("chain", view.P, labels=view.labels, center=view.center, scale=view.scale,
                       states=view.states, caption=view.caption)
        assert scene.view == "phase" and scene.phase.visible and not scene.satellite.visible
        assert scene.level_set.visible and not scene.no_model.visible
        assert tuple(server.initial_camera.position) == PLANE_CAMERA[0]
        x = np.array([[1.3, 0.2, 0.0], [1.2, 0.1, -0.1], [1.1, 0.05, 0.0]])
        scene.update(x[-1], x, v0=0.3)
        np.testing.assert_allclose(scene.state_marker.position[:2], (x[-1, :2] - view.center) * view.scale, atol=1e-6)
        assert np.asarray(scene.level_set.points).shape[0] > 100  # the shadow's outline was drawn
        scene.show_region(0.05)  # a certified level: its dashed outline, inside the level set of V0 = 0.3
        assert scene.region.visible and scene.region_label.visible
        region = np.asarray(scene.region.points)[:, 0, :2]
        level = np.asarray(scene.level_set.points)[:, 0, :2]
        assert np.max(np.abs(region)) < np.max(np.abs(level))
        y = region / view.scale
        np.testing.assert_allclose(np.einsum("si,ij,sj->s", y, view.P, y), 0.05, rtol=1e-5)
        scene.show_region(None)
        assert not scene.region.visible
        scene.show_env("satellite")  # back to the satellite: its camera again
        assert not scene.phase.visible and tuple(server.initial_camera.position) != PLANE_CAMERA[0]
    finally:
        server.stop()


def test_the_run_files_give_the_certified_level(tmp_path) -> None:
    from app.learning import RunFiles

    files = RunFiles(tmp_path, "chain")
    assert files.certified_level() is None
    (tmp_path / "certificate.json").write_text('{"c_star": 0.42, "condition": "sampled"}')
    assert files.certified_level() == 0.42
    (tmp_path / "certificate.json").write_text('{"c_star": null}')
    assert files.certified_level() is None


def test_the_status_panel_reads_out_the_certified_region() -> None:
    from app.learning import certificate_row

    assert certificate_row(None) is None and certificate_row({"c_star": 1.0}) is None  # incomplete: no row
    name, text = certificate_row({"c_star": 5.889, "condition": "sampled", "eta0": 0.1, "share_inside": 1.0,
                                  "starts": 200})
    assert name == "certified region"
    assert text == "V(e) ≤ c* = 5.89 (sampled, eta0 0.1): 100% of 200 starts inside"
    _, text = certificate_row({"c_star": 0.5, "condition": "continuous", "eta0": 0.3, "share_inside": 0.875,
                               "starts": 200})
    assert "88% of 200 starts inside" in text and "the rest not certified" in text


def test_nct_phase_plane_draws_its_certified_ellipse() -> None:
    """NCT's phase plane (its own error coordinates) draws {V(e) <= c*} as the ellipse e'Pe = c*."""
    server = make_server("127.0.0.1", free_port())
    try:
        scene = Scene(server)
        P = design_clf(make_system("nct")).P
        scene.show_env("nct", P)
        scene.show_region(2.0)
        assert scene.region.visible
        e = np.asarray(scene.region.points)[:, 0, :2]
        np.testing.assert_allclose(np.einsum("si,ij,sj->s", e, P, e), 2.0, rtol=1e-5)
        scene.show_env("satellite")
        scene.show_region(2.0)  # no phase plane: nothing drawn
        assert not scene.region.visible
    finally:
        server.stop()
