"""Refinement between lattice poses (shared.learning.refine): the local search of Q' that
``deictic eval --refine`` and ``deictic serve --refine`` run about the lattice's best."""

from __future__ import annotations

import math
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
from server_harness import STATE_KEY, make_checkpoint, serve

from server.settings import ServerSettings
from server.state_token import StateTokenCodec
from shared.abstraction import action_patch
from shared.api import act_request
from shared.footprint import pick_height
from shared.heightmap import Heightmap, centred_origin
from shared.lattice import Action, index_to_action
from shared.learning.checkpoint import load_model
from shared.learning.configs import RefineConfig
from shared.learning.qmodels import StateBatch
from shared.learning.refine import candidate_poses, refine, score_poses
from shared.learning.spec import evaluator

ORIGIN = centred_origin((100, 100), 0.005)


def scene(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    hm = np.zeros((100, 100), np.float32)
    for _ in range(3):
        r, c = rng.integers(15, 75, size=2)
        hm[r : r + 9, c : c + 13] = rng.uniform(0.02, 0.05)
    return hm


def states(hm: np.ndarray, hand: float = 0.0) -> StateBatch:
    return StateBatch(torch.from_numpy(hm)[None], torch.tensor([hand]), None)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("refine") / "a.safetensors", seed=3)


@pytest.fixture(scope="module")
def ckpt_k2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("refine2") / "k2.safetensors", k=2, seed=10)


def test_the_spelling_is_parsed_and_bad_ones_are_refused() -> None:
    assert RefineConfig.parse("off") is None
    cfg = RefineConfig.parse("3x5x7")
    assert cfg == RefineConfig(candidates=3, offsets=5, turns=7)
    assert cfg is not None and cfg.spec() == "3x5x7" and cfg.poses_per_candidate == 175
    for bad in ("3x5", "ax5x5", "3x4x5", "0x5x5", "3x5x-1", ""):
        with pytest.raises(ValueError):
            RefineConfig.parse(bad)
    with pytest.raises(ValueError, match="refine"):
        ServerSettings(refine="3x5")


def test_the_poses_span_half_a_step_about_each_candidate(ckpt: Path) -> None:
    model, _ = load_model(ckpt)
    lat = model.lattice
    cfg = RefineConfig(candidates=2, offsets=3, turns=3)
    eff, xy, th = candidate_poses(lat, [7, 60], cfg)
    assert len(eff) == len(th) == 2 * 27
    step, turn = lat.step, math.pi / lat.n_orientations
    for block, idx in enumerate((7, 60)):
        a = index_to_action(lat, idx)
        rows = slice(block * 27, (block + 1) * 27)
        centre = block * 27 + 13  # the middle of the 3 x 3 x 3 grid
        assert (xy[centre, 0], xy[centre, 1], th[centre]) == pytest.approx((a.x, a.y, a.theta))
        assert np.abs(xy[rows] - [a.x, a.y]).max() == pytest.approx(step / 2)
        assert np.abs(th[rows] - a.theta).max() == pytest.approx(turn / 2)
        assert set(eff[rows]) == {lat.effectors.index(a.effector)}


def test_the_refined_answer_is_at_least_the_lattice_best_and_near_a_top_action(
    ckpt: Path,
) -> None:
    model, _ = load_model(ckpt)
    ev = evaluator(model).eval()
    cfg = RefineConfig(candidates=3, offsets=5, turns=5)
    moved = 0
    for seed in range(4):
        s = states(scene(seed))
        with torch.no_grad():
            q = ev.all_q(s)[0]
        found = refine(ev, s, q, cfg)
        assert found is not None
        # The lattice's best pose is among those scored, by crop and batch (~dense).
        assert found.value >= float(q.max()) - 1e-4
        assert found.index in q.topk(3).indices.tolist()
        a = index_to_action(model.lattice, found.index)
        assert found.action.effector == a.effector
        assert abs(found.action.x - a.x) <= model.lattice.step / 2 + 1e-9
        assert abs(found.action.theta - a.theta) <= math.pi / model.lattice.n_orientations / 2
        # Its value is Q' of the patch at that pose.
        again = score_poses(
            ev.q,
            s,
            np.array([model.lattice.effectors.index(a.effector)]),
            np.array([[found.action.x, found.action.y]]),
            np.array([found.action.theta]),
        )
        assert float(again[0]) == pytest.approx(found.value, rel=1e-5, abs=1e-6)
        moved += (found.action.x, found.action.y, found.action.theta) != (a.x, a.y, a.theta)
    assert moved > 0, "random Q' is never best exactly at a lattice pose"


def test_the_flat_baseline_has_nothing_to_refine(tmp_path: Path) -> None:
    model, _ = load_model(make_checkpoint(tmp_path / "flat.safetensors", algo="dqn", valid=False))
    s = states(scene())
    q = evaluator(model).all_q(s)[0]
    assert refine(evaluator(model), s, q, RefineConfig()) is None


