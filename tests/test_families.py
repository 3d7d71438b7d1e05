"""Unseen objects and size jitter (issue 27, docs/robustness.md): held-out families.

The draws are checked without physics (many episodes' worth, on layout-only tasks):
nominal draws nothing and keeps the split's objects; unseen objects lie in their
documented ranges, which miss every training, test and final object; jitter stays
within +-s and keeps the grasped face inside the jaws. With physics: nominal scenes
are those of the commit before the families (pinned scene hashes), every task resets
under each axis and both, and the oracle still solves unseen, jittered scenes, so
the success rules fire on them. The command line's flags reach the task, and bad
values are refused in one line.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.abstraction import HistoryTracker
from shared.learning.action_selection import OraclePolicy
from shared.sim.gripper import GripperConfig
from shared.sim.sensor import SENSORS
from shared.tasks import TaskConfigError, make_task
from shared.tasks import families as fam
from shared.tasks.block_align import FINAL_RATIOS, BlockAlign, BlockAlignConfig
from shared.tasks.cube_in_mug import (
    BASE_MUG,
    FINAL_SIDES,
    TEST_MUGS,
    TRAIN_MUGS,
    CubeInMug,
    CubeInMugConfig,
)
from shared.tasks.cubes_in_row import CubeTask, in_row
from shared.tasks.peg_in_hole import PegInHole, PegInHoleConfig
from shared.tasks.sim_task import SimTask
from shared.tasks.stack_rect import BLOCKS, StackRect
from workers.evaluate import rollout

TASKS = (
    "cubes-in-row",
    "stack-3",
    "stack-4",
    "stack-rect",
    "cube-in-mug",
    "peg-in-hole",
    "block-align",
)
AXES = {"unseen": ("unseen", 0.0), "jitter": ("nominal", 0.15), "both": ("unseen", 0.15)}
S = 0.15
DRAWS = 200
WIDEST = fam.widest_grasp(GripperConfig().jaws.stroke)


def inside(v: float, ranges: fam.Ranges, tol: float = 1e-9) -> bool:
    return any(lo - tol <= v <= hi + tol for lo, hi in ranges)


def overlap(a: fam.Ranges, b: fam.Ranges) -> bool:
    return any(lo <= hi_b and lo_b <= hi for lo, hi in a for lo_b, hi_b in b)


def rngs(n: int = DRAWS) -> list[np.random.Generator]:
    return [np.random.default_rng(i) for i in range(n)]


def layout(name: str, **options: object) -> SimTask:
    t = make_task(name, physics=False, **options)
    assert isinstance(t, SimTask)
    return t


def draws(t: SimTask, rng: np.random.Generator) -> list[tuple[float, ...]]:
    """One episode's objects as the task draws them, without a scene, as size tuples: the
    cubes', the blocks', (cube side, mug inner apothem), the peg's (x, y, height,
    clearance, fixture side), block-align's block or disk."""
    if isinstance(t, CubeTask):
        return list(t.draw_sizes(rng))
    if isinstance(t, StackRect):
        return list(t.draw_blocks(rng))
    if isinstance(t, BlockAlign):
        t.draw_objects(rng)
        return [t.disk if t.disks else t.block]
    if isinstance(t, CubeInMug):
        shape, side = t.draw_objects(rng)
        return [(side, shape.inner_radius)]
    assert isinstance(t, PegInHole)
    p, fixture = t.draw_objects(rng)
    return [(p.x, p.y, p.height, p.clearance, fixture.side)]


# -- nominal: what it drew before ---------------------------------------------------


@pytest.mark.parametrize("name", TASKS)
def test_nominal_draws_nothing_and_keeps_the_splits_objects(name: str) -> None:
    t = layout(name)
    rng, ref = np.random.default_rng(1), np.random.default_rng(1)
    if isinstance(t, CubeInMug):  # the mug is the split's own draw, as before
        assert t.draw_objects(rng) == (t.draw_mug(ref), t.ccfg.cube_size)
    elif isinstance(t, CubeTask):
        assert draws(t, rng) == [(t.ccfg.cube,) * 3] * t.ccfg.n_cubes
    elif isinstance(t, StackRect):
        assert draws(t, rng) == list(BLOCKS)
    elif isinstance(t, BlockAlign):
        assert draws(t, rng) == [t.bcfg.block]
    else:
        assert isinstance(t, PegInHole)
        assert t.draw_objects(rng) == (t.pcfg.section, t.pcfg.fixture_shape)
    assert rng.bit_generator.state == ref.bit_generator.state


