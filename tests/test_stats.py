"""shared.stats: Wilson, the two-level bootstrap, the worst seed, stack-rect's measures."""

from __future__ import annotations

import pytest

from shared.stats import SeedEpisodes, over_seeds, stack_rect_measures, two_level_bootstrap, wilson


def seeds_of(*rates: tuple[int, int]) -> list[SeedEpisodes]:
    """Seeds with ``wins`` successes of ``n`` episodes each."""
    return [SeedEpisodes.of(i, [1.0] * w + [0.0] * (n - w)) for i, (w, n) in enumerate(rates)]


def test_wilson_known_values() -> None:
    assert wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert wilson(50, 100) == pytest.approx((0.4038, 0.5962), abs=1e-4)
    assert wilson(0, 0) == (0.0, 1.0)


def test_all_success_seeds_bootstrap_to_a_point_and_only_then() -> None:
    assert two_level_bootstrap(seeds_of((200, 200), (200, 200), (200, 200))) == (1.0, 1.0)
    low, high = two_level_bootstrap(seeds_of((200, 200), (199, 200), (200, 200)))
    assert low < high <= 1.0


def test_the_reported_interval_keeps_the_binomial_error_of_flawless_seeds() -> None:
    s = over_seeds(seeds_of((200, 200), (200, 200), (200, 200)))
    assert s.mean == s.high == 1.0
    assert s.low == pytest.approx(wilson(600, 600)[0]) and s.low < 0.995


def test_the_bootstrap_widens_with_seed_spread() -> None:
    even = two_level_bootstrap(seeds_of((180, 200), (180, 200), (180, 200)))
    spread = two_level_bootstrap(seeds_of((160, 200), (180, 200), (200, 200)))
    assert spread[1] - spread[0] > 2 * (even[1] - even[0])
    # Seed variance alone: every episode of a seed alike, seeds apart.
    two = two_level_bootstrap(seeds_of((0, 50), (50, 50)))
    assert two[0] == 0.0 and two[1] == 1.0


def test_the_worst_seed_has_its_own_column() -> None:
    s = over_seeds(seeds_of((196, 200), (200, 200), (176, 200)))
    assert (s.worst_seed, s.worst) == (2, 0.88)
    assert s.worst_low == pytest.approx(wilson(176, 200)[0])
    assert s.per_seed[1][0] == 1.0 and s.trials == 600
    assert s.low < s.mean < s.high


def test_ratio_episodes_resample_whole_episodes() -> None:
    s = SeedEpisodes.of(0, [1, 2, 0], [2, 2, 1])
    assert s.rate == pytest.approx(3 / 5)
    with pytest.raises(ValueError):
        SeedEpisodes.of(0, [2], [1])
    with pytest.raises(ValueError):
        SeedEpisodes.of(0, [], [])


def test_stack_rect_measures_known_answer() -> None:
    def step(ep: int, action: str, executed: bool, reward: float) -> dict[str, object]:
        return {"episode": ep, "action": action, "executed": str(executed), "reward": reward}

    steps = [
        # Episode 0: five pick/place pairs, five stacks (every stack it could).
        *[s for _ in range(5) for s in (step(0, "pick", True, 0), step(0, "place", True, 1))],
        # Episode 1: a failed grasp (executed pick, nothing held, the place a no-op), a
        # stack, a place that made none.
        step(1, "pick", True, 0),
        step(1, "place", False, 0),
        step(1, "pick", True, 0),
        step(1, "place", True, 1),
        step(1, "pick", True, 0),
        step(1, "place", True, 0),
    ]
    m = stack_rect_measures(7, [0, 1, 2], steps, possible=5)  # episode 2 took no step
    assert m.per_place.rate == pytest.approx(6 / 7)  # stacks per stacking attempt
    assert m.per_pick.rate == pytest.approx(6 / 8)  # failed grasps count
    assert m.every_stack.rate == pytest.approx(1 / 3)
    assert m.per_place.seed == 7
