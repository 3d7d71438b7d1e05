"""The rules that decide what the arm does, written once for simulator, server and client:
the held object's depth below the TCP, the approach waypoint and the carry angle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.footprint import Footprint, held_below, pick_height, place_height
from shared.heightmap import Heightmap, centred_origin
from shared.primitives import PrimitiveConfig, approach_pose, carry_angle, waypoints
from shared.robot import ToolPose

PS = 0.005
SHAPE = (80, 80)


def heightmap(*boxes: tuple[float, float, float]) -> Heightmap:
    """A 40 cm square table with centred square boxes (half side, height, on top of):
    each box's height is added to what lies under it."""
    data = np.zeros(SHAPE, np.float32)
    origin = centred_origin(SHAPE, PS)
    ys = origin[1] - np.arange(SHAPE[0]) * PS
    xs = origin[0] + np.arange(SHAPE[1]) * PS
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    for half, height, _ in boxes:
        data[(np.abs(xx) <= half) & (np.abs(yy) <= half)] += height
    return Heightmap(data, PS, origin)


def test_an_object_reaches_its_grasp_height_above_what_it_stands_on() -> None:
    fp = Footprint()
    hm = heightmap((0.02, 0.04, 0.0))  # a 4 cm cube on the table; the span reaches the table
    z = pick_height(hm, 0.0, 0.0, 0.0, fp)
    assert z == pytest.approx(0.04 - fp.grasp_depth)
    assert held_below(hm, 0.0, 0.0, 0.0, z, fp) == pytest.approx(z)
    # A place on the empty table opens with the cube's bottom a clearance above it.
    empty = heightmap()
    below = held_below(hm, 0.0, 0.0, 0.0, z, fp)
    assert place_height(empty, 0.1, 0.1, 0.0, below, fp) == pytest.approx(below + fp.clearance)


def test_the_depth_is_never_negative() -> None:
    # A 1 cm plate on a slab wider than the open jaws: the pads close 1 cm below the
    # plate's top, which is below the plate's support; the object reaches 0 below.
    fp = Footprint()
    hm = heightmap((0.15, 0.05, 0.0), (0.02, 0.01, 0.05))
    z = pick_height(hm, 0.0, 0.0, 0.0, fp)
    assert z == pytest.approx(0.06 - fp.grasp_depth) and z < 0.05
    assert held_below(hm, 0.0, 0.0, 0.0, z, fp) == 0.0
    # On the bare table the TCP stops at min_z, which is then the depth.
    table = heightmap()
    z = pick_height(table, 0.0, 0.0, 0.0, fp)
    assert z == fp.min_z and held_below(table, 0.0, 0.0, 0.0, z, fp) == fp.min_z


def test_the_approach_starts_above_the_pose_and_never_below_travel_height() -> None:
    pose = ToolPose(0.1, -0.1, 0.03, 0.4)
    assert approach_pose(pose, PrimitiveConfig(approach=0.06, travel_z=0.0)).z == pytest.approx(
        0.09
    )
    assert approach_pose(pose, PrimitiveConfig(approach=0.06, travel_z=0.25)).z == 0.25
    above, at, back = waypoints(pose, PrimitiveConfig(approach=0.1, travel_z=0.12))
    assert at == pose and above == back
    assert above._replace(z=pose.z) == pose and above.z == pytest.approx(0.13)


def test_the_carry_angle_turns_the_short_way_from_the_grasp_while_holding() -> None:
    # Empty hand: the equal of theta modulo pi nearest the jaws now.
    assert carry_angle(3.0, 0.0) == pytest.approx(3.0 - math.pi)
    assert carry_angle(0.2, 0.0) == pytest.approx(0.2)
    # Holding: nearest the grasp, wherever the wrist has turned since.
    assert carry_angle(3.0, 0.0, grasp=2.5) == pytest.approx(3.0)
    for theta in np.linspace(-4.0, 4.0, 17):
        for ref in (-2.0, 0.0, 1.3):
            got = carry_angle(float(theta), 0.7, grasp=ref)
            assert abs(got - ref) <= math.pi / 2 + 1e-9
            assert math.sin(2 * (got - theta)) == pytest.approx(0.0, abs=1e-9)
