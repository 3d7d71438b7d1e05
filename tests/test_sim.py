"""The pybullet suite: heightmap paths, gripper physics, block-align and its oracle."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pybullet
import pytest

from shared.abstraction import HistoryTracker
from shared.lattice import Action, index_to_action
from shared.learning.action_selection import OraclePolicy
from shared.primitives import PrimitiveConfig, pick, place
from shared.robot import ToolPose
from shared.sim.gripper import FloatingGripper
from shared.sim.scene import Scene
from shared.tasks import make_task
from shared.tasks.block_align import STAGES, BlockAlign, BlockAlignConfig
from shared.tasks.curriculum import load_stages
from workers.evaluate import rollout


def _random_scene(scene: Scene, rng: np.random.Generator, n: int = 6) -> list[int]:
    bodies = []
    for _ in range(n):
        x, y = rng.uniform(-0.2, 0.2, 2)
        if rng.random() < 0.5:
            he = tuple(rng.uniform(0.01, 0.04, 3))
            bodies.append(scene.add_box(he, x, y, rng.uniform(0, math.pi)))  # type: ignore[arg-type]
        else:
            bodies.append(
                scene.add_cylinder(rng.uniform(0.01, 0.03), rng.uniform(0.01, 0.06), x, y)
            )
    scene.settle(bodies)
    return bodies


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fast_stitched_and_raycast_heightmaps_agree(seed: int) -> None:
    with Scene() as scene:
        _random_scene(scene, np.random.default_rng(seed))
        fast = scene.heightmap()
        ray = scene.raycast_heightmap()
        st = scene.stitched_heightmap()
        assert fast.shape == ray.shape == st.heightmap.shape == (100, 100)
        assert fast.data.dtype == np.float32 and fast.data.max() > 0.01
        assert (np.abs(fast.data - ray.data) < 0.003).mean() >= 0.99
        both = st.valid
        assert both.mean() > 0.9
        assert (np.abs(fast.data - st.heightmap.data)[both] < 0.003).mean() >= 0.99


@pytest.mark.parametrize("name", ["stack-rect", "cube-in-mug", "peg-in-hole"])
def test_the_fast_path_reads_the_same_heights_without_drawing_the_table(name: str) -> None:
    task = make_task(name)
    try:
        for seed in (0, 1):
            task.reset(seed=seed)
            for _ in range(2):
                fast = task.scene.heightmap()
                drawn = task.scene.heightmap(draw_table=True)
                assert fast.data.max() > 0.01
                np.testing.assert_array_equal(fast.data, drawn.data)
                # the drawn table is back where the cameras see it
                st = task.scene.stitched_heightmap()
                assert st.valid.mean() > 0.9
                if task.step(task.oracle()).terminated:
                    break
    finally:
        task.close()


def test_heightmap_frame_convention() -> None:
    with Scene() as scene:
        scene.add_box((0.01, 0.01, 0.02), 0.1, -0.15)
        hm = scene.heightmap()
        r, c = np.unravel_index(np.argmax(hm.data), hm.shape)
        x = hm.origin[0] + c * hm.pixel_size
        y = hm.origin[1] - r * hm.pixel_size
        assert abs(x - 0.1) < 0.011 and abs(y + 0.15) < 0.011
        assert abs(float(hm.data.max()) - 0.04) < 0.002


def test_grasp_is_physical() -> None:
    with Scene() as scene:
        g = FloatingGripper(scene.client)
        cube = scene.add_box((0.02, 0.02, 0.02), 0.05, 0.0, 0.3)
        heavy = scene.add_box((0.06, 0.06, 0.02), -0.15, 0.0, mass=50.0)
        scene.settle([cube, heavy])
        cfg = PrimitiveConfig(approach=0.06, travel_z=0.2)
        g.teleport(ToolPose(0.05, 0.0, 0.2, 0.3))
        assert pick(g, ToolPose(0.05, 0.0, 0.02, 0.3), cfg)
        assert scene.pose(cube)[0][2] > 0.15  # it came up with the fingers
        place(g, ToolPose(-0.15, 0.0, 0.065, 0.0), cfg)
        scene.settle([cube])
        pos, _ = scene.pose(cube)
        assert abs(pos[2] - 0.06) < 0.005 and scene.tilt(cube) < 0.1  # stacked on the slab
        # Closing on empty table: nothing held.
        g.teleport(ToolPose(0.15, 0.15, 0.2, 0.0))
        assert not pick(g, ToolPose(0.15, 0.15, 0.01, 0.0), cfg)
        # Too wide for the 85 mm stroke: the jaws cannot close around it.
        g.teleport(ToolPose(-0.15, 0.0, 0.2, 0.0))
        assert not pick(g, ToolPose(-0.15, 0.0, 0.03, 0.0), cfg) or scene.pose(heavy)[0][2] < 0.03


def test_table_1_is_data() -> None:
    stages = load_stages("block_align")
    assert [s.positions for s in stages] == [25, 25, 25, 25, 81, 289, 841, 841]
    assert [s.orientations for s in stages] == [2, 8, 2, 4, 8, 8, 8, 16]
    assert [s.objects for s in stages] == ["disks"] * 2 + ["blocks"] * 6
    assert stages[-1].actions == 26_912
    assert stages == STAGES


@pytest.mark.parametrize("stage", [1, 2, 4, 8])
def test_block_align_lattice_follows_the_stage(stage: int) -> None:
    task = make_task("block-align", stage=stage)
    try:
        assert task.lattice.size == STAGES[stage - 1].actions
        obs = task.reset(seed=3)
        assert obs.heightmap.shape == (100, 100) and obs.hand == 0.0
    finally:
        task.close()


@pytest.mark.parametrize("stage", [1, 3, 8])
def test_block_align_oracle(stage: int) -> None:
    task = make_task("block-align", stage=stage)
    try:
        res = rollout(OraclePolicy(task), task, HistoryTracker(1, task.crop_size), 12, seed=stage)
    finally:
        task.close()
    assert res.success_rate >= 0.9
    assert res.mean_steps <= 3.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_block_align_oracle_places_where_it_meant_to_wherever_the_hand_took_the_block(
    seed: int,
) -> None:
    """On the arm the held block waits at the view pose, not above where it lay. The
    place the oracle picks must not depend on that: the view pose once sat over every
    target and the oracle gave up on them (benchmarks/carry_speed.py, 1 scene in 10)."""
    task = BlockAlign(BlockAlignConfig(stage=8))
    try:
        task.reset(seed=seed)
        pick_action = task.oracle()
        task.step(pick_action)
        assert task.held is not None and task.held_from is not None
        assert (
            math.hypot(task.held_from[0] - pick_action.x, task.held_from[1] - pick_action.y) < 0.01
        )
        meant = task.oracle()
        assert meant.effector == "place"
        c = task.scene.client
        _, quat = c.getBasePositionAndOrientation(task.held)
        c.resetBasePositionAndOrientation(task.held, [meant.x, meant.y, 0.35], quat)
        assert task.oracle() == meant
    finally:
        task.close()


def test_same_seed_same_scene_and_split_streams() -> None:
    a, b = BlockAlign(), BlockAlign()
    try:
        ha = a.reset(seed=11).heightmap.data
        hb = b.reset(seed=11).heightmap.data
        np.testing.assert_array_equal(ha, hb)
        assert a.scene_hash == b.scene_hash
        a.reset(seed=12)
        assert a.scene_hash != b.scene_hash
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("split", ["pose-train", "pose-test"])
def test_pose_splits_partition_object_poses(split: str) -> None:
    task = make_task("block-align", stage=5, split=split)
    try:
        for seed in range(6):
            task.reset(seed=seed)
            assert len(task.initial_poses) == 2  # type: ignore[attr-defined]
            for x, _, yaw in task.initial_poses:  # type: ignore[attr-defined]
                inside = x < 0 and (yaw % math.pi) < math.pi / 4
                assert inside == (split == "pose-train")
    finally:
        task.close()


def test_bad_actions() -> None:
    task = make_task("block-align", stage=1)
    try:
        task.reset(seed=0)
        with pytest.raises(ValueError, match="finite"):
            task.step(Action("pick", math.inf, 0.0, 0.0))
        r = task.step(Action("pick", 2.0, 0.0, 0.0))
        assert r.info["invalid_action"] and not r.terminated
        r = task.step(index_to_action(task.lattice, task.lattice.n_poses))  # place, empty hand
        assert r.info["noop"]
    finally:
        task.close()


@pytest.mark.slow
def test_many_environments_do_not_leak_clients() -> None:
    before = _connected()
    for i in range(200):
        t = BlockAlign()
        if i % 50 == 0:
            t.reset(seed=i)
        t.close()
    assert _connected() == before


def _connected() -> int:
    """Live pybullet physics clients in this process."""
    return sum(pybullet.getConnectionInfo(i)["isConnected"] for i in range(64))


@pytest.mark.parametrize(
    "name,opts,k",
    [
        ("grid-disk-3", {}, 1),
        ("grid-disk-4", {}, 2),
        ("block-align", {"stage": 1}, 1),
        ("block-align", {"stage": 8}, 2),
        ("cubes-in-row", {}, 1),
        ("stack-3", {}, 2),
        ("stack-4", {}, 1),
        ("stack-rect", {}, 2),
        ("cube-in-mug", {"split": "test"}, 2),
        ("peg-in-hole", {"split": "test"}, 1),
    ],
)
def test_gymnasium_env_checker(name: str, opts: dict, k: int) -> None:
    from gymnasium.utils.env_checker import check_env

    from shared.tasks.gym_env import DeicticEnv

    env = DeicticEnv(name, k=k, **opts)
    try:
        check_env(env, skip_render_check=True)
        for i in (0, 5, env.task.lattice.size - 1):
            assert env.index_from_action(env.action_from_index(i)) == i
        obs, info = env.reset(seed=4)
        again, _ = env.reset(seed=4)
        np.testing.assert_array_equal(obs["heightmap"], again["heightmap"])
        assert ("held" in obs) == (k == 2)
    finally:
        env.close()


def test_depth_noise_and_randomisation() -> None:
    from shared.camera import Intrinsics
    from shared.sim.depth_noise import DepthNoise, apply_depth_noise

    intr = Intrinsics.from_fov(64, 48, 45.0)
    depth = np.full((48, 64), 0.45, np.float32)
    depth[10:20, 10:30] = 0.40
    noisy = apply_depth_noise(depth, intr, DepthNoise(), np.random.default_rng(0))
    valid = noisy > 0
    assert 0.7 < valid.mean() < 1.0  # holes and edge dropout
    err = np.abs(noisy - depth)[valid]
    assert 0 < err.mean() < 0.003 and err.max() < 0.02
    again = apply_depth_noise(depth, intr, DepthNoise(), np.random.default_rng(0))
    np.testing.assert_array_equal(noisy, again)

    task = make_task(
        "block-align", stage=3, observation="stitched", sensor="legacy", randomize=True
    )
    try:
        obs = task.reset(seed=5)
        assert obs.heightmap.data.max() > 0.02
        res = rollout(OraclePolicy(task), task, HistoryTracker(1, task.crop_size), 3, seed=5)
        assert res.success_rate >= 2 / 3
    finally:
        task.close()


@pytest.mark.parametrize(
    "name,opts",
    [("block-align", {"stage": 5}), pytest.param("stack-3", {}, marks=pytest.mark.slow)],
)
def test_ur5_twin_runs_the_same_tasks(name: str, opts: dict) -> None:
    """Evaluation as on the robot: the UR5 twin drives every path of the same primitives."""
    task = make_task(name, robot="ur5", **opts)
    try:
        assert task.arm is not None  # type: ignore[attr-defined]
        res = rollout(OraclePolicy(task), task, HistoryTracker(1, task.crop_size), 3, seed=1)
    finally:
        task.close()
    assert res.success_rate == 1.0


class PosedBlocks(BlockAlign):
    """block-align with its two blocks put at given (x, y, yaw) after each spawn."""

    def __init__(self, poses: list[tuple[float, float, float]], **options: Any) -> None:
        self.poses = poses
        super().__init__(BlockAlignConfig(**options))

    def spawn(self, rng: np.random.Generator) -> None:
        super().spawn(rng)
        c = self.scene.client
        for body, (x, y, yaw) in zip(self.objects, self.poses, strict=True):
            c.resetBasePositionAndOrientation(
                body, [x, y, self.bcfg.block[2] / 2], c.getQuaternionFromEuler([0.0, 0.0, yaw])
            )


@pytest.mark.parametrize("robot", ["floating", "ur5"])
def test_a_held_block_turns_the_short_way_from_its_grasp(robot: str) -> None:
    """What training learns a place does, the twin does too: a block held off-centre
    turns about the TCP by the short way from the grasp angle to the place's, although
    the twin's wrist turns on its way home in between (from there, the place's equal
    nearest the wrist's yaw is the one half a turn away, with the block on the far side)."""
    grasp = math.pi / 2 - 0.12
    task = PosedBlocks([(0.05, 0.0, grasp), (-0.15, -0.15, 0.0)], stage=8, robot=robot)
    try:
        task.reset(seed=5)
        block = task.objects[0]
        # Jaws across the block's width (along its yaw), 1.5 cm along its length.
        px, py = np.array([0.05, 0.0]) + 0.015 * np.array([-math.sin(grasp), math.cos(grasp)])
        task.step(Action("pick", float(px), float(py), grasp))
        assert task.held == block
        tcp = task.gripper.tcp_pose()
        held = task.scene.pose(block)[0][:2] - np.array([tcp.x, tcp.y])
        task.step(Action("place", 0.05, 0.1, grasp + 0.3))
        assert task.held is None
        landed = task.scene.pose(block)[0][:2] - np.array([0.05, 0.1])
        # The hand turned from where it is now (the twin's wrist at home) to the place.
        turned = math.atan2(landed[1], landed[0]) - math.atan2(held[1], held[0])
        expected = grasp + 0.3 - tcp.theta
        assert abs((turned - expected + math.pi) % (2 * math.pi) - math.pi) < 0.15
    finally:
        task.close()


