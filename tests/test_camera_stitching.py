"""Depth camera model, multi-view heightmap stitching, and the pybullet depth renderer."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pybullet
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from numpy.typing import NDArray
from pybullet_utils.bullet_client import BulletClient

from shared.camera import Intrinsics, Pose3, deproject, pixel_grid, project, to_world
from shared.heightmap import pixel_to_world, world_to_pixel
from shared.sim.camera import render_depth, view_matrix, zbuffer_to_depth
from shared.stitching import HeightmapGrid, View, stitch

GRID = HeightmapGrid.centred((80, 80), 0.004)
"""A 0.32 m square workspace at 4 mm per cell."""
BOX_LO = np.array([0.022, -0.062, 0.0])
"""Box min corner: its x, y edges lie on cell centres (columns 45, rows 55)."""
BOX_HI = np.array([0.082, 0.018, 0.045])
"""Box max corner (columns 60, rows 35); 4.5 cm tall, off-centre on purpose."""
TOL = 0.003
"""Metres: the accuracy asked of stitched heights."""

coord = st.floats(-2.0, 2.0, allow_nan=False)


def four_views_poses(radius: float = 0.35, height: float = 0.6) -> list[Pose3]:
    """Cameras on four sides of the workspace, all looking at its centre."""
    return [
        Pose3.look_at(
            (radius * math.cos(a), radius * math.sin(a), height), (0.0, 0.0, 0.0), (0, 0, 1)
        )
        for a in np.deg2rad([45.0, 135.0, 225.0, 315.0])
    ]


def world_rays(intr: Intrinsics, pose: Pose3) -> NDArray[np.float64]:
    """(H, W, 3) world directions whose ray parameter is the z-depth."""
    uu, vv = pixel_grid(intr)
    cam = np.stack(
        [(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], axis=-1
    ).astype(np.float64)
    return cam @ pose.rotation.T


def raycast(
    intr: Intrinsics, pose: Pose3, lo: NDArray[np.float64], hi: NDArray[np.float64]
) -> NDArray[np.float32]:
    """Analytic z-depth of the table plane z = 0 and an axis-aligned box [lo, hi]."""
    d = world_rays(intr, pose)
    e = pose.translation
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = np.where(d[..., 2] < 0, -e[2] / d[..., 2], np.inf)
        t1 = (lo - e) / d
        t2 = (hi - e) / d
    t_near = np.minimum(t1, t2).max(axis=-1)
    t_far = np.maximum(t1, t2).min(axis=-1)
    hit_box = (t_far >= t_near) & (t_near > 0)
    t = np.where(hit_box, np.minimum(t_near, t_plane), t_plane)
    return np.where(np.isfinite(t), t, 0.0).astype(np.float32)


def box_truth(
    grid: HeightmapGrid, lo: NDArray[np.float64], hi: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Ideal max-fusion heights: box top on every cell whose square touches the box."""
    h, w = grid.shape
    rc = np.stack(np.meshgrid(np.arange(h), np.arange(w), indexing="ij"), axis=-1)
    xy = pixel_to_world(rc.astype(np.float64), grid.origin, grid.pixel_size)
    eps = 1e-6
    on = (
        (xy[..., 0] >= lo[0] - eps)
        & (xy[..., 0] <= hi[0] + eps)
        & (xy[..., 1] >= lo[1] - eps)
        & (xy[..., 1] <= hi[1] + eps)
    )
    return np.where(on, hi[2], 0.0), xy


@pytest.fixture
def client() -> Iterator[BulletClient]:
    """A private DIRECT pybullet client, disconnected after the test."""
    c = BulletClient(connection_mode=pybullet.DIRECT)
    try:
        yield c
    finally:
        c.disconnect()


# --- camera model -------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 12),
    st.integers(1, 12),
    st.floats(10.0, 2000.0),
    st.floats(10.0, 2000.0),
    st.floats(-20.0, 30.0),
    st.floats(-20.0, 30.0),
    st.data(),
)
def test_deproject_then_project_returns_each_pixel_and_its_depth(
    w: int, h: int, fx: float, fy: float, cx: float, cy: float, data: st.DataObject
) -> None:
    intr = Intrinsics(w, h, fx, fy, cx, cy)
    depth = data.draw(arrays(np.float32, (h, w), elements=st.floats(0.0625, 50.0, width=32)))
    pts = deproject(depth, intr)
    np.testing.assert_array_equal(pts[..., 2], depth)
    uu, vv = pixel_grid(intr)
    uv = project(pts, intr)
    np.testing.assert_allclose(uv[..., 0], uu, atol=1e-3)
    np.testing.assert_allclose(uv[..., 1], vv, atol=1e-3)


