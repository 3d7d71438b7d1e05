"""The code hash: which version of the sources that decide a figure made it.

A figure depends on the code that trained the policy, simulated its episodes and
served its answers, and on the recipes and stage tables that code reads. The code
hash is the SHA-256 of those files (:data:`HASHED`): each file's path relative to
the repository root, a NUL, the SHA-256 of its bytes and a newline, over the files
in sorted path order. Paths count, so moving a file changes the hash; bytes count,
so a comment does too (the hash cannot tell which edits matter, and must not guess).
Left out: caches and the shipped policies' checkpoints (shipping a release's
policies must not change the hash the release was measured on).

Every training run records it in ``settings.json`` (``workers.run_log``), and
``benchmarks/release.py`` reuses a run or a result only when its recorded hash is
this tree's. It is also the key that unseals the ``final`` split
(:func:`check_release_key`).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
"""The repository (or installed tree) root: the folder that holds ``shared/``."""
HASHED_DIRS = ("shared", "workers", "server", "robot_client", "cli")
"""Packages whose sources decide training, simulation, serving and the product path."""
HASHED_SUFFIXES = (".py", ".toml", ".json")
"""Python sources, recipes (``workers/recipes/*.toml``), stage tables
(``shared/tasks/curricula/*.json``) and the sim calibration."""
EXCLUDED_PARTS = ("__pycache__", "shipped_policies")
RELEASE_KEY_ENV = "DEICTIC_RELEASE_KEY"
"""The environment variable through which ``benchmarks/release.py`` hands the release
key to ``deictic robot`` (read once, in ``cli``): the only way to the final split."""


class SealedSplit(ValueError):
    """The ``final`` split was asked for without the release key."""


def hashed_files(root: Path = ROOT) -> list[Path]:
    """The files the code hash covers under ``root``, in sorted path order."""
    files = [
        p
        for d in HASHED_DIRS
        for p in (root / d).rglob("*")
        if p.is_file()
        and p.suffix in HASHED_SUFFIXES
        and not any(part in EXCLUDED_PARTS for part in p.relative_to(root).parts)
    ]
    return sorted(files, key=lambda p: p.relative_to(root).as_posix())


def code_hash(root: Path = ROOT) -> str:
    """The SHA-256 (hex) of the sources under ``root`` (module docstring)."""
    h = hashlib.sha256()
    for p in hashed_files(root):
        digest = hashlib.sha256(p.read_bytes()).hexdigest()
        h.update(f"{p.relative_to(root).as_posix()}\0{digest}\n".encode())
    return h.hexdigest()


def check_release_key(key: str | None) -> None:
    """Refuse the ``final`` split unless ``key`` is this tree's code hash.

    The key is the code hash itself, so a key left behind in a shell stops working
    at the next source edit, and a release can only measure the code it reports.
    """
    if not key:
        raise SealedSplit(
            "split 'final' is sealed: only benchmarks/release.py reads it (docs/evaluation.md)"
        )
    if key != code_hash():
        raise SealedSplit(
            "split 'final' is sealed: the release key is not this tree's code hash "
            "(the sources changed since the release began; docs/evaluation.md)"
        )
