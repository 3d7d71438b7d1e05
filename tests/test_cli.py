"""The ``deictic`` console script, run as a real process."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

DEICTIC = str(Path(sys.executable).parent / "deictic")


def run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([DEICTIC, *args], capture_output=True, text=True, timeout=timeout)


def test_tasks_lists_grid_disk() -> None:
    p = run("tasks")
    assert p.returncode == 0
    names = [line.split()[0] for line in p.stdout.splitlines()]
    assert names[:3] == ["grid-disk-3", "grid-disk-4", "grid-disk-5"]
    assert "block-align" in names


@pytest.mark.slow
def test_train_then_eval_round_trip(tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = run(
        *("train", "--task", "grid-disk-3", "--algo", "deictic", "--episodes", "150"),
        *("--seed", "0", "--out", str(out), "--eval-every", "50"),
    )
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["checkpoint"] == str(out / "checkpoint.safetensors")
    assert "success" in p.stderr  # the progress bar shows the running success rate
    for name in (
        "metrics.csv",
        "eval.csv",
        "eval_episodes.csv",
        "checkpoint.safetensors",
        "best.safetensors",
        "settings.json",
        "curve.png",
    ):
        assert (out / name).is_file()
    assert summary["best"] == str(out / "best.safetensors")
    settings = json.loads((out / "settings.json").read_text())["recipe"]["settings"]
    assert settings["episodes"] == {"value": 150, "source": "command line"}
    assert settings["dqn.lr"]["source"].startswith("paper")
    p = run("eval", "--checkpoint", str(out / "checkpoint.safetensors"), "--episodes", "20")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert set(res) == {
        "success_rate",
        "mean_steps",
        "episodes",
        "ci_low",
        "ci_high",
        "stream",
        "seed",
    }
    assert res["episodes"] == 20 and res["stream"] == "test"
    assert res["ci_low"] <= res["success_rate"] <= res["ci_high"]
    # Deictic Q' transfers to a bigger grid; the flat baseline cannot.
    p = run(
        "eval",
        "--checkpoint",
        str(out / "checkpoint.safetensors"),
        "--task",
        "grid-disk-5",
        "--episodes",
        "5",
    )
    assert p.returncode == 0, p.stderr


def test_oracle_eval() -> None:
    p = run("eval", "--policy", "oracle", "--task", "grid-disk-5", "--episodes", "30")
    assert p.returncode == 0
    res = json.loads(p.stdout)
    assert (res["success_rate"], res["mean_steps"], res["episodes"]) == (1.0, 2.0, 30)
    assert 0.88 < res["ci_low"] < 1.0 == res["ci_high"]  # Wilson 95% for 30 of 30


@pytest.fixture(scope="module")
def flat_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("flat")
    p = run(
        "train",
        "--task",
        "grid-disk-3",
        "--algo",
        "dqn",
        "--episodes",
        "3",
        "--out",
        str(out),
        "--no-progress",
    )
    assert p.returncode == 0, p.stderr
    return out / "checkpoint.safetensors"


def _bad(tmp_path: Path, flat: Path) -> list[list[str]]:
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00not a checkpoint")
    return [
        ["train", "--task", "grid-disk-9"],
        ["train", "--task", "grid-disk-3", "--episodes", "0"],
        ["train", "--task", "grid-disk-3", "--episodes", "ten"],
        ["train", "--task", "grid-disk-3", "--seed", "-1"],
        ["train", "--task", "grid-disk-3", "--eps-start", "1.5"],
        [
            "train",
            "--task",
            "grid-disk-3",
            "--curriculum",
            "--episodes",
            "1",
            "--out",
            str(tmp_path / "c"),
        ],
        ["train", "--task", "grid-disk-3", "--min-patch-height", "nan"],
        [
            "train",
            "--task",
            "grid-disk-3",
            "--algo",
            "dqn",
            "--min-patch-height",
            "0.01",
            "--episodes",
            "1",
            "--out",
            str(tmp_path / "z"),
        ],
        [
            "train",
            "--task",
            "grid-disk-3",
            "--algo",
            "dqn",
            "--k",
            "2",
            "--episodes",
            "1",
            "--out",
            str(tmp_path / "x"),
        ],
        [
            "train",
            "--task",
            "grid-disk-3",
            "--device",
            "cuda:7",
            "--episodes",
            "1",
            "--out",
            str(tmp_path / "y"),
        ],
        ["eval", "--checkpoint", str(tmp_path / "missing.safetensors")],
        ["eval", "--checkpoint", str(junk)],
        ["eval", "--checkpoint", str(flat), "--task", "grid-disk-5"],
        ["eval", "--policy", "oracle"],
        ["eval"],
        ["frobnicate"],
        [],
    ]


@pytest.mark.slow
def test_bad_usage_exits_2_with_one_line(tmp_path: Path, flat_checkpoint: Path) -> None:
    for args in _bad(tmp_path, flat_checkpoint):
        p = run(*args)
        assert p.returncode == 2, (args, p.stderr)
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1, (args, p.stderr)
        assert "Traceback" not in p.stderr and "error" in lines[0]


@pytest.mark.slow
def test_render_writes_a_gif(tmp_path: Path) -> None:
    from PIL import Image

    out = tmp_path / "ep.gif"
    p = run("render", "--task", "block-align", "--stage", "1", "--seed", "2", "--out", str(out))
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert res["success"] and res["frames"] == res["steps"] + 1
    with Image.open(out) as im:
        # scene | heightmap picture (400 px, height scale, caption band)
        assert im.n_frames == res["frames"] and im.size == (864, 436)
    p = run("render", "--task", "grid-disk-3", "--out", str(tmp_path / "x.png"))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_sim_oracle_eval_with_split_and_stage() -> None:
    p = run(
        "eval",
        "--policy",
        "oracle",
        "--task",
        "block-align",
        "--stage",
        "3",
        "--split",
        "pose-test",
        "--episodes",
        "5",
        "--seed",
        "1",
    )
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout.strip().splitlines()[-1])["success_rate"] >= 0.8
    p = run("eval", "--policy", "oracle", "--task", "block-align", "--stage", "9")
    assert p.returncode == 2 and "stages 1-8" in p.stderr
    p = run("eval", "--policy", "oracle", "--task", "grid-disk-3", "--split", "test")
    assert p.returncode == 2 and "takes no" in p.stderr


@pytest.mark.slow
def test_train_with_every_scaling_tool_and_reload(tmp_path: Path) -> None:
    out = tmp_path / "tools"
    p = run(
        *("train", "--task", "grid-disk-4", "--episodes", "8", "--out", str(out), "--no-progress"),
        *("--eval-episodes", "3", "--eps-start", "0.5", "--prioritized", "--double"),
        *("--value-target", "--eta", "0.3", "--min-patch-height", "0.01", "--k", "2"),
    )
    assert p.returncode == 0, p.stderr
    p = run("eval", "--checkpoint", str(out / "checkpoint.safetensors"), "--episodes", "3")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["episodes"] == 3


@pytest.mark.slow
def test_sigterm_stops_training_and_keeps_the_checkpoint(tmp_path: Path) -> None:
    import signal
    import time

    from shared.learning.checkpoint import read_checkpoint

    out = tmp_path / "run"
    proc = subprocess.Popen(
        [DEICTIC, "train", "--task", "grid-disk-3", "--episodes", "1000000", "--out", str(out)]
        + ["--eval-every", "20", "--eval-episodes", "5", "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not (out / "eval.csv").exists() or len((out / "eval.csv").read_text().split()) < 2:
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        stdout, _ = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["interrupted"] is True and 20 <= summary["episodes_done"] < 1_000_000
    _, meta = read_checkpoint(out / "checkpoint.safetensors")
    assert meta.episodes == summary["episodes_done"]
    assert (out / "curve.png").exists()