def test_deproject_marks_zero_negative_and_non_finite_depth_invalid() -> None:
    intr = Intrinsics.from_fov(5, 1, 60.0)
    depth = np.array([[0.0, -1.0, 0.5, np.nan, np.inf]], dtype=np.float32)
    pts = deproject(depth, intr)
    assert np.isnan(pts[0, [0, 1, 3, 4]]).all()
    # The principal point, pixel (2, 0), sees straight down the optical axis.
    np.testing.assert_allclose(pts[0, 2], [0.0, 0.0, 0.5])


def test_from_fov_puts_the_top_edge_at_half_the_vertical_fov() -> None:
    intr = Intrinsics.from_fov(64, 48, 50.0)
    assert intr.fx == intr.fy and (intr.cx, intr.cy) == (31.5, 23.5)
    # The image's top edge, v = -0.5, is fov / 2 above the optical axis.
    top = project(np.array([0.0, -math.tan(math.radians(25.0)), 1.0]), intr)
    assert math.isclose(top[1], -0.5, abs_tol=1e-9)


@settings(max_examples=60, deadline=None)
@given(coord, coord, coord, coord, coord, coord)
def test_look_at_is_a_proper_rotation_aimed_at_the_target(
    ex: float, ey: float, ez: float, tx: float, ty: float, tz: float
) -> None:
    eye, target = np.array([ex, ey, ez]), np.array([tx, ty, tz])
    forward = target - eye
    dist = float(np.linalg.norm(forward))
    assume(dist > 0.05 and np.linalg.norm(np.cross(forward / dist, [0, 0, 1])) > 1e-3)
    pose = Pose3.look_at(eye, target)
    r = pose.rotation
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert math.isclose(np.linalg.det(r), 1.0, abs_tol=1e-12)
    np.testing.assert_allclose(r[:, 2], forward / dist, atol=1e-12)
    # Image up (-y) never points down: the view is not rolled over.
    assert -r[2, 1] >= -1e-12
    # The target is on the optical axis, so it projects to the principal point.
    intr = Intrinsics.from_fov(9, 7, 60.0)
    cam = to_world(target, pose.inverse())
    np.testing.assert_allclose(cam[2], dist, rtol=1e-9)
    np.testing.assert_allclose(project(cam, intr), [intr.cx, intr.cy], atol=1e-6)
    back = to_world(to_world(np.array([0.1, -0.2, 0.3]), pose), pose.inverse())
    np.testing.assert_allclose(back, [0.1, -0.2, 0.3], atol=1e-9)


def test_look_at_refuses_degenerate_views_and_pose_refuses_non_rotations() -> None:
    with pytest.raises(ValueError, match="parallel"):
        Pose3.look_at((0, 0, 1), (0, 0, 0))
    with pytest.raises(ValueError, match="coincide"):
        Pose3.look_at((0, 0, 1), (0, 0, 1))
    with pytest.raises(ValueError, match="orthonormal"):
        Pose3(np.diag([1.0, 1.0, -1.0]), np.zeros(3))


# --- stitching ----------------------------------------------------------------------


def test_stitch_frame_convention_x_is_columns_and_y_is_rows_decreasing() -> None:
    # A straight-down camera with up = +y sees the table the way the heightmap does.
    intr = Intrinsics.from_fov(101, 101, 30.0)
    pose = Pose3.look_at((0.1, 0.2, 1.0), (0.1, 0.2, 0.0), (0, 1, 0))
    grid = HeightmapGrid((80, 80), 0.01, (-0.5, 0.5))
    depth = np.zeros((101, 101), np.float32)
    k = 10
    depth[50, 50] = 0.97  # the principal point: world (0.1, 0.2, 0.03)
    depth[50, 50 + k] = 0.95  # k pixels right of it
    depth[50 + k, 50] = 0.93  # k pixels below it
    res = stitch([View(depth, intr, pose)], grid)
    hm = res.heightmap.data
    # (0.1, 0.2) is column (0.1 + 0.5) / 0.01 = 60 and row (0.5 - 0.2) / 0.01 = 30.
    assert res.valid.sum() == 3 and res.valid[30, 60]
    assert math.isclose(hm[30, 60], 0.03, abs_tol=1e-5)
    # Image right is world +x: same row, larger column.
    c = int(np.floor((0.1 + 0.95 * k / intr.fx + 0.5) / 0.01 + 0.5))
    assert c > 60 and math.isclose(hm[30, c], 0.05, abs_tol=1e-5)
    # Image down is world -y: same column, larger row.
    r = int(np.floor((0.5 - (0.2 - 0.93 * k / intr.fy)) / 0.01 + 0.5))
    assert r > 30 and math.isclose(hm[r, 60], 0.07, abs_tol=1e-5)


