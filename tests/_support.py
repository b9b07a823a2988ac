"""Helpers shared by several test modules (importable: pytest puts ``tests/`` on ``sys.path``)."""

from __future__ import annotations

import math
import re
import socket
import subprocess
import time
from collections.abc import Callable

from sacclf_core.systems import System


class Pendulum(System):
    """A user system as a newcomer writes one (a damped pendulum, upright target): no compiled
    model, so the filter runs its Python path."""

    name = "pendulum"
    desired_state = (0.0, 0.0)
    action_low, action_high = (-2.0,), (2.0,)

    def f(self, x):
        return [x[1], 9.81 * math.sin(x[0]) - 0.1 * x[1]]

    def g(self, x):
        return [[0.0], [1.0]]

    def sample_initial_state(self, rng):
        return rng.uniform(-0.5, 0.5, size=2)


#: SAC overrides for real but tiny training runs: updates start after 40 steps on 8x8 networks.
TINY = ["sac.learning_starts=40", "sac.batch_size=32", "sac.net_arch=8,8", "sac.buffer_size=5000"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(predicate: Callable[[], bool], timeout: float, period: float = 0.1) -> bool:
    """Poll ``predicate`` every ``period`` s until it is true or ``timeout`` s pass; its last value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(period)
    return predicate()


def read_dashboard_url(proc: subprocess.Popen[str], lines: list[str], timeout: float) -> str:
    """The URL a starting dashboard prints on its stdout; every line read is appended to ``lines``.

    Raises:
        AssertionError: no URL within ``timeout`` s or before the output ended.
    """
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"SAC-CLF dashboard: (http://\S+)", line)
        if m:
            return m.group(1)
    raise AssertionError("the dashboard printed no URL:\n" + "".join(lines))


def unlock(page: object, passcode_box: object, code: str) -> None:
    """Unlock a dashboard tab in chromium: the passcode typed into ``passcode_box``, then the Unlock
    button's click, once the button is there and enabled.

    The click is dispatched to the button itself (its ``click`` event, which the page's handler
    receives as from a mouse). Playwright's ``click()`` first waits for the button to stand still
    over two animation frames, and on a loaded machine the live status rows above it reflow at
    every update, so it timed out (30 s) there while the button stood ready."""
    from playwright import sync_api

    passcode_box.fill(code)  # type: ignore[attr-defined]
    button = page.get_by_role("button", name="Unlock")  # type: ignore[attr-defined]
    sync_api.expect(button).to_be_enabled(timeout=90_000)
    button.dispatch_event("click")
