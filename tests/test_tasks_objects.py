"""cube-in-mug and peg-in-hole: oracles, success rules, the mug penalty, splits and seeding."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from shared.abstraction import HistoryTracker
from shared.lattice import Action, action_to_index
from shared.learning.action_selection import OraclePolicy
from shared.sim.scene import MAX_PARTS
from shared.tasks.cube_in_mug import (
    BASE_MUG,
    TEST_MUGS,
    TRAIN_MUGS,
    CubeInMug,
    CubeInMugConfig,
    MugShape,
    mug_parts,
    train_mugs,
)
from shared.tasks.cube_in_mug import make as make_mug
from shared.tasks.peg_in_hole import PegInHole
from shared.tasks.peg_in_hole import make as make_peg
from workers.evaluate import rollout

Maker = Callable[..., CubeInMug | PegInHole]


@pytest.fixture
def mug_task() -> Iterator[CubeInMug]:
    task = make_mug()
    task.reset(seed=3)
    yield task
    task.close()


@pytest.fixture
def peg_task() -> Iterator[PegInHole]:
    task = make_peg(split="test")
    task.reset(seed=3)
    yield task
    task.close()


def _put(
    task: CubeInMug | PegInHole,
    body: int,
    xyz: tuple[float, float, float],
    yaw: float = 0.0,
    roll: float = 0.0,
) -> None:
    c = task.scene.client
    c.resetBasePositionAndOrientation(body, xyz, c.getQuaternionFromEuler([roll, 0.0, yaw]))


@pytest.mark.parametrize("make", [make_mug, make_peg], ids=["cube-in-mug", "peg-in-hole"])
@pytest.mark.parametrize("split", ["train", "test"])
def test_oracle_solves_the_task(make: Maker, split: str) -> None:
    task = make(split=split)
    try:
        res = rollout(OraclePolicy(task), task, HistoryTracker(1, task.crop_size), 20, seed=7)
        task.reset(seed=7)
        assert task.feasible
    finally:
        task.close()
    assert res.success_rate >= 0.95
    assert res.mean_steps <= 2.2


# -- cube-in-mug ----------------------------------------------------------------------


def _mug_point(task: CubeInMug, z: float, radial: float = 0.0) -> tuple[float, float, float]:
    """World point z above the mug's foot, ``radial`` off its axis, square to the handle."""
    p, yaw = task.scene.pose(task.mug)
    foot = p[2] - task.mug_shape.centre_height
    a = yaw + math.pi / 2
    return (p[0] + radial * math.cos(a), p[1] + radial * math.sin(a), foot + z)


def test_cube_in_mug_success_rule(mug_task: CubeInMug) -> None:
    t, m = mug_task, mug_task.mug_shape
    half = t.ccfg.cube_size / 2
    assert t.reward() == (0.0, False)  # as spawned
    _put(t, t.cube, _mug_point(t, m.floor + half))
    assert t.reward() == (1.0, True)
    t.held = t.cube
    assert t.reward() == (0.0, False)  # still in the hand
    t.held = None
    _put(t, t.cube, _mug_point(t, m.height + half + 0.002))  # resting on the rim
    assert t.reward() == (0.0, False)
    _put(t, t.cube, _mug_point(t, half, radial=m.radius + 0.03))  # beside the mug
    assert t.reward() == (0.0, False)


def test_cube_in_a_fallen_mug_does_not_count(mug_task: CubeInMug) -> None:
    t = mug_task
    p, yaw = t.scene.pose(t.mug)
    _put(t, t.cube, _mug_point(t, t.mug_shape.floor + t.ccfg.cube_size / 2))
    _put(t, t.mug, (p[0], p[1], p[2]), yaw, roll=0.0)
    assert t.cube_in_mug()
    _put(t, t.mug, (p[0], p[1], p[2]), yaw, roll=math.pi / 2)
    assert not t.cube_in_mug()


