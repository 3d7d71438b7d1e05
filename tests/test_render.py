"""The raster renderer (shared.sim.raster) against TinyRenderer, today's rendering.

Every simulated task's scenes (seeds, curriculum stages, off-lattice poses, a
held object lowered into view) are rendered both ways on the same physics: the
fast path's heightmaps agree within 1 mm on >= 99.9 % of pixels, and so do the
stitched path's depth views. The raster renderer draws a cylinder as
TinyRenderer does (Bullet's faceted hull, 1 mm margin), so what disagrees is
samples on the very edge of a face.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from shared.camera import Intrinsics, Pose3
from shared.robot import ToolPose
from shared.sim.camera import capture, quadrant_rig, render_depth
from shared.sim.depth_noise import DepthNoise
from shared.sim.raster import (
    OrthoGrid,
    ShapeReader,
    box_solid,
    ortho_distance,
    pinhole_depth,
    tiny_cylinder_solid,
)
from shared.sim.scene import PARK_Z, Scene, WorkspaceConfig
from shared.tasks import TASKS, make_task, task_layout

TOL = 1e-3
"""Metres: a pixel agrees when the two renders are this close."""
SHARE = 0.999
"""Share of pixels that must agree."""
HAND_IN_VIEW = 0.15
"""TCP height at which the hand and a held object are inside both paths' views."""
SIMULATED = [name for name, spec in TASKS.items() if spec.simulated]


@dataclass
class Tally:
    """Pixels compared and how many disagreed, over many renders."""

    pixels: int = 0
    off: int = 0
    worst: float = 0.0
    renders: int = 0
    shares: list[float] = field(default_factory=list)

    def add(self, a: np.ndarray, b: np.ndarray) -> None:
        err = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
        self.pixels += err.size
        self.off += int((err > TOL).sum())
        self.worst = max(self.worst, float(err.max()))
        self.renders += 1
        self.shares.append(float((err <= TOL).mean()))

    @property
    def share(self) -> float:
        return 1.0 - self.off / max(self.pixels, 1)


def _carry_hand(task: object, z: float) -> None:
    """Carry the gripper, and what it holds, to TCP height ``z`` where it is (the task's
    own carry: a jump, then a few physics steps, so every renderer sees the new poses)."""
    tcp = task.gripper.tcp_pose()  # type: ignore[attr-defined]
    task._carry_to(ToolPose(tcp.x, tcp.y, z, tcp.theta))  # type: ignore[attr-defined]


def compare(scene: Scene, fast: Tally, stitched: Tally) -> None:
    fast.add(scene.heightmap(renderer="raster").data, scene.heightmap(renderer="tiny").data)
    rig = quadrant_rig(scene.ws.size)
    reader = ShapeReader(scene.client)
    for r, t in zip(
        capture(scene.client, rig, renderer="raster", reader=reader),
        capture(scene.client, rig, renderer="tiny"),
        strict=True,
    ):
        stitched.add(r.depth, t.depth)


def agreement(
    name: str, seeds: range, steps: int = 3, stitched_views: bool = True, **options: object
) -> tuple[Tally, Tally]:
    """Fast-path and stitched-view tallies of ``name`` (with task ``options``) over
    scenes of every kind."""
    fast, views = Tally(), Tally()
    stages = task_layout(name).stages or (None,)
    for seed in seeds:
        stage = 1 + seed % len(stages) if stages[0] is not None else 0
        task = make_task(name, stage=stage, off_lattice=bool(seed % 2), **options)
        try:
            task.reset(seed=seed)
            for _ in range(steps):
                compare(task.scene, fast, views if stitched_views else Tally())
                res = task.step(task.oracle())
                if task.held is not None and task.arm is None:  # type: ignore[attr-defined]
                    # Parked out of view after a pick: bring hand and object into it.
                    _carry_hand(task, HAND_IN_VIEW)
                    compare(task.scene, fast, views if stitched_views else Tally())
                    _carry_hand(task, PARK_Z)
                if res.terminated or res.truncated:
                    break
        finally:
            task.close()
    return fast, views


# -- pure geometry ---------------------------------------------------------------------


def test_ortho_cast_reads_box_and_cylinder_tops_and_nothing_elsewhere() -> None:
    box = box_solid((0.02, 0.03, 0.04))
    cylinder = tiny_cylinder_solid(0.03, 0.01)
    for solid in (box, cylinder):
        assert np.all(solid.vertices @ solid.normals.T <= solid.offsets + 1e-9)
        for normal, offset, face in zip(solid.normals, solid.offsets, solid.faces, strict=True):
            assert len(face) >= 3
            assert np.allclose(solid.vertices[list(face)] @ normal, offset)
    # TinyRenderer's cylinder: Bullet's hull with its 1 mm margin, a pole straight up.
    assert np.isclose(cylinder.vertices[:, 2].max(), 0.011)
    assert 0.03 < np.linalg.norm(cylinder.vertices[:, :2], axis=1).max() <= 0.031 + 1e-9
    # Samples at odd multiples of 5 mm, off every face.
    grid = OrthoGrid(x0=-0.105, y0=0.105, step=0.01, shape=(22, 22), top=1.0, near=0.5, far=1.5)
    dist = ortho_distance([box], grid)
    hit = np.isfinite(dist)
    assert np.allclose(1.0 - dist[hit], 0.04)
    assert hit.sum() == 4 * 6  # |x| <= 2 cm, |y| <= 3 cm
    top = 1.0 - ortho_distance([cylinder], grid)
    # 8 samples a quadrant, |(x, y)| <= 2.92 cm; the faceted top is 10-11 mm high.
    assert np.isfinite(top).sum() == 32
    assert np.all((top[np.isfinite(top)] > 0.01) & (top[np.isfinite(top)] <= 0.011))


