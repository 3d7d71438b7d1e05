"""Distractors (issue 27, docs/robustness.md): real bodies that every task keeps right.

Per task: a seed gives the same cluttered scene, the heightmap sees the clutter,
a pick that closes on a distractor holds it and carries it where it is placed,
and the success rule is fooled by no configuration that uses one (built by
teleporting bodies), while a genuinely solved scene with clutter present still
succeeds. The renderers and the UR5 twin's bookkeeping are checked once.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pybullet
import pytest

from shared.heightmap import Heightmap, world_to_pixel
from shared.lattice import Action
from shared.sim.distractors import KINDS, DistractorFamily, place_distractors
from shared.sim.scene import IDENTITY, Scene, WorkspaceConfig
from shared.tasks import make_task
from shared.tasks.sim_task import SimTask

TASKS = (
    "stack-3",
    "stack-4",
    "cubes-in-row",
    "stack-rect",
    "cube-in-mug",
    "peg-in-hole",
    "block-align",
)
SEED = 3


@pytest.fixture(scope="module", params=TASKS)
def task(request: pytest.FixtureRequest) -> Iterator[SimTask]:
    t = make_task(request.param, distractors=2)
    assert isinstance(t, SimTask)
    yield t
    t.close()


def _teleport(t: SimTask, body: int, x: float, y: float, z: float, yaw: float = 0.0) -> None:
    c = t.scene.client
    c.resetBasePositionAndOrientation(body, [x, y, z], c.getQuaternionFromEuler([0, 0, yaw]))
    c.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0])


def _height(t: SimTask, body: int) -> float:
    lo, hi = t.scene.client.getAABB(body)
    return float(hi[2] - lo[2])


def _top(t: SimTask, body: int) -> float:
    return float(t.scene.client.getAABB(body)[1][2])


def _aside(t: SimTask) -> None:
    """Distractors out of the way, still on the table: near two corners."""
    for d, (x, y) in zip(t.distractors, ((-0.19, -0.19), (0.19, -0.19)), strict=True):
        _teleport(t, d, x, y, _height(t, d) / 2 + 0.001, 0.0)


def _settle(t: SimTask) -> None:
    t.scene.settle(t.bodies, max_steps=480)


def _max_in_box(hm: Heightmap, lo: tuple[float, ...], hi: tuple[float, ...]) -> float:
    """Highest heightmap reading over the AABB's footprint (lo, hi)."""
    (r0, c0), (r1, c1) = world_to_pixel(
        np.array([[lo[0], hi[1]], [hi[0], lo[1]]]), hm.origin, hm.pixel_size
    )
    rows = slice(max(int(math.floor(r0)), 0), int(math.ceil(r1)) + 1)
    cols = slice(max(int(math.floor(c0)), 0), int(math.ceil(c1)) + 1)
    return float(hm.data[rows, cols].max())


def grasp(t: SimTask, body: int) -> Action:
    """A pick across a distractor's narrow side: a box's x side, any side of a cylinder,
    across the x arm of an ell."""
    c = t.scene.client
    p, yaw = t.scene.pose(body)
    shapes = c.getCollisionShapeData(body, -1)
    if len(shapes) == 2:  # an ell: grasp its x arm at that arm's centre
        arm = np.asarray(
            c.multiplyTransforms(*c.getBasePositionAndOrientation(body), shapes[0][5], IDENTITY)[0]
        )
        return Action("pick", float(arm[0]), float(arm[1]), (yaw + math.pi / 2) % math.pi)
    if shapes[0][2] == pybullet.GEOM_BOX:
        sx, sy, _ = shapes[0][3]
        theta = yaw if sx <= sy else yaw + math.pi / 2
        return Action("pick", float(p[0]), float(p[1]), theta % math.pi)
    return Action("pick", float(p[0]), float(p[1]), yaw % math.pi)


def _gap(t: SimTask, body: int, x: float, y: float) -> float:
    """Distance from (x, y) to a body's footprint (its AABB; 0 inside it)."""
    lo, hi = t.scene.client.getAABB(body)
    return math.hypot(max(lo[0] - x, 0.0, x - hi[0]), max(lo[1] - y, 0.0, y - hi[1]))


def free_spot(
    t: SimTask, body: int, away: tuple[float, float] | None = None
) -> tuple[float, float]:
    """A table spot as far as can be (9 cm, else 7, else 6) from every other body's
    footprint, and 10 cm from ``away``."""
    others = [b for b in t.bodies if b != body]
    grid = [
        (float(x), float(y))
        for x in np.linspace(-0.17, 0.17, 9)
        for y in np.linspace(-0.17, 0.17, 9)
    ]
    for gap in (0.09, 0.07, 0.06):
        for x, y in grid:
            if away is not None and math.hypot(x - away[0], y - away[1]) < 0.1:
                continue
            if all(_gap(t, b, x, y) > gap for b in others):
                return x, y
    raise AssertionError("no free spot")


