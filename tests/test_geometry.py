"""Pure geometry: pixel <-> world, rotated zero-padded crops (Eq. 2)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.geometry import crop, crop_many, crop_taps
from shared.heightmap import centred_origin, pixel_to_world, world_to_pixel

finite = st.floats(-10, 10, allow_nan=False)


@given(finite, finite, st.floats(0.001, 0.1), finite, finite)
def test_world_pixel_round_trip(x: float, y: float, ps: float, ox: float, oy: float) -> None:
    rc = world_to_pixel(np.array([x, y]), (ox, oy), ps)
    back = pixel_to_world(rc, (ox, oy), ps)
    assert np.allclose(back, [x, y], atol=1e-9)


def test_rows_run_along_minus_y_and_columns_along_x() -> None:
    origin = centred_origin((5, 7), 0.1)
    assert np.allclose(pixel_to_world(np.array([0.0, 0.0]), origin, 0.1), [-0.3, 0.2])
    assert np.allclose(world_to_pixel(np.array([0.0, 0.0]), origin, 0.1), [2.0, 3.0])
    # One pixel down the rows is 0.1 m towards -y; one column right is +x.
    assert np.allclose(pixel_to_world(np.array([1.0, 1.0]), origin, 0.1), [-0.2, 0.1])


def _window(img: np.ndarray, r: int, c: int, size: int) -> np.ndarray:
    """Reference: the zero-padded axis-aligned window centred on (r, c), odd size."""
    h = size // 2
    pad = np.pad(img, h)
    return pad[r : r + size, c : c + size]


@settings(max_examples=60)
@given(
    st.integers(1, 12),
    st.integers(1, 12),
    st.sampled_from([1, 3, 5, 9]),
    st.data(),
)
def test_axis_aligned_crop_is_zero_padded_window(
    h: int, w: int, size: int, data: st.DataObject
) -> None:
    rng = np.random.default_rng(data.draw(st.integers(0, 2**31)))
    img = rng.random((h, w)).astype(np.float32)
    r = data.draw(st.integers(0, h - 1))
    c = data.draw(st.integers(0, w - 1))
    np.testing.assert_array_equal(crop(img, (r, c), 0.0, size), _window(img, r, c, size))


def test_quarter_turn_rotates_the_patch_clockwise() -> None:
    rng = np.random.default_rng(0)
    img = rng.random((15, 15)).astype(np.float32)
    base = crop(img, (7, 6), 0.0, 5)
    turned = crop(img, (7, 6), math.pi / 2, 5)
    # Turning the crop frame counter-clockwise turns its contents clockwise.
    np.testing.assert_allclose(turned, np.rot90(base, k=-1), atol=1e-6)
    np.testing.assert_allclose(crop(img, (7, 6), math.pi, 5), np.rot90(base, k=2), atol=1e-6)


def test_crop_follows_the_object_when_it_moves() -> None:
    """Pose invariance: a shifted scene cropped at the shifted pose gives the same patch."""
    rng = np.random.default_rng(1)
    img = np.zeros((30, 30), np.float32)
    img[10:14, 8:11] = rng.random((4, 3))
    for dr, dc in [(3, 5), (-4, 7), (9, -2)]:
        moved = np.roll(img, (dr, dc), axis=(0, 1))
        for theta in (0.0, 0.7, 2.1):
            a = crop(img, (11.5, 9.0), theta, 7)
            b = crop(moved, (11.5 + dr, 9.0 + dc), theta, 7)
            np.testing.assert_allclose(a, b, atol=1e-6)


def test_bilinear_between_pixels_and_zero_outside() -> None:
    img = np.array([[0.0, 2.0], [4.0, 6.0]], np.float32)
    assert crop(img, (0.5, 0.5), 0.0, 1)[0, 0] == np.float32(3.0)
    corner = crop(img, (0, 0), 0.0, 3)
    np.testing.assert_array_equal(corner, [[0, 0, 0], [0, 0, 2], [0, 4, 6]])
    assert crop(img, (-5, -5), 0.3, 3).sum() == 0


@given(st.floats(-3, 20), st.floats(-3, 20), st.floats(-7, 7))
def test_tap_weights_are_a_partition_of_unity_inside(r: float, c: float, theta: float) -> None:
    taps = crop_taps(np.array([[r, c]]), np.array([theta]), 5, (17, 17))
    inside = taps.pixel < 17 * 17
    total = taps.weight.sum(-1)
    full = inside.all(-1)
    np.testing.assert_allclose(total[full], 1.0, atol=1e-12)
    assert (taps.weight[~inside] == 0).all()


def test_crop_many_matches_single_crops() -> None:
    rng = np.random.default_rng(2)
    img = rng.random((20, 16)).astype(np.float32)
    centers = rng.uniform(-2, 20, size=(12, 2))
    thetas = rng.uniform(0, math.pi, size=12)
    many = crop_many(img, centers, thetas, 6)
    for i in range(12):
        np.testing.assert_array_equal(many[i], crop(img, tuple(centers[i]), thetas[i], 6))
