"""A finer heightmap for a simulated task (``pixel_size``) with the strided first
convolution that keeps its dense pass cheap (``stem_stride``), end to end: the task,
training, the checkpoint's declared grid and evaluation."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from shared.learning.checkpoint import load_model
from shared.tasks import make_task, task_layout
from workers.config import TrainConfig
from workers.train import train

DEICTIC = str(Path(sys.executable).parent / "deictic")


def test_a_task_renders_at_its_pixel_size_and_the_oracle_still_solves_it() -> None:
    layout = task_layout("peg-in-hole", pixel_size=0.0025, crop_size=48)
    assert layout.heightmap.shape == (200, 200) and layout.heightmap.pixel_size == 0.0025
    task = make_task("peg-in-hole", pixel_size=0.0025, crop_size=48, off_lattice=True)
    try:
        solved = 0
        for seed in range(3):
            obs = task.reset(seed=900 + seed)
            assert obs.heightmap.data.shape == (200, 200)
            for _ in range(4):
                res = task.step(task.oracle())
                if res.terminated or res.truncated:
                    break
            solved += bool(res.info.get("success"))
        assert solved == 3
    finally:
        task.close()


def test_training_scales_the_patch_and_the_checkpoint_declares_the_grid(tmp_path: Path) -> None:
    cfg = TrainConfig(
        task="peg-in-hole",
        episodes=2,
        out=tmp_path,
        device="cpu",
        progress=False,
        dense=True,
        pixel_size=0.0025,
        stem_stride=2,
        eval_every=0,
        eval_episodes=1,
    )
    train(cfg)
    path = tmp_path / "checkpoint.safetensors"
    _, meta = load_model(path)
    assert meta.spec.heightmap.shape == (200, 200)
    # 24 px at 5 mm is 48 at 2.5 mm; the strided trunk sees 50 whole (50 -> 24 -> 8 -> 6 -> 2).
    assert meta.spec.crop_size == 50 and meta.task_options["crop_size"] == 50
    assert meta.task_options["pixel_size"] == 0.0025
    assert meta.spec.network.stem_stride == 2
    # Evaluation opens the task the checkpoint declares: the same 2.5 mm grid.
    out = subprocess.run(
        [DEICTIC, "eval", "--checkpoint", str(path), "--episodes", "1", "--off-lattice"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads(out.stdout.strip().splitlines()[-1])["episodes"] == 1
