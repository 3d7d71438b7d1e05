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
from shared.learning.checkpoint import load_model, read_checkpoint, with_card
from shared.learning.qmodels import retarget
from shared.learning.spec import evaluator
from shared.net import free_port, wait_ready
from shared.shipped_policies import shipped_policy, shipped_tasks
from shared.tasks import TASKS, make_task
from workers.evaluate import rollout

DEICTIC = Path(sys.executable).with_name("deictic")
CARD_KEYS = {
    "task", "stage", "recipe", "seed", "train_command", "code_version",
    "test_success", "test_ci95", "test_episodes", "test_condition",
}  # fmt: skip


def test_a_card_travels_in_the_checkpoint_and_a_plain_one_has_none(tmp_path: Path) -> None:
    plain = make_checkpoint(tmp_path / "p.safetensors")
    assert read_checkpoint(plain)[1].card is None
    card = {"task": "block-align", "test_success": 0.5}
    meta = with_card(plain, tmp_path / "shipped.safetensors", card)
    back = read_checkpoint(tmp_path / "shipped.safetensors")
    assert meta.card == card == back[1].card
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