@pytest.mark.parametrize("stage", [1, 3])
def test_coarse_stages_are_solvable_on_their_own_lattice(stage: int) -> None:
    """A policy restricted to the stage's lattice can align: a neighbour one step away counts."""
    from shared.lattice import action_to_index

    task = make_task("block-align", stage=stage)
    try:
        solved = tried = 0
        for seed in range(4):
            task.reset(seed=seed)
            (xa, ya, yaw_a), (xb, yb, yaw_b) = task.initial_poses  # type: ignore[attr-defined]
            step = task.lattice_step  # type: ignore[attr-defined]
            lat = task.lattice
            pts = {tuple(np.round(p, 6)) for p in lat.positions[0]}
            # Blocks side by side need the jaws across the short side, as the oracle grasps.
            theta_a, theta_b = yaw_a % math.pi, yaw_b % math.pi
            c, s = math.cos(yaw_b), math.sin(yaw_b)
            for dx, dy in ((c * step, s * step), (-c * step, -s * step)):
                target = (round(xb + dx, 6), round(yb + dy, 6))
                if target in pts and math.dist(target, (xa, ya)) > 1e-6:
                    break
            else:
                continue
            pick = Action("pick", xa, ya, theta_a)
            place = Action("place", target[0], target[1], theta_b)
            action_to_index(lat, pick, tol=1e-5)
            action_to_index(lat, place, tol=1e-5)
            task.step(pick)
            tried += 1
            solved += task.step(place).reward > 0
    finally:
        task.close()
    assert tried >= 2 and solved == tried


