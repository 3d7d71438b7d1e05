"""Checkpoints: safetensors + JSON metadata, round trip, and no unpickling ever."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from shared.abstraction import AbstractState
from shared.heightmap import HeightmapContract
from shared.learning.checkpoint import (
    CheckpointError,
    CheckpointMeta,
    load_model,
    read_checkpoint,
    save_checkpoint,
)
from shared.learning.configs import ConvConfig
from shared.learning.qmodels import state_batch
from shared.learning.spec import ModelSpec
from shared.tasks.grid_disk import GridDisk, GridDiskConfig


def _model_and_meta(algo: str, k: int = 1, eta: float = 0.0):  # type: ignore[no-untyped-def]
    torch.manual_seed(3)
    env = GridDisk(GridDiskConfig(size=4))
    obs = env.reset(seed=1)
    hm = obs.heightmap
    image = HeightmapContract.of(hm)
    cfg = ConvConfig()
    spec = ModelSpec(algo, env.lattice, image, env.crop_size, k, cfg, 0.0, eta)
    model = spec.build()
    meta = CheckpointMeta(spec=spec, task=env.name, step=12, episodes=3)
    return env, obs, model, meta


@pytest.mark.parametrize(
    "algo,k,eta", [("deictic", 1, 0.0), ("deictic", 2, 0.0), ("dqn", 1, 0.0), ("deictic", 1, 0.3)]
)
def test_round_trip_gives_identical_q(tmp_path: Path, algo: str, k: int, eta: float) -> None:
    env, obs, model, meta = _model_and_meta(algo, k, eta)
    path = tmp_path / "c.safetensors"
    save_checkpoint(path, model, meta)
    assert [p.name for p in tmp_path.iterdir()] == ["c.safetensors"]  # no temp file left
    loaded, meta2 = load_model(path)
    assert meta2 == meta
    held = torch.zeros(9, 9).numpy() if k == 2 else None
    batch = state_batch([obs], [AbstractState(0.0, held)], torch.device("cpu"))
    torch.testing.assert_close(loaded.all_q(batch), model.all_q(batch), rtol=0, atol=0)
    assert loaded.lattice.same_as(env.lattice)


def test_metadata_is_plain_json_in_the_header(tmp_path: Path) -> None:
    _, _, model, meta = _model_and_meta("deictic")
    path = tmp_path / "c.safetensors"
    save_checkpoint(path, model, meta)
    header_len = int.from_bytes(path.read_bytes()[:8], "little")
    header = json.loads(path.read_bytes()[8 : 8 + header_len])
    d = json.loads(header["__metadata__"]["deictic"])
    for key in (
        "algo",
        "task",
        "network",
        "lattice",
        "crop_size",
        "step",
        "code_version",
        "heightmap",
        "k",
    ):
        assert key in d


class _Boom:
    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (Path("/tmp/deictic-pwned").touch, ())


def test_pickles_are_refused_and_never_run(tmp_path: Path) -> None:
    evil = tmp_path / "evil.safetensors"
    evil.write_bytes(pickle.dumps(_Boom()))
    with pytest.raises(CheckpointError, match="not a safetensors"):
        read_checkpoint(evil)
    assert not Path("/tmp/deictic-pwned").exists()
    legacy = tmp_path / "legacy.pt"
    torch.save({"w": torch.zeros(2)}, legacy)
    with pytest.raises(CheckpointError):
        load_model(legacy)


def test_missing_truncated_and_mismatched_files(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="does not exist"):
        read_checkpoint(tmp_path / "nope.safetensors")
    _, _, model, meta = _model_and_meta("deictic")
    good = tmp_path / "good.safetensors"
    save_checkpoint(good, model, meta)
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(good.read_bytes()[:-100])
    with pytest.raises(CheckpointError):
        load_model(cut)
    bare = tmp_path / "bare.safetensors"
    save_file({"w": torch.zeros(2)}, str(bare))
    with pytest.raises(CheckpointError, match="no deictic metadata"):
        load_model(bare)
    wrong = tmp_path / "wrong.safetensors"
    save_file({"w": torch.zeros(2)}, str(wrong), metadata={"deictic": meta.to_json()})
    with pytest.raises(CheckpointError, match="does not match"):
        load_model(wrong)
    future = tmp_path / "future.safetensors"
    d = json.loads(meta.to_json()) | {"format_version": 99}
    save_file({"w": torch.zeros(2)}, str(future), metadata={"deictic": json.dumps(d)})
    with pytest.raises(CheckpointError, match="format"):
        load_model(future)


def test_a_blind_dense_checkpoint_is_refused_not_misread(tmp_path: Path) -> None:
    """Checkpoints of the old dense network (valid convolutions on a 24 px crop, which saw
    rows and columns 0-16 only) have the same tensor shapes as a 17 px network's, so only
    the metadata can tell: loading one names the blind rows and the size to retrain at."""
    from shared.heightmap import centred_origin
    from shared.lattice import Lattice

    image = HeightmapContract((100, 100), 0.005, centred_origin((100, 100), 0.005))
    lattice = Lattice.rotated_grid(5, 5, 0.105, 2)
    cfg = ConvConfig(valid=True)
    same_shapes = ModelSpec("deictic", lattice, image, 17, 1, cfg).build()
    meta = CheckpointMeta(
        spec=ModelSpec("deictic", lattice, image, 24, 1, cfg),
        task="block-align",
        step=0,
        episodes=0,
        task_options={"stage": 1, "rotated_lattice": True},
    )
    path = tmp_path / "old.safetensors"
    save_checkpoint(path, same_shapes, meta)
    with pytest.raises(CheckpointError, match="sees rows 0-16 of a 24 px side.*is 26"):
        load_model(path)
