"""Any registered task as a ``gymnasium.Env``.

Observation: ``heightmap`` (H, W) float32 metres, ``hand`` (1,) float32 gripper
state, and for k = 2 ``held``, the patch of the held object. Action:
``effector`` (0 pick, 1 place) and ``pose`` (x, y, theta). The lattice helpers
map a policy's action index to this action and back.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from shared.abstraction import AbstractState, HistoryTracker
from shared.lattice import EFFECTORS, Action, action_to_index, index_to_action
from shared.tasks import make_task
from shared.tasks.base import Observation


class DeicticEnv(gymnasium.Env):
    """A gymnasium view of one task (see module docstring)."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, task: str, k: int = 1, **options: Any) -> None:
        self.task = make_task(task, **options)
        self.tracker = HistoryTracker(k, self.task.crop_size)
        obs = self.task.reset(seed=0)
        h, w = obs.heightmap.shape
        s = self.task.crop_size
        fields: dict[str, spaces.Space[Any]] = {
            "heightmap": spaces.Box(0.0, np.inf, (h, w), np.float32),
            "hand": spaces.Box(0.0, 1.0, (1,), np.float32),
        }
        if k == 2:
            fields["held"] = spaces.Box(0.0, np.inf, (s, s), np.float32)
        self.observation_space = spaces.Dict(fields)
        half_x = w * obs.heightmap.pixel_size / 2
        half_y = h * obs.heightmap.pixel_size / 2
        self.action_space = spaces.Dict(
            {
                "effector": spaces.Discrete(len(EFFECTORS)),
                "pose": spaces.Box(
                    np.array([-half_x, -half_y, 0.0], np.float32),
                    np.array([half_x, half_y, math.pi], np.float32),
                    dtype=np.float32,
                ),
            }
        )
        self._last: Observation = obs
        self._state: AbstractState = self.tracker.reset(obs.hand)

    def _pack(self, obs: Observation, state: AbstractState) -> dict[str, np.ndarray]:
        out = {
            "heightmap": obs.heightmap.data,
            "hand": np.array([state.hand], np.float32),
        }
        if state.held is not None:
            out["held"] = state.held
        return out

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31))
        obs = self.task.reset(seed=seed)
        self._last, self._state = obs, self.tracker.reset(obs.hand)
        return self._pack(obs, self._state), {"scene_hash": getattr(self.task, "scene_hash", "")}

    def step(
        self, action: dict[str, Any]
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        x, y, theta = (float(v) for v in np.asarray(action["pose"], dtype=np.float64))
        act = Action(EFFECTORS[int(action["effector"])], x, y, theta)
        res = self.task.step(act)
        self._state = self.tracker.step(self._last.heightmap, act, res.observation.hand)
        self._last = res.observation
        return (
            self._pack(res.observation, self._state),
            res.reward,
            res.terminated,
            res.truncated,
            res.info,
        )

    def action_from_index(self, index: int) -> dict[str, Any]:
        """The gymnasium action of lattice action ``index``."""
        a = index_to_action(self.task.lattice, index)
        pose = np.array([a.x, a.y, a.theta % math.pi], np.float32)
        return {"effector": EFFECTORS.index(a.effector), "pose": pose}

    def index_from_action(self, action: dict[str, Any]) -> int:
        """The lattice index of a gymnasium action that lies on the lattice."""
        x, y, theta = (float(v) for v in np.asarray(action["pose"], dtype=np.float64))
        act = Action(EFFECTORS[int(action["effector"])], x, y, theta)
        return action_to_index(self.task.lattice, act, tol=1e-5)

    def close(self) -> None:
        self.task.close()