# Scene hashes of nominal resets measured on d1838bf, before the families existed.
PINNED = {
    ("cubes-in-row", "train", False): "14a0126e79b44393",
    ("cubes-in-row", "pose-test", True): "42fd2d75125fb105",
    ("stack-3", "train", False): "a29892f7f452b334",
    ("stack-3", "pose-test", True): "dec22548a898afa0",
    ("stack-4", "train", False): "f28eae8708445403",
    ("stack-4", "pose-test", True): "44057d583d6a2d45",
    ("stack-rect", "train", False): "df90d0f5d53303be",
    ("stack-rect", "pose-test", True): "f614003f93adeb25",
    ("cube-in-mug", "train", False): "1b17277ef6c9cf3a",
    ("cube-in-mug", "pose-test", True): "0430ed4bd8535b7e",
    ("peg-in-hole", "train", False): "f3c996845dbb43e6",
    ("peg-in-hole", "pose-test", True): "8163c3487852fdd6",
    ("block-align", "train", False): "d102d07fbb4d80e8",
    ("block-align", "pose-test", True): "c7d1ee07744ef2be",
}


@pytest.mark.parametrize(("name", "split", "off"), list(PINNED), ids=lambda v: str(v))
def test_nominal_scenes_are_unchanged(name: str, split: str, off: bool) -> None:
    t = make_task(name, split=split, off_lattice=off)
    assert isinstance(t, SimTask)
    try:
        t.reset(seed=5)
        assert t.scene_hash == PINNED[name, split, off]
    finally:
        t.close()


# -- unseen: in the documented ranges, outside every split's -------------------------


def test_the_families_miss_every_training_test_and_final_object() -> None:
    cube = 0.04  # the cube tasks' only cube, every split
    assert not inside(cube, fam.CUBOID_ALONG) and not inside(cube, fam.CUBOID_HEIGHT)
    assert not inside(1.0, fam.CUBOID_ASPECT)
    for w, length, h in BLOCKS:  # stack-rect's blocks, every split
        assert not inside(w, fam.RECT_SHORT) and not inside(h, fam.RECT_HEIGHT)
        assert not inside(length / w, fam.RECT_RATIO)
    mug_sides = {BASE_MUG.sides, *FINAL_SIDES, *(m.sides for m in (*TRAIN_MUGS, *TEST_MUGS))}
    assert not mug_sides & set(fam.CONTAINER_SIDES)
    assert not inside(CubeInMugConfig().cube_size, fam.UNSEEN_CUBE)
    peg = PegInHoleConfig()  # the final split moves the hole, not the peg
    assert "square" not in fam.PEG_SECTIONS
    assert not inside(peg.clearance, fam.PEG_CLEARANCE)
    assert not inside(peg.peg_height, fam.PEG_HEIGHT)
    align = BlockAlignConfig()
    final_short, final_height = ((0.02, 0.04),), ((0.02, 0.035),)  # final_block's ranges
    for ratios, shorts in fam.ALIGN_FAMILIES:
        assert not overlap((ratios,), FINAL_RATIOS)
        assert not inside(align.block[1] / align.block[0], (ratios,))
        assert not overlap((shorts,), final_short)
    assert not overlap(fam.ALIGN_HEIGHT, final_height)
    assert not inside(align.disk_radius, fam.DISK_RADIUS)
    assert not inside(align.disk_height, fam.DISK_HEIGHT)


def test_unseen_draws_lie_in_their_families() -> None:
    cubes, rect = layout("stack-3", objects="unseen"), layout("stack-rect", objects="unseen")
    mug, peg = layout("cube-in-mug", objects="unseen"), layout("peg-in-hole", objects="unseen")
    blocks = layout("block-align", objects="unseen")
    disks = layout("block-align", stage=1, objects="unseen")
    kinds = set()
    for rng in rngs():
        for x, y, h in draws(cubes, rng):
            assert inside(x, fam.CUBOID_ALONG) and inside(h, fam.CUBOID_HEIGHT)
            assert inside(y / x, fam.CUBOID_ASPECT)
            assert min(x, y) >= fam.CUBOID_TALL_FOOT or h <= fam.CUBOID_HEIGHT[0][1]
        for w, length, h in draws(rect, rng):
            assert inside(w, fam.RECT_SHORT) and inside(h, fam.RECT_HEIGHT)
            assert inside(length / w, fam.RECT_RATIO) or length == fam.RECT_LONGEST
        shape, side = mug.draw_objects(rng)
        assert shape.sides in fam.CONTAINER_SIDES and shape.handles in (0, 1) and not shape.loop
        assert inside(side, fam.UNSEEN_CUBE)
        assert shape.inner_radius > side / math.sqrt(2) + 0.003  # the cube goes in
        section, _ = peg.draw_objects(rng)
        kinds.add(section.kind)
        assert inside(section.clearance, fam.PEG_CLEARANCE)
        assert inside(section.height, fam.PEG_HEIGHT)
        ((w, length, h),) = draws(blocks, rng)
        assert any(inside(length / w, (r,)) and inside(w, (s,)) for r, s in fam.ALIGN_FAMILIES)
        assert inside(h, fam.ALIGN_HEIGHT) and length <= 0.073
        ((r, h),) = draws(disks, rng)
        assert inside(r, fam.DISK_RADIUS) and inside(h, fam.DISK_HEIGHT)
    assert kinds == set(fam.PEG_SECTIONS)