def test_pinhole_cast_sees_a_plane_at_its_pinhole_depth() -> None:
    intr = Intrinsics.from_fov(64, 48, 45.0)
    pose = Pose3.look_at((0.0, 0.0, 0.45), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    table = box_solid((1.0, 1.0, 0.01))
    shifted = type(table)(
        table.normals,
        table.offsets + table.normals @ [0, 0, -0.01],
        table.vertices + [0, 0, -0.01],
        table.faces,
    )
    depth = pinhole_depth([shifted], intr, pose, 0.01, 10.0)
    assert np.allclose(depth, 0.45)


# -- against TinyRenderer --------------------------------------------------------------


def test_raster_agrees_with_tiny_renderer_on_a_few_scenes() -> None:
    for name in ("block-align", "cube-in-mug"):
        fast, views = agreement(name, range(2), steps=2)
        assert fast.share >= SHARE, (name, fast)
        assert views.share >= SHARE, (name, views)


@pytest.mark.slow
@pytest.mark.parametrize("name", SIMULATED)
def test_raster_agrees_with_tiny_renderer_on_every_task(name: str) -> None:
    fast, views = agreement(name, range(12), steps=4)
    print(
        f"{name}: fast {fast.share:.6f} ({fast.off} of {fast.pixels} px off by > 1 mm, "
        f"max {fast.worst * 1e3:.1f} mm, {fast.renders} heightmaps); "
        f"stitched views {views.share:.6f} ({views.off} of {views.pixels} off, "
        f"max {views.worst * 1e3:.1f} mm, {views.renders} views)"
    )
    assert fast.renders >= 24 and views.renders >= 96
    assert fast.share >= SHARE
    assert views.share >= SHARE


@pytest.mark.slow
def test_raster_agrees_with_tiny_renderer_beside_the_ur5_twin() -> None:
    fast, views = agreement("block-align", range(4), steps=3, robot="ur5")
    assert fast.renders >= 4
    assert fast.share >= SHARE and views.share >= SHARE


def test_a_random_scene_with_tilted_boxes_agrees_in_every_view() -> None:
    rng = np.random.default_rng(3)
    with Scene() as scene:
        for _ in range(8):
            x, y = rng.uniform(-0.2, 0.2, 2)
            if rng.random() < 0.5:
                he = tuple(float(v) for v in rng.uniform(0.01, 0.04, 3))
                scene.add_box(he, x, y, rng.uniform(0, math.pi), z=0.1)  # type: ignore[arg-type]
            else:
                scene.add_cylinder(rng.uniform(0.01, 0.03), rng.uniform(0.01, 0.06), x, y)
        scene.step(60)  # tumbling: tilted poses
        fast, views = Tally(), Tally()
        compare(scene, fast, views)
        assert fast.share >= SHARE and views.share >= SHARE
        intr = quadrant_rig(0.5).intrinsics
        oblique = Pose3.look_at((0.3, -0.3, 0.4), (0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0))
        a = pinhole_depth(ShapeReader(scene.client).shapes(), intr, oblique, 0.01, 10.0)
        b = render_depth(scene.client, intr, oblique)
        assert float((np.abs(a - b) <= TOL).mean()) >= SHARE


def test_the_tiny_renderer_stays_an_option_and_a_bad_name_is_refused() -> None:
    task = make_task("block-align", workspace=WorkspaceConfig(renderer="tiny"))
    try:
        assert task.scene.ws.renderer == "tiny"  # type: ignore[attr-defined]
        assert task.reset(seed=0).heightmap.data.max() > 0
    finally:
        task.close()
    with pytest.raises(ValueError, match="renderer"):
        WorkspaceConfig(renderer="opengl")


def test_the_noise_model_applies_to_the_raster_views() -> None:
    task = make_task("block-align")
    try:
        task.reset(seed=1)
        rig = quadrant_rig(0.5)
        clean = capture(task.scene.client, rig)  # type: ignore[attr-defined]
        noisy = capture(task.scene.client, rig, DepthNoise(), np.random.default_rng(0))  # type: ignore[attr-defined]
        again = capture(task.scene.client, rig, DepthNoise(), np.random.default_rng(0))  # type: ignore[attr-defined]
        for c, n, g in zip(clean, noisy, again, strict=True):
            assert (c.depth > 0).all()
            assert (n.depth == 0).mean() > 0.001  # holes and edge dropout
            valid = n.depth > 0
            assert 0 < np.abs(n.depth - c.depth)[valid].max() < 0.01
            assert np.array_equal(n.depth, g.depth)
    finally:
        task.close()
