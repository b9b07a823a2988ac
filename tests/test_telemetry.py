"""The telemetry stream: bounded, cursor semantics, safe across threads; episode metrics."""

from __future__ import annotations

import itertools
import math
import threading

import numpy as np
import pytest

from sacclf_core.errors import ConfigError
from sacclf_core.telemetry import EpisodeAccumulator, EpisodeRecord, StepRecord, Telemetry


def _rec(step: int) -> StepRecord:
    return StepRecord.empty(step=step, n=2, k=2, m=1)


def test_ring_buffer_keeps_only_the_newest_records_and_cursor_skips_overwritten() -> None:
    tel = Telemetry(step_capacity=5)
    for i in range(1, 13):
        tel.push_step(_rec(i))
    assert len(tel) == 5
    cursor, recs = tel.read_steps(0)
    assert cursor == 12 and [r.step for r in recs] == [8, 9, 10, 11, 12]
    tel.push_step(_rec(13))
    cursor, recs = tel.read_steps(cursor)
    assert cursor == 13 and [r.step for r in recs] == [13]
    assert tel.read_steps(cursor) == (13, [])
    assert tel.latest_step().step == 13


def test_read_with_limit_pages_through_in_order() -> None:
    tel = Telemetry(step_capacity=100)
    for i in range(1, 11):
        tel.push_step(_rec(i))
    cursor, seen = 0, []
    while True:
        cursor, recs = tel.read_steps(cursor, limit=3)
        if not recs:
            break
        seen += [r.step for r in recs]
    assert seen == list(range(1, 11))


def test_decimation_selects_every_nth_step() -> None:
    tel = Telemetry(decimate=4)
    assert [s for s in range(1, 17) if tel.wants(s)] == [4, 8, 12, 16]


@pytest.mark.parametrize("kwargs, match", [
    ({"step_capacity": 0}, r"step_capacity must be an integer in \[1, 1e\+07\], got 0"),
    ({"decimate": 0}, r"decimate must be an integer in \[1, 1e\+06\], got 0"),
])
def test_bad_sizes_are_refused(kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        Telemetry(**kwargs)


def test_concurrent_consumer_sees_every_kept_record_once_and_memory_stays_bounded() -> None:
    tel = Telemetry(step_capacity=256, episode_capacity=16)
    n = 30_000
    seen: list[int] = []
    done = threading.Event()

    def consume() -> None:
        cursor = 0
        while True:
            finished = done.is_set()
            cursor, recs = tel.read_steps(cursor)
            seen.extend(r.step for r in recs)
            if finished and not recs:
                return

    t = threading.Thread(target=consume)
    t.start()
    for i in range(1, n + 1):
        tel.push_step(_rec(i))
        if i % 1000 == 0:
            tel.push_episode(EpisodeAccumulator().finish(episode=i // 1000, step=i))
    done.set()
    t.join(10)
    assert not t.is_alive()
    assert len(tel) == 256
    assert tel.steps_pushed == n
    assert all(b > a for a, b in itertools.pairwise(seen))  # strictly increasing: no repeats
    assert seen[-1] == n
    ep_cursor, eps = tel.read_episodes(0)
    assert ep_cursor == 30 and len(eps) == 16 and eps[-1].episode == 30


def test_episode_accumulator_metrics_on_known_steps() -> None:
    acc = EpisodeAccumulator()
    us = [np.array([0.0, 1.0]), np.array([1.0, 1.0]), np.array([1.0, -1.0]), np.array([1.0, -1.0])]
    for i, u in enumerate(us):
        acc.add(state_cost=0.5, reward=-0.7, u=u, slack=[0.0, 0.2, 0.0, 0.1][i], intervened=i % 2 == 0,
                violated=i == 3, eta=[0.1, 0.3, 0.2, 0.1][i], solve_time=1e-5, V_next=0.25)
    rec = acc.finish(episode=3, step=40)
    assert rec.length == 4
    assert rec.cost_J == pytest.approx(2.0)
    assert rec.return_ == pytest.approx(-2.8)
    assert rec.violation_rate == pytest.approx(0.25)
    assert rec.slack_sum == pytest.approx(0.3)
    assert rec.slack_rate == pytest.approx(0.5)
    assert rec.intervention_rate == pytest.approx(0.5)
    # |du|: (1, 0), (0, 2), (0, 0) -> total 3 over 3 steps x 2 inputs
    assert rec.total_variation == pytest.approx(3.0)
    assert rec.smoothness == pytest.approx(0.5)
    assert (rec.eta_min, rec.eta_max) == (pytest.approx(0.1), pytest.approx(0.3))
    assert rec.solve_time_mean == pytest.approx(1e-5)
    assert rec.final_V == pytest.approx(0.25)
    d = rec.to_dict()
    assert list(d) == EpisodeRecord.fields()


def test_records_serialise_non_finite_values_as_null() -> None:
    rec = StepRecord.empty(step=1, n=2, k=2, m=1)
    d = rec.to_dict()
    assert d["V_next"] is None and d["x"] == [0.0, 0.0]
    empty = EpisodeAccumulator().finish(episode=0, step=0)
    assert math.isnan(empty.eta_min) and empty.to_dict()["eta_min"] is None
