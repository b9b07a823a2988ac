"""The container's dashboard in chromium: read-only without the printed passcode, operable with it.

Run by ``scripts/docker-smoke.sh`` against a running container (``--url``), with the passcode the
container printed (``docker logs``) and the run directory it writes to through the mounted volume
(``--runs``), so that every check is on what the running training received, not only on the page:

* a tab that never entered the passcode says it is viewing only; its eta0 change snaps back and
  its Kick is refused, and neither reaches the run's ``events.jsonl``;
* a second tab enters the printed passcode, unlocks, sets eta0 = 0.25 and kicks: both reach the run;
* a third tab, opened while the second is unlocked, shows eta0 = 0.25 and is read-only as the first;
* a screenshot of the operator's tab goes to ``--screenshot``.

Debian's chromium (``/usr/bin/chromium``), headless, with the flags the test suite uses.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path

from playwright import sync_api

CHROMIUM = "/usr/bin/chromium"
#: for every page action and check: on a loaded 2-core machine a software-rendered page is slow
TIMEOUT = 120_000
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def wait_until(predicate: Callable[[], bool], timeout: float, period: float = 0.2) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(period)
    return predicate()


def events(runs: Path, kind: str) -> list[dict]:
    """The events of ``kind`` in the (only) run under ``runs`` so far."""
    found = sorted(runs.glob("dashboard-*/events.jsonl"))
    if not found:
        return []
    lines = found[-1].read_text().split("\n")[:-1]  # complete lines only
    return [e for line in lines if (e := json.loads(line))["event"] == kind]


def labelled_input(page: sync_api.Page, label: str) -> sync_api.Locator:
    lab = page.locator("label").filter(has_text=re.compile(f"^{re.escape(label)}$"))
    lab.wait_for(timeout=90_000)
    return lab.locator("xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]").locator("input").first


def number_box(page: sync_api.Page, label: str) -> sync_api.Locator:
    """The number input beside the slider labelled ``label``."""
    lab = page.locator("label").filter(has_text=re.compile(f"^{re.escape(label)}$"))
    lab.wait_for(timeout=90_000)
    slider_id = lab.get_attribute("for")
    return page.locator(f"[id='{slider_id}']").locator("xpath=..").locator("input.mantine-NumberInput-input")


def locked_tab(browser: sync_api.Browser, url: str, eta0_shown: str) -> sync_api.Page:
    """A new tab that never entered the passcode: it says so, shows eta0 = ``eta0_shown``, and
    its eta0 change snaps back and its Kick is refused."""
    tab = browser.new_page(viewport={"width": 1000, "height": 700})
    tab.set_default_timeout(TIMEOUT)
    tab.goto(url)
    sync_api.expect(tab.get_by_text("Viewing only until unlocked")).to_be_visible(timeout=TIMEOUT)
    eta0 = number_box(tab, "eta0")
    sync_api.expect(eta0).to_have_value(eta0_shown, timeout=TIMEOUT)
    eta0.fill("0.9")
    eta0.press("Enter")
    sync_api.expect(eta0).to_have_value(eta0_shown, timeout=TIMEOUT)
    tab.get_by_role("button", name="Kick").click()
    sync_api.expect(tab.get_by_text("kick was not changed").first).to_be_visible(timeout=TIMEOUT)
    return tab


def check(url: str, passcode: str, runs: Path, screenshot: Path) -> None:
    expect = sync_api.expect
    t0 = time.monotonic()

    def say(text: str) -> None:
        print(f"docker-smoke browser ({time.monotonic() - t0:.0f} s): {text}", flush=True)
    # Each tab renders the 3-D scene in software here: at most two are open at once.
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            locked_tab(browser, url, "0.1").close()
            time.sleep(2.0)
            assert events(runs, "kick") == [] and events(runs, "set_filter_params") == [], \
                "a tab without the passcode changed the run"
            say("without the passcode the tab is read-only (eta0 snapped back, Kick refused, nothing reached "
                "the run)")

            operator = browser.new_page(viewport={"width": 1280, "height": 900})
            operator.set_default_timeout(TIMEOUT)
            operator.goto(url)
            labelled_input(operator, "passcode").fill(passcode)
            operator.get_by_role("button", name="Unlock").click()
            expect(operator.get_by_text("unlocked: this tab may change the run")).to_be_visible(timeout=TIMEOUT)
            number_box(operator, "eta0").fill("0.25")
            expect(operator.get_by_text("eta0 = 0.25 sent to the running filter")).to_be_visible(timeout=TIMEOUT)
            assert wait_until(lambda: [e["changed"] for e in events(runs, "set_filter_params")]
                              == [{"eta0": [0.1, 0.25]}], 60), events(runs, "set_filter_params")
            operator.get_by_role("button", name="Kick").click()
            expect(operator.get_by_text(re.compile(r"kick of .* sent")).first).to_be_visible(timeout=TIMEOUT)
            assert wait_until(lambda: len(events(runs, "kick")) == 1, 60), "the operator's kick did not reach the run"
            say("with the printed passcode the tab operates the run (eta0 0.1 -> 0.25 and a kick, both in "
                "events.jsonl)")

            locked_tab(browser, url, "0.25").close()
            time.sleep(2.0)
            assert len(events(runs, "kick")) == 1 and len(events(runs, "set_filter_params")) == 1, \
                "a tab without the passcode changed the run while another was unlocked"
            say("a new tab, while the operator's is unlocked: shows eta0 0.25 and is read-only")

            for button in operator.locator(".mantine-Notification-closeButton").all():
                if button.is_visible():
                    button.click()
            screenshot.parent.mkdir(parents=True, exist_ok=True)
            operator.screenshot(path=str(screenshot))
            assert screenshot.stat().st_size > 50_000, f"{screenshot}: {screenshot.stat().st_size} bytes"
            say(f"screenshot {screenshot} ({screenshot.stat().st_size:,} bytes)")
        finally:
            browser.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", required=True, help="the dashboard's page, e.g. http://127.0.0.1:18431")
    ap.add_argument("--passcode", required=True, help="the operator passcode the container printed")
    ap.add_argument("--runs", type=Path, required=True, help="the host directory mounted as the runs volume")
    ap.add_argument("--screenshot", type=Path, required=True, help="where the PNG goes")
    args = ap.parse_args(argv)
    try:
        check(args.url, args.passcode, args.runs, args.screenshot)
    except (AssertionError, sync_api.Error) as e:
        print(f"docker-smoke browser: FAILED: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