def test_stitch_takes_the_max_over_views_clips_below_table_and_zeros_unknown() -> None:
    intr = Intrinsics.from_fov(21, 21, 20.0)
    pose = Pose3.look_at((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0, 1, 0))
    grid = HeightmapGrid.centred((40, 40), 0.01)
    # Constant z-depth from a straight-down camera: flat layers 1 cm, 2 cm up
    # and 2 cm below the table.
    low, high, below = (
        View(np.full((21, 21), d, np.float32), intr, pose) for d in (0.99, 0.98, 1.02)
    )
    res = stitch([low, high, below], grid)
    hm = res.heightmap
    assert hm.data.dtype == np.float32 and hm.shape == (40, 40)
    assert hm.origin == grid.origin and hm.pixel_size == grid.pixel_size
    assert 0 < res.valid.sum() < 40 * 40
    assert (hm.data[~res.valid] == 0).all()
    top = stitch([high], grid).valid
    assert top.sum() > 100
    np.testing.assert_allclose(hm.data[top], 0.02, atol=1e-5)
    assert (hm.data[res.valid & ~top] <= 0.01 + 1e-5).all()
    # The below-table layer alone: observed cells, clipped to the table.
    alone = stitch([below], grid)
    assert alone.valid.any() and (alone.heightmap.data == 0).all()


def test_stitch_reproduces_an_analytic_box_scene_from_four_views() -> None:
    intr = Intrinsics.from_fov(320, 240, 45.0)
    views = [View(raycast(intr, p, BOX_LO, BOX_HI), intr, p) for p in four_views_poses()]
    res = stitch(views, GRID)
    truth, _ = box_truth(GRID, BOX_LO, BOX_HI)
    err = np.abs(res.heightmap.data - truth)[res.valid]
    assert res.valid.mean() > 0.95
    assert (err <= TOL).mean() >= 0.99
    assert res.valid[truth > 0].all()


def test_fill_holes_is_off_by_default_and_fills_single_bounded_holes() -> None:
    intr = Intrinsics.from_fov(121, 121, 30.0)
    pose = Pose3.look_at((0.0, 0.0, 0.5), (0.0, 0.0, 0.0), (0, 1, 0))
    grid = HeightmapGrid.centred((9, 9), 0.01)
    depth = raycast(intr, pose, np.array([0.0, -0.2, 0.0]), np.array([0.2, 0.2, 0.02]))
    # The box's left edge runs along column 4's centres (x = 0). Blank every
    # pixel landing in cell (4, 4): its neighbours are table (left), box top
    # (right) and seam cells that see the top (above, below).
    pts = to_world(deproject(depth, intr), pose)
    rc = np.floor(world_to_pixel(pts[..., :2], grid.origin, grid.pixel_size) + 0.5)
    depth = np.where((rc == [4, 4]).all(axis=-1), 0.0, depth).astype(np.float32)
    plain = stitch([View(depth, intr, pose)], grid)
    assert not plain.valid[4, 4] and plain.valid.sum() == 80
    filled = stitch([View(depth, intr, pose)], grid, fill_holes=True)
    assert filled.valid.all()
    neighbours = plain.heightmap.data[[3, 5, 4, 4], [4, 4, 3, 5]]
    assert math.isclose(filled.heightmap.data[4, 4], neighbours.max())
    assert math.isclose(filled.heightmap.data[4, 4], 0.02, abs_tol=1e-5)
    np.testing.assert_array_equal(
        filled.heightmap.data[plain.valid], plain.heightmap.data[plain.valid]
    )


def test_stitch_four_vga_views_is_fast() -> None:
    intr = Intrinsics.from_fov(640, 480, 45.0)
    views = [View(raycast(intr, p, BOX_LO, BOX_HI), intr, p) for p in four_views_poses()]
    grid = HeightmapGrid.centred((100, 100), 0.0032)
    stitch(views, grid)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        stitch(views, grid)
        times.append(time.perf_counter() - t0)
    # The budget is 100 ms; the bound is loose so a slow CI box does not flake.
    assert float(np.median(times)) < 0.3


