"""The depth sensor model (shared.sim.sensor), the cleaning step (shared.cleaning), /v1/act
with a validity mask, and the executed z of a simulated step."""

from __future__ import annotations

import io
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from server_harness import make_checkpoint, settings

from server.app import create_app
from shared.api import act_request, encode_mask_png, encode_npy
from shared.camera import Intrinsics, Pose3
from shared.cleaning import CleaningConfig, clean_heightmap
from shared.heightmap import centred_origin
from shared.sim.sensor import (
    SENSORS,
    SensorEpisode,
    StereoSensor,
    believed,
    draw_episode,
    sense,
    sensor_preset,
    shadow,
    stereo_depth,
    true_camera,
)
from shared.stitching import View

INTR = Intrinsics.from_fov(160, 120, 45.0)
DOWN = Pose3.look_at((0.0, 0.0, 0.45), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))


def stereo(name: str) -> StereoSensor:
    sensor = sensor_preset(name)
    assert isinstance(sensor, StereoSensor)
    return sensor


D415 = stereo("d415")


def box_depth(near: float = 0.40, far: float = 0.45) -> np.ndarray:
    """A flat table at ``far`` with a box top at ``near`` over columns 60-99."""
    depth = np.full((120, 160), far, np.float32)
    depth[40:80, 60:100] = near
    return depth


def quiet(sensor: StereoSensor, **changes: float) -> StereoSensor:
    """``sensor`` with every random artefact off except those in ``changes``."""
    from dataclasses import replace

    off = dict(subpixel=0.0, projector_dropout=0.0, flying=0.0, dark_fraction=0.0, depth_unit=1e-9)
    return replace(sensor, **{**off, **changes})


def test_presets_are_named_and_min_z_follows_the_disparity_range() -> None:
    assert set(SENSORS) == {"none", "legacy", "d415", "d435", "calibration", "d435-miscalibrated"}
    assert SENSORS["none"] is None
    d435 = stereo("d435")
    # Min-Z = f B / 126: about 0.29 m (D415) and 0.18 m (D435) at 848 x 480.
    assert D415.min_z == pytest.approx(0.29, abs=0.01)
    assert d435.min_z == pytest.approx(0.177, abs=0.01)
    with pytest.raises(ValueError, match="unknown sensor"):
        sensor_preset("kinect")


def test_stereo_shadow_lies_on_the_far_side_of_a_step_and_is_as_wide_as_the_disparity() -> None:
    depth = box_depth()
    band = shadow(depth, INTR.fx, D415.baseline)
    width = INTR.fx * D415.baseline * (1 / 0.40 - 1 / 0.45)  # disparity step, pixels
    cols = np.flatnonzero(band[60])
    assert cols.size == pytest.approx(width, abs=1.0)
    assert cols.max() < 60 and cols.min() >= 60 - math.ceil(width) - 1  # left of the box
    assert not band[:40].any() and not band[:, 60:].any()  # nothing off the step's far side
    flat = np.full((120, 160), 0.45, np.float32)
    assert not shadow(flat, INTR.fx, D415.baseline).any()


def test_holes_appear_in_the_shadow_and_at_edges() -> None:
    depth = box_depth()
    ep = SensorEpisode.exact()
    out = stereo_depth(View(depth, INTR, DOWN), quiet(D415), ep, np.random.default_rng(0))
    lost = (out == 0) & (depth > 0)
    assert lost[60, 50:60].sum() >= 2  # the occlusion band left of the box
    assert not lost[:30].any()  # the open table reads everywhere
    # Flying pixels: edge pixels read between the two depths.
    fly = stereo_depth(
        View(depth, INTR, DOWN), quiet(D415, flying=1.0), ep, np.random.default_rng(0)
    )
    edge = fly[40:80, 99]
    assert ((edge > 0.401) & (edge < 0.449)).mean() > 0.5


