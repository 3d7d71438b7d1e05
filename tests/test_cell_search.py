"""The cell search (shared.learning.qmodels.CellQ): a cell value Q'_c ranks the lattice,
and Q' scores the exact poses that refinement searches about its best."""

from __future__ import annotations

import json
import math
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
from server_harness import make_checkpoint, serve
from test_offsets import one_action_two_poses
from test_refine import _body, scene

from shared.learning.checkpoint import load_model, read_checkpoint, save_checkpoint
from shared.learning.configs import DQNConfig, RefineConfig
from shared.learning.dense import DenseDeicticQ
from shared.learning.dqn import DQN
from shared.learning.qmodels import CellQ, StateBatch
from shared.learning.refine import deictic_of, refine, score_poses
from shared.learning.replay import Transitions
from shared.learning.spec import ModelSpec, evaluation_name, evaluator


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cell") / "c.safetensors"
    return make_checkpoint(path, seed=6, cell_search=True)


def states(seed: int) -> StateBatch:
    return StateBatch(torch.from_numpy(scene(seed))[None], torch.zeros(1), None)


def test_the_lattice_pass_is_the_cell_value_dense_and_exact(ckpt: Path) -> None:
    model, meta = load_model(ckpt)
    assert isinstance(model, CellQ) and meta.spec.cell_search
    assert ModelSpec.from_dict(meta.spec.to_dict()).cell_search
    keys = set(model.state_dict())
    assert any(k.startswith("fine.") for k in keys) and any(k.startswith("cell.") for k in keys)
    assert not any(k.startswith("search.") for k in keys)  # the weights are saved once
    ev = evaluator(model)
    assert ev is model and isinstance(model.search, DenseDeicticQ)
    assert evaluation_name(ev) == "dense"
    s = states(2)
    with torch.no_grad():
        dense, crop, fine = ev.all_q(s), model.cell.all_q(s), model.fine.all_q(s)
    torch.testing.assert_close(dense, crop, rtol=1e-5, atol=1e-6)
    assert (dense - fine).abs().max() > 1e-3  # two networks
    # Refinement and the executed pose read Q', not Q'_c.
    assert deictic_of(model) is model.fine
    cfg = RefineConfig(2, 5, 3)
    found = refine(ev, s, dense[0], cfg)
    assert found is not None and found.index in dense[0].topk(2).indices.tolist()
    eff = np.array([model.lattice.effectors.index(found.action.effector)])
    again = score_poses(
        model.fine, s, eff, np.array([[found.action.x, found.action.y]]),
        np.array([found.action.theta]),
    )  # fmt: skip
    assert float(again[0]) == pytest.approx(found.value, rel=1e-5, abs=1e-6)


def test_a_copy_searches_with_its_own_weights(ckpt: Path, tmp_path: Path) -> None:
    model, meta = load_model(ckpt)
    ev = evaluator(model)
    dqn = DQN(ev, DQNConfig(batch_size=2), torch.device("cpu"))
    assert isinstance(dqn.target, CellQ) and dqn.target.search.q is dqn.target.cell  # type: ignore[union-attr]
    with torch.no_grad():
        for p in dqn.online.cell.parameters():  # type: ignore[union-attr]
            p.add_(0.1)
    s = states(3)
    with torch.no_grad():
        assert not torch.allclose(dqn.online.all_q(s), dqn.target.all_q(s))
    save_checkpoint(tmp_path / "x.safetensors", dqn.online, meta)  # type: ignore[arg-type]
    back, _ = load_model(tmp_path / "x.safetensors")
    with torch.no_grad():
        torch.testing.assert_close(evaluator(back).all_q(s), dqn.online.all_q(s))
    tensors, _ = read_checkpoint(tmp_path / "x.safetensors")
    assert len(tensors) == len(dqn.online.state_dict())


def test_the_cell_learns_the_mean_of_its_cell_and_q_prime_each_pose(ckpt: Path) -> None:
    """One lattice action executed at two poses of its cell, rewarded 1 and 0: Q' learns
    each where it was executed, Q'_c the cell's mean at the lattice pose."""
    torch.manual_seed(0)
    model, _ = load_model(ckpt)
    dqn = DQN(evaluator(model), DQNConfig(batch_size=2, lr=1e-3), torch.device("cpu"))
    batch = one_action_two_poses(model.lattice.step)
    for _ in range(300):
        dqn.update(batch)
    s = StateBatch(torch.from_numpy(batch.image), torch.zeros(2), None)
    index, off = torch.from_numpy(batch.action), torch.from_numpy(batch.offset)
    with torch.no_grad():
        fine = dqn.online.taken_q(s, index, off)
        cell = dqn.online.all_q(s)[0, 12]
    assert float(fine[0]) > 0.8 and float(fine[1]) < 0.2, fine
    assert float(cell) == pytest.approx(0.5, abs=0.15)


def test_the_margin_lifts_the_demonstrated_cell_above_the_others(ckpt: Path) -> None:
    torch.manual_seed(1)
    model, _ = load_model(ckpt)
    img = scene(7)[None]
    one = np.ones(1, np.float32)
    with torch.no_grad():  # a pose on a block: an empty patch is every empty patch
        mass = model.fine.patches(torch.from_numpy(img))[0].flatten(1).sum(1)
    index = np.array([int(mass.argmax())], np.int64)
    off = np.array([[model.lattice.step / 4, 0.0, math.pi / 40]], np.float32)
    cfg = DQNConfig(batch_size=1, lr=1e-3)
    dqn = DQN(evaluator(model), cfg, torch.device("cpu"))
    demo = Transitions(img, np.zeros(1, np.float32), None, index, one, img, one, None, one, off)
    for _ in range(200):
        dqn.update(demo, demo=np.ones(1, np.bool_))
    with torch.no_grad():
        q_c = dqn.online.all_q(states(7))[0]
    a = int(index[0])
    others = torch.cat([q_c[:a], q_c[a + 1 :]])
    assert float(q_c[a]) >= float(others.max()) + 0.5 * cfg.demo.margin


def test_the_server_ranks_cells_and_answers_q_prime_at_the_refined_pose(ckpt: Path) -> None:
    hm = scene(4)
    with serve(ckpt, refine="2x5x3") as url:
        info = httpx.get(f"{url}/v1/policy").json()
        out = httpx.post(f"{url}/v1/act", json=_body(hm), timeout=30).json()
    assert "cell values" in json.dumps(info)
    model, _ = load_model(ckpt)
    s = states(4)
    with torch.no_grad():
        q_c = evaluator(model).all_q(s)[0]
    assert out["refined"] and out["index"] in q_c.topk(2).indices.tolist()
    eff = np.array([model.lattice.effectors.index(out["action"])])
    fine = score_poses(
        model.fine, s, eff, np.array([[out["x"], out["y"]]]), np.array([out["theta"]])
    )
    assert out["q"] == pytest.approx(float(fine[0]), rel=1e-4, abs=1e-5)
    # The other answers are the lattice's, ranked and valued by the cell.
    for c in out["top_k"][1:]:
        assert c["q"] == pytest.approx(float(q_c[c["index"]]), rel=1e-4, abs=1e-5)