def test_unseen_overrides_the_final_splits_own_family() -> None:
    from shared.code_hash import code_hash

    t = layout("block-align", split="final", release_key=code_hash(), objects="unseen")
    for rng in rngs(50):
        ((w, length, _),) = draws(t, rng)
        assert not any(lo <= length / w <= hi for lo, hi in FINAL_RATIOS)


# -- varied: the training family, clear of unseen and final ----------------------------


def test_the_varied_family_misses_the_unseen_and_final_families() -> None:
    # The final split's blocks differ from training's by their ratio (its sizes and heights
    # include the training block's 25 mm): the varied family keeps to other ratios.
    assert not overlap(fam.VARIED_ALIGN_RATIO, FINAL_RATIOS)
    for ratios, shorts in fam.ALIGN_FAMILIES:
        assert not overlap(fam.VARIED_ALIGN_RATIO, (ratios,))
        assert not overlap((fam.VARIED_ALIGN_SHORT,), (shorts,))
    assert not overlap(fam.VARIED_ALIGN_HEIGHT, fam.ALIGN_HEIGHT)
    align = BlockAlignConfig()
    assert inside(align.block[1] / align.block[0], fam.VARIED_ALIGN_RATIO)  # about training's
    assert not overlap(fam.VARIED_CUBOID_ALONG, fam.CUBOID_ALONG)
    assert not overlap(fam.VARIED_CUBOID_ASPECT, fam.CUBOID_ASPECT)
    assert not overlap(fam.VARIED_CUBOID_HEIGHT, fam.CUBOID_HEIGHT)
    cube = 0.04  # the cube tasks' training cube
    assert inside(cube, fam.VARIED_CUBOID_ALONG) and inside(cube, fam.VARIED_CUBOID_HEIGHT)


def test_varied_draws_lie_in_their_family_and_stay_apart_from_final() -> None:
    blocks = layout("block-align", objects="varied")
    disks = layout("block-align", stage=1, objects="varied")
    cubes = layout("stack-4", objects="varied")
    ratios = []
    for rng in rngs():
        for x, y, h in draws(cubes, rng):
            assert inside(x, fam.VARIED_CUBOID_ALONG) and inside(h, fam.VARIED_CUBOID_HEIGHT)
            assert inside(y / x, fam.VARIED_CUBOID_ASPECT)
        ((w, length, h),) = draws(blocks, rng)
        ratios.append(length / w)
        assert inside(length / w, fam.VARIED_ALIGN_RATIO) and inside(h, fam.VARIED_ALIGN_HEIGHT)
        assert fam.VARIED_ALIGN_SHORT[0] <= w <= fam.VARIED_ALIGN_SHORT[1]
        assert length <= fam.VARIED_ALIGN_LONGEST + 1e-12
        assert draws(disks, rng) == [
            (BlockAlignConfig().disk_radius, BlockAlignConfig().disk_height)
        ]
    assert max(ratios) - min(ratios) > 0.4  # the family does vary
    from shared.code_hash import code_hash

    final = layout("block-align", split="final", release_key=code_hash(), objects="varied")
    for rng in rngs(50):  # the final split keeps its own blocks under "varied"
        ((w, length, _),) = draws(final, rng)
        assert any(lo <= length / w <= hi for lo, hi in FINAL_RATIOS)


@pytest.mark.parametrize("name", ["cube-in-mug", "peg-in-hole", "stack-rect"])
def test_tasks_without_a_varied_family_refuse_it(name: str) -> None:
    assert name not in fam.VARIED_TASKS
    with pytest.raises((ValueError, TaskConfigError), match="no varied object family"):
        make_task(name, physics=False, objects="varied")


