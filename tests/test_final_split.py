"""The sealed final split: generated, sealed, and disjoint from train and test.

Nothing here runs a policy on it: the release benchmark alone measures it.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from shared import seeding
from shared.code_hash import RELEASE_KEY_ENV, code_hash
from shared.tasks import TASKS, make_task

DEICTIC = str(Path(sys.executable).parent / "deictic")
SIMULATED = sorted(name for name, t in TASKS.items() if t.simulated)
FINAL = seeding.STREAMS.index("final") * seeding.SPAN


def run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [DEICTIC, *args], capture_output=True, text=True, timeout=120, env=env, check=False
    )


def test_the_final_stream_has_its_own_range() -> None:
    seeds = {s: set(seeding.episode_seeds(3, s, 300)) for s in seeding.STREAMS}
    assert all(seeding.in_stream(x, "final") for x in seeds["final"])
    assert all(FINAL <= x < FINAL + seeding.SPAN for x in seeds["final"])
    for other in ("train", "validation", "test"):
        assert not seeds["final"] & seeds[other]
        assert not any(seeding.in_stream(x, "final") for x in seeds[other])
    assert seeding.stream_of(FINAL) == "final"


@pytest.mark.parametrize("task", SIMULATED)
def test_every_simulated_task_has_a_sealed_final_split(task: str) -> None:
    with pytest.raises(ValueError, match="is sealed"):
        make_task(task, split="final", physics=False)
    with pytest.raises(ValueError, match="not this tree.s code hash"):
        make_task(task, split="final", release_key="0" * 64, physics=False)
    sim = make_task(task, split="final", release_key=code_hash(), physics=False)
    assert sim.cfg.split == "final"  # type: ignore[attr-defined]


def test_the_final_split_resets_only_from_the_final_stream() -> None:
    sim = make_task("stack-3", split="final", release_key=code_hash())
    try:
        with pytest.raises(ValueError, match="final seed stream"):
            sim.reset(seed=5)
        with pytest.raises(ValueError, match="final"):
            sim.reset()
        a = sim.reset(seed=FINAL + 11).heightmap.data.copy()
        assert np.array_equal(a, sim.reset(seed=FINAL + 11).heightmap.data)
    finally:
        sim.close()
    test = make_task("stack-3", split="test")
    try:
        with pytest.raises(ValueError, match="final seed stream"):
            test.reset(seed=FINAL + 11)
    finally:
        test.close()


def test_final_mugs_are_new_shapes_not_rescalings() -> None:
    from shared.sim.scene import Part
    from shared.tasks.cube_in_mug import (
        BASE_MUG,
        FINAL_SIDES,
        TEST_MUGS,
        TRAIN_MUGS,
        final_mug,
        mug_parts,
    )

    seen = {m.signature() for m in (*TRAIN_MUGS, *TEST_MUGS, BASE_MUG)}
    assert not set(FINAL_SIDES) & {m.sides for m in (*TRAIN_MUGS, *TEST_MUGS, BASE_MUG)}
    rng = np.random.default_rng(0)
    for _ in range(500):
        m = final_mug(rng)
        assert m.signature() not in seen
        assert m.inner_radius > 0.03 / math.sqrt(2) + 0.003  # the cube fits through
        parts: list[Part] = mug_parts(m)
        assert len(parts) <= 16  # pybullet keeps 16 children of a shape array


def test_final_blocks_have_new_aspect_ratios_within_the_gripper() -> None:
    from shared.footprint import JawGeometry
    from shared.tasks.block_align import BlockAlignConfig, final_block

    train = BlockAlignConfig().block
    rng = np.random.default_rng(0)
    for _ in range(500):
        short, long, height = final_block(rng)
        ratio = long / short
        assert not 1.7 < ratio < 2.4 and abs(ratio - train[1] / train[0]) > 0.25
        assert 0.02 <= short <= 0.04 < JawGeometry().stroke - 0.04 and long <= 0.08 + 1e-9
        assert 0.02 <= height <= 0.035


def _resets(task: str, n: int) -> list[dict[str, Any]]:
    """What ``n`` final-split resets of ``task`` drew: feasibility, hole, block, mug."""
    sim = make_task(task, split="final", release_key=code_hash())
    out = []
    try:
        for i in range(n):
            sim.reset(seed=seeding.episode_seed(0, "final", i))
            out.append(
                {k: getattr(sim, k, None) for k in ("feasible", "hole", "block", "mug_shape")}
            )
    finally:
        sim.close()
    return out


def test_final_scenes_are_generated_from_the_new_families() -> None:
    """Scenes of each family build and are feasible (no policy, no oracle is run)."""
    from shared.tasks.peg_in_hole import FINAL_AWAY, PegInHole

    pegs = _resets("peg-in-hole", 12)
    ref = PegInHole()
    try:
        for s in pegs:
            hole = s["hole"]
            assert min(math.dist(hole[:2], h[:2]) for h in (ref.hole_a, ref.hole_b)) >= (
                FINAL_AWAY - 0.026  # off the lattice, up to half a step from its lattice pose
            )
            assert s["feasible"]
    finally:
        ref.close()
    holes = {(round(s["hole"][0], 3), round(s["hole"][2] % (math.pi / 2), 2)) for s in pegs}
    assert len(holes) >= 10  # many poses across SE(2), not one pose B
    mugs = _resets("cube-in-mug", 6)
    assert all(s["feasible"] and s["mug_shape"].name.startswith("final") for s in mugs)
    blocks = _resets("block-align", 6)
    assert all(s["block"] != (0.025, 0.05, 0.025) for s in blocks)


@pytest.mark.parametrize(
    "args",
    [
        ("eval", "--task", "stack-3", "--policy", "oracle", "--split", "final"),
        ("eval", "--task", "stack-3", "--policy", "oracle", "--stream", "final"),
        ("train", "--task", "stack-3", "--split", "final", "--episodes", "1"),
        ("render", "--task", "stack-3", "--split", "final"),
        ("learner", "--task", "stack-3", "--split", "final"),
    ],
)
def test_every_command_refuses_the_final_split_in_one_line(args: tuple[str, ...]) -> None:
    env = {**os.environ, RELEASE_KEY_ENV: code_hash()}  # even with the key
    p = run(*args, env=env)
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "sealed" in p.stderr


def test_the_robot_client_takes_final_only_with_the_release_key() -> None:
    args = ("robot", "--server", "http://127.0.0.1:9", "--backend", "sim", "--task", "stack-3")
    sealed = (*args, "--split", "final")
    env = {k: v for k, v in os.environ.items() if k != RELEASE_KEY_ENV}
    for key in (None, "stale"):
        p = run(*sealed, env=env if key is None else {**env, RELEASE_KEY_ENV: key})
        assert p.returncode == 2, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1 and "sealed" in p.stderr
