"""Every random stream of a run, derived from its one ``--seed``.

Two runs with the same seed make the same random choices: the same episode
start states, exploration, replay samples and initial weights, on one process
or many. Streams are told apart by name, through numpy's ``SeedSequence``, so
adding a stream never shifts another.

Episode start states come from four seed streams that never overlap
(docs/evaluation.md): ``train`` (training episodes), ``validation`` (the
periodic evaluations a run uses to choose the policy it ships), ``test``
(held-out figures during development) and ``final`` (the release figures,
read only by ``benchmarks/release.py`` on the sealed ``final`` split). Each
lives in its own range of reset seeds, so no test or final scene is ever a
training or validation scene, whatever the run seeds.
"""

from __future__ import annotations

import zlib

import numpy as np

STREAMS = ("train", "validation", "test", "final")
"""The episode seed streams, in the order of their ranges."""
SPAN = 1_000_000_000
"""Reset seeds of stream i lie in [i * SPAN, (i + 1) * SPAN)."""


def _key(name: str) -> int:
    return zlib.crc32(name.encode())


def sequence(run_seed: int, purpose: str, *index: int) -> np.random.SeedSequence:
    """The seed sequence of ``purpose`` (and optional indices) in run ``run_seed``."""
    if run_seed < 0:
        raise ValueError(f"seeds are >= 0, got {run_seed}")
    return np.random.SeedSequence([run_seed, _key(purpose), *index])


def generator(run_seed: int, purpose: str, *index: int) -> np.random.Generator:
    """A numpy generator for ``purpose``: e.g. 'explore', 'replay', ('worker', i)."""
    return np.random.default_rng(sequence(run_seed, purpose, *index))


def int_seed(run_seed: int, purpose: str, *index: int) -> int:
    """A 63-bit integer seed for ``purpose`` (torch's manual_seed, a worker's --seed)."""
    return int(sequence(run_seed, purpose, *index).generate_state(1, np.uint64)[0] >> 1)


def episode_seed(run_seed: int, stream: str, index: int) -> int:
    """The reset seed of episode ``index`` of ``stream`` in run ``run_seed``."""
    if stream not in STREAMS:
        raise ValueError(f"unknown seed stream {stream!r}; choose from {STREAMS}")
    state = sequence(run_seed, f"episodes/{stream}", index).generate_state(1, np.uint64)[0]
    return STREAMS.index(stream) * SPAN + int(state % SPAN)


def episode_seeds(run_seed: int, stream: str, n: int, start: int = 0) -> list[int]:
    """Reset seeds of episodes ``start`` .. ``start + n - 1`` of ``stream``."""
    return [episode_seed(run_seed, stream, i) for i in range(start, start + n)]


def stream_of(reset_seed: int) -> str:
    """Which stream a reset seed belongs to."""
    i = reset_seed // SPAN
    if not 0 <= i < len(STREAMS):
        raise ValueError(f"{reset_seed} is in no seed stream")
    return STREAMS[i]


def in_stream(reset_seed: int, stream: str) -> bool:
    """Whether ``reset_seed`` lies in ``stream``'s range of reset seeds."""
    i = STREAMS.index(stream)
    return i * SPAN <= reset_seed < (i + 1) * SPAN