# --- pybullet renderer --------------------------------------------------------------


def add_table(c: BulletClient) -> None:
    """The table: a static plane at z = 0."""
    c.createMultiBody(
        0,
        c.createCollisionShape(pybullet.GEOM_PLANE),
        c.createVisualShape(pybullet.GEOM_PLANE),
    )


def test_view_matrix_matches_pybullet_look_at() -> None:
    eye, target = (0.4, -0.3, 0.8), (0.05, 0.1, 0.0)
    ours = view_matrix(Pose3.look_at(eye, target)).flatten(order="F")
    np.testing.assert_allclose(ours, pybullet.computeViewMatrix(eye, target, (0, 0, 1)), atol=1e-6)


def test_zbuffer_conversion_endpoints() -> None:
    d = zbuffer_to_depth(np.array([0.0, 1.0]), 0.1, 5.0)
    assert d.dtype == np.float32
    np.testing.assert_allclose(d, [0.1, 0.0], rtol=1e-6)


def test_rendered_table_depth_matches_the_pinhole_model_to_sub_pixel(
    client: BulletClient,
) -> None:
    add_table(client)
    # An off-centre principal point, so any half-pixel slip would show.
    intr = Intrinsics(160, 120, 150.0, 140.0, 60.0, 70.0)
    pose = Pose3.look_at((0.5, 0.3, 0.7), (0.0, 0.0, 0.0))
    depth = render_depth(client, intr, pose)
    d = world_rays(intr, pose)
    truth = -pose.translation[2] / d[..., 2]
    assert (depth > 0).all()
    # Half a pixel here is several millimetres of depth.
    assert np.abs(depth - truth).max() < 2e-4


def test_rendering_nothing_reads_zero(client: BulletClient) -> None:
    add_table(client)
    intr = Intrinsics.from_fov(32, 24, 45.0)
    up = Pose3.look_at((0.0, 0.0, 0.5), (0.0, 0.0, 1.0), (0, 1, 0))
    depth = render_depth(client, intr, up)
    assert depth.shape == (24, 32) and depth.dtype == np.float32
    assert (depth == 0).all()


def test_pybullet_box_scene_stitches_to_its_height_map(client: BulletClient) -> None:
    add_table(client)
    half = (BOX_HI - BOX_LO) / 2
    centre = (BOX_HI + BOX_LO) / 2
    client.createMultiBody(
        0,
        client.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half.tolist()),
        client.createVisualShape(pybullet.GEOM_BOX, halfExtents=half.tolist()),
        basePosition=centre.tolist(),
    )
    intr = Intrinsics.from_fov(320, 240, 45.0)
    views = [View(render_depth(client, intr, p), intr, p) for p in four_views_poses()]
    res = stitch(views, GRID)
    hm = res.heightmap.data
    _, xy = box_truth(GRID, BOX_LO, BOX_HI)
    ps = GRID.pixel_size
    # Interior: cells a full cell inside the top face's edges.
    interior = (
        (xy[..., 0] > BOX_LO[0] + ps)
        & (xy[..., 0] < BOX_HI[0] - ps)
        & (xy[..., 1] > BOX_LO[1] + ps)
        & (xy[..., 1] < BOX_HI[1] - ps)
    )
    assert interior.sum() >= 100 and res.valid[interior].all()
    np.testing.assert_allclose(hm[interior], BOX_HI[2], atol=TOL)
    away = (
        (xy[..., 0] < BOX_LO[0] - 2 * ps)
        | (xy[..., 0] > BOX_HI[0] + 2 * ps)
        | (xy[..., 1] < BOX_LO[1] - 2 * ps)
        | (xy[..., 1] > BOX_HI[1] + 2 * ps)
    )
    table = away & res.valid
    assert table.sum() > 0.8 * away.sum()
    assert np.abs(hm[table]).max() <= TOL
    # Frame convention: the box sits at +x, -y; its mirror images are bare table.
    for (x, y), z in {
        (centre[0], centre[1]): BOX_HI[2],
        (-centre[0], centre[1]): 0.0,
        (centre[0], -centre[1]): 0.0,
    }.items():
        r, c = np.floor(world_to_pixel(np.array([x, y]), GRID.origin, ps) + 0.5).astype(int)
        assert math.isclose(hm[r, c], z, abs_tol=TOL)
    r, c = np.floor(world_to_pixel(centre[:2], GRID.origin, ps) + 0.5).astype(int)
    assert c > GRID.shape[1] // 2 and r > GRID.shape[0] // 2