# -- per task ---------------------------------------------------------------------


def test_a_seed_gives_the_same_cluttered_scene_and_the_task_spawns_as_before(
    task: SimTask,
) -> None:
    task.reset(seed=SEED)
    assert len(task.distractors) == 2
    first = task.scene_hash
    poses = [task.scene.pose(b)[0] for b in task.bodies]
    task.reset(seed=SEED + 1)
    assert task.scene_hash != first
    task.reset(seed=SEED)
    assert task.scene_hash == first
    assert all(
        np.allclose(p, task.scene.pose(b)[0]) for p, b in zip(poses, task.bodies, strict=True)
    )
    plain = make_task(task.name)
    assert isinstance(plain, SimTask)
    try:
        plain.reset(seed=SEED)
        assert plain.distractors == [] and plain.scene_hash != first
        # Distractors are drawn after the task's own objects: those spawn as they did.
        assert plain.initial_poses == task.initial_poses
    finally:
        plain.close()


def test_distractors_stand_clear_and_show_in_the_heightmap(task: SimTask) -> None:
    hm = task.reset(seed=SEED).heightmap
    half = task.cfg.workspace.size / 2
    for d in task.distractors:
        lo, hi = task.scene.client.getAABB(d)
        assert task.stands_on_table(d)
        assert max(abs(lo[0]), abs(lo[1]), abs(hi[0]), abs(hi[1])) < half
        assert _max_in_box(hm, lo, hi) == pytest.approx(hi[2], abs=0.003)
        for b in task.objects:
            blo, bhi = task.scene.client.getAABB(b)
            apart = max(blo[0] - hi[0], lo[0] - bhi[0], blo[1] - hi[1], lo[1] - bhi[1])
            assert apart > 0.0, "a distractor overlaps a task object"


def test_a_pick_on_a_distractor_holds_it_and_carries_it_where_it_is_placed(
    task: SimTask,
) -> None:
    task.reset(seed=SEED)
    d = task.distractors[0]
    # Clutter may block the jaws where it spawned (as on a real table): grasp it in the open.
    x, y = free_spot(task, d)
    _teleport(task, d, x, y, _height(task, d) / 2 + 0.001)
    _settle(task)
    before = task.scene.pose(d)[0]
    task.step(grasp(task, d))
    assert task.held == d
    assert task.scene.pose(d)[0][2] > 0.3  # lifted with the parked gripper
    target = free_spot(task, d, away=(float(before[0]), float(before[1])))
    task.step(task.place_held_at(target, task.gripper.tcp_pose().theta % math.pi))
    assert task.held is None
    now = task.scene.pose(d)[0]
    assert np.hypot(*(now[:2] - np.asarray(target))) < 0.015
    assert np.hypot(*(now[:2] - before[:2])) > 0.05
    assert task.stands_on_table(d)


def _stack(t: SimTask, bodies: list[int], x: float, y: float, z0: float) -> None:
    """``bodies`` teleported into a tower at (x, y) from height z0 up (no settling)."""
    z = z0
    for b in bodies:
        h = _height(t, b)
        _teleport(t, b, x, y, z + h / 2)
        z += h


