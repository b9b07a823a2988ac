"""The learning curve's y axis: diverged training episodes are cut off at the top, lines spread over
decades take a log axis, so that the policy's evaluations and the LQR line stay readable."""

from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

import numpy as np
import pytest
from _support import free_port

from app.curve import curve_axis, learning_chart, log_axis, typical
from app.plots import EpisodeHistory, EpisodeTrace, LearningView, LivePlots
from app.server import make_server

#: training episodes of a badly weighted plant: a third diverged at about 10,000
EPISODES = [230.0, 9800.0, 180.0, 210.0, 10400.0, 150.0, 120.0, 9900.0, 90.0, 70.0, 60.0, 55.0]


def _history(values: list[float]) -> SimpleNamespace:
    """An episode history whose curve metric (NCT: -return_) is ``values``."""
    return SimpleNamespace(step=[100.0 * (i + 1) for i in range(len(values))], cost=[v / 2 for v in values],
                           return_=[-v for v in values])


def _share(axis_range: tuple[float, float], value: float, log: bool) -> float:
    """Where ``value`` sits on the axis, 0 (bottom) to 1 (top)."""
    lo, hi = axis_range
    if log:
        return (math.log10(value) - math.log10(lo)) / (math.log10(hi) - math.log10(lo))
    return (value - lo) / (hi - lo)


def test_diverged_episodes_are_cut_off_and_the_lines_fill_the_axis() -> None:
    lv = LearningView(env="nct", eval_steps=[400.0, 800.0, 1200.0], eval_values=[40.0, 31.0, 27.0],
                      refs={"lqr": 25.0, "filter_alone": 60.0, "J_star": 21.0})
    chart = learning_chart(lv, _history(EPISODES))
    axis = chart.axis
    assert not axis.log and axis.clipped
    lo, hi = axis.ticks[0]
    assert 60.0 <= hi <= 100.0  # the filter-alone line fits, the 10,000s do not stretch the axis
    assert _share((lo, hi), 25.0, False) > 0.2  # LQR well off the bottom
    assert axis.episodes_label("training episodes") == "training episodes (diverged: above the top)"
    assert axis.label("J_total = ...", "J_total") == "J_total = ..."
    assert chart.scales["y"] == {"range": (lo, hi)}


def test_lines_spread_over_decades_take_a_log_axis() -> None:
    """A diverged LQR reference (251.9) and filter alone (6,000) beside a policy at 25: log scale."""
    lv = LearningView(env="pvtol", eval_steps=[2000.0, 4000.0], eval_values=[30.0, 25.0],
                      refs={"lqr": 251.9, "filter_alone": 6000.0})
    chart = learning_chart(lv, _history(EPISODES))
    axis = chart.axis
    assert axis.log and chart.scales["y"]["distr"] == 3
    (lo, hi), pos, labels = axis.ticks
    assert lo <= 25.0 and hi >= 6000.0 and len(set(labels)) == len(pos) >= 3
    for v in (25.0, 251.9, 6000.0):
        assert 0.0 <= _share((lo, hi), v, True) <= 1.0
    assert _share((lo, hi), 251.9, True) - _share((lo, hi), 25.0, True) > 0.2  # apart, not flattened
    assert axis.label("J_total = ∫ (r_e(x) + u'Ru) dt", "J_total") == "J_total, log scale"


def test_before_the_first_evaluation_the_typical_episodes_decide_the_axis() -> None:
    chart = learning_chart(LearningView(env="nct"), _history(EPISODES))
    assert chart.axis.clipped and not chart.axis.log
    assert 230.0 <= chart.axis.ticks[0][1] < 1000.0
    assert sorted(typical(EPISODES)) == sorted(v for v in EPISODES if v < 1000)


def test_a_healthy_run_keeps_its_linear_axis_over_every_line() -> None:
    """The satellite's usual picture (policy 0.55, LQR 0.54, filter alone 1.73): linear, nothing cut off."""
    axis = curve_axis([0.9, 0.6, 0.55, 0.54, 1.73], [2.1, 1.4, 1.1, 0.8, 0.7], fit_episodes=False)
    assert not axis.log and not axis.clipped
    assert axis.ticks[0][0] == 0.0 and axis.ticks[0][1] >= 1.73
    assert axis.episodes_label("state cost J") == "state cost J"


@pytest.mark.parametrize("values", [[25.0, 6000.0], [0.003, 0.5], [1.0, 1e9], [12.0, 13.0]])
def test_log_ticks_cover_the_data_with_three_labels_or_more(values: list[float]) -> None:
    (lo, hi), pos, labels = log_axis(values)
    assert lo <= min(values) and hi >= max(values) and pos[0] == lo and pos[-1] == hi
    assert len(pos) >= 3 and len(set(labels)) == len(labels) and all(b > a for a, b in itertools.pairwise(pos))
    assert len(pos) <= 12


def test_the_charts_get_the_axis_on_a_real_server() -> None:
    """LivePlots sends the log scale and the label to the learning curve, and cuts the episode-cost
    chart's diverged episodes off."""
    server = make_server("127.0.0.1", free_port())
    try:
        plots = LivePlots(server)
        plots.configure(1, "–", server.gui.add_folder("plots"), "pvtol", episode_s=10.0)
        history = EpisodeHistory()
        history.extend([SimpleNamespace(episode=i, cost_J=v / 2, violation_rate=0.0, intervention_rate=0.0,
                                        step=100 * (i + 1), return_=-v) for i, v in enumerate(EPISODES)])
        lv = LearningView(env="pvtol", eval_steps=[400.0, 800.0], eval_values=[30.0, 25.0],
                          refs={"lqr": 251.9, "filter_alone": 6000.0}, version=1)
        plots.update(EpisodeTrace(), history, lv)
        learn = plots.handles["learn"]
        assert learn.scales["y"]["distr"] == 3 and learn.axes[1]["label"] == "J_total, log scale"
        assert learn.series[2]["label"] == "training episodes (diverged: above the top)"
        assert np.isfinite(np.asarray(learn.data[3])).all()  # the LQR line is drawn
        cost = plots.handles["cost"]
        assert cost.series[1]["label"] == "state cost J (diverged: above the top)"
        assert cost.scales["y"]["range"][1] < 1000.0 and "distr" not in cost.scales["y"]
    finally:
        server.stop()
