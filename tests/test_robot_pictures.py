"""Step pictures: the chosen pose is drawn where ``world_to_pixel`` puts it, GIFs per episode.

Pure drawing, no robot or server: the robot client's on_step hook is fed
hand-made rows and answers.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image, ImageSequence

from robot_client.loop import StepRecord
from robot_client.run import StepPictures
from shared.api import ActionChoice, ActResponse, Effector
from shared.heightmap import Heightmap, world_to_pixel
from shared.pictures import ALT_ALPHA, PICK, PLACE, SCALE, Mark, draw_step

PIXEL = 0.005
ORIGIN = (-0.2475, 0.2475)
"""A 100 x 100 heightmap of the 0.5 m workspace, like the sim calibration's."""


def heightmap() -> Heightmap:
    data = np.zeros((100, 100), np.float32)
    data[20:30, 60:70] = 0.04  # a block, so the picture is not flat
    return Heightmap(data, PIXEL, ORIGIN)


def picture_pixel(x: float, y: float) -> tuple[int, int]:
    """(column, row) in the picture of workspace (x, y): the pixel world_to_pixel gives,
    upscaled SCALE times."""
    row, col = world_to_pixel(np.array([x, y]), ORIGIN, PIXEL)
    return int((col + 0.5) * SCALE), int((row + 0.5) * SCALE)


@pytest.mark.parametrize(
    ("effector", "x", "y", "theta", "want"),
    [
        ("pick", 0.1125, 0.1375, 0.3, PICK),  # upper right: rows run along -y
        ("place", -0.1525, -0.0625, 2.0, PLACE),  # lower left
    ],
)
def test_the_chosen_pose_has_its_marker_colour_where_world_to_pixel_puts_it(
    effector: str, x: float, y: float, theta: float, want: tuple[int, int, int]
) -> None:
    hm = heightmap()
    img = draw_step(hm, "step 1", Mark(effector, x, y, theta), [Mark("pick", 0.0, 0.0, 0.0)])
    assert img.size[0] > 100 * SCALE and img.size[1] > 100 * SCALE  # height scale, caption
    u, v = picture_pixel(x, y)
    assert img.getpixel((u, v)) == want
    # Mirrored in y the pose would land elsewhere: the frame is not flipped.
    mu, mv = picture_pixel(x, -y)
    assert img.getpixel((mu, mv)) != want
    # The jaw line runs along theta: 30 mm out along it is still marker-coloured.
    ju, jv = picture_pixel(x + 0.03 * math.cos(theta), y + 0.03 * math.sin(theta))
    assert img.getpixel((ju, jv)) == want
    # An alternative is faint: a blend of its colour and the heightmap's, not the colour.
    au, av = picture_pixel(0.0, 0.0)
    faint = np.array(img.getpixel((au, av)))
    assert not np.array_equal(faint, PICK)
    bare = np.array(draw_step(hm, "step 1").getpixel((au, av)))
    blend = bare + (np.array(PICK) - bare) * ALT_ALPHA / 255
    assert np.abs(faint - blend).max() <= 2


def record(episode: int, step: int, choice: ActionChoice, executed: bool = True) -> StepRecord:
    """The log row of ``choice`` executed (or not) as the best answer, timed at 0."""
    pose = choice.model_dump(include={"action", "x", "y", "z", "theta", "q"})
    untimed: dict[str, Any] = dict.fromkeys(("observe_s", "act_s", "execute_s"), 0.0)
    holding = choice.action == "pick"
    return StepRecord(
        episode=episode,
        step=step,
        rank=0,
        **pose,
        policy_version="v",
        executed=executed,
        holding=holding,
        reward=0.0,
        done=False,
        **untimed,
    )


def answer(action: Effector, x: float, y: float) -> ActResponse:
    ranked = [
        ActionChoice(
            action=action,
            x=x + 0.01 * i,
            y=y,
            z=0.02,
            theta=0.5,
            q=0.9 - i,
            index=i,
            state_token="t",
        )
        for i in range(3)
    ]
    return ActResponse(**ranked[0].model_dump(), policy_version="v", top_k=ranked)


def test_step_pictures_write_a_png_per_step_and_a_gif_per_episode(tmp_path: Path) -> None:
    hook = StepPictures(tmp_path, gif=True)
    hm = heightmap()
    steps: dict[int, list[tuple[Effector, float, float]]] = {
        0: [("pick", 0.1, 0.1), ("place", -0.1, 0.0)],
        1: [("pick", 0.05, -0.05)],
    }
    for episode, poses in steps.items():
        for i, (action, x, y) in enumerate(poses):
            a = answer(action, x, y)
            hook(record(episode, i + 1, a.top_k[0]), hm, a)
    gifs = hook.close()
    assert [g.name for g in gifs] == ["episode000.gif", "episode001.gif"]
    for gif, poses in zip(gifs, steps.values(), strict=True):
        with Image.open(gif) as im:
            assert (
                len(list(ImageSequence.Iterator(im))) == len(poses) + 1
            )  # the start, then one per step
    png = tmp_path / "heightmaps" / "episode000_step02.png"
    with Image.open(png) as im:
        assert im.convert("RGB").getpixel(picture_pixel(-0.1, 0.0)) == PLACE
    assert len(list((tmp_path / "heightmaps").glob("*.png"))) == 3


def test_without_gif_no_gif_is_written(tmp_path: Path) -> None:
    hook = StepPictures(tmp_path)
    a = answer("pick", 0.0, 0.0)
    hook(record(0, 1, a.top_k[0], executed=False), heightmap(), a)
    assert hook.close() == [] and not list(tmp_path.glob("*.gif"))
