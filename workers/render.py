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
from shared.episode import Policy, Step, run_episode  # noqa: E402
from shared.heightmap import Heightmap  # noqa: E402
from shared.tasks.base import Observation, Task  # noqa: E402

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


class _Frames:
    """An observer drawing one frame per step: scene (if simulated) | heightmap."""

    def __init__(self, task: Task, seed: int) -> None:
        self.task, self.seed = task, seed
        self.frames: list[Image.Image] = []
        self.vmax = 0.01

    def first(self, observation: Observation) -> None:
        hm = observation.heightmap
        self.vmax = max(float(hm.data.max()), 0.01)
        caption = f"{self.task.name} seed {self.seed}: start"
        self.frames.append(_frame(self.task, hm, self.vmax, caption))

    def step(self, step: Step) -> None:
        a, res = step.decision.action, step.result
        caption = (
            f"step {step.index + 1}: {a.effector} x={a.x:+.3f} y={a.y:+.3f} "
            f"th={np.degrees(a.theta):.0f}deg r={res.reward:g}"
        )
        self.frames.append(_frame(self.task, res.observation.heightmap, self.vmax, caption))


def render_episode(
    task: Task,
    policy: Policy,
    tracker: HistoryTracker,
    seed: int,
    out: Path,
    ms_per_frame: int = 700,
) -> RenderResult:
    """Run one episode and write it as a GIF: scene (if simulated) | heightmap per step."""
    frames = _Frames(task, seed)
    summary = run_episode(task, policy, tracker, (frames,), seed=seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    first, *rest = frames.frames
    first.save(out, save_all=True, append_images=rest, duration=ms_per_frame, loop=0)
    return RenderResult(out, len(frames.frames), summary.success, summary.steps)
