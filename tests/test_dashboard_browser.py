"""The dashboard in a real browser: Debian's chromium, headless, driven by Playwright.

The dashboard runs in this process (viser server, controller and the default training worker,
on a free port) with real SAC-CLF training on the satellite (small networks). The test finds the
eta0, omega_eta and beta controls in the page, changes eta0 by typing into its number box and
checks the running filter holds the new value within 2 s; checks that a refused value snaps
back in the page with the reason shown; that a second tab shows the same value; that the charts
receive growing data and the satellite node moves; and takes a screenshot (into the test's temporary
directory; ``SACCLF_SCREENSHOT=docs/dashboard.png`` refreshes the README's picture).
WebGL is software-rendered here, so the test checks function, not frame rate.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")
viser = pytest.importorskip("viser")
sync_api = pytest.importorskip("playwright.sync_api")

from _support import free_port  # noqa: E402

from app.server import Dashboard, make_server  # noqa: E402
from app.worker import DEFAULT_WORKER, make_worker, wait_for  # noqa: E402
from sacclf_core.config import RunConfig  # noqa: E402

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
#: where the screenshot goes when set (relative to the repository root), else the test's tmp_path
SCREENSHOT_ENV = "SACCLF_SCREENSHOT"
ROOT = Path(__file__).resolve().parent.parent

if not CHROMIUM.exists():
    pytest.skip(f"{CHROMIUM} not installed (scripts/setup.sh installs it)", allow_module_level=True)


def _number_box(page: sync_api.Page, label: str) -> sync_api.Locator:
    """The number input next to the slider labelled ``label``."""
    lab = page.locator("label").filter(has_text=re.compile(f"^{re.escape(label)}$"))
    lab.wait_for(timeout=90_000)
    slider_id = lab.get_attribute("for")
    return page.locator(f"[id='{slider_id}']").locator("xpath=..").locator("input.mantine-NumberInput-input")


def _charts(page: sync_api.Page) -> dict[str, dict]:
    """Title -> {n: samples, last_x} of every uPlot chart in the page (viser's E2E testpoint)."""
    return page.evaluate("""() => {
      const ups = (window.__viserTestpoints || {}).uplots || {};
      const out = {};
      for (const {chart} of Object.values(ups)) {
        const title = chart.root.querySelector('.u-title').textContent;
        const x = chart.data[0];
        out[title] = {n: x.length, last_x: x[x.length - 1]};
      }
      return out;
    }""")


def _satellite_pose(page: sync_api.Page) -> list[float] | None:
    return page.evaluate("""() => {
      const pose = window.__viserMutable && window.__viserMutable.nodePoseData['/satellite'];
      return pose ? Array.from(pose.wxyz) : null;
    }""")


@pytest.fixture
def dashboard(tmp_path: Path):
    config = RunConfig.for_env("satellite").with_overrides(
        ["total_steps=1000000", "env.horizon=200", "final_eval=false", "checkpoint_interval=0",
         "save_replay_buffer=false", "sac.learning_starts=100", "sac.batch_size=64", "sac.net_arch=32,32"])
    server = make_server("127.0.0.1", free_port())
    worker = make_worker(DEFAULT_WORKER)
    dash = Dashboard(server, worker, config, tmp_path / "runs")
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
            boxes = {name: _number_box(page, name) for name in ("eta0", "omega_eta", "beta")}
            for box in boxes.values():
                sync_api.expect(box).to_be_visible()
            sync_api.expect(boxes["eta0"]).to_have_value("0.1")
            assert wait_for(lambda: worker.status() is not None and worker.status().step > 20, 120)

            # the charts fill and keep growing; the satellite turns
            page.wait_for_function("() => Object.keys((window.__viserTestpoints||{}).uplots||{}).length == 5",
                                   timeout=60_000)
            v_title = "CLF value V(e) this episode"
            assert wait_for(lambda: _charts(page)[v_title]["n"] > 5, 60), _charts(page)
            first, pose0 = _charts(page), _satellite_pose(page)
            assert wait_for(lambda: _charts(page)[v_title] != first[v_title] and _satellite_pose(page) != pose0, 30)
            seen = _charts(page)[v_title]
            assert seen["n"] > first[v_title]["n"] or seen["last_x"] < first[v_title]["last_x"]  # grew, or new episode
            assert pose0 is not None and len(pose0) == 4

            # change eta0 in the page: the running filter has it within 2 s
            boxes["eta0"].fill("0.42")
            t0 = time.monotonic()
            assert wait_for(lambda: worker.filter_params().eta0 == 0.42, 2.0), worker.filter_params()
            elapsed = time.monotonic() - t0
            assert elapsed < 2.0
            sync_api.expect(page.get_by_text("eta0 = 0.42 sent to the running filter")).to_be_visible()

            # a refused value says why and snaps back in the page
            boxes["eta0"].fill("0")
            sync_api.expect(page.get_by_text("eta0 must be in (0, 100], got 0").first).to_be_visible()
            sync_api.expect(boxes["eta0"]).to_have_value("0.42", timeout=10_000)
            assert worker.filter_params().eta0 == 0.42

            # a second tab sees the same run and the same value
            other = browser.new_page(viewport={"width": 1200, "height": 800})
            other.goto(url)
            sync_api.expect(_number_box(other, "eta0")).to_have_value("0.42", timeout=60_000)
            other.close()

            # the changes list and the status show the change
            sync_api.expect(page.get_by_text(re.compile(r"eta0\s*0\.1 → 0\.42"))).to_be_visible()
            assert wait_for(lambda: len(_charts(page)["Episode cost J over episodes (lower is better)"]) > 0, 5)
            target = os.environ.get(SCREENSHOT_ENV)
            _screenshot(page, dash, ROOT / target if target else tmp_path / "dashboard.png")
        finally:
            browser.close()


def _screenshot(page: sync_api.Page, dash: Dashboard, path: Path) -> None:
    """A screenshot at ``path``, once episodes have finished and the current one is half through."""
    wait_for(lambda: dash.worker.status().episodes >= 2 and len(dash.trace) >= 120, 120)
    for button in page.locator(".mantine-Notification-closeButton").all():
        if button.is_visible():
            button.click()
    page.mouse.move(800, 990)  # keep the cursor off the charts
    time.sleep(1.0)
    path.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(path))
    assert path.stat().st_size > 50_000
