"""The repository stays lean: what git tracks is code, docs, summaries and the shipped
policies, never run artefacts (issue 30).

- No tracked file is over 2 MiB, except the shipped policies' checkpoints.
- No tracked path is resume state (``progress_state*``, ``progress_replay*``,
  ``learner_state*``, replay buffers, a run's ``progress.json``) or a per-step picture
  (a robot test's ``heightmaps/``, ``episode*_step*.png``), outside ``tests/data``.
  A run that is unfinished and must go on in another session may keep its resume state
  while it runs: name its folder in ``UNFINISHED_RUNS`` and take it out when the run ends.
- The tracked tree (``git ls-files`` sizes summed) is at most 25 MiB. An unfinished run's
  folder counts toward neither size limit while it is named there (a release in parts
  keeps every seed's resume state and checkpoint until its last part), and a name there
  must be a tracked folder, so one left behind after its run ended fails.

Each test skips, saying why, outside a git checkout of the project (an unpacked sdist).
"""

from __future__ import annotations

import fnmatch
import os
import shutil
import subprocess
from pathlib import Path, PurePosixPath

import pytest

ROOT = Path(__file__).resolve().parents[1]
MiB = 1024 * 1024
MAX_FILE_BYTES = 2 * MiB
MAX_TREE_BYTES = 25 * MiB
POLICY_DIRS = ("shared/shipped_policies/",)
"""Where the shipped checkpoints live."""
UNFINISHED_RUNS: tuple[str, ...] = ()
"""Run folders (``docs/results/...``) whose resume state may be tracked while they run
(a release in parts, docs/evaluation.md); none now: the release on code 86f98a3ea2b7
(``docs/results/release_runs``) was ended after its part 4 and slimmed."""
RESUME_STATE = (
    "state.safetensors",
    "state_replay.npz",
    "progress_state*",
    "progress_replay*",
    "learner_state*",
    "replay.safetensors",
    "replay*.npz",
)
"""Names of resume state and replay buffers, anywhere outside ``tests/data``."""
RESULTS = "docs/results/"
RESULTS_RESUME_STATE = ("progress.json",)
"""Resume state by a name that is too plain to refuse outside a run folder."""
STEP_PICTURES = ("episode*_step*.png",)


def tracked() -> list[str]:
    """The paths git tracks in the project's checkout (relative, POSIX); skip outside one."""
    if shutil.which("git") is None:
        pytest.skip("git is not installed, so there is no tracked tree to check")
    top = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--show-toplevel"],
        capture_output=True,
        text=True,
        check=False,
    )
    if top.returncode != 0:
        pytest.skip(f"{ROOT} is not a git checkout: {top.stderr.strip()}")
    if Path(top.stdout.strip()).resolve() != ROOT:
        pytest.skip(f"{ROOT} is not the top of its git checkout ({top.stdout.strip()})")
    out = subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", "-z"], capture_output=True, check=True
    ).stdout
    return [p for p in out.decode().split("\0") if p]


def unfinished(path: str) -> bool:
    """Whether ``path`` lies in a run folder named in ``UNFINISHED_RUNS``."""
    return any(path.startswith(run.rstrip("/") + "/") for run in UNFINISHED_RUNS)


def size(path: str) -> int:
    """Bytes of a tracked path in the work tree (a link's own size; 0 once deleted)."""
    try:
        return os.lstat(ROOT / path).st_size
    except FileNotFoundError:
        return 0


def is_run_artefact(path: str) -> bool:
    """Resume state, a replay buffer or a per-step picture, by its name and folder."""
    p = PurePosixPath(path)
    if path.startswith("tests/data/"):
        return False
    if any(fnmatch.fnmatch(p.name, pat) for pat in STEP_PICTURES) or "heightmaps" in p.parts[:-1]:
        return True
    if unfinished(path):
        return False
    if path.startswith(RESULTS) and p.name in RESULTS_RESUME_STATE:
        return True
    return any(fnmatch.fnmatch(p.name, pat) for pat in RESUME_STATE)


@pytest.mark.parametrize(
    ("path", "artefact"),
    [
        ("docs/results/paper_tasks/runs/stack-3/deictic-seed0/progress_state.safetensors", True),
        ("docs/results/x/runs/a/progress_replay.npz", True),
        ("runs/a/learner_state.safetensors", True),
        ("docs/results/x/replay.safetensors", True),
        ("docs/results/x/progress.json", True),
        ("docs/results/x/robot_test/heightmaps/episode003_step02.png", True),
        ("docs/results/x/robot_test/heightmaps/view.png", True),
        ("tests/data/replay_small.npz", False),
        ("docs/results/x/metrics.csv", False),
        ("docs/results/compose_learning/progress.csv", False),
        ("docs/results/replay_precision/runs.csv", False),
        ("shared/learning/replay.py", False),
        ("docs/results/x/curve.png", False),
    ],
)
def test_run_artefacts_are_told_from_summaries_by_name(path: str, artefact: bool) -> None:
    assert is_run_artefact(path) is artefact


def test_no_tracked_file_is_over_2_mib_outside_the_shipped_policies() -> None:
    big = {
        p: size(p)
        for p in tracked()
        if not p.startswith(POLICY_DIRS) and not unfinished(p) and size(p) > MAX_FILE_BYTES
    }
    assert big == {}, (
        f"tracked files over {MAX_FILE_BYTES // MiB} MiB (run artefacts belong in an "
        f"ignored folder, shipped checkpoints in {' or '.join(POLICY_DIRS)}): {big}"
    )


def test_no_tracked_path_is_resume_state_or_a_per_step_picture() -> None:
    found = [p for p in tracked() if is_run_artefact(p)]
    assert found == [], (
        f"{len(found)} tracked run artefacts (resume state, replay buffers, per-step "
        f"pictures; `git rm` them, or name an unfinished run in UNFINISHED_RUNS): {found[:20]}"
    )


def test_the_tracked_tree_is_at_most_25_mib() -> None:
    paths = [p for p in tracked() if not unfinished(p)]
    total = sum(size(p) for p in paths)
    largest = sorted(paths, key=size, reverse=True)[:10]
    assert total <= MAX_TREE_BYTES, (
        f"the tracked tree is {total / MiB:.1f} MiB, over {MAX_TREE_BYTES // MiB} MiB; "
        f"largest: {[(p, size(p)) for p in largest]}"
    )


def test_every_unfinished_run_named_is_a_tracked_folder() -> None:
    paths = tracked()
    gone = [run for run in UNFINISHED_RUNS if not any(p.startswith(run + "/") for p in paths)]
    assert gone == [], (
        f"UNFINISHED_RUNS names folders that track nothing (their runs ended: take them out): "
        f"{gone}"
    )
