"""benchmarks/robustness.py: the axes on the release harness, the report from the
manifest, and the typical failure of each axis."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from conftest import frozen_sources
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import robustness  # noqa: E402

from shared.code_hash import code_hash  # noqa: E402
from shared.tables import write_csv  # noqa: E402


def step(ep: int, n: int, action: str, **kw: Any) -> dict[str, Any]:
    row = {"episode": ep, "step": n, "rank": 0, "action": action, "executed": True}
    row.update({"holding": action == "pick", "reward": 0.0, "held": "", **kw})
    return row


def as_text(rows: list[dict[str, Any]]) -> list[dict[str, str]]:
    return [{k: str(v) for k, v in r.items()} for r in rows]


def test_a_failed_episode_is_classed_at_the_step_that_shows_it() -> None:
    held = [step(0, 1, "pick", held="distractor"), step(0, 2, "place")]
    assert robustness.failure_class(as_text(held), 10) == ("held a distractor", 1)
    missed = [step(0, 1, "pick"), step(0, 2, "place"), step(0, 3, "pick", holding=False)]
    assert robustness.failure_class(as_text(missed), 10) == ("grasp closed on nothing", 3)
    stuck = [step(0, 1, "pick", executed=False, rank=-1)]
    assert robustness.failure_class(as_text(stuck), 10)[0] == "no executable answer"
    wrong = [step(0, 1, "pick"), step(0, 2, "place")]
    assert robustness.failure_class(as_text(wrong), 10) == ("placed wrong, scene unsolvable", 2)
    assert robustness.failure_class(as_text(wrong), 2)[0] == "out of steps after a wrong place"


def fake(d: Path, task: str, seed: int, condition: str, wins: int, n: int) -> dict[str, Any]:
    """A result whose failures hold a distractor at step 1, with their step pictures."""
    (d / "heightmaps").mkdir(parents=True, exist_ok=True)
    eps = [
        {"episode": i, "seed": i, "steps": 2, "success": i < wins, "reward": 1} for i in range(n)
    ]
    steps = []
    for i in range(n):
        steps.append(step(i, 1, "pick", held="distractor" if i >= wins else "object"))
        steps.append(step(i, 2, "place", reward=float(i < wins)))
        for s in (1, 2):
            Image.new("RGB", (40, 40), "grey").save(
                d / "heightmaps" / f"episode{i:03d}_step0{s}.png"
            )
    write_csv(d / "episodes.csv", eps)
    write_csv(d / "steps.csv", steps)
    return {
        "task": task, "seed": seed, "condition": condition, "episodes": n,
        "episodes_csv": str(d / "episodes.csv"), "steps_csv": str(d / "steps.csv"),
    }  # fmt: skip


def test_the_report_gives_each_axis_its_drop_margin_and_typical_failure(tmp_path: Path) -> None:
    results = {}
    for seed in (0, 1):
        for condition, wins in (
            ("off_lattice", 20),
            ("axis:distractors", 19),
            ("axis:combined", 16),
        ):
            d = tmp_path / "stack-3" / str(seed) / condition
            results[f"stack-3/seed{seed}/{condition}"] = fake(
                d, "stack-3", seed, condition, wins, 20
            )
    doc = {"code_hash": "c" * 64, "commit": "abc", "results": results}
    head = robustness.report(tmp_path, doc, draws=300)
    for name in ("robustness.csv", "robustness.md", "robustness.png"):
        assert (tmp_path / name).is_file()
    assert head["stack-3/distractors"] == {"mean": 0.95, "drop_points": 5.0, "within": True}
    assert head["stack-3/combined"] == {"mean": 0.8, "drop_points": 20.0, "within": False}
    assert head["all_within"] is False
    picture = tmp_path / "failures" / "distractors.png"
    assert picture.is_file() and "held a distractor" in str(head["failures"])
    assert Image.open(picture).height > 40  # the caption above the step's picture


def test_every_axis_is_a_flag_set_of_deictic_robot() -> None:
    from cli.main import build_parser

    parser = build_parser()
    base = ["robot", "--server", "http://x", "--backend", "sim", "--task", "stack-3"]
    for name, flags in robustness.AXES.items():
        a = parser.parse_args([*base, *flags])
        assert a.off_lattice is True, name
    assert robustness.MARGIN["combined"] == 10.0


@pytest.mark.slow
def test_a_smoke_robustness_run_adds_its_axes_to_the_release_manifest(tmp_path: Path) -> None:
    src, env = frozen_sources(tmp_path)
    out = tmp_path / "release"
    script = src / "benchmarks" / "robustness.py"
    cmd = [sys.executable, str(script), "--smoke", "--out", str(out), "--draws", "200"]
    cmd += ["--axes", "distractors", "combined"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env, check=False)
    assert p.returncode == 0, p.stderr[-3000:]
    head = json.loads(p.stdout.strip().splitlines()[-1])
    assert head["code_hash"] == code_hash(src)
    manifest = json.loads((out / "manifest.json").read_text())
    for condition in ("off_lattice", "axis:distractors", "axis:combined"):
        res = manifest["results"][f"block-align/seed0/{condition}"]
        assert "--split final" in res["robot_command"] and "--off-lattice" in res["robot_command"]
    assert (
        "--distractors 2" in manifest["results"]["block-align/seed0/axis:combined"]["robot_command"]
    )
    assert (out / "robustness.md").is_file()
