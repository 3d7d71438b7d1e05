"""The policies that ship in the package: their cards, a brief evaluation, serve and eval."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
import torch
from server_harness import make_checkpoint

from shared.abstraction import HistoryTracker
from shared.heightmap import HeightmapContract
from shared.learning.action_selection import QPolicy
from shared.learning.checkpoint import (
    file_sha256,
    load_model,
    read_checkpoint,
    weights_sha256,
    with_card,
)
from shared.learning.qmodels import retarget
from shared.learning.spec import evaluator
from shared.net import free_port, wait_ready
from shared.shipped_policies import shipped_policy, shipped_tasks
from shared.tasks import TASKS, make_task
from workers.evaluate import rollout

DEICTIC = Path(sys.executable).with_name("deictic")
ROOT = Path(__file__).resolve().parents[1]
CARD_KEYS = {
    "task", "stage", "recipe", "seed", "train_command", "code_version",
    "test_success", "test_ci95", "test_episodes", "test_condition",
    "weights_sha256", "checkpoint_sha256", "code_hash", "release",
}  # fmt: skip
RELEASE_KEYS = {
    "manifest", "key", "code_hash", "checkpoint_sha256", "protocol", "success", "ci95",
    "episodes", "on_lattice_success",
}  # fmt: skip
"""What a card that claims a release figure names (benchmarks/release.py ``ship``)."""


def test_a_card_travels_in_the_checkpoint_and_a_plain_one_has_none(tmp_path: Path) -> None:
    plain = make_checkpoint(tmp_path / "p.safetensors")
    assert read_checkpoint(plain)[1].card is None
    card = {"task": "block-align", "test_success": 0.5}
    meta = with_card(plain, tmp_path / "shipped.safetensors", card)
    back = read_checkpoint(tmp_path / "shipped.safetensors")
    got = meta.card
    assert got is not None and got == back[1].card and card.items() <= got.items()
    # The card names the weights (checkable here) and the file the run chose.
    assert got["weights_sha256"] == weights_sha256(read_checkpoint(plain)[0])
    assert got["checkpoint_sha256"] == file_sha256(plain)
    assert all(torch.equal(v, read_checkpoint(plain)[0][k]) for k, v in back[0].items())


def test_an_unshipped_task_is_a_clear_error() -> None:
    with pytest.raises(LookupError, match="shipped"):
        shipped_policy("no-such-task")


def test_every_simulated_task_ships_a_policy() -> None:
    """A user who serves or evaluates any registered simulated task gets a trained policy."""
    simulated = sorted(name for name, t in TASKS.items() if t.simulated)
    assert [t for t in simulated if t not in shipped_tasks()] == []


@pytest.mark.parametrize(
    "task",
    # stack-rect's 20 episodes take ~17 s; the others a few seconds each.
    [pytest.param(t, marks=pytest.mark.slow) if t == "stack-rect" else t for t in shipped_tasks()],
)
def test_a_shipped_policy_matches_its_card_and_solves_its_task(task: str) -> None:
    """The card says what the metadata says, and 20 held-out episodes mostly succeed."""
    assert task in TASKS and TASKS[task].simulated
    model, meta = load_model(shipped_policy(task))
    card = meta.card
    assert card is not None and set(card) >= CARD_KEYS, card
    assert card["task"] == meta.task == task
    assert card["stage"] == meta.task_options.get("stage")
    assert card["code_version"] == meta.code_version
    assert card["test_episodes"] >= 100 and 0 <= card["test_ci95"][0] <= card["test_success"]
    sim = make_task(task, **{**meta.task_options, "off_lattice": False})
    try:
        hm = sim.reset(seed=0).heightmap
        net = retarget(model, sim.lattice, HeightmapContract.of(hm))
        policy = QPolicy(evaluator(net), torch.device("cpu"))
        res = rollout(policy, sim, HistoryTracker(meta.k, sim.crop_size), 20, 11, "test")
    finally:
        sim.close()
    # Far above chance on 26,912 actions; the card's figure is over >= 200 episodes.
    assert res.success_rate >= 0.7, res


@pytest.mark.skipif(not shipped_tasks(), reason="no policy ships yet")
@pytest.mark.slow
def test_serve_and_eval_take_the_shipped_policy_of_a_task(tmp_path: Path) -> None:
    task = shipped_tasks()[0]
    out = subprocess.run(
        [str(DEICTIC), "eval", "--task", task, "--episodes", "3", "--threads", "1"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(out.stdout.strip().splitlines()[-1])["episodes"] == 3
    port = free_port()
    env = {**os.environ, "DEICTIC_TORCH_THREADS": "1"}
    proc = subprocess.Popen(
        [str(DEICTIC), "serve", "--task", task, "--port", str(port)],
        env=env,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc, 90)
        info = httpx.get(f"{url}/v1/policy").json()
        assert info["task"] == task and info["card"]["task"] == task
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    bad = subprocess.run(
        [str(DEICTIC), "serve", "--task", "no-such-task"], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "no policy ships" in bad.stderr


def card_problems(path: Path, root: Path = ROOT) -> list[str]:
    """Where a shipped checkpoint's card disagrees with its weights or, when it claims a
    release figure, with the release manifest it names (paths relative to ``root``)."""
    from shared.stats import stack_rect_measures
    from shared.tables import read_csv

    tensors, meta = read_checkpoint(path)
    card = meta.card or {}
    problems = [f"card lacks {k}" for k in sorted(CARD_KEYS - set(card))]
    if card.get("weights_sha256") != weights_sha256(tensors):
        problems.append("weights_sha256 is not the checkpoint's")
    rel = card.get("release")
    if rel is None:  # made before the first release: no release figure, no code hash claimed
        return problems + ([] if card.get("code_hash") is None else ["code_hash without release"])
    problems += [f"release lacks {k}" for k in sorted(RELEASE_KEYS - set(rel))]
    manifest_path = Path(rel["manifest"])
    manifest_path = manifest_path if manifest_path.is_absolute() else root / manifest_path
    if not manifest_path.is_file():
        return [*problems, f"no release manifest at {manifest_path}"]
    manifest = json.loads(manifest_path.read_text())
    result = manifest["results"].get(rel["key"])
    run = manifest["runs"].get(rel["key"].rsplit("/", 1)[0])
    if result is None or run is None:
        return [*problems, f"the manifest has no result {rel['key']}"]
    checks = {
        "code hash": {
            card["code_hash"],
            rel["code_hash"],
            manifest["code_hash"],
            result["code_hash"],
        },
        "checkpoint": {
            card["checkpoint_sha256"],
            rel["checkpoint_sha256"],
            run["checkpoint_sha256"],
            result["checkpoint_sha256"],
        },
        "protocol": {rel["protocol"], result["protocol"]},
        "episodes": {rel["episodes"], result["episodes"]},
        "seed": {card["seed"], run["seed"]},
        "task": {card["task"], run["task"], meta.task},
    }
    problems += [
        f"{what} differs: {sorted(map(str, v))}" for what, v in checks.items() if len(v) > 1
    ]
    eps = Path(result["episodes_csv"])
    if eps.is_file():  # the figure, re-counted from the result's own episodes
        rows = read_csv(eps)
        if meta.task == "stack-rect":  # stacks per stacking attempt
            steps = read_csv(Path(result["steps_csv"]))
            episodes = [int(r["episode"]) for r in rows]
            rate = stack_rect_measures(0, episodes, steps, possible=1).per_place.rate
        else:
            rate = sum(r["success"] == "True" for r in rows) / len(rows)
        if abs(rel["success"] - rate) > 1e-4:
            problems.append(f"release success {rel['success']} is not the episodes' {rate:.4f}")
    return problems


@pytest.mark.parametrize("task", shipped_tasks())
def test_a_card_names_its_weights_and_binds_to_the_release_manifest(task: str) -> None:
    """The card's hash is its checkpoint's; a card that claims a release figure agrees with
    the release manifest on the code hash, the checkpoint, the protocol and the figure."""
    assert card_problems(shipped_policy(task)) == []
