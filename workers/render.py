"""Episode GIFs: what the scene looks like beside what the agent sees (its heightmap).

Each step's frame is the scene and the heightmap the step acted on, drawn by
``shared.pictures`` with the chosen pose on it (the robot client's pictures);
a last frame shows the end of the episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from shared.abstraction import HistoryTracker
from shared.episode import Policy, Step, run_episode
from shared.heightmap import Heightmap
from shared.pictures import SCALE, Mark, draw_step, step_caption, write_gif
from shared.tasks.base import Observation, Task


@dataclass(frozen=True)
class RenderResult:
    """What an episode GIF shows."""

    path: Path
    frames: int
    success: bool
    steps: int


def _scene_image(task: Task, side: int) -> NDArray[np.uint8] | None:
    scene = getattr(task, "scene", None)
    if scene is None:
        return None
    from shared.sim.camera import render_rgb

    return render_rgb(scene.client, side, side)


def _frame(scene: NDArray[np.uint8] | None, picture: Image.Image) -> Image.Image:
    if scene is None:
        return picture
    img = Image.new("RGB", (scene.shape[1] + picture.width, max(scene.shape[0], picture.height)))
    img.paste(Image.fromarray(scene), (0, 0))
    img.paste(picture, (scene.shape[1], 0))
    return img


class _Frames:
    """An observer drawing one frame per step, scene (if simulated) | picture, and the end."""

    def __init__(self, task: Task, seed: int) -> None:
        self.task, self.seed = task, seed
        self.frames: list[Image.Image] = []
        self.vmax = 0.01
        self._scene: NDArray[np.uint8] | None = None

    def _look(self, hm: Heightmap) -> None:
        # The scene before the next step: that step's frame shows what it acted on.
        self._scene = _scene_image(self.task, hm.shape[0] * SCALE)

    def first(self, observation: Observation) -> None:
        self.vmax = max(float(observation.heightmap.data.max()), 0.01)
        self._look(observation.heightmap)

    def step(self, step: Step) -> None:
        d, res = step.decision, step.result
        a = d.action
        noop = res.info.get("noop")
        caption = step_caption(
            f"{self.task.name} seed {self.seed} step {step.index + 1}",
            a.effector,
            d.q,
            res.reward,
            None if noop is None else not noop,
        )
        hm = step.observation.heightmap
        picture = draw_step(hm, caption, Mark(a.effector, a.x, a.y, a.theta), vmax=self.vmax)
        self.frames.append(_frame(self._scene, picture))
        self._look(res.observation.heightmap)
        if step.done:
            verdict = "solved" if res.info.get("success") else "not solved"
            end = f"{self.task.name} seed {self.seed}: end, {verdict} in {step.index + 1} steps"
            last = draw_step(res.observation.heightmap, end, vmax=self.vmax)
            self.frames.append(_frame(self._scene, last))


def render_episode(
    task: Task,
    policy: Policy,
    tracker: HistoryTracker,
    seed: int,
    out: Path,
    ms_per_frame: int = 700,
) -> RenderResult:
    """Run one episode and write it as a GIF: scene (if simulated) | picture per step, then
    the end."""
    frames = _Frames(task, seed)
    summary = run_episode(task, policy, tracker, (frames,), seed=seed)
    write_gif(frames.frames, out, ms_per_frame)
    return RenderResult(out, len(frames.frames), summary.success, summary.steps)