@pytest.mark.parametrize("name", ["block-align", "cubes-in-row", "stack-4"])
def test_the_oracle_solves_varied_objects(name: str) -> None:
    task = make_task(name, objects="varied", off_lattice=True)
    try:
        res = rollout(
            OraclePolicy(task), task, HistoryTracker(2, task.crop_size), 10, 0, "validation"
        )
        assert res.success_rate >= 0.9
    finally:
        task.close()


# -- jitter: within +-s, the grasped face within the jaws ----------------------------


def test_jitter_box_stays_within_s_and_the_jaws() -> None:
    for rng in rngs():
        box = (0.06, 0.03, 0.04)
        got = fam.jitter_box(rng, box, S, WIDEST, box[0])
        f = got[0] / box[0]
        assert 1 - S <= f <= 1 + S and np.allclose(np.array(got) / box, f)
        assert got[0] <= WIDEST + 1e-12
    assert fam.jitter_box(np.random.default_rng(0), (0.1, 0.1, 0.1), 0.0, 0.05, 0.1) == (0.1,) * 3


NOMINAL = {"stack-3": 0.04, "cube-in-mug": 0.03, "peg-in-hole": 0.025, "block-align": 0.025}
"""The nominal size of what the jaws close across, per task (stack-rect: BLOCKS)."""


@pytest.mark.parametrize("name", ["stack-rect", *NOMINAL])
@pytest.mark.parametrize("axes", ["jitter", "both"])
def test_jittered_objects_stay_within_s_and_the_jaws(name: str, axes: str) -> None:
    objects, jitter = AXES[axes]
    t = layout(name, objects=objects, size_jitter=jitter)
    for rng in rngs():
        d = draws(t, rng)
        # The grasped face: along x (cubes), the short side, the cube, the peg's widest.
        grasped = [max(v[:2]) if name == "peg-in-hole" else v[0] for v in d]
        assert max(grasped) <= WIDEST
        if axes == "jitter":
            nominal = [b[0] for b in BLOCKS] if name == "stack-rect" else [NOMINAL[name]] * len(d)
            f = np.array(grasped) / nominal
            assert np.all((f >= 1 - S - 1e-9) & (f <= 1 + S + 1e-9)), f
        if name == "peg-in-hole":  # the hole keeps the clearance, the walls 1 cm at least
            ((x, y, _, clearance, side),) = d
            assert side / 2 - (max(x, y) + clearance) / 2 >= 0.01 - 1e-9


def test_a_row_of_unequal_cuboids() -> None:
    sides = np.array([[0.03, 0.03], [0.05, 0.05], [0.04, 0.04]])
    row = np.array([[0.0, 0.0], [0.0, 0.048], [0.0, 0.101]])  # mean side + 8 mm apart
    assert in_row(row, sides)
    assert not in_row(row, 0.07)  # as 7 cm cubes they would overlap
    assert not in_row(row * [1.0, 2.0], sides)


# -- physics: every task resets under each axis; the oracle still solves them --------


@pytest.mark.parametrize("name", TASKS)
def test_every_task_resets_under_both_axes(name: str) -> None:
    for axes, split, off, clutter in (
        ("unseen", "train", False, 0),
        ("jitter", "pose-test", True, 0),
        ("both", "test", True, 2),
    ):
        objects, jitter = AXES[axes]
        t = make_task(
            name,
            split=split,
            off_lattice=off,
            distractors=clutter,
            objects=objects,
            size_jitter=jitter,
        )
        assert isinstance(t, SimTask)
        try:
            hashes = set()
            for seed in (11, 12):
                t.reset(seed=seed)
                hashes.add(t.scene_hash)
                assert getattr(t, "feasible", True), (axes, seed)
                assert len(t.distractors) == clutter
            assert len(hashes) == 2
        finally:
            t.close()


def test_unseen_objects_differ_from_the_nominal_scene() -> None:
    for name in TASKS:
        seen, unseen = make_task(name), make_task(name, objects="unseen")
        assert isinstance(seen, SimTask) and isinstance(unseen, SimTask)
        try:
            seen.reset(seed=5)
            unseen.reset(seed=5)
            assert seen.scene_hash != unseen.scene_hash
        finally:
            seen.close()
            unseen.close()


@pytest.mark.parametrize("name", TASKS)
def test_the_oracle_solves_unseen_jittered_scenes(name: str) -> None:
    t = make_task(name, objects="unseen", size_jitter=S, off_lattice=True)
    assert isinstance(t, SimTask)
    try:
        res = rollout(OraclePolicy(t), t, HistoryTracker(1, t.crop_size), 3, 0, "validation")
    finally:
        t.close()
    assert res.success_rate == 1.0


