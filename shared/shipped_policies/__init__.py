"""The policies that ship with the project: one checkpoint per task, each with its card.

``<task>.safetensors`` is the policy a run of the task's recipe chose on validation
episodes, with a model card in its metadata (``CheckpointMeta.card``: task, stage,
recipe, seed, training command, code version and its success on held-out test
episodes with a 95% interval). ``deictic serve --task T`` serves it, ``deictic eval
--task T`` evaluates it, ``GET /v1/policy`` returns its card. Made by
``benchmarks/paper_tasks.py`` (block-align: ``benchmarks/block_align.py``), with
:func:`shared.learning.checkpoint.with_card`.
"""

from __future__ import annotations

from pathlib import Path

POLICY_DIR = Path(__file__).resolve().parent


def shipped_tasks() -> list[str]:
    """The tasks a policy ships for, sorted."""
    return sorted(p.stem for p in POLICY_DIR.glob("*.safetensors"))


def shipped_policy(task: str) -> Path:
    """The shipped checkpoint of ``task``; LookupError naming those there are if none."""
    path = POLICY_DIR / f"{task}.safetensors"
    if not path.is_file():
        there = ", ".join(shipped_tasks()) or "none"
        raise LookupError(f"no policy ships for {task!r} (shipped: {there})")
    return path