def test_moving_the_mug_costs(mug_task: CubeInMug) -> None:
    t = mug_task
    p, yaw = t.scene.pose(t.mug)
    _put(t, t.mug, (p[0] + 0.005, p[1], p[2]), yaw)  # under the 1 cm tolerance
    assert t.reward() == (0.0, False)
    _put(t, t.mug, (p[0] + 0.02, p[1], p[2]), yaw)
    assert t.reward() == pytest.approx((-0.1, False))
    _put(t, t.mug, (p[0], p[1], p[2]), yaw + 0.2)  # turned in place
    assert t.reward() == pytest.approx((-0.1, False))
    _put(t, t.mug, (p[0] + 0.02, p[1], p[2]), yaw)
    _put(t, t.cube, _mug_point(t, t.mug_shape.floor + t.ccfg.cube_size / 2))
    assert t.reward() == pytest.approx((0.9, True))  # solved, but the step moved the mug


def test_grasping_the_mug_is_penalised(mug_task: CubeInMug) -> None:
    t, m = mug_task, mug_task.mug_shape
    x, y, _ = _mug_point(t, 0.0, radial=m.radius - m.wall / 2)  # on the wall
    _, yaw = t.scene.pose(t.mug)
    r = t.step(Action("pick", x, y, (yaw + math.pi / 2) % math.pi))
    assert t.held == t.mug
    assert r.reward == pytest.approx(-0.1) and not r.terminated
    r = t.step(t.oracle())  # the oracle puts it back where it was
    assert t.held is None and r.reward == pytest.approx(-0.1)
    r = t.step(t.oracle())  # a step that leaves the mug alone costs nothing
    assert r.reward == 0.0 and t.held == t.cube


def test_train_and_test_mugs_are_disjoint_shapes() -> None:
    assert len(TRAIN_MUGS) == 6 and len(TEST_MUGS) == 8
    assert train_mugs() == TRAIN_MUGS  # the seeded set is fixed
    base = BASE_MUG.signature()
    assert all(m.signature() == base for m in TRAIN_MUGS)  # rescalings of one mug
    assert len({(m.radius, m.height) for m in TRAIN_MUGS}) == 6
    test_sigs = {m.signature() for m in TEST_MUGS}
    assert len(test_sigs) == 8 and base not in test_sigs
    assert not {m.name for m in TRAIN_MUGS} & {m.name for m in TEST_MUGS}
    for m in (*TRAIN_MUGS, *TEST_MUGS):
        assert len(mug_parts(m)) <= MAX_PARTS  # pybullet would drop the rest
        assert m.inner_radius > 0.03 / math.sqrt(2) + 0.003  # the cube drops in
        assert m.reach_radius < 0.11


@pytest.mark.parametrize(
    "split,options,mugs",
    [("train", {"train_scales": None}, TRAIN_MUGS), ("test", {}, TEST_MUGS)],
    ids=["six-train-mugs", "test"],
)
def test_splits_draw_their_own_mugs(
    split: str, options: dict[str, object], mugs: tuple[MugShape, ...]
) -> None:
    task = make_mug(split=split, **options)
    try:
        seen = set()
        for seed in range(12):
            task.reset(seed=seed)
            seen.add(task.mug_shape)
            for x, y, _ in task.initial_poses:
                assert abs(x) <= 0.25 and abs(y) <= 0.25
        assert seen <= set(mugs) and len(seen) >= 3
    finally:
        task.close()


@pytest.mark.parametrize("split", ["train", "pose-train", "pose-test"])
def test_training_splits_draw_a_fresh_rescaled_mug_each_episode(split: str) -> None:
    """Every episode's mug is a rescaling of the base within ``train_scales``, the same
    for the same seed, new for another, and never one of the test shapes."""
    task = make_mug(split=split)
    (xy_lo, xy_hi), (z_lo, z_hi) = task.ccfg.train_scales or ((0.0, 0.0), (0.0, 0.0))
    try:
        drawn = []
        for seed in range(8):
            task.reset(seed=seed)
            m = task.mug_shape
            drawn.append(m)
            assert m.signature() == BASE_MUG.signature()
            assert xy_lo <= m.radius / BASE_MUG.radius <= xy_hi
            assert z_lo <= m.height / BASE_MUG.height <= z_hi
            assert m not in TRAIN_MUGS
            assert task.feasible
        assert len(set(drawn)) == len(drawn)
        task.reset(seed=3)
        assert task.mug_shape == drawn[3]
        test_sigs = {m.signature() for m in TEST_MUGS}
        assert BASE_MUG.signature() not in test_sigs
    finally:
        task.close()


