"""The dashboard in a real browser: Debian's chromium, headless, driven by Playwright.

The dashboard runs in this process (viser server, controller and the default training worker,
on a free port) with real SAC-CLF training on the satellite (small networks, an evaluation of
the policy every 300 steps) behind an operator passcode. One browser session: the first tab
unlocks with the passcode, finds the eta0, omega_eta and beta controls, changes eta0 by typing
into its number box and checks the running filter holds the new value within 2 s; checks that a
refused value snaps back with the reason shown; that the charts receive growing data and the
satellite node moves; that the learning curve has at least two evaluation points and its two
reference lines, and the eta0 change as a labelled marker; that a Kick raises V(e) in the chart
and V then decays, with a kick marker; that the LQR ghost appears and disappears with its
checkbox; that every chart's y axis has at least three tick labels; and that a second, locked
tab sees the same value but its Kick is refused. It takes the manual's screenshots of both tabs
(``docs/images/screenshots/``, not committed; ``SACCLF_SCREENSHOT=docs/dashboard.png`` refreshes the
README's picture instead of the manual's).
WebGL is software-rendered here, so the test checks function, not frame rate.
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

import pytest
from _screens import docs_screenshot
from _support import free_port, unlock
from playwright import sync_api

from app.access import AccessPolicy
from app.gate import OperatorGate
from app.server import Dashboard, make_server
from app.worker import DEFAULT_WORKER, make_worker, wait_for
from sacclf_core.config import RunConfig

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
CODE = "browser-test-passcode"
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
#: where the README's screenshot goes when set (relative to the repository root), else the manual's folder
SCREENSHOT_ENV = "SACCLF_SCREENSHOT"
ROOT = Path(__file__).resolve().parent.parent

if not CHROMIUM.exists():
    pytest.fail(f"{CHROMIUM} not installed (scripts/setup.sh installs it)", pytrace=False)


def _number_box(page: sync_api.Page, label: str) -> sync_api.Locator:
    """The number input next to the slider labelled ``label``."""
    lab = page.locator("label").filter(has_text=re.compile(f"^{re.escape(label)}$"))
    lab.wait_for(timeout=90_000)
    slider_id = lab.get_attribute("for")
    return page.locator(f"[id='{slider_id}']").locator("xpath=..").locator("input.mantine-NumberInput-input")


def _charts(page: sync_api.Page) -> dict[str, dict]:
    """Title -> {n, last_x, data, axes} of every uPlot chart in the page (viser's E2E testpoint).

    ``data``: the series as lists (NaN/null as None); ``axes``: per axis its side and the tick
    labels uPlot drew (``_values``).
    """
    return page.evaluate("""() => {
      const ups = (window.__viserTestpoints || {}).uplots || {};
      const out = {};
      for (const {chart} of Object.values(ups)) {
        const title = chart.root.querySelector('.u-title').textContent;
        const x = chart.data[0];
        out[title] = {n: x.length, last_x: x[x.length - 1],
                      data: chart.data.map(s => Array.from(s, v => (v === null || Number.isNaN(v)) ? null : v)),
                      axes: chart.axes.map(a => ({side: a.side, values: (a._values || []).map(String)}))};
      }
      return out;
    }""")


LEARN = "Learning curve: deterministic policy through the filter (lower is better)"
V_TITLE = "CLF value V(e) this episode"


def _marker_labels(chart: dict) -> list[str]:
    """Labels drawn on the top (marker) axes of a chart."""
    return [v for a in chart["axes"] if a["side"] == 0 for v in a["values"]]


def _kick_then_decay(chart: dict, kick: dict) -> bool:
    """The V(e) series steps up to the kick's V_after (from V below it) and then falls again."""
    V = chart["data"][1]
    for i in range(1, len(V) - 5):
        if V[i] is not None and V[i - 1] is not None and abs(V[i] / kick["V_after"] - 1) < 1e-3 \
                and V[i - 1] < 0.7 * V[i]:
            after = [v for v in V[i:] if v is not None]
            return len(after) > 5 and after[-1] < 0.8 * V[i]
    return False


def _node(page: sync_api.Page, name: str) -> dict | None:
    """Visibility and pose of a scene node as the page holds them."""
    return page.evaluate("""(name) => {
      const tree = window.__viserSceneTree && window.__viserSceneTree.getState();
      const node = tree && tree[name];
      const pose = window.__viserMutable && window.__viserMutable.nodePoseData[name];
      if (!node) return null;
      return {visible: node.visibility !== false, wxyz: pose ? Array.from(pose.wxyz) : null};
    }""", name)


def _input(page: sync_api.Page, label: str) -> sync_api.Locator:
    """The input element labelled ``label``."""
    lab = page.locator("label").filter(has_text=re.compile(f"^{re.escape(label)}$"))
    lab.wait_for(timeout=90_000)
    return lab.locator("xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]").locator("input").first


def _kicks(dash: Dashboard) -> list[dict]:
    """The kick events of the current run."""
    path = Path(dash.worker.status().out_dir) / "events.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if '"event": "kick"' in line]


def _satellite_pose(page: sync_api.Page) -> list[float] | None:
    return page.evaluate("""() => {
      const pose = window.__viserMutable && window.__viserMutable.nodePoseData['/satellite'];
      return pose ? Array.from(pose.wxyz) : null;
    }""")


@pytest.fixture
def dashboard(tmp_path: Path):
    config = RunConfig.for_env("satellite").with_overrides(
        ["total_steps=1000000", "env.horizon=200", "final_eval=false", "checkpoint_interval=0",
         "save_replay_buffer=false", "sac.learning_starts=100", "sac.batch_size=64", "sac.net_arch=32,32",
         "eval_interval=300", "eval_episodes=2"])
    server = make_server("127.0.0.1", free_port())
    worker = make_worker(DEFAULT_WORKER)
    dash = Dashboard(server, worker, config, tmp_path / "runs")
    OperatorGate(dash, AccessPolicy(host="127.0.0.1", passcode=CODE))
    dash.start()
    try:
        yield dash, f"http://127.0.0.1:{server.get_port()}"
    finally:
        dash.shutdown()
        server.stop()
        worker.close()


def test_dashboard_in_chromium(dashboard: tuple[Dashboard, str], tmp_path: Path) -> None:
    dash, url = dashboard
    worker = dash.worker
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 1100})
            page.goto(url)
            # this tab unlocks with the operator passcode
            unlock(page, _input(page, "passcode"), CODE)
            sync_api.expect(page.get_by_text("unlocked: this tab may change the run")).to_be_visible(timeout=30_000)

            boxes = {name: _number_box(page, name) for name in ("eta0", "omega_eta", "beta")}
            for box in boxes.values():
                sync_api.expect(box).to_be_visible()
            sync_api.expect(boxes["eta0"]).to_have_value("0.1")
            assert wait_for(lambda: worker.status() is not None and worker.status().step > 20, 120)

            # the charts fill and keep growing; the satellite turns
            page.wait_for_function("() => Object.keys((window.__viserTestpoints||{}).uplots||{}).length == 7",
                                   timeout=60_000)
            assert wait_for(lambda: _charts(page)[V_TITLE]["n"] > 5, 60), _charts(page)
            first, pose0 = _charts(page), _satellite_pose(page)
            assert wait_for(lambda: _charts(page)[V_TITLE]["n"] != first[V_TITLE]["n"]
                            and _satellite_pose(page) != pose0, 30)
            assert pose0 is not None and len(pose0) == 4

            # change eta0 in the page: the running filter has it within 2 s
            boxes["eta0"].fill("0.42")
            t0 = time.monotonic()
            assert wait_for(lambda: worker.filter_params().eta0 == 0.42, 2.0), worker.filter_params()
            assert time.monotonic() - t0 < 2.0
            sync_api.expect(page.get_by_text("eta0 = 0.42 sent to the running filter")).to_be_visible()

            # a refused value says why and snaps back in the page
            boxes["eta0"].fill("0")
            sync_api.expect(page.get_by_text("eta0 must be in (0, 100], got 0").first).to_be_visible()
            sync_api.expect(boxes["eta0"]).to_have_value("0.42", timeout=10_000)
            assert worker.filter_params().eta0 == 0.42

            # the learning curve: two evaluations or more, both reference lines, the eta0 change as a marker
            def learning_ready() -> bool:
                c = _charts(page)[LEARN]
                evals = [v for v in c["data"][1] if v is not None]
                lqr = [v for v in c["data"][3] if v is not None]
                alone = [v for v in c["data"][4] if v is not None]
                return len(evals) >= 2 and bool(lqr) and bool(alone) and "eta0 0.42" in _marker_labels(c)
            assert wait_for(learning_ready, 180), _charts(page)[LEARN]
            learn = _charts(page)[LEARN]
            assert len({v for v in learn["data"][3] if v is not None}) == 1  # a horizontal line
            assert all(v > 0 for v in learn["data"][1] if v is not None)

            # a Kick raises V(e) in the chart and V decays afterwards; the kick is marked
            kick_button = page.get_by_role("button", name="Kick")
            seen = None
            for _ in range(5):  # an episode may end right after a kick: kick again
                before = len(_kicks(dash))
                kick_button.click()
                assert wait_for(lambda b=before: len(_kicks(dash)) > b, 10), "the kick did not reach the run"
                kick = _kicks(dash)[-1]
                assert kick["V_after"] != kick["V_before"] and kick["size"] == 0.5
                if kick["V_after"] < 1.5 * kick["V_before"]:  # a random-direction impulse against the motion
                    continue                                  # can lower V: kick again for a visible step
                if wait_for(lambda k=kick: _kick_then_decay(_charts(page)[V_TITLE], k) and "kick 0.5" in
                            _marker_labels(_charts(page)[V_TITLE]), 8, period=0.05):
                    seen = _charts(page)[V_TITLE]
                    break
            assert seen is not None, _charts(page)[V_TITLE]
            sync_api.expect(page.get_by_text("kick of 0.5 rad/s sent")).to_be_visible()

            # the LQR ghost appears beside the satellite and turns; then it is hidden again
            ghost_box = _input(page, "LQR ghost")
            assert _node(page, "/ghost")["visible"] is False
            ghost_box.check()
            assert wait_for(lambda: _node(page, "/ghost")["visible"] is True, 10)
            g0 = _node(page, "/ghost/satellite")["wxyz"]
            assert wait_for(lambda: _node(page, "/ghost/satellite")["wxyz"] != g0, 20)
            ghost_box.uncheck()
            assert wait_for(lambda: _node(page, "/ghost")["visible"] is False, 10)
            assert dash.scene.ghost_root.visible is False

            # every chart's y axis carries at least three tick labels
            for title, chart in _charts(page).items():
                left = [a for a in chart["axes"] if a["side"] == 3]
                assert left and len([v for v in left[0]["values"] if v]) >= 3, (title, chart["axes"])

            # a second tab sees the same run and value, but it is locked: its Kick is refused
            other = browser.new_page(viewport={"width": 1200, "height": 800})
            other.goto(url)
            sync_api.expect(_number_box(other, "eta0")).to_have_value("0.42", timeout=60_000)
            before = len(_kicks(dash))
            other.get_by_role("button", name="Kick").click()
            sync_api.expect(other.get_by_text("kick was not changed").first).to_be_visible(timeout=10_000)
            time.sleep(1.0)
            assert len(_kicks(dash)) == before
            docs_screenshot(other, "locked-tab")  # the manual's picture of a locked tab
            other.close()

            # the changes list shows the change
            sync_api.expect(page.get_by_text(re.compile(r"eta0\s*0\.1 → 0\.42"))).to_be_visible()

            # Reset: a new run, and the previous run's learning curve on the same axes to compare with
            previous = Path(worker.status().out_dir).name
            page.get_by_role("button", name="Reset").click()
            assert wait_for(lambda: Path(worker.status().out_dir).name != previous, 60)

            def overlaid() -> bool:
                c = _charts(page)[LEARN]
                return len([v for v in c["data"][5] if v is not None]) >= 2 and \
                    len([v for v in c["data"][1] if v is not None]) >= 1
            assert wait_for(overlaid, 120), _charts(page)[LEARN]
            assert dash.learning.overlay_label == previous
            boxes["beta"].fill("0.5")  # a marker in the new run, for the screenshot
            assert wait_for(lambda: worker.filter_params().beta == 0.5, 5)
            ghost_box.check()  # the screenshot shows the ghost
            kick_button.click()
            target = os.environ.get(SCREENSHOT_ENV)
            _screenshot(page, dash, ROOT / target if target else None)
        finally:
            browser.close()


def _screenshot(page: sync_api.Page, dash: Dashboard, path: Path | None) -> None:
    """The manual's screenshot (or one at ``path``), once episodes have finished and the current one is
    half through."""
    wait_for(lambda: len(dash.learning.eval_steps) >= 3, 120)
    for button in page.locator(".mantine-Notification-closeButton").all():
        if button.is_visible():
            button.click()
    page.mouse.move(800, 1090)  # keep the cursor off the charts
    wait_for(lambda: 90 <= len(dash.trace) <= 130, 60, period=0.01)
    time.sleep(0.3)
    path = docs_screenshot(page, "dashboard", path)
    assert path.stat().st_size > 50_000
