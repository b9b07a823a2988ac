"""The dashboard's status panel says which CLF condition the running filter enforces."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from app.controls import format_status
from sacclf_core import FilterParams
from sacclf_core.training import RunStatus


def _status(params: FilterParams, *, use_filter: bool = True) -> RunStatus:
    return RunStatus(state="running", step=10, total_steps=100, episodes=0, steps_per_s=5.0,
                     last_cost=math.nan, violation_rate=0.0, params=params, error=None,
                     out_dir=Path("runs/x"), use_filter=use_filter)


@pytest.mark.parametrize(
    ("params", "expected"),
    [
        (FilterParams(condition="sampled"), "| CLF condition | sampled (V decreases over each step, rk4 prediction) |"),
        (FilterParams(condition="sampled", predictor="euler"), "sampled (V decreases over each step, euler"),
        (FilterParams(condition="continuous"), "| CLF condition | continuous (paper: Vdot <= -eta V at the step"),
    ],
)
def test_status_names_the_condition(params: FilterParams, expected: str) -> None:
    assert expected in format_status(_status(params), worker="thread", scene_hz=20.0)


def test_plain_sac_status_says_no_filter() -> None:
    text = format_status(_status(FilterParams(), use_filter=False), worker="thread", scene_hz=20.0)
    assert "| CLF condition | none (plain SAC, monitored) |" in text
