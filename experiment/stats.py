"""The statistics a claim needs: intervals for rates, times over every start, paired tests on shared starts.

Pure functions of plain numbers (no scipy: exact binomial tails are a few lines).

* :func:`wilson` — the 95 % Wilson score interval of a success rate (sound at 0/n and n/n, unlike the
  normal approximation).
* :func:`all_starts_times` — time to goal with a miss counted as *never*: the median over every start (it
  exists only when more than half scored) and the mean of min(time, limit); no survivorship.
* :func:`mcnemar` — are two agents' successes on the same starts distinguishable? (exact, on the
  discordant pairs).
* :func:`sign_test` — are two agents' times on the same starts distinguishable? (a miss is slower than any goal).
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from typing import Sequence

#: z of a two-sided 95 % interval.
Z95 = 1.959963984540054
#: Below this p a paired difference is called distinguishable.
ALPHA = 0.05


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of successes/n ((0, 1) when n = 0)."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"successes {successes} outside 0..{n}")
    p = successes / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exact at the ends (no rounding past the rate)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


@dataclass(frozen=True)
class StartTimes:
    """Time to goal over every start, a miss counted as never (see the module docstring)."""

    median_all: float | None  # median over every start, a miss = never: None unless more than half scored
    mean_capped: float | None  # mean of min(time, limit) over every start, a miss = the limit (None: no starts)
    median_goals: float | None  # the successful episodes' median (survivorship: shown beside, labelled)


def all_starts_times(times: Sequence[float], scored: Sequence[bool], limit: float) -> StartTimes:
    """`times[i]` the episode's end time, `scored[i]` whether it ended in a goal, `limit` the episode time limit."""
    if len(times) != len(scored):
        raise ValueError("times and scored must have one entry per start")
    n = len(times)
    goals = sorted(float(t) for t, s in zip(times, scored) if s)
    if n == 0:
        return StartTimes(None, None, None)
    ordered = goals + [math.inf] * (n - len(goals))  # a miss is slower than every goal
    median = statistics.median(ordered)
    capped = statistics.fmean(min(float(t), limit) if s else limit for t, s in zip(times, scored))
    return StartTimes(median if math.isfinite(median) else None, capped,
                      statistics.median(goals) if goals else None)


def binomial_two_sided(k: int, n: int) -> float:
    """Exact two-sided p of k or a more extreme count in n fair coin flips (1.0 for n = 0)."""
    if n <= 0:
        return 1.0
    k = min(k, n - k)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


@dataclass(frozen=True)
class Paired:
    """One paired comparison of agent A against agent B on the starts both played."""

    pairs: int  # shared starts
    a_better: int  # starts where A did better (scored where B missed; or faster)
    b_better: int
    p: float  # exact two-sided p

    @property
    def distinguishable(self) -> bool:
        return self.p < ALPHA

    def verdict(self, a: str = "A", b: str = "B") -> str:
        """'A better (p = 0.02)', 'B better (...)' or 'not distinguishable (p = 0.5)'."""
        if not self.distinguishable:
            return f"not distinguishable (p = {self.p:.2g})"
        return f"{a if self.a_better > self.b_better else b} better (p = {self.p:.2g})"

    def to_dict(self) -> dict[str, float | int | bool]:
        return {"pairs": self.pairs, "a_better": self.a_better, "b_better": self.b_better, "p": self.p,
                "distinguishable": self.distinguishable}


def mcnemar(a_scored: Sequence[bool], b_scored: Sequence[bool]) -> Paired:
    """Exact McNemar test of two agents' successes on the same starts (index i = the same start)."""
    if len(a_scored) != len(b_scored):
        raise ValueError("both agents must have played the same starts")
    a_only = sum(bool(a) and not bool(b) for a, b in zip(a_scored, b_scored))
    b_only = sum(bool(b) and not bool(a) for a, b in zip(a_scored, b_scored))
    return Paired(len(a_scored), a_only, b_only, binomial_two_sided(a_only, a_only + b_only))


def sign_test(a_times: Sequence[float], b_times: Sequence[float]) -> Paired:
    """Sign test of two agents' times on the same starts (a miss given as math.inf); ties are dropped."""
    if len(a_times) != len(b_times):
        raise ValueError("both agents must have played the same starts")
    faster = sum(a < b for a, b in zip(a_times, b_times))
    slower = sum(a > b for a, b in zip(a_times, b_times))
    return Paired(len(a_times), faster, slower, binomial_two_sided(faster, faster + slower))