def test_noise_grows_with_range_squared_and_readings_are_quantised() -> None:
    sensor = quiet(D415, subpixel=D415.subpixel, depth_unit=1e-9)
    ep = SensorEpisode.exact()
    stds = []
    for z in (0.3, 0.6):
        depth = np.full((120, 160), z, np.float32)
        out = stereo_depth(View(depth, INTR, DOWN), sensor, ep, np.random.default_rng(1))
        stds.append(float(out.std()))
        assert stds[-1] == pytest.approx(float(D415.rms_error(z)), rel=0.1)
    assert stds[1] / stds[0] == pytest.approx(4.0, rel=0.15)
    coarse = quiet(D415, subpixel=D415.subpixel, depth_unit=0.001)
    depth = np.full((120, 160), 0.4213, np.float32)
    out = stereo_depth(View(depth, INTR, DOWN), coarse, ep, np.random.default_rng(2))
    steps = out[out > 0] / 0.001
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-3)


def test_calibration_error_is_drawn_per_episode_and_reproducible() -> None:
    a = draw_episode(D415, np.random.default_rng(np.random.SeedSequence([3, 7919, 1])))
    b = draw_episode(D415, np.random.default_rng(np.random.SeedSequence([3, 7919, 1])))
    c = draw_episode(D415, np.random.default_rng(np.random.SeedSequence([4, 7919, 1])))
    np.testing.assert_array_equal(a.camera_from_believed.matrix(), b.camera_from_believed.matrix())
    assert a.focal_scale == b.focal_scale != c.focal_scale
    t = np.linalg.norm(a.camera_from_believed.translation)
    assert 0 < t < 0.02  # millimetres, not centimetres
    view = believed(View(box_depth(), INTR, DOWN), a)
    assert view.intrinsics.fx == pytest.approx(INTR.fx * a.focal_scale)
    # The twin renders at the true camera: the inverse of what the cell believes.
    pose, intr = true_camera(view.pose, view.intrinsics, a)
    np.testing.assert_allclose(pose.matrix(), DOWN.matrix(), atol=1e-9)
    assert intr.fx == pytest.approx(INTR.fx)
    assert draw_episode(None, np.random.default_rng(0)).focal_scale == 1.0


def test_the_calibration_preset_is_true_depth_off_by_exactly_3_mm_and_1_degree() -> None:
    sensor = sensor_preset("calibration")
    views = [View(box_depth(), INTR, DOWN)]
    axes = []
    for seed in range(5):
        ep = draw_episode(sensor, np.random.default_rng(seed))
        error = ep.camera_from_believed
        assert np.linalg.norm(error.translation) == pytest.approx(0.003)
        angle = math.degrees(math.acos((np.trace(error.rotation) - 1) / 2))
        assert angle == pytest.approx(1.0)
        axes.append(error.translation)
        got = sense(views, sensor, ep, np.random.default_rng(seed))[0]
        np.testing.assert_array_equal(got.depth, views[0].depth)  # no artefact but the pose
        assert got.pose.matrix() == pytest.approx(DOWN.matrix() @ error.matrix())
    assert len({tuple(np.round(a, 6)) for a in axes}) == 5  # a fresh direction per episode
    both = draw_episode(sensor_preset("d435-miscalibrated"), np.random.default_rng(0))
    assert np.linalg.norm(both.camera_from_believed.translation) == pytest.approx(0.003)


def test_sense_is_reproducible_from_the_seed_and_none_passes_through() -> None:
    views = [View(box_depth(), INTR, DOWN)]
    ep = draw_episode(D415, np.random.default_rng(5))
    one = sense(views, D415, ep, np.random.default_rng(9))
    two = sense(views, D415, ep, np.random.default_rng(9))
    np.testing.assert_array_equal(one[0].depth, two[0].depth)
    assert sense(views, None, ep, np.random.default_rng(9))[0] is views[0]


# -- cleaning ---------------------------------------------------------------------------


def block_map() -> np.ndarray:
    hm = np.zeros((100, 100), np.float32)
    hm[40:50, 40:50] = 0.04
    hm[60:62, 20:40] = 0.03  # a thin wall two cells wide
    return hm


def test_cleaning_fills_holes_from_the_lower_side_and_honours_the_mask() -> None:
    hm = block_map()
    valid = np.ones(hm.shape, bool)
    valid[44:46, 44:46] = False  # a hole inside the top
    valid[40:50, 38:40] = False  # a shadow beside the block
    raw = hm.copy()
    raw[~valid] = 0.5  # whatever unknown cells hold is ignored
    out = clean_heightmap(raw, valid)
    np.testing.assert_allclose(out.data, hm)
    assert out.valid.all() and out.filled == int((~valid).sum())


