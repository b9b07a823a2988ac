"""Short versions of the dashboard load script (``benchmarks/load_dashboard.py``): several tabs at
once, connect/disconnect cycles, slider changes at 100/s. Real server, real training (process
worker), tabs are websocket clients of viser's protocol. The 10-minute soak is ``-m slow``.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("load_dashboard", ROOT / "benchmarks" / "load_dashboard.py")
load = importlib.util.module_from_spec(_spec)
sys.modules["load_dashboard"] = load
_spec.loader.exec_module(load)


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory):
    s = load.serve(tmp_path_factory.mktemp("load") / "runs")
    try:
        yield s
    finally:
        s.close()


def test_several_tabs_at_once_all_receive_updates_and_training_goes_on(served) -> None:
    r = load.phase_tabs(served, clients=3, seconds=4.0)
    assert r["registered"] == 3 and not r["errors"]
    assert r["frames_per_s_min"] > 1.0  # every tab kept receiving frames
    assert r["steps_per_s"] > 0.0 and r["http_ms_max"] < 10_000


def test_connect_disconnect_cycles_leave_no_client_behind(served) -> None:
    r = load.phase_cycles(served, cycles=10)
    assert r["settled"] and r["clients_left"] == 0 and r["steps"] > 0


def test_slider_changes_at_100_per_second_are_all_accepted_in_order(served) -> None:
    r = load.phase_sliders(served, rate=100.0, seconds=2.0)
    assert r["sent"] == 200 and r["accepted"] == 200 and r["accepted_in_order"]
    assert r["applied_is_ordered_subsequence"] and r["final_applied"] and r["applied_to_filter"] > 0
    assert r["steps_during"] > 0


@pytest.mark.slow
def test_soak_ten_minutes_memory_flat_once_the_buffers_are_full(served) -> None:
    from app.worker import wait_for

    assert wait_for(lambda: served.step() >= 24_000, 1800.0, period=1.0)
    r = load.phase_soak(served, seconds=600.0)
    assert r["error"] is None and r["final_eta0_ok"] and r["max_frame_gap_s"] < 10.0
    assert r["server_slope_mb_per_min"] < 1.0 and r["training_slope_mb_per_min"] < 1.0