@pytest.mark.parametrize("stage", [1, 3, 8])
def test_no_scene_starts_solved(stage: int) -> None:
    task = make_task("block-align", stage=stage)
    try:
        for seed in range(15):
            task.reset(seed=seed)
            assert task.reward() == (0.0, False), seed  # type: ignore[attr-defined]
    finally:
        task.close()


@pytest.mark.parametrize("stage", [1, 3, 5, 8])
def test_a_place_one_step_beside_an_object_sees_it(stage: int) -> None:
    """The deictic patch of the nearest lattice place beside an object must show the object,
    or no Q' (and no height heuristic) could tell it from an empty place (BlockAlignConfig)."""
    from shared.abstraction import action_patch

    task = make_task("block-align", stage=stage)
    try:
        step = task.lattice_step  # type: ignore[attr-defined]
        assert step <= task.bcfg.max_step + 1e-9  # type: ignore[attr-defined]
        obs = task.reset(seed=2)
        x, y, _ = task.initial_poses[0]
        for dx, dy in ((step, 0.0), (-step, 0.0), (0.0, step), (0.0, -step)):
            patch = action_patch(
                obs.heightmap, Action("place", x + dx, y + dy, 0.0), task.crop_size
            )
            assert float(patch.max()) > 0.01, (dx, dy)
    finally:
        task.close()


@pytest.mark.parametrize("stage", [4, 6])
def test_objects_spawn_at_poses_of_the_rotated_lattice(stage: int) -> None:
    """On a rotated lattice each object lies on the grid of its own orientation, so the
    pick across it and the places one step along its axes are lattice actions."""
    from shared.lattice import action_to_index

    task = make_task("block-align", stage=stage, rotated_lattice=True)
    try:
        step = task.lattice_step  # type: ignore[attr-defined]
        for seed in range(5):
            task.reset(seed=seed)
            for x, y, yaw in task.initial_poses:
                action_to_index(task.lattice, Action("pick", x, y, yaw), tol=1e-6)
                c, s = math.cos(yaw), math.sin(yaw)
                on = 0
                for dx, dy in ((c, s), (-c, -s), (-s, c), (s, -c)):
                    try:
                        place = Action("place", x + step * dx, y + step * dy, yaw)
                        action_to_index(task.lattice, place, tol=1e-6)
                        on += 1
                    except ValueError:
                        pass  # beyond the grid's edge
                assert on >= 2, (seed, x, y, yaw)
    finally:
        task.close()
