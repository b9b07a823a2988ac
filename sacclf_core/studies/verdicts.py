"""The verdict rules: each claim of the paper judged from per-seed numbers, with its rule in words.

Every rule returns a :class:`Judgement`: ``"reproduced"``, ``"partly"`` or ``"not reproduced"``
(``"no data"`` when a side has no run), the rule that decided it, and the numbers it used. The
rules are pure functions of numbers, so that a test can give them constructed values.

Runs are paired by seed (seed s of one variant against seed s of the other); a claim that a cost
is *lower* needs it on most seeds *and* a difference of means larger than the seeds' spread.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

REPRODUCED, PARTLY, NOT_REPRODUCED, NO_DATA = "reproduced", "partly", "not reproduced", "no data"
#: Share of paired seeds on which a "lower" claim must hold (4 of 5).
SEED_SHARE = 0.8
#: Relative tolerance of a "similar" claim: means within 10 % of the larger one count as similar.
SIMILAR_RTOL = 0.1
#: Measured CLF violation rate (over every training step from the first) that counts as safe: the
#: 0.1 % target of the violation rule (docs/ARCHITECTURE.md, decision 7).
SAFE_RATE = 1e-3

PerSeed = Mapping[int, float]


@dataclass(frozen=True)
class Judgement:
    """A verdict, the rule that decided it and the numbers it used."""

    verdict: str
    rule: str
    numbers: str


def _finite(values: PerSeed) -> dict[int, float]:
    return {s: float(v) for s, v in values.items() if v is not None and math.isfinite(float(v))}


def mean_std(values: PerSeed) -> tuple[float, float]:
    """Mean and population std of the finite values (NaN, NaN when there are none)."""
    a = np.array(list(_finite(values).values()))
    return (float(a.mean()), float(a.std())) if a.size else (math.nan, math.nan)


def fmt_ms(values: PerSeed, digits: int = 3) -> str:
    """``"1.23 ± 0.4 (n=5)"``."""
    m, s = mean_std(values)
    n = len(_finite(values))
    return "–" if not n else f"{m:.{digits}g} ± {s:.2g} (n={n})"


def _paired(a: PerSeed, b: PerSeed) -> list[tuple[float, float]]:
    a, b = _finite(a), _finite(b)
    return [(a[s], b[s]) for s in sorted(set(a) & set(b))]


def needed_seeds(n: int) -> int:
    """Paired seeds of ``n`` on which a "lower" claim must hold: ``ceil(SEED_SHARE n)``."""
    return math.ceil(SEED_SHARE * n - 1e-9)


LOWER_RULE = (f"reproduced: lower on >= {int(SEED_SHARE * 100)} % of paired seeds (4 of 5) and the means differ "
              "by more than the larger std; partly: lower mean only; not reproduced: mean not lower")


def lower(a: PerSeed, b: PerSeed, *, what: str = "J") -> Judgement:
    """The claim "``a`` is lower than ``b``" (a cost, a command variation)."""
    pairs = _paired(a, b)
    if not pairs:
        return Judgement(NO_DATA, LOWER_RULE, "")
    wins = sum(x < y for x, y in pairs)
    (ma, sa), (mb, sb) = mean_std(a), mean_std(b)
    nums = f"{what} {fmt_ms(a)} vs {fmt_ms(b)}; lower on {wins} of {len(pairs)} seeds"
    if wins >= needed_seeds(len(pairs)) and mb - ma > max(sa, sb):
        return Judgement(REPRODUCED, LOWER_RULE, nums)
    return Judgement(PARTLY if ma < mb else NOT_REPRODUCED, LOWER_RULE, nums)


SIMILAR_RULE = (f"reproduced: the means differ by at most max(larger std, {int(SIMILAR_RTOL * 100)} % of the larger "
                "mean); partly: by at most twice that; not reproduced: more")


def similar(a: PerSeed, b: PerSeed, *, what: str = "J") -> Judgement:
    """The claim "``a`` and ``b`` are similar"."""
    if not _paired(a, b):
        return Judgement(NO_DATA, SIMILAR_RULE, "")
    (ma, sa), (mb, sb) = mean_std(a), mean_std(b)
    allowed = max(sa, sb, SIMILAR_RTOL * max(abs(ma), abs(mb)))
    diff = abs(ma - mb)
    nums = f"{what} {fmt_ms(a)} vs {fmt_ms(b)}; |difference| {diff:.3g}, allowed {allowed:.3g}"
    verdict = REPRODUCED if diff <= allowed else PARTLY if diff <= 2 * allowed else NOT_REPRODUCED
    return Judgement(verdict, SIMILAR_RULE, nums)


LOWER_TIGHTER_RULE = ("reproduced: lower on >= 80 % of paired seeds, the means differ by more than the larger std, "
                      "and a smaller std; partly: lower mean only; not reproduced: mean not lower")


def lower_and_tighter(a: PerSeed, b: PerSeed) -> Judgement:
    """The claim "``a`` has a markedly lower mean cost and a smaller spread than ``b``"."""
    low = lower(a, b)
    if low.verdict == NO_DATA:
        return Judgement(NO_DATA, LOWER_TIGHTER_RULE, "")
    tighter = mean_std(a)[1] < mean_std(b)[1]
    verdict = REPRODUCED if low.verdict == REPRODUCED and tighter else (
        NOT_REPRODUCED if low.verdict == NOT_REPRODUCED else PARTLY)
    return Judgement(verdict, LOWER_TIGHTER_RULE, low.numbers)


STEADIER_RULE = "reproduced: lower mean and smaller std; partly: one of the two; not reproduced: neither"


def steadier(a: PerSeed, b: PerSeed) -> Judgement:
    """The claim "``a`` has a (small) cost reduction and a better stability (smaller spread) than ``b``"."""
    if not _paired(a, b):
        return Judgement(NO_DATA, STEADIER_RULE, "")
    (ma, sa), (mb, sb) = mean_std(a), mean_std(b)
    hits = (ma < mb) + (sa < sb)
    return Judgement((NOT_REPRODUCED, PARTLY, REPRODUCED)[hits], STEADIER_RULE, f"J {fmt_ms(a)} vs {fmt_ms(b)}")


def combine(judgements: Sequence[Judgement], labels: Sequence[str]) -> Judgement:
    """One verdict over several settings (strict and slight): reproduced if all are, not reproduced
    if none is even partly, partly otherwise."""
    have = [(j, lab) for j, lab in zip(judgements, labels, strict=True) if j.verdict != NO_DATA]
    if not have:
        return Judgement(NO_DATA, judgements[0].rule if judgements else "", "")
    verdicts = {j.verdict for j, _ in have}
    verdict = REPRODUCED if verdicts == {REPRODUCED} else NOT_REPRODUCED if verdicts == {NOT_REPRODUCED} else PARTLY
    rule = f"{have[0][0].rule}; over the settings: reproduced if every one is, not reproduced if none is even partly"
    return Judgement(verdict, rule, "; ".join(f"{lab}: {j.numbers} ({j.verdict})" for j, lab in have))


SAFE_RULE = (f"reproduced: the measured violation rate over every training step from the first is at most "
             f"{SAFE_RATE:.1%} on every seed; partly: its mean is at most half of plain SAC's; not reproduced: more")


def safe(rates: PerSeed, plain: PerSeed) -> Judgement:
    """The claim "SAC-CLF is safe during learning": per-seed violation rates against plain SAC's."""
    r = _finite(rates)
    if not r:
        return Judgement(NO_DATA, SAFE_RULE, "")
    m, p = mean_std(r)[0], mean_std(plain)[0]
    nums = (f"violations {100 * m:.2f} % of training steps (seeds {min(r.values()):.2%} to {max(r.values()):.2%})"
            + (f"; plain SAC {100 * p:.2f} %" if math.isfinite(p) else ""))
    if max(r.values()) <= SAFE_RATE:
        return Judgement(REPRODUCED, SAFE_RULE, nums)
    return Judgement(PARTLY if math.isfinite(p) and m <= 0.5 * p else NOT_REPRODUCED, SAFE_RULE, nums)


