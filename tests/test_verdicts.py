"""The verdict rules of the results page, on constructed per-seed numbers, in both directions."""

from __future__ import annotations

import math

import pytest

from sacclf_core.studies import verdicts as rules


def _seeds(*values: float) -> dict[int, float]:
    return dict(enumerate(values))


def test_lower_needs_four_of_five_seeds_and_a_gap_beyond_the_spread() -> None:
    clear = rules.lower(_seeds(1.0, 1.1, 0.9, 1.0, 1.05), _seeds(2.0, 2.1, 1.9, 2.2, 2.0))
    assert clear.verdict == rules.REPRODUCED and "lower on 5 of 5 seeds" in clear.numbers
    # lower on 3 of 5 seeds only, and a mean a little lower: partly
    some = rules.lower(_seeds(1.0, 1.0, 1.0, 3.0, 3.0), _seeds(2.0, 2.0, 2.0, 2.1, 2.1))
    assert some.verdict == rules.PARTLY
    # lower on every seed, but by less than the spread: partly
    noisy = rules.lower(_seeds(1.0, 5.0, 1.0, 5.0, 1.0), _seeds(1.1, 5.1, 1.1, 5.1, 1.1))
    assert noisy.verdict == rules.PARTLY
    assert rules.lower(_seeds(2.0, 2.0, 2.0), _seeds(1.0, 1.0, 1.0)).verdict == rules.NOT_REPRODUCED
    assert rules.lower({}, _seeds(1.0)).verdict == rules.NO_DATA


def test_pairs_are_by_seed_not_by_position() -> None:
    a = {0: 1.0, 1: 1.0, 2: 1.0, 3: 1.0, 4: 1.0}
    b = {0: 2.0, 1: 2.0, 2: 2.0, 3: 2.0, 7: 0.5}  # seed 7 has no partner and is not counted
    assert "lower on 4 of 4 seeds" in rules.lower(a, b).numbers
    assert rules.needed_seeds(5) == 4 and rules.needed_seeds(3) == 3 and rules.needed_seeds(1) == 1


def test_similar_allows_the_spread_or_ten_percent() -> None:
    assert rules.similar(_seeds(1.0, 1.2, 0.8), _seeds(1.05, 1.25, 0.85)).verdict == rules.REPRODUCED
    assert rules.similar(_seeds(1.0, 1.0), _seeds(1.15, 1.15)).verdict == rules.PARTLY  # 0.15 > 0.115, <= 0.23
    assert rules.similar(_seeds(1.0, 1.0), _seeds(2.0, 2.0)).verdict == rules.NOT_REPRODUCED


def test_lower_and_tighter_and_steadier() -> None:
    a, b = _seeds(1.0, 1.1, 1.0, 1.05, 1.0), _seeds(3.0, 5.0, 2.5, 4.0, 3.5)
    assert rules.lower_and_tighter(a, b).verdict == rules.REPRODUCED
    assert rules.lower_and_tighter(b, a).verdict == rules.NOT_REPRODUCED
    wide = _seeds(0.1, 0.2, 0.1, 0.2, 1.9)  # lower on 4 of 5, but a larger std than b
    tight_b = _seeds(2.0, 2.05, 2.0, 2.05, 2.0)
    assert rules.lower_and_tighter(wide, tight_b).verdict == rules.PARTLY
    assert rules.steadier(a, b).verdict == rules.REPRODUCED
    assert rules.steadier(_seeds(1.0, 3.0), _seeds(2.1, 2.1)).verdict == rules.PARTLY  # lower mean, larger spread
    assert rules.steadier(b, a).verdict == rules.NOT_REPRODUCED


def test_combine_over_settings() -> None:
    r, p, n = (rules.Judgement(v, "rule", "x") for v in (rules.REPRODUCED, rules.PARTLY, rules.NOT_REPRODUCED))
    assert rules.combine([r, r], ["strict", "slight"]).verdict == rules.REPRODUCED
    assert rules.combine([r, n], ["strict", "slight"]).verdict == rules.PARTLY
    assert rules.combine([p, p], ["strict", "slight"]).verdict == rules.PARTLY
    assert rules.combine([n, n], ["strict", "slight"]).verdict == rules.NOT_REPRODUCED
    assert "strict: x (reproduced); slight: x (not reproduced)" in rules.combine([r, n], ["strict", "slight"]).numbers


def test_safe_is_the_violation_target_on_every_seed() -> None:
    plain = _seeds(0.5, 0.6)
    assert rules.safe(_seeds(0.0, 0.0005), plain).verdict == rules.REPRODUCED
    assert rules.safe(_seeds(0.0, 0.002), plain).verdict == rules.PARTLY  # one seed above 0.1 %, far below plain SAC
    assert rules.safe(_seeds(0.4, 0.45), plain).verdict == rules.NOT_REPRODUCED
    assert rules.safe(_seeds(0.4, 0.45), {}).verdict == rules.NOT_REPRODUCED  # nothing to compare with


def test_efficient_counts_never_as_infinitely_many_steps() -> None:
    inf = math.inf
    j, plain_j = _seeds(1.0, 1.0, 1.0), _seeds(3.0, 3.0, 3.0)
    assert rules.efficient([500, 1000, 1500], j, [4000, inf, inf], plain_j).verdict == rules.REPRODUCED
    assert rules.efficient([inf, inf, inf], j, [4000, inf, inf], plain_j).verdict == rules.PARTLY  # cheaper, not faster
    assert rules.efficient([inf, inf, inf], plain_j, [4000, 5000, inf], j).verdict == rules.NOT_REPRODUCED
    assert rules.fmt_steps([500, 1000, inf]) == "1,000 (500-never)"
    assert rules.fmt_steps([500, inf, inf]) == "never (500-never)"
    assert rules.fmt_steps([inf]) == "never"


@pytest.mark.parametrize("values", [_seeds(1.0, 2.0, 3.0), {0: 1.0, 1: math.nan, 2: 3.0, 3: 2.0}])
def test_mean_std_ignores_missing_values(values: dict[int, float]) -> None:
    assert rules.mean_std(values) == pytest.approx((2.0, math.sqrt(2 / 3)))
