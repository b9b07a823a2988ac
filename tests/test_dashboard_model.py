"""The filter-model chart in a real browser: ticking "model bias" mid-demo shows the learned model
take over from the nominal one, and the violations stop.

The dashboard runs in this process (real SAC-CLF training on the satellite behind an operator
passcode), Debian's chromium drives it. After the tab unlocks, the test ticks "model bias", which
starts a new run on the biased plant; in that run's first episode the filter-model chart shows V's
measured change per step beside the nominal model's prediction (off by the bias) and, once the
learned model has its data, the filter's own prediction (on the measured line), with the
correction's and the margin's size; the status table names the model; and the CLF violations of the
steps before the model acted stop once it acts. It saves the manual's screenshot of the chart.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _screens import docs_screenshot
from _support import free_port, unlock
from playwright import sync_api
from test_dashboard_browser import CHROMIUM, CHROMIUM_ARGS, CODE, _charts, _input

from app.access import AccessPolicy
from app.gate import OperatorGate
from app.plots import TITLES
from app.server import Dashboard, make_server
from app.worker import DEFAULT_WORKER, make_worker, wait_for
from sacclf_core.config import RunConfig

pytestmark = pytest.mark.browser

MODEL = TITLES["model"]
FILTER = TITLES["filter"]


@pytest.fixture
def dashboard(tmp_path: Path):
    config = RunConfig.for_env("satellite").with_overrides(
        ["total_steps=1000000", "final_eval=false", "checkpoint_interval=0", "save_replay_buffer=false",
         "sac.learning_starts=100", "sac.batch_size=64", "sac.net_arch=32,32", "learn.select_every=0"])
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


def _series(chart: dict, i: int) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in chart["data"][i]], dtype=float)


def test_ticking_model_bias_shows_the_learned_model_take_over(dashboard: tuple[Dashboard, str]) -> None:
    dash, url = dashboard
    worker = dash.worker
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 1100})
            page.goto(url)
            unlock(page, _input(page, "passcode"), CODE)
            sync_api.expect(page.get_by_text("unlocked: this tab may change the run")).to_be_visible(timeout=30_000)
            assert wait_for(lambda: worker.status() is not None and worker.status().step > 20, 120)
            first = Path(worker.status().out_dir).name

            _input(page, "model bias").check()  # a new run, on the biased plant
            assert wait_for(lambda: Path(worker.status().out_dir).name != first, 60)
            run = Path(worker.status().out_dir)
            assert wait_for(lambda: (run / "config.json").is_file(), 30)
            assert json.loads((run / "config.json").read_text())["env"]["bias"] == "both"
            assert wait_for(lambda: worker.status().step > 160 and _charts(page).get(MODEL, {}).get("n", 0) > 150,
                            180), worker.status()
            sync_api.expect(page.get_by_text("learned: the nominal model plus the fitted correction")).to_be_visible(
                timeout=30_000)

            charts = _charts(page)
            chart = charts[MODEL]
            measured, nominal, learned, size, margin = (_series(chart, i) for i in range(1, 6))
            acts = np.flatnonzero(np.isfinite(learned))
            assert acts.size > 100 and 10 < acts[0] < 60, acts[:5]  # nominal-only until the model has data
            start = acts[0]
            off_nominal = np.nanmedian(np.abs(nominal[start:] - measured[start:]))
            off_learned = np.nanmedian(np.abs(learned[start:] - measured[start:]))
            assert off_learned < 0.05 * off_nominal, (off_learned, off_nominal)  # the bias, learned
            assert np.nanmax(size[start:]) > 0 and np.nanmax(margin[start:]) > 0
            violated = _series(charts[FILTER], 2)
            before, after = np.nansum(violated[:start]), np.nansum(violated[start:])
            assert before >= 3 and after <= 1, (before, after)  # the violations stop as the model acts
            # the chart is re-drawn as its data and axes arrive, faster than an element screenshot waits for it to
            # stand still on a loaded machine: scroll it into the middle of the plot panel and take the page
            page.evaluate("(t) => [...document.querySelectorAll('.u-title')].find(e => e.textContent.includes(t))"
                          ".closest('.uplot').scrollIntoView({block: 'center'})", MODEL)
            docs_screenshot(page, "filter-model")
        finally:
            browser.close()
