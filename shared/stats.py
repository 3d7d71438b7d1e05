"""Success statistics that carry every source of variance (docs/evaluation.md).

A release figure is a rate measured on a few training seeds, each over a few
hundred episodes. Two things vary: which seed (the training run) and which
episodes. The statistics here keep both:

- per seed, a Wilson interval over its trials (:func:`wilson`);
- over seeds, a two-level bootstrap (:func:`two_level_bootstrap`): resample the
  seeds with replacement, then each drawn seed's episodes with replacement, and
  take the mean over the drawn seeds of each one's rate. Its percentile interval
  widens with the spread between seeds and with the episode noise within each;
  :func:`over_seeds` reports it never narrower than the Wilson interval of all
  episodes pooled, so that seeds with no failure still carry the binomial
  uncertainty a bootstrap of constant data cannot see;
- the worst seed, reported in its own column, never averaged away.

A rate is a ratio of sums over episodes: an episode contributes a numerator and
a denominator (success and 1; or, for stack-rect, stacks made and stacking or
pick attempts: :func:`stack_rect_measures`), so resampling episodes keeps the
attempts of one episode together. Pure numpy, no torch.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Z95 = 1.959963984540054
"""The standard normal's two-sided 95% quantile."""


def wilson(successes: float, trials: float, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial rate; (0, 1) without trials."""
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass(frozen=True)
class SeedEpisodes:
    """One seed's episodes: each one's numerator and denominator (e.g. success and 1)."""

    seed: int
    num: NDArray[np.float64]
    den: NDArray[np.float64]

    @classmethod
    def of(
        cls, seed: int, num: Iterable[float], den: Iterable[float] | None = None
    ) -> SeedEpisodes:
        n = np.asarray(list(num), dtype=np.float64)
        d = np.ones_like(n) if den is None else np.asarray(list(den), dtype=np.float64)
        if n.shape != d.shape or n.ndim != 1 or len(n) == 0:
            raise ValueError(f"seed {seed}: need one numerator and denominator per episode")
        if np.any(d < 0) or np.any(n < 0) or np.any(n > d):
            raise ValueError(f"seed {seed}: need 0 <= numerator <= denominator")
        return cls(seed, n, d)

    @property
    def rate(self) -> float:
        total = float(self.den.sum())
        return float(self.num.sum()) / total if total > 0 else 0.0

    def interval(self) -> tuple[float, float]:
        """Wilson 95% interval over this seed's trials."""
        return wilson(float(self.num.sum()), float(self.den.sum()))


def two_level_bootstrap(
    seeds: Sequence[SeedEpisodes], draws: int = 10_000, seed: int = 0, level: float = 0.95
) -> tuple[float, float]:
    """Percentile interval of the mean over seeds of each seed's rate, resampling seeds and
    then each drawn seed's episodes (module docstring). Degenerate (low == high) exactly
    when no resample can differ: every episode of every seed has the same rate."""
    if not seeds:
        raise ValueError("no seeds to bootstrap")
    rng = np.random.default_rng(seed)
    means = np.zeros(draws)
    picks = rng.integers(len(seeds), size=(draws, len(seeds)))
    for j, s in enumerate(seeds):
        # Every time seed j is drawn, its episodes are resampled afresh.
        times = int((picks == j).sum())
        if times == 0:
            continue
        idx = rng.integers(len(s.num), size=(times, len(s.num)))
        num, den = s.num[idx].sum(axis=1), s.den[idx].sum(axis=1)
        rates = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
        rows, _ = np.nonzero(picks == j)
        np.add.at(means, rows, rates)
    means /= len(seeds)
    tail = (1 - level) / 2 * 100
    low, high = np.percentile(means, [tail, 100 - tail])
    return (float(low), float(high))


@dataclass(frozen=True)
class OverSeeds:
    """A figure over seeds: mean, interval, the worst seed and every seed's own figure."""

    mean: float
    low: float
    high: float
    worst: float
    worst_seed: int
    worst_low: float
    """Wilson lower bound of the worst seed."""
    per_seed: Mapping[int, tuple[float, float, float]]
    """seed -> (rate, Wilson low, Wilson high)."""
    trials: int
    """Trials over all seeds (episodes, or attempts for a per-attempt measure)."""


def over_seeds(seeds: Sequence[SeedEpisodes], draws: int = 10_000, seed: int = 0) -> OverSeeds:
    """Mean over seeds, its two-level bootstrap interval widened to contain the pooled
    Wilson interval, and the worst seed (module docstring)."""
    boot_low, boot_high = two_level_bootstrap(seeds, draws, seed)
    num = sum(float(s.num.sum()) for s in seeds)
    den = sum(float(s.den.sum()) for s in seeds)
    pool_low, pool_high = wilson(num, den)
    rates = [s.rate for s in seeds]
    worst = seeds[int(np.argmin(rates))]
    return OverSeeds(
        mean=float(np.mean(rates)),
        low=min(boot_low, pool_low),
        high=max(boot_high, pool_high),
        worst=worst.rate,
        worst_seed=worst.seed,
        worst_low=worst.interval()[0],
        per_seed={s.seed: (s.rate, *s.interval()) for s in seeds},
        trials=int(den),
    )


@dataclass(frozen=True)
class StackRectEpisodes:
    """stack-rect's three measures of one seed, each as per-episode numerators/denominators."""

    per_place: SeedEpisodes
    """Stacks per stacking attempt (executed place): the paper's measure."""
    per_pick: SeedEpisodes
    """Stacks per pick attempt (executed pick): failed grasps count against it."""
    every_stack: SeedEpisodes
    """Share of episodes that made every stack they could."""


def stack_rect_measures(
    seed: int, episodes: Sequence[int], steps: Sequence[Mapping[str, object]], possible: int
) -> StackRectEpisodes:
    """stack-rect's measures from a robot run's steps (``steps.csv`` rows: ``episode``,
    ``action``, ``executed``, ``reward``), over ``episodes`` (every episode of the run,
    those without a step included). A stack is an executed place with a positive reward;
    ``possible`` is the most stacks an episode can make (its steps allow one per
    pick/place pair, its blocks one fewer than there are)."""
    index = {e: i for i, e in enumerate(episodes)}
    stacks, places, picks = (np.zeros(len(episodes)) for _ in range(3))
    for s in steps:
        i = index[int(str(s["episode"]))]
        if str(s["executed"]) not in ("True", "true", "1"):
            continue
        if s["action"] == "pick":
            picks[i] += 1
        elif s["action"] == "place":
            places[i] += 1
            stacks[i] += float(str(s["reward"])) > 0
    full = (stacks >= possible).astype(np.float64)
    return StackRectEpisodes(
        SeedEpisodes.of(seed, stacks, places),
        SeedEpisodes.of(seed, np.minimum(stacks, picks), picks),
        SeedEpisodes.of(seed, full),
    )
