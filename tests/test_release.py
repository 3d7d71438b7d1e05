"""benchmarks/release.py and the code hash: resume, the refusal to mix code, the report."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from conftest import frozen_sources
from server_harness import make_checkpoint

from shared.code_hash import ROOT, code_hash, hashed_files
from shared.learning.checkpoint import file_sha256, read_checkpoint
from shared.tables import write_csv

sys.path.insert(0, str(ROOT / "benchmarks"))
import release  # noqa: E402


def tree(root: Path) -> Path:
    for rel, text in {
        "shared/a.py": "A = 1\n",
        "workers/recipes/t.deictic.toml": "episodes = 1\n",
        "server/b.py": "B = 2\n",
        "docs/readme.md": "not hashed\n",
        "shared/__pycache__/a.cpython-312.pyc": "cache",
        "shared/shipped_policies/t.json": "{}",
    }.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root


def test_the_code_hash_is_stable_and_follows_every_hashed_source(tmp_path: Path) -> None:
    root = tree(tmp_path)
    first = code_hash(root)
    assert code_hash(root) == first and len(first) == 64
    names = [p.relative_to(root).as_posix() for p in hashed_files(root)]
    assert names == ["server/b.py", "shared/a.py", "workers/recipes/t.deictic.toml"]
    (root / "docs/readme.md").write_text("edited\n")
    (root / "shared/shipped_policies/t.json").write_text('{"card": 1}')
    assert code_hash(root) == first  # docs and shipped policies are not code
    (root / "shared/a.py").write_text("A = 2\n")
    assert code_hash(root) != first
    (root / "shared/a.py").write_text("A = 1\n")
    assert code_hash(root) == first
    (root / "workers/recipes/t.deictic.toml").write_text("episodes = 2\n")
    assert code_hash(root) != first  # a recipe is code
    (root / "workers/recipes/t.deictic.toml").write_text("episodes = 1\n")
    (root / "server/b.py").rename(root / "server/c.py")
    assert code_hash(root) != first  # so is where a file lives


def test_this_trees_hash_covers_training_simulation_serving_and_recipes() -> None:
    names = {p.relative_to(ROOT).as_posix() for p in hashed_files()}
    for must in (
        "shared/tasks/sim_task.py",
        "workers/train.py",
        "server/scoring.py",
        "robot_client/loop.py",
        "workers/recipes/stack-3.deictic.toml",
    ):
        assert must in names
    assert not any("shipped_policies" in n for n in names)


def finished_run(out: Path, task: str, seed: int, code: str) -> Path:
    d = out / "runs" / task / f"seed{seed}"
    d.mkdir(parents=True)
    (d / "settings.json").write_text(json.dumps({"code_hash": code}))
    (d / "train.json").write_text(json.dumps({"episodes_done": 4, "env_steps": 9, "wall_s": 1}))
    (d / "best.json").write_text(json.dumps({"stage": 1, "validation_success": 0.5}))
    make_checkpoint(d / "best.safetensors")
    return d


def no_subprocess(*args: Any, **kwargs: Any) -> Any:
    raise AssertionError(f"nothing should run: {args}")


def test_resume_reuses_finished_parts_and_runs_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    code = code_hash()
    monkeypatch.setattr(release, "code_hash", lambda: code)  # others may edit the tree
    finished_run(tmp_path, "stack-3", 0, code)
    manifest = release.Manifest.open(tmp_path, code, "abc")
    monkeypatch.setattr(subprocess, "run", no_subprocess)
    monkeypatch.setattr(subprocess, "Popen", no_subprocess)
    run = release.train("stack-3", 0, tmp_path, manifest, smoke=False)
    assert run["code_hash"] == code and len(run["checkpoint_sha256"]) == 64
    kept = {
        "task": "stack-3",
        "seed": 0,
        "condition": "off_lattice",
        "episodes": 200,
        "code_hash": code,
        "checkpoint_sha256": run["checkpoint_sha256"],
    }
    manifest.update("results", "stack-3/seed0/off_lattice", kept)
    assert release.evaluate(run, "off_lattice", 200, manifest) == kept
    back = json.loads((tmp_path / "manifest.json").read_text())
    assert back["runs"]["stack-3/seed0"]["checkpoint_sha256"] == run["checkpoint_sha256"]
    again = release.Manifest.open(tmp_path, code, "abc")
    assert len(again.doc["parts"]) == 2  # a second part of the same release


def test_mixed_code_hashes_are_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    code = code_hash()
    monkeypatch.setattr(release, "code_hash", lambda: code)
    monkeypatch.setattr(subprocess, "run", no_subprocess)
    release.Manifest.open(tmp_path / "a", "1" * 64, "old").save()
    with pytest.raises(release.MixedCodeError, match="mix code hashes"):
        release.Manifest.open(tmp_path / "a", code, "new")
    # A run trained by other code is not reused, and not resumed.
    finished_run(tmp_path / "b", "stack-3", 1, "2" * 64)
    manifest = release.Manifest.open(tmp_path / "b", code, "new")
    with pytest.raises(release.MixedCodeError, match="refusing to reuse"):
        release.train("stack-3", 1, tmp_path / "b", manifest, smoke=False)
    # A kept result of other code is refused, not re-measured beside it.
    run = {"task": "stack-3", "seed": 1, "checkpoint_sha256": "x", "dir": str(tmp_path)}
    manifest.update("results", "stack-3/seed1/on_lattice", {"code_hash": "3" * 64})
    with pytest.raises(release.MixedCodeError):
        release.evaluate(run, "on_lattice", 200, manifest)


def test_the_command_refuses_another_codes_folder_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "rel"
    release.Manifest.open(out, "4" * 64, "old").save()
    assert release.main(["--out", str(out), "--tasks", "stack-3", "--seeds", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mix code hashes" in err[0]
    assert release.main(["--episodes", "50", "--out", str(out)]) == 2  # under 200: smoke only


def fake_result(d: Path, task: str, seed: int, condition: str, wins: int, n: int) -> dict[str, Any]:
    d.mkdir(parents=True, exist_ok=True)
    eps = [
        {"episode": i, "seed": i, "steps": 2, "success": i < wins, "reward": 1} for i in range(n)
    ]
    steps = [
        {"episode": i, "action": a, "executed": True, "reward": float(a == "place" and i < wins)}
        for i in range(n)
        for a in ("pick", "place")
    ]
    write_csv(d / "episodes.csv", eps)
    write_csv(d / "steps.csv", steps)
    return {
        "task": task,
        "seed": seed,
        "condition": condition,
        "episodes": n,
        "episodes_csv": str(d / "episodes.csv"),
        "steps_csv": str(d / "steps.csv"),
    }


def test_the_report_is_made_from_the_manifest(tmp_path: Path) -> None:
    results = {}
    for task in ("stack-3", "stack-rect"):
        for seed, (off, on) in enumerate(((18, 20), (20, 20), (15, 20))):
            for condition, wins in (("off_lattice", off), ("on_lattice", on)):
                d = tmp_path / task / str(seed) / condition
                results[f"{task}/seed{seed}/{condition}"] = fake_result(
                    d, task, seed, condition, wins, 20
                )
    doc = {"code_hash": "c" * 64, "commit": "abc", "results": results, "wall_s": 3}
    headline = release.report(tmp_path, doc, draws=500)
    for name in ("results.csv", "results.md", "release.png"):
        assert (tmp_path / name).is_file()
    off = headline["stack-3/off_lattice/success"]
    assert isinstance(off, dict)
    assert off["mean"] == pytest.approx((0.9 + 1.0 + 0.75) / 3, abs=1e-4)
    assert off["worst"] == 0.75 and off["ci95"][0] < 0.75 < off["ci95"][1]
    assert headline["stack-3/on_lattice/success"]["mean"] == 1.0
    assert {k.split("/")[2] for k in headline if k.startswith("stack-rect/off")} == {
        "success",
        "per_pick",
        "every_stack",
    }
    rows = release.table(doc, draws=200)
    s3 = next(r for r in rows if (r["task"], r["condition"]) == ("stack-3", "off_lattice"))
    assert s3["off_minus_on"] == pytest.approx(float(str(s3["mean"])) - 1.0, abs=1e-4)
    assert s3["worst_seed"] == 2 and "2:0.750" in str(s3["seeds"])


@pytest.mark.slow
def test_a_smoke_release_runs_end_to_end_and_resumes(tmp_path: Path) -> None:
    """Train block-align stage 1 for a few episodes, serve it, run the twin on the final
    split off and on the lattice; a second call reuses every part."""
    src, env = frozen_sources(tmp_path)
    out = tmp_path / "release"
    script = src / "benchmarks" / "release.py"
    cmd = [sys.executable, str(script), "--smoke", "--out", str(out), "--draws", "200"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env, check=False)
    assert p.returncode == 0, p.stderr[-3000:]
    headline = json.loads(p.stdout.strip().splitlines()[-1])
    code = code_hash(src)
    assert headline["code_hash"] == code
    assert set(headline) >= {
        "block-align/off_lattice/success",
        "block-align/on_lattice/success",
    }
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["code_hash"] == code and manifest["smoke"] is True
    run = manifest["runs"]["block-align/seed0"]
    assert len(run["checkpoint_sha256"]) == 64
    settings = json.loads((out / "runs/block-align/seed0/settings.json").read_text())
    assert settings["code_hash"] == code
    for condition in ("off_lattice", "on_lattice"):
        res = manifest["results"][f"block-align/seed0/{condition}"]
        assert res["code_hash"] == code and "--split final" in res["robot_command"]
        assert Path(res["episodes_csv"]).is_file()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, check=False)
    assert p.returncode == 0, p.stderr[-3000:]
    again = json.loads((out / "manifest.json").read_text())
    assert len(again["parts"]) == 2
    assert again["results"] == manifest["results"]  # nothing re-measured
    assert (out / "results.md").is_file() and (out / "release.png").is_file()


def test_a_shipped_release_card_binds_and_a_disagreeing_manifest_is_caught(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from test_shipped_policies import card_problems

    import shared.shipped_policies

    code = "d" * 64
    policies = tmp_path / "policies"
    policies.mkdir()
    monkeypatch.setattr(shared.shipped_policies, "POLICY_DIR", policies)
    runs, results = {}, {}
    for seed, stage in ((0, 1), (1, 2)):  # seed 1 reached the further stage: it ships
        d = tmp_path / "runs" / f"seed{seed}"
        d.mkdir(parents=True)
        ckpt = make_checkpoint(d / "best.safetensors")
        runs[f"block-align/seed{seed}"] = {
            "task": "block-align",
            "seed": seed,
            "train_command": "deictic train ...",
            "checkpoint": str(ckpt),
            "checkpoint_sha256": file_sha256(ckpt),
            "chosen_on": {"stage": stage, "validation_success": 0.9},
        }
        for condition, wins in (("off_lattice", 17), ("on_lattice", 20)):
            r = fake_result(d / condition, "block-align", seed, condition, wins, 20)
            r.update(
                code_hash=code,
                checkpoint_sha256=runs[f"block-align/seed{seed}"]["checkpoint_sha256"],
                protocol=f"final, {condition}",
                robot_command="deictic robot ...",
            )
            results[f"block-align/seed{seed}/{condition}"] = r
    doc = {"code_hash": code, "commit": "abc", "runs": runs, "results": results}
    (tmp_path / release.PUBLISHED).mkdir(parents=True)
    manifest = tmp_path / release.PUBLISHED / "manifest.json"
    manifest.write_text(json.dumps(doc))
    shipped = Path(release.ship("block-align", doc))
    assert shipped == policies / "block-align.safetensors"
    assert card_problems(shipped, root=tmp_path) == []
    card = read_checkpoint(shipped)[1].card
    assert card is not None and card["seed"] == 1 and card["release"]["success"] == 0.85
    results["block-align/seed1/off_lattice"]["code_hash"] = "e" * 64  # re-measured elsewhere
    manifest.write_text(json.dumps(doc))
    assert any("code hash differs" in p for p in card_problems(shipped, root=tmp_path))


def test_between_parts_only_an_unfinished_trainings_resume_state_is_kept(tmp_path: Path) -> None:
    out = tmp_path / "release"
    files = {
        "manifest.json": "{}",
        "runs/t/seed0/train.json": "{}",  # finished: its replay goes
        "runs/t/seed0/state.safetensors": "x",
        "runs/t/seed0/state_replay.npz": "x",
        "runs/t/seed0/best.safetensors": "x",
        "runs/t/seed0/checkpoint.safetensors": "x",  # the last, not the chosen one
        "runs/t/seed0/metrics.csv": "a\n",
        "runs/t/seed0/calibration.toml": "x",  # the twin's, named by a result's command
        "runs/t/seed0/final_off_lattice/episodes.csv": "a\n",
        "runs/t/seed0/final_off_lattice/heightmaps/episode000_step00.png": "x",
        "runs/t/seed1/state.safetensors": "x",  # unfinished: its state stays
        "runs/t/seed1/state_replay.npz": "x",
        "runs/t/seed1/best.safetensors.tmp": "x",
    }
    for rel, text in files.items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_text(text)
    kept = {p.relative_to(out).as_posix() for p in release.kept_paths(out)}
    assert kept == {
        "manifest.json",
        "runs/t/seed0/train.json",
        "runs/t/seed0/best.safetensors",
        "runs/t/seed0/metrics.csv",
        "runs/t/seed0/calibration.toml",
        "runs/t/seed0/final_off_lattice/episodes.csv",
        "runs/t/seed1/state.safetensors",
        "runs/t/seed1/state_replay.npz",
    }


def test_the_twin_reads_the_heightmap_at_the_checkpoints_pixel_size(tmp_path: Path) -> None:
    import tomllib

    at_5mm = make_checkpoint(tmp_path / "a.safetensors")
    assert (
        release.twin_calibration({"checkpoint": at_5mm, "dir": tmp_path}) == release.SIM_CALIBRATION
    )
    fine = make_checkpoint(tmp_path / "b.safetensors", side=200, pixel_size=0.0025)
    made = release.twin_calibration({"checkpoint": fine, "dir": tmp_path})
    assert made == tmp_path / release.RUN_CALIBRATION
    cal, sim = (tomllib.loads(p.read_text()) for p in (made, release.SIM_CALIBRATION))
    assert cal["workspace"]["pixel_size"] == 0.0025
    assert {**cal["workspace"], "pixel_size": 0.005} == sim["workspace"]
    assert {k: v for k, v in cal.items() if k != "workspace"} == {
        k: v for k, v in sim.items() if k != "workspace"
    }
    from robot_client.calibration import load_calibration

    assert load_calibration(made).workspace.pixel_size == 0.0025
    _, robot = release.robot_commands(
        "peg-in-hole", 0, {"checkpoint": fine, "dir": tmp_path}, (), 200, 1, tmp_path
    )
    assert robot[robot.index("--calibration") + 1] == str(made)