def _body(hm: np.ndarray, holding: bool = False, token: str | None = None) -> dict:
    return act_request(hm, 0.005, ORIGIN, holding, token, 4).model_dump(mode="json")


def test_the_server_answers_the_refined_pose_first_and_the_lattice_after(
    ckpt: Path, ckpt_k2: Path
) -> None:
    hm = scene(2)
    with serve(ckpt) as plain, serve(ckpt, refine="3x5x5") as refined:
        off = httpx.post(f"{plain}/v1/act", json=_body(hm), timeout=30).json()
        on = httpx.post(f"{refined}/v1/act", json=_body(hm), timeout=30).json()
        assert httpx.get(f"{refined}/v1/policy").json()["refine"] == "3x5x5"
        assert httpx.get(f"{plain}/v1/policy").json()["refine"] == "off"
    assert not any(c["refined"] for c in off["top_k"])
    assert on["refined"] and on["top_k"][0]["refined"]
    assert on["q"] >= off["q"] - 1e-4
    assert 0 <= on["theta"] < math.pi
    assert [c["index"] for c in on["top_k"][1:]] == [c["index"] for c in off["top_k"][1:]]
    assert not any(c["refined"] for c in on["top_k"][1:])
    # The offset a learner learns the step at: from the lattice pose to the scored one.
    model, _ = load_model(ckpt)
    a = index_to_action(model.lattice, on["index"])
    dx, dy, dtheta = on["offset"]
    assert (a.x + dx, a.y + dy) == pytest.approx((on["x"], on["y"]), abs=1e-9)
    assert (a.theta + dtheta) % math.pi == pytest.approx(on["theta"], abs=1e-9)
    assert abs(dtheta) <= math.pi / model.lattice.n_orientations / 2 + 1e-9
    assert all(c["offset"] == [0.0, 0.0, 0.0] for c in off["top_k"] + on["top_k"][1:])
    h = Heightmap(hm, 0.005, ORIGIN)
    if on["action"] == "pick":
        assert on["z"] == pytest.approx(pick_height(h, on["x"], on["y"], on["theta"]))
    # A k = 2 pick's token holds the patch at the refined pose, as it was scored.
    codec = StateTokenCodec(STATE_KEY.encode())
    with serve(ckpt_k2, refine="1x3x3") as u:
        c = httpx.Client(base_url=u, timeout=30)
        info = c.get("/v1/policy").json()
        for seed in range(6):
            out = c.post("/v1/act", json=_body(scene(seed))).json()
            if out["action"] == "pick" and out["refined"]:
                break
        else:
            pytest.skip("no refined pick among six scenes")
        from server.state_token import contract_id

        contract = contract_id(info["k"], info["crop_size"], info["heightmap"])
        hand = codec.read(out["state_token"], contract)
        got = Heightmap(scene(seed), 0.005, ORIGIN)
        near = [
            action_patch(got, Action("pick", out["x"], out["y"], t), info["crop_size"])
            for t in (out["theta"], out["theta"] - math.pi)
        ]
        assert any(np.allclose(hand.held, p, atol=1e-5) for p in near)


@pytest.mark.parametrize("spacing", [1.0, 2.0])
def test_many_poses_are_cropped_as_their_taps_read_them(spacing: float) -> None:
    """Refinement's crops (one grid_sample) are the taps' to float64 round-off: inside,
    across and outside the image's edge, on pixel centres and between them."""
    from shared.geometry import crop_taps
    from shared.learning.qmodels import read_taps, sample_crops

    rng = np.random.default_rng(0)
    img = torch.from_numpy(rng.uniform(0.0, 0.1, (2, 60, 70)))
    centers = rng.uniform(-8.0, 78.0, (200, 2))
    centers[:40] = np.round(centers[:40])
    theta = rng.uniform(-4.0, 4.0, 200)
    theta[:20] = 0.0
    taps = crop_taps(centers, theta, 15, (60, 70), spacing)
    want = read_taps(img, torch.from_numpy(taps.pixel), torch.from_numpy(taps.weight))
    got = sample_crops(img, centers, theta, 15, spacing)
    assert got.dtype == torch.float64 and got.shape == want.shape == (2, 200, 15, 15)
    assert float((got - want).abs().max()) < 1e-9


def test_one_held_patch_for_many_poses_scores_as_if_repeated(ckpt_k2: Path) -> None:
    model, _ = load_model(ckpt_k2)
    net = model.net
    rng = np.random.default_rng(1)
    side = model.crop_size
    patch = torch.from_numpy(rng.uniform(0, 0.05, (7, side, side)).astype(np.float32))
    held = torch.from_numpy(rng.uniform(0, 0.05, (1, side, side)).astype(np.float32))
    hand = torch.ones(7)
    with torch.no_grad():
        once = net.all_effectors(patch, hand, held)
        repeated = net.all_effectors(patch, hand, held.expand(7, -1, -1))
    torch.testing.assert_close(once, repeated, rtol=1e-6, atol=1e-7)
