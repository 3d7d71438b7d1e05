"""Episode GIFs: what the scene looks like beside what the agent sees (its heightmap)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
from matplotlib import colormaps  # noqa: E402
from numpy.typing import NDArray  # noqa: E402
from PIL import Image, ImageDraw  # noqa: E402

from shared.abstraction import HistoryTracker  # noqa: E402
from shared.heightmap import Heightmap  # noqa: E402
from shared.tasks.base import Task  # noqa: E402
from workers.evaluate import PolicyFn, episode, is_success  # noqa: E402

SIDE = 320
"""Pixel height of each panel."""


@dataclass(frozen=True)
class RenderResult:
    """What an episode GIF shows."""

    path: Path
    frames: int
    success: bool
    steps: int


def heightmap_image(hm: Heightmap, vmax: float, side: int = SIDE) -> NDArray[np.uint8]:
    """The heightmap as a colour image (viridis, 0 to ``vmax`` metres), ``side`` tall."""
    rgb = colormaps["viridis"](np.clip(hm.data / max(vmax, 1e-6), 0.0, 1.0))[..., :3]
    img = Image.fromarray((rgb * 255).astype(np.uint8)).resize(
        (side, side), Image.Resampling.NEAREST
    )
    return np.asarray(img)


def _scene_image(task: Task) -> NDArray[np.uint8] | None:
    scene = getattr(task, "scene", None)
    if scene is None:
        return None
    from shared.sim.camera import render_rgb

    return render_rgb(scene.client, SIDE, SIDE)


def _frame(task: Task, hm: Heightmap, vmax: float, caption: str) -> Image.Image:
    panels = [p for p in (_scene_image(task), heightmap_image(hm, vmax)) if p is not None]
    img = Image.fromarray(np.concatenate(panels, axis=1))
    ImageDraw.Draw(img).text((6, 6), caption, fill=(255, 255, 255))
    return img


def render_episode(
    task: Task,
    policy: PolicyFn,
    tracker: HistoryTracker,
    seed: int,
    out: Path,
    ms_per_frame: int = 700,
) -> RenderResult:
    """Run one episode and write it as a GIF: scene (if simulated) | heightmap per step."""
    obs = task.reset(seed=seed)
    vmax = max(float(obs.heightmap.data.max()), 0.01)
    frames = [_frame(task, obs.heightmap, vmax, f"{task.name} seed {seed}: start")]
    solved, steps = False, 0
    for action, res in episode(policy, task, tracker, obs):
        steps += 1
        solved = solved or is_success(res)
        caption = (
            f"step {steps}: {action.effector} x={action.x:+.3f} y={action.y:+.3f} "
            f"th={np.degrees(action.theta):.0f}deg r={res.reward:g}"
        )
        frames.append(_frame(task, res.observation.heightmap, vmax, caption))
    out.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=ms_per_frame, loop=0)
    return RenderResult(out, len(frames), solved, steps)