def test_cleaning_removes_spikes_pits_and_flying_pixels() -> None:
    hm = block_map()
    dirty = hm.copy()
    dirty[20, 20] = 0.05  # spike on the table
    dirty[45, 45] = 0.0  # pit in the top (no mask: 0 reads as table, but it is alone)
    dirty[45, 50] = 0.021  # a flying pixel beside the block's edge
    out = clean_heightmap(dirty)
    assert out.replaced == 3 and out.data[45, 50] in (0.0, np.float32(0.04))
    out.data[45, 50] = 0.0
    np.testing.assert_allclose(out.data, hm)


def test_cleaning_keeps_clean_maps_and_leaves_what_it_cannot_fill_unknown() -> None:
    hm = block_map()
    out = clean_heightmap(hm)
    np.testing.assert_array_equal(out.data, hm)
    assert out.replaced == 0 and out.filled == 0
    valid = np.ones(hm.shape, bool)
    valid[5:35, 65:95] = False  # a 30-cell unseen square: it closes from its corners inward
    out = clean_heightmap(hm, valid, CleaningConfig(passes=2))
    assert out.valid[5, 65] and out.valid[34, 94] and not out.valid[15:25, 75:85].any()
    assert (out.data[15:25, 75:85] == 0).all()
    with pytest.raises(ValueError, match="mask shape"):
        clean_heightmap(hm, valid[:10])


@pytest.mark.parametrize("task", ["stack-3", "block-align", "cube-in-mug"])
def test_cleaning_keeps_the_simulators_clean_heightmaps(task: str) -> None:
    """Box-shaped tasks' maps come back exactly; the round mug's rim has a few
    part-covered cells with no neighbour near their height, which take the nearer side
    (its wall or the table), leaving the heights the gripper goes to as they were."""
    from shared.footprint import pick_height
    from shared.heightmap import Heightmap
    from shared.tasks import make_task

    t = make_task(task)
    try:
        for seed in range(3):
            hm = t.reset(seed=seed).heightmap
            out = clean_heightmap(hm.data)
            if task != "cube-in-mug":
                np.testing.assert_array_equal(out.data, hm.data)
                continue
            assert out.replaced <= 12 and out.filled == 0
            a = t.oracle()
            after = Heightmap(out.data, hm.pixel_size, hm.origin)
            assert pick_height(after, a.x, a.y, a.theta) == pytest.approx(
                pick_height(hm, a.x, a.y, a.theta), abs=0.005
            )
    finally:
        t.close()


# -- /v1/act with a mask ------------------------------------------------------------------

ORIGIN = centred_origin((100, 100), 0.005)


@pytest.fixture(scope="module")
def app_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    ckpt = make_checkpoint(tmp_path_factory.mktemp("mask") / "a.safetensors", seed=3)
    with TestClient(create_app(settings(ckpt))) as c:
        yield c


def answer(client: TestClient, hm: np.ndarray, valid: np.ndarray | None = None) -> list[tuple]:
    req = act_request(hm, 0.005, ORIGIN, False, None, 5, valid)
    r = client.post("/v1/act", json=req.model_dump(mode="json"))
    assert r.status_code == 200, r.text
    return chosen(r.json())


def chosen(out: dict) -> list[tuple]:
    """The ranked (index, z, q) of an answer (state tokens carry a fresh nonce)."""
    return [(c["index"], c["z"], c["q"]) for c in out["top_k"]]


def test_act_with_a_mask_scores_the_cleaned_map(app_client: TestClient) -> None:
    hm = block_map()
    valid = np.ones(hm.shape, bool)
    valid[40:50, 30:40] = False
    raw = hm.copy()
    raw[~valid] = 0.3  # unknown cells that, read as heights, would be a tower
    cleaned = clean_heightmap(raw, valid).data
    with_mask = answer(app_client, raw, valid)
    assert with_mask == answer(app_client, cleaned)
    assert with_mask != answer(app_client, raw)  # without a mask 0.3 is read as height
    # Multipart: the mask as .npy or as an 8-bit PNG gives the same answer.
    fields = {"pixel_size": "0.005", "origin_x": str(ORIGIN[0]), "origin_y": str(ORIGIN[1])}
    fields |= {"holding": "false", "top_k": "5"}
    buf = io.BytesIO()
    np.save(buf, valid)
    for mask in (buf.getvalue(), encode_mask_png(valid)):
        files = {"heightmap": ("h.npy", encode_npy(raw)), "valid": ("v", mask)}
        r = app_client.post("/v1/act", data=fields, files=files)
        assert r.status_code == 200, r.text
        assert chosen(r.json()) == with_mask