def test_the_success_rule_is_not_fooled_by_a_distractor(task: SimTask) -> None:
    t = task
    t.reset(seed=SEED)
    d = t.distractors[0]
    name = t.name
    c = t.scene.client
    if name.startswith("stack-") and name != "stack-rect":
        _teleport(t, d, 0.0, 0.0, _height(t, d) / 2)
        _stack(t, t.objects, 0.0, 0.0, _top(t, d))  # a tower standing on a distractor
        assert t.reward() == (0.0, False)
        _stack(t, [t.objects[0], d, *t.objects[1:]], 0.0, 0.0, 0.0)  # one level a distractor
        assert t.reward() == (0.0, False)
        _stack(t, [*t.objects[:-1], d], 0.0, 0.0, 0.0)  # a distractor as the top cube
        _teleport(t, t.objects[-1], 0.15, 0.15, _height(t, t.objects[-1]) / 2)
        assert t.reward() == (0.0, False)
        _aside(t)
        _stack(t, t.objects, 0.0, 0.0, 0.0)
    elif name == "cubes-in-row":
        s = _height(t, t.objects[0])
        pitch = s + 0.008
        for i, b in enumerate(t.objects):
            _teleport(t, b, 0.0, (i - 1) * pitch, s / 2)
        _teleport(t, d, 0.0, pitch, _height(t, d) / 2)
        _teleport(t, t.objects[2], 0.0, pitch, _top(t, d) + s / 2)  # in line, on a distractor
        assert t.reward() == (0.0, False)
        _aside(t)
        for i, b in enumerate(t.objects):
            _teleport(t, b, 0.0, (i - 1) * pitch, s / 2)
    elif name == "stack-rect":
        top = t.objects[0]
        _teleport(t, d, 0.0, 0.0, _height(t, d) / 2)
        _teleport(t, top, 0.0, 0.0, _top(t, d) + _height(t, top) / 2)  # a block on a distractor
        n = len(t.objects)
        assert t.reward() == (0.0, False) and len(t.objects) == n
        _aside(t)
        below = t.objects[-1]  # the largest block
        _teleport(t, below, 0.0, 0.0, _height(t, below) / 2)
        _teleport(t, top, 0.0, 0.0, _height(t, below) + _height(t, top) / 2)
    elif name == "cube-in-mug":
        mug, cube = t.objects[1], t.objects[0]
        mx, my, _ = t.scene.pose(mug)[0]
        _teleport(t, d, float(mx), float(my), 0.012 + _height(t, d) / 2)  # a distractor in the mug
        assert t.reward()[1] is False
        _aside(t)
        c.resetBasePositionAndOrientation(cube, [mx, my, 0.03], IDENTITY)
    elif name == "peg-in-hole":
        peg, fixture = t.objects
        hx, hy, _ = t.scene.pose(fixture)[0]
        _teleport(t, d, float(hx), float(hy), _height(t, d) / 2)
        assert t.reward() == (0.0, False)  # a distractor in the hole is not the peg
        _teleport(t, peg, float(hx), float(hy), _top(t, d) + _height(t, peg) / 2)
        assert t.reward() == (0.0, False)  # the peg over the hole, standing on a distractor
        _aside(t)
        _, hyaw = t.scene.pose(fixture)
        _teleport(t, peg, float(hx), float(hy), _height(t, peg) / 2 + 0.001, hyaw)
    elif name == "block-align":
        a, b = t.objects
        (pa, ya) = t.scene.pose(a)
        w = _block_width(t, a)
        cx, cy = math.cos(ya), math.sin(ya)
        x, y = float(pa[0] + (w + 0.01) * cx), float(pa[1] + (w + 0.01) * cy)
        _teleport(t, d, x, y, _height(t, d) / 2)
        _teleport(t, b, x, y, _top(t, d) + _height(t, b) / 2, ya)  # in line, on a distractor
        assert t.reward() == (0.0, False)
        _aside(t)
        _teleport(t, a, 0.0, 0.0, _height(t, a) / 2 + 0.001, 0.0)
        _teleport(t, b, w + 0.01, 0.0, _height(t, b) / 2 + 0.001, 0.0)
    else:
        raise AssertionError(f"no case for {name}")
    # The genuine article with the distractors still on the table: solved (stack-rect
    # scores each stack made, and ends only when fewer than two blocks are left).
    _settle(t)
    r, done = t.reward()
    solved = r > 0 if name == "stack-rect" else done and r > 0
    assert solved, f"{name}: a solved scene with distractors present is not solved"


def _block_width(t: SimTask, body: int) -> float:
    shape = t.scene.client.getCollisionShapeData(body, -1)[0]
    if shape[2] == pybullet.GEOM_BOX:
        return float(shape[3][0])
    return float(shape[3][1] * 2)  # a disk: its diameter


# -- once -------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_renders_the_same_in_both_renderers_and_the_stitched_path(kind: str) -> None:
    with Scene(WorkspaceConfig()) as scene:
        rng = np.random.default_rng(0)
        bodies = place_distractors(scene, rng, 3, (), DistractorFamily(kinds=(kind,)))
        assert len(bodies) == 3
        scene.settle(bodies)
        raster = scene.heightmap(renderer="raster")
        tiny = scene.heightmap(renderer="tiny")
        stitched = scene.stitched_heightmap().heightmap
        for b in bodies:
            lo, hi = scene.client.getAABB(b)
            for hm, tol in ((raster, 0.003), (tiny, 0.003), (stitched, 0.006)):
                assert _max_in_box(hm, lo, hi) == pytest.approx(hi[2], abs=tol)
        off = np.abs(raster.data - tiny.data) > 0.003
        assert off.mean() < 0.01


def test_a_crowded_table_gets_fewer_distractors_and_never_hangs() -> None:
    with Scene(WorkspaceConfig()) as scene:
        family = DistractorFamily(tries=20)
        bodies = place_distractors(scene, np.random.default_rng(1), 200, (), family)
        assert 0 < len(bodies) < 200


def test_negative_distractors_are_refused() -> None:
    with pytest.raises(ValueError, match="distractors"):
        make_task("stack-3", distractors=-1)
