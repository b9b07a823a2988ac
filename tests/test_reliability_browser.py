"""The operator lock in a real browser: Debian's chromium, headless, driven by Playwright.

A dashboard served as it is beyond loopback with a passcode (the policy is built for
``0.0.0.0``; the socket listens on 127.0.0.1 only), thread worker, real SAC-CLF training on NCT.
One tab types into eta0 while locked (the running filter keeps its value and the box goes back),
enters a wrong then the right passcode, and then changes eta0; a second tab stays locked.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from _support import free_port, unlock
from playwright import sync_api

from app.access import AccessPolicy
from app.gate import OperatorGate
from app.server import Dashboard, make_server
from app.worker import ThreadWorker, wait_for
from sacclf_core.config import RunConfig

pytestmark = [pytest.mark.browser, pytest.mark.slow]

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
CODE = "stage-door-7731"

if not CHROMIUM.exists():
    pytest.fail(f"{CHROMIUM} not installed (scripts/setup.sh installs it)", pytrace=False)


def _input(page: sync_api.Page, label: str, css: str) -> sync_api.Locator:
    lab = page.locator("label").filter(has_text=re.compile(f"^{re.escape(label)}$"))
    lab.first.wait_for(timeout=90_000)
    if not css:  # a text box: the input in the label's row
        return lab.first.locator("xpath=ancestor::div[.//input][1]//input").first
    element_id = lab.first.get_attribute("for")
    return page.locator(f"[id='{element_id}']").locator("xpath=..").locator(css)


def test_only_the_tab_with_the_passcode_changes_the_run(tmp_path: Path) -> None:
    port = free_port()
    cfg = RunConfig.for_env("nct").with_overrides(
        ["total_steps=1000000", "final_eval=false", "checkpoint_interval=0", "save_replay_buffer=false",
         "sac.learning_starts=40", "sac.batch_size=32", "sac.net_arch=8,8"])
    server, worker = make_server("127.0.0.1", port), ThreadWorker()
    dash = Dashboard(server, worker, cfg, tmp_path / "runs")
    OperatorGate(dash, AccessPolicy(host="0.0.0.0", passcode=CODE))
    dash.start()
    url = f"http://127.0.0.1:{server.get_port()}"
    try:
        assert wait_for(lambda: worker.status() is not None and worker.status().step > 20, 120)
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1600, "height": 1100})
                page.goto(url)
                sync_api.expect(page.get_by_text("Viewing only until unlocked")).to_be_visible(timeout=90_000)
                eta0 = _input(page, "eta0", "input.mantine-NumberInput-input")
                eta0.fill("0.8")
                sync_api.expect(page.get_by_text("eta0 was not changed").first).to_be_visible(timeout=20_000)
                sync_api.expect(eta0).to_have_value("0.1", timeout=20_000)
                assert worker.filter_params().eta0 == 0.1

                code = _input(page, "passcode", "")
                unlock(page, code, "wrong-guess")
                sync_api.expect(page.get_by_text("wrong passcode")).to_be_visible(timeout=20_000)
                unlock(page, code, CODE)
                sync_api.expect(page.get_by_text("unlocked: this tab may change the run")).to_be_visible(
                    timeout=20_000)
                eta0.fill("0.42")
                assert wait_for(lambda: worker.filter_params().eta0 == 0.42, 20), worker.filter_params()

                other = browser.new_page(viewport={"width": 1200, "height": 900})
                other.goto(url)
                other_eta0 = _input(other, "eta0", "input.mantine-NumberInput-input")
                sync_api.expect(other_eta0).to_have_value("0.42", timeout=60_000)  # viewers see the change
                other_eta0.fill("1.5")
                sync_api.expect(other.get_by_text("eta0 was not changed").first).to_be_visible(timeout=20_000)
                assert worker.filter_params().eta0 == 0.42
                assert CODE not in other.content() and CODE not in page.content()
            finally:
                browser.close()
    finally:
        dash.shutdown()
        server.stop()
        worker.close()
