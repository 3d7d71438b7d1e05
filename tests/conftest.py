"""Test-wide settings: one torch thread, as the 2-core CI machine prefers for tiny nets."""

import os

import torch

torch.set_num_threads(1)


def live(var: str) -> bool:
    """Whether a live test may change the machine outside the repository (install system
    packages, start daemons, add network namespaces): ``var=1`` asks for it, ``var=0``
    turns it off, and with ``var`` unset it runs only in CI (``CI=true``)."""
    asked = os.environ.get(var, "").strip().lower()
    if asked:
        return asked not in ("0", "false", "no", "off")
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def live_only(var: str, what: str, changes: str):  # type: ignore[no-untyped-def]
    """The skip mark of a live test (:func:`live`): its reason names the command that
    runs it and what that changes on the machine."""
    import pytest

    return pytest.mark.skipif(
        not live(var),
        reason=f"live {what} test: run with {var}=1 make test ({changes}); CI=true runs it",
    )


def quick_run(out, task, **settings):  # type: ignore[no-untyped-def]
    """A test's training config: CPU, no progress bar, one closing evaluation of 50
    episodes unless ``settings`` say otherwise."""
    from workers.config import TrainConfig

    base = {"device": "cpu", "progress": False, "eval_every": 0, "eval_episodes": 50}
    return TrainConfig(task=task, out=out, **{**base, **settings})


def frozen_sources(tmp_path):  # type: ignore[no-untyped-def]
    """A copy of the hashed sources and the benchmarks under ``tmp_path/src``, and the
    environment that runs it (PYTHONPATH before the editable install): a release refuses
    a tree that changes under it, and this one may be edited meanwhile."""
    import os
    import shutil
    from pathlib import Path

    from shared.code_hash import HASHED_DIRS, ROOT

    src = Path(tmp_path) / "src"
    for pkg in (*HASHED_DIRS, "benchmarks"):
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__", "out"))
    return src, {**os.environ, "PYTHONPATH": str(src)}