def test_the_widest_and_narrowest_drawn_mugs_still_take_the_cube() -> None:
    (xy_lo, xy_hi), (z_lo, z_hi) = CubeInMugConfig().train_scales or ((1, 1), (1, 1))
    for xy, z in ((xy_lo, z_lo), (xy_hi, z_hi), (xy_lo, z_hi), (xy_hi, z_lo)):
        m = BASE_MUG.scaled("corner", xy, z)
        assert len(mug_parts(m)) <= MAX_PARTS
        assert m.inner_radius > 0.03 / math.sqrt(2) + 0.003  # the cube drops in
        assert m.reach_radius < 0.11


# -- peg-in-hole ----------------------------------------------------------------------


def test_peg_in_hole_success_rule(peg_task: PegInHole) -> None:
    t, c = peg_task, peg_task.pcfg
    hx, hy, hyaw = t.hole
    h = c.peg_height / 2
    assert t.reward() == (0.0, False)
    _put(t, t.peg, (hx, hy, h), hyaw)
    assert t.reward() == (1.0, True)
    _put(t, t.peg, (hx, hy, h + 0.02), hyaw)  # only half way in
    assert t.reward() == (0.0, False)
    off = c.peg_side / 2 + c.clearance / 2 + 0.003
    _put(t, t.peg, (hx + off * math.cos(hyaw), hy + off * math.sin(hyaw), h), hyaw)
    assert t.reward() == (0.0, False)  # beside the hole
    _put(t, t.peg, (hx, hy, h), hyaw, roll=0.3)
    assert t.reward() == (0.0, False)  # jammed at a slant
    _put(t, t.peg, (hx, hy, h), hyaw)
    t.held = t.peg
    assert t.reward() == (0.0, False)


def test_peg_in_hole_poses_a_and_b() -> None:
    a, b = make_peg(split="train"), make_peg(split="test")
    try:
        holes = set()
        for task in (a, b):
            for seed in range(3):
                task.reset(seed=seed)
                holes.add(task.hole)
                assert task.initial_poses[1] == task.hole
                x, y, theta = task.hole
                action_to_index(task.lattice, Action("place", x, y, theta))  # on the lattice
        assert holes == {a.hole_a, b.hole_b}
        (xa, ya, ta), (xb, yb, tb) = a.hole_a, b.hole_b
        assert math.hypot(xa - xb, ya - yb) > 0.1 and abs(ta - tb) > 0.5
    finally:
        a.close()
        b.close()


# -- both -----------------------------------------------------------------------------


@pytest.mark.parametrize("make", [make_mug, make_peg], ids=["cube-in-mug", "peg-in-hole"])
def test_same_seed_same_scene(make: Maker) -> None:
    a, b = make(split="test"), make(split="test")
    try:
        np.testing.assert_array_equal(
            a.reset(seed=5).heightmap.data, b.reset(seed=5).heightmap.data
        )
        assert a.scene_hash == b.scene_hash and a.initial_poses == b.initial_poses
        a.reset(seed=6)
        assert a.scene_hash != b.scene_hash
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("make", [make_mug, make_peg], ids=["cube-in-mug", "peg-in-hole"])
@pytest.mark.parametrize("split", ["pose-train", "pose-test"])
def test_pose_splits_partition_object_poses(make: Maker, split: str) -> None:
    task = make(split=split)
    try:
        for seed in range(4):
            task.reset(seed=seed)
            assert len(task.initial_poses) == 2
            for x, _, yaw in task.initial_poses:
                inside = x < 0 and (yaw % math.pi) < math.pi / 4
                assert inside == (split == "pose-train")
        res = rollout(OraclePolicy(task), task, HistoryTracker(1, task.crop_size), 2, seed=1)
        assert res.success_rate == 1.0
    finally:
        task.close()