def test_round_and_rectangular_pegs_go_in() -> None:
    t = make_task("peg-in-hole", objects="unseen")
    assert isinstance(t, PegInHole)
    solved: set[str] = set()
    try:
        for seed in range(20, 40):
            t.reset(seed=seed)
            if t.section.kind in solved:
                continue
            for _ in range(4):
                r = t.step(t.oracle())
                if r.terminated:
                    break
            assert r.reward > 0 and t.inserted(), t.section
            solved.add(t.section.kind)
            if solved == set(fam.PEG_SECTIONS):
                break
    finally:
        t.close()
    assert solved == set(fam.PEG_SECTIONS)


@pytest.mark.parametrize(
    ("name", "seeds"),
    [
        # validation-stream scenes where a distractor lies on the target a
        # distractor-blind oracle would choose first
        ("cubes-in-row", (1753845716, 1960581946, 1510099527)),
        ("block-align", (1510099527, 1102937178)),
    ],
)
def test_the_oracle_plans_around_distractors(name: str, seeds: tuple[int, ...]) -> None:
    t = make_task(name, objects="unseen", size_jitter=S, distractors=2)
    assert isinstance(t, SimTask)
    try:
        for seed in seeds:
            t.reset(seed=seed)
            for _ in range(t.cfg.max_steps):
                r = t.step(t.oracle())
                if r.terminated:
                    break
            assert r.reward > 0, seed
    finally:
        t.close()


# -- bad values; the command line ----------------------------------------------------


@pytest.mark.parametrize(
    "options",
    [{"objects": "novel"}, {"size_jitter": -0.1}, {"size_jitter": fam.SIZE_JITTER_LIMIT}],
    ids=str,
)
def test_bad_values_are_refused(options: dict[str, object]) -> None:
    with pytest.raises(TaskConfigError):
        make_task("stack-3", physics=False, **options)


def test_the_largest_jitter_below_the_limit_is_accepted() -> None:
    make_task("stack-3", physics=False, size_jitter=math.nextafter(fam.SIZE_JITTER_LIMIT, 0))


def test_cli_flags_reach_the_task_and_the_twin() -> None:
    from cli.main import build_parser
    from cli.options import task_options
    from cli.robot import _config

    p = build_parser()
    a = p.parse_args(["eval", "--task", "stack-3", "--objects", "unseen", "--size-jitter", "0.15"])
    assert task_options(a) == {"objects": "unseen", "size_jitter": 0.15}
    a = p.parse_args(
        ["robot", "--server", "http://h:1", "--backend", "sim", "--task", "stack-3"]
        + ["--objects", "unseen", "--size-jitter", "0.15", "--sensor", "calibration"]
    )
    options = _config(a).task_options
    assert options["objects"] == "unseen" and options["size_jitter"] == 0.15
    assert options["sensor"] == "calibration"
    for command in ("eval", "robot"):
        sub = p._subparsers._group_actions[0].choices[command]  # type: ignore[union-attr]
        sensor = next(x for x in sub._actions if x.dest == "sensor")
        assert tuple(sensor.choices) == tuple(SENSORS)


@pytest.mark.parametrize(
    "argv",
    [
        ["eval", "--task", "stack-3", "--objects", "novel"],
        ["eval", "--task", "stack-3", "--size-jitter", "0.5"],
        ["eval", "--task", "stack-3", "--size-jitter", "x"],
        ["robot", "--server", "http://h:1", "--backend", "sim", "--task", "t"]
        + ["--size-jitter", "-1"],
    ],
    ids=lambda v: " ".join(v[-2:]),
)
def test_cli_refuses_bad_values(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    from cli.main import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and argv[-2] in err[0]


def test_cli_refuses_unseen_objects_for_training_and_the_arm(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from cli.main import main

    assert main(["train", "--task", "stack-3", "--objects", "unseen", "--out", "x"]) == 2
    assert "held out" in capsys.readouterr().err
    argv = ["robot", "--server", "http://h:1", "--backend", "ur", "--robot-ip", "1.2.3.4"]
    assert main([*argv, "--task", "stack-3", "--objects", "unseen"]) == 2
    assert "--backend sim" in capsys.readouterr().err
    argv = ["eval", "--task", "grid-disk-3", "--policy", "oracle", "--size-jitter", "0.1"]
    assert main(argv) == 2
    assert "takes no --size-jitter" in capsys.readouterr().err
