"""The cell's spool: episodes on disk until acknowledged, one identity across restarts."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from shared.spool import IDENTITY, Spool, SpoolError


def test_a_spool_keeps_its_identity_and_its_pending_episodes_across_restarts(
    tmp_path: Path,
) -> None:
    s = Spool(tmp_path, "cell-a")
    for seq in range(3):
        assert s.reserve() == seq
        s.put(seq, f"episode {seq}".encode())
    s.drop(1)
    again = Spool(tmp_path, "cell-a")
    assert again.incarnation == s.incarnation
    assert again.reserve() == 3
    assert again.seqs() == [0, 2]
    assert again.read(2) == b"episode 2"


def test_a_crash_between_an_episode_and_the_identity_never_reuses_its_seq(
    tmp_path: Path,
) -> None:
    s = Spool(tmp_path, "cell-a")
    s.put(0, b"zero")
    doc = json.loads((tmp_path / IDENTITY).read_text())
    (tmp_path / IDENTITY).write_text(json.dumps({**doc, "next_seq": 0}))  # as if killed
    assert Spool(tmp_path, "cell-a").reserve() == 1


def test_a_spool_refuses_another_cell_a_damaged_identity_and_out_of_order_puts(
    tmp_path: Path,
) -> None:
    s = Spool(tmp_path, "cell-a")
    with pytest.raises(SpoolError, match="next one"):
        s.put(5, b"x")
    with pytest.raises(SpoolError, match="spool of 'cell-a'"):
        Spool(tmp_path, "cell-b")
    (tmp_path / IDENTITY).write_text("{not json")
    with pytest.raises(SpoolError, match="not a spool identity"):
        Spool(tmp_path, "cell-a")