def test_act_refuses_a_mask_off_the_contract_and_documents_it(app_client: TestClient) -> None:
    hm = block_map()
    req = act_request(hm, 0.005, ORIGIN, False).model_dump(mode="json")
    req["valid"] = act_request(hm[:50], 0.005, ORIGIN, False, valid=np.ones((50, 100), bool))
    req["valid"] = req["valid"].model_dump(mode="json")["valid"]
    r = app_client.post("/v1/act", json=req)
    assert r.status_code in (409, 422) and r.json()["error"] == "contract_mismatch"
    schema = app_client.get("/openapi.json").json()["components"]["schemas"]
    assert "valid" in schema["ActRequest"]["properties"]
    assert "reads as table" in schema["ActRequest"]["properties"]["valid"]["description"]


# -- the executed z -------------------------------------------------------------------------


def test_a_sim_step_executes_the_actions_own_z() -> None:
    from shared.tasks import make_task
    from shared.tasks.sim_task import SimTask

    task = make_task("stack-3")
    assert isinstance(task, SimTask)
    try:
        task.reset(seed=0)
        a = task.oracle()
        assert a.effector == "pick" and a.z is None
        task.step(a._replace(z=0.25))  # closes far above the cube: grasps nothing
        assert task.held is None
        task.step(a)  # z from the heightmap it saw: the cube is grasped
        assert task.held is not None
    finally:
        task.close()


@pytest.mark.parametrize("sensor", ["d415", "legacy"])
def test_stitched_task_with_a_sensor_is_reproducible(sensor: str) -> None:
    from shared.tasks import TaskConfigError, make_task
    from shared.tasks.sim_task import SimTask

    t = make_task("stack-3", observation="stitched", sensor=sensor)
    assert isinstance(t, SimTask)
    try:
        one = t.reset(seed=2).heightmap.data
        two = t.reset(seed=2).heightmap.data
        np.testing.assert_array_equal(one, two)
        assert not np.array_equal(one, t.reset(seed=3).heightmap.data)
        assert t.cfg.cleans == (sensor == "d415")
    finally:
        t.close()
    with pytest.raises(TaskConfigError, match="stitched"):
        make_task("stack-3", sensor=sensor)


def test_cli_flags_reach_the_task(tmp_path: Path) -> None:
    from cli.main import build_parser
    from cli.options import task_options

    a = build_parser().parse_args(
        ["eval", "--task", "stack-3", "--observation", "stitched", "--sensor", "d435"]
    )
    assert task_options(a) == {"observation": "stitched", "sensor": "d435"}


def test_the_twins_wrist_camera_reads_through_the_sensor_and_its_calibration_error() -> None:
    """The twin renders from the true camera, off the calibrated one by the episode's
    error, through the sensor; the same seed reads the same depth."""
    from robot_client.calibration import load_calibration
    from robot_client.loop import CellEnvironment
    from robot_client.sim_backend import make_sim_cell

    sim_cal = Path(__file__).resolve().parents[1] / "robot_client" / "calibration.sim.toml"
    cal = load_calibration(sim_cal)
    cell = make_sim_cell("stack-3", cal, sensor="d415", observation="stitched")
    try:
        env = CellEnvironment(cell.robot, cell.camera, cal, cell.episodes, 10)
        task = cell.episodes.task
        cell.episodes.reset(3)
        cell.robot.move_to(cal.view_poses()[0])
        one = cell.camera.capture()
        err = task.sensor_episode.camera_from_believed
        assert np.linalg.norm(err.translation) > 0 and task.sensor_episode.focal_scale != 1.0
        cell.episodes.reset(3)
        cell.robot.move_to(cal.view_poses()[0])
        np.testing.assert_array_equal(one, cell.camera.capture())
        hm = env.observe()
        assert hm.data.max() > 0.03  # the cubes are still seen, through the artefacts
    finally:
        cell.close()
