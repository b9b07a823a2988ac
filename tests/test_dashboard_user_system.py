"""The dashboard in chromium on systems it has no 3-D model for, defined in a temporary module.

A two-state system gets the phase plane (its own axis labels, its trajectory moving); a
three-state one, in a 1280 px wide window, the plane of two of its states in the middle panel
(the caption naming them, drawn whole inside the panel, the trajectory and the level set's shadow
on the canvas, the state moving) and a state x(t) chart. On both, the charts fill, the eta0 slider
reaches the running filter, and a Kick of the system's own size is applied and logged; the
three-state run also resumes from its checkpoint in a second dashboard. Both pages are the
manual's screenshots of a user's plant (``docs/images/screenshots/``).
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np
import pytest
from _screens import docs_screenshot
from _support import TINY, free_port, wait_until
from playwright import sync_api
from test_dashboard_browser import CHROMIUM, CHROMIUM_ARGS, _charts, _node, _number_box

from app.server import Dashboard, make_server
from app.worker import make_worker, wait_for
from sacclf_core.config import RunConfig

pytestmark = pytest.mark.browser

MODULE = '''
import math
import numpy as np
from sacclf_core.systems import System


class Swing(System):
    desired_state = (0.0, 0.0)
    action_low, action_high = (-6.0,), (6.0,)
    state_labels = ("swing angle", "swing rate")
    kick_max = 0.8

    def f(self, x):
        return [x[1], 9.81 * math.sin(x[0]) - 0.2 * x[1]]

    def g(self, x):
        return [[0.0], [1.0]]

    def sample_initial_state(self, rng):
        return rng.uniform(-0.3, 0.3, size=2)


class Chain(System):
    """Three integrators in a row, the last one driven."""

    desired_state = (1.0, 0.0, 0.0)
    action_low, action_high = (-2.0,), (2.0,)
    state_labels = ("position", "velocity", "acceleration")

    def f(self, x):
        return [x[1], x[2], -x[2]]

    def g(self, x):
        return [[0.0], [0.0], [1.0]]

    def sample_initial_state(self, rng):
        return np.array([1.0, 0.0, 0.0]) + rng.uniform(-0.5, 0.5, size=3)
'''
STATE_TITLE = "State x(t) this episode"
V_TITLE = "CLF value V(e) this episode"


@pytest.fixture
def module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    name = f"dashplants_{os.getpid()}"
    (tmp_path / f"{name}.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    return name


def _dashboard(config: RunConfig, runs: Path) -> Dashboard:
    server = make_server("127.0.0.1", free_port())
    return Dashboard(server, make_worker("thread"), config, runs)


def _close(dash: Dashboard) -> None:
    dash.shutdown()
    dash.server.stop()
    dash.worker.close()


def _config(name: str) -> RunConfig:
    return RunConfig.for_env(name).with_overrides(
        [*TINY, "total_steps=1000000", "env.horizon=60", "final_eval=false", "checkpoint_interval=0",
         "save_replay_buffer=false", "eval_interval=150", "eval_episodes=1"])


def _kicks(dash: Dashboard) -> list[dict]:
    path = Path(dash.worker.status().out_dir) / "events.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if '"event": "kick"' in line]


def _label(page: sync_api.Page, name: str) -> str | None:
    """The text of the scene label ``name`` as the page holds it."""
    return page.evaluate("(n) => { const t = window.__viserSceneTree.getState()[n];"
                         " return t ? t.message.props.text : null; }", name)


def _middle_panel(page: sync_api.Page) -> dict:
    """What the middle panel's canvas shows, read off its pixels: its width, the columns of the dark
    (text) pixels in the band above the plane's vertical axis (the caption), and how many pixels have
    the trajectory's blue and the level set's orange."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(page.locator("canvas").first.screenshot())).convert("RGB")).astype(int)
    w = img.shape[1]
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    grey = (np.abs(r - g) < 12) & (np.abs(g - b) < 12) & (r > 100) & (r < 225)
    column = grey[:, w // 2 - 4:w // 2 + 5].any(axis=1)  # the vertical axis through the middle, and text
    runs: list[list[int]] = []  # runs of grey rows, joined across the gaps (< 11 rows) lines crossing it leave
    for y in np.nonzero(column)[0]:
        if runs and y - runs[-1][1] < 11:
            runs[-1][1] = int(y)
        else:
            runs.append([int(y), int(y)])
    top = max(runs, key=lambda run: run[1] - run[0])[0] if runs else 0  # the axis: the longest; its top end
    band = slice(max(top - 45, 0), max(top - 2, 0))
    dark = (r[band] < 90) & (g[band] < 90) & (b[band] < 90)
    cols = np.nonzero(dark.any(axis=0))[0]
    blue = (b > 150) & (r < 90) & (g < 140)
    orange = (r > 190) & (g > 90) & (g < 160) & (b < 80)
    return {"width": w, "caption_cols": (int(cols.min()), int(cols.max())) if cols.size else None,
            "blue": int(blue.sum()), "orange": int(orange.sum())}


def _kick_and_slider(page: sync_api.Page, dash: Dashboard, size: float) -> None:
    """eta0 typed in the page reaches the filter; a Kick of ``size`` lands in the run."""
    box = _number_box(page, "eta0")
    box.fill("0.33")
    assert wait_for(lambda: dash.worker.filter_params().eta0 == 0.33, 5.0), dash.worker.filter_params()
    before = len(_kicks(dash))
    page.get_by_role("button", name="Kick").click()
    assert wait_until(lambda: len(_kicks(dash)) > before, 15), "the kick did not reach the run"
    kick = _kicks(dash)[-1]
    assert kick["size"] == pytest.approx(size)
    assert abs(sum(d * d for d in kick["delta"]) ** 0.5 - size) < 1e-9


def test_user_systems_in_chromium(module: str, tmp_path: Path) -> None:
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} not installed (scripts/setup.sh installs it)", pytrace=False)
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            # a two-state system: the phase plane with its own labels, the state moving on it
            dash = _dashboard(_config(f"{module}:Swing"), tmp_path / "runs")
            dash.start()
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 1000})
                page.goto(f"http://127.0.0.1:{dash.server.get_port()}")
                assert dash.scene.view == "phase"
                assert wait_until(lambda: (_node(page, "/phase") or {}).get("visible") is True, 60)
                assert _node(page, "/satellite")["visible"] is False
                assert page.evaluate("() => window.__viserSceneTree.getState()['/phase/x1'].message.props.text") \
                    == "swing angle"
                # the seven charts of a built-in system and the state x(t) chart
                page.wait_for_function("() => Object.keys((window.__viserTestpoints||{}).uplots||{}).length == 8",
                                       timeout=60_000)
                assert wait_until(lambda: _charts(page)[V_TITLE]["n"] > 5, 90)
                state = _charts(page)[STATE_TITLE]
                assert len(state["data"]) == 3  # t and the two states
                first = tuple(dash.scene.state_marker.position)
                assert wait_until(lambda: tuple(dash.scene.state_marker.position) != first, 30)
                sync_api.expect(page.get_by_text("kick size [state units]")).to_be_visible()
                _kick_and_slider(page, dash, 0.2)  # the default: a quarter of kick_max = 0.8
                docs_screenshot(page, "user-system-phase-plane")  # the manual's picture of a user's plant
                page.close()
            finally:
                _close(dash)

            # a three-state system: the plane of two of its states, and the state chart; stopped, then resumed
            dash = _dashboard(_config(f"{module}:Chain"), tmp_path / "runs")
            dash.start()
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 900})
                page.goto(f"http://127.0.0.1:{dash.server.get_port()}")
                assert dash.scene.view == "phase"
                assert wait_until(lambda: (_node(page, "/phase") or {}).get("visible") is True, 60)
                assert _node(page, "/satellite")["visible"] is False and _node(page, "/no_model")["visible"] is False
                assert _label(page, "/phase/caption") == "position × velocity (2 of 3 states)"
                assert (_label(page, "/phase/x1"), _label(page, "/phase/x2")) == ("position", "velocity")
                assert _node(page, "/phase/level_set")["visible"] is True
                # the run's certificate: its region drawn on the plane (the level set's shadow at c*), read out
                assert wait_until(lambda: dash.scene.region.visible, 90)
                assert wait_until(lambda: (_node(page, "/phase/region") or {}).get("visible") is True, 60)
                assert [row for row in dash._learning_rows() if row[0] == "certified region"]
                page.get_by_text("certified region").first.wait_for(timeout=60_000)
                first = tuple(dash.scene.state_marker.position)
                assert wait_until(lambda: tuple(dash.scene.state_marker.position) != first, 30)

                def state_filled() -> bool:
                    c = _charts(page).get(STATE_TITLE)
                    return c is not None and len(c["data"]) == 4 and c["n"] > 5 and \
                        any(v is not None and abs(v) > 0.4 for v in c["data"][1])
                assert wait_until(state_filled, 90), _charts(page).get(STATE_TITLE)
                _kick_and_slider(page, dash, 0.25)
                close = page.locator(".mantine-Notification-closeButton")  # software-WebGL notice over the canvas
                for i in range(close.count()):
                    close.nth(i).click()
                assert wait_until(lambda: _middle_panel(page)["blue"] > 30, 30), _middle_panel(page)
                panel = _middle_panel(page)
                assert panel["orange"] > 30, panel  # the level set's shadow
                assert panel["caption_cols"] is not None, panel  # the caption is drawn above the plane ...
                lo, hi = panel["caption_cols"]
                assert lo >= 3 and hi <= panel["width"] - 4, panel  # ... whole, inside the 1280 px window's middle
                docs_screenshot(page, "user-system-plane")
                run_dir = Path(dash.worker.status().out_dir)
                page.close()
            finally:
                _close(dash)
            step = json.loads((run_dir / "checkpoints" / "latest.json").read_text())["step"]
            assert step > 0
            config = RunConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
            assert config.env.name == f"{module}:Chain"
            dash = _dashboard(config, tmp_path / "runs")
            try:
                dash.worker.start_run(config, run_dir, resume=True)
                dash.start(start_training=False)
                assert wait_for(lambda: dash.worker.status().step > step, 60)
                assert wait_until(lambda: dash.scene_updates > 0 and len(dash.trace) > 0, 30)
            finally:
                _close(dash)
        finally:
            browser.close()
