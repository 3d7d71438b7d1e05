"""shared.procfs.keep_freed_memory: a batched dense pass stops page-faulting its buffers.

Each arm runs in its own interpreter: the allocator's settings last for the process."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

PASSES = """
import resource, sys, torch
from shared.heightmap import HeightmapContract, centred_origin
from shared.lattice import Lattice
from shared.learning.configs import ConvConfig
from shared.learning.dense import DenseDeicticQ, dense_network
from shared.learning.networks import DeicticQNet
from shared.learning.qmodels import DeicticQ, StateBatch
from shared.procfs import keep_freed_memory

torch.set_num_threads(1)
if sys.argv[1] == "kept":
    assert keep_freed_memory()
lattice = Lattice.rotated_grid(29, 29, 0.015, 16)
grid = HeightmapContract((100, 100), 0.005, centred_origin((100, 100), 0.005))
cfg, crop = dense_network(ConvConfig(), 24)
dense = DenseDeicticQ(DeicticQ(DeicticQNet(crop, 1, 2, cfg), lattice, grid, crop))
states = StateBatch(torch.rand(4, 100, 100) * 0.08, torch.zeros(4), None)
with torch.inference_mode():
    dense.all_q(states)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(3):
        dense.all_q(states)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def minor_faults(arm: str) -> int:
    """Minor page faults of three dense passes of 4 states (block-align stage 8)."""
    out = subprocess.run(
        [sys.executable, "-c", PASSES, arm], cwd=ROOT, capture_output=True, text=True, check=True
    )
    return int(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_kept_heap_stops_refaulting_a_batched_pass() -> None:
    default, kept = minor_faults("default"), minor_faults("kept")
    # Measured: 81,000-89,000 faults by default (the buffers mapped anew each pass)
    # against 9,073 kept.
    assert kept * 3 < default, (kept, default)