EFFICIENT_RULE = ("reproduced: fewer steps to 1.2 J_LQR (median over seeds; never counts as infinitely many) and a "
                  "lower mean final J than plain SAC; partly: one of the two; not reproduced: neither")


def fmt_steps(values: Sequence[float]) -> str:
    """Median (range) of steps to a level, ``never`` for a seed that did not reach it."""
    if not values:
        return "–"
    med = float(np.median(values))
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return "never"
    hi = f"{max(values):,.0f}" if all(map(math.isfinite, values)) else "never"
    return f"{med:,.0f} ({min(finite):,.0f}-{hi})" if math.isfinite(med) else f"never ({min(finite):,.0f}-{hi})"


def efficient(steps: Sequence[float], final: PerSeed, plain_steps: Sequence[float], plain_final: PerSeed
              ) -> Judgement:
    """The claim "SAC-CLF is sample-efficient and outperforms plain SAC"."""
    if not steps or not plain_steps:
        return Judgement(NO_DATA, EFFICIENT_RULE, "")
    faster = float(np.median(steps)) < float(np.median(plain_steps))
    cheaper = mean_std(final)[0] < mean_std(plain_final)[0]
    nums = (f"steps to 1.2 J_LQR {fmt_steps(steps)} vs {fmt_steps(plain_steps)}; final J {fmt_ms(final)} vs "
            f"{fmt_ms(plain_final)}")
    return Judgement((NOT_REPRODUCED, PARTLY, REPRODUCED)[faster + cheaper], EFFICIENT_RULE, nums)


__all__ = ["NOT_REPRODUCED", "NO_DATA", "PARTLY", "REPRODUCED", "SAFE_RATE", "SEED_SHARE", "Judgement", "combine",
           "efficient", "fmt_ms", "fmt_steps", "lower", "lower_and_tighter", "mean_std", "needed_seeds", "safe",
           "similar", "steadier"]
