"""The one description of a Q-model: everything needed to build it and to check its input.

:class:`ModelSpec` is what the trainer, the Zenoh actor, the checkpoint loader
and the policy server build their model from (:meth:`ModelSpec.build`), and
:func:`evaluator` is the one call that gives the fastest exact evaluator of a
built model on its lattice (dense convolution where it applies, the model
itself otherwise). A checkpoint's metadata is a spec plus counters
(:mod:`shared.learning.checkpoint`); the weights message on the wire carries a
spec as a typed field (``workers.wire.WeightsMeta``).

It is a pydantic dataclass: built from JSON (``from_dict``, or as a field of a
pydantic model) it is validated, and ``to_dict`` gives the JSON form, whose
keys are those of the checkpoint metadata since format 1.
"""

from __future__ import annotations

from dataclasses import fields, replace
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, ConfigDict, PlainSerializer, ValidationError
from pydantic.dataclasses import dataclass as checked_dataclass

from shared.heightmap import HeightmapContract
from shared.lattice import Lattice
from shared.learning.configs import ConvConfig
from shared.learning.dense import DenseDeicticQ
from shared.learning.networks import DeicticQNet
from shared.learning.qmodels import ALGOS, CellQ, DeicticQ, FlatQ, HierarchicalQ, QFunction

Evaluator = QFunction | DenseDeicticQ
"""What scores every lattice action: a Q-function, or its exact dense evaluation."""


def _from_json(cls: Any) -> BeforeValidator:
    return BeforeValidator(lambda v: v if isinstance(v, cls) else cls.from_dict(v))


LatticeField = Annotated[
    Lattice, _from_json(Lattice), PlainSerializer(lambda v: v.to_dict(), return_type=dict)
]
ConvField = Annotated[
    ConvConfig, _from_json(ConvConfig), PlainSerializer(lambda v: v.to_dict(), return_type=dict)
]


@checked_dataclass(frozen=True, config=ConfigDict(extra="forbid", arbitrary_types_allowed=True))
class ModelSpec:
    """A Q-model's architecture, lattice, input contract and masks (no weights)."""

    algo: str
    """'deictic' (Q' over deictic patches) or 'dqn' (the flat dueling baseline)."""
    lattice: LatticeField
    """The actions the model scores."""
    heightmap: HeightmapContract
    """The heightmap grid it reads."""
    crop_size: int
    """Side of the deictic patch in pixels."""
    k: int
    """History length of the abstract state (Eq. 3): 1, or 2 with the held patch."""
    network: ConvField
    """The convolutional network's shape."""
    min_patch_height: float = 0.0
    """Height heuristic threshold in metres (0: off)."""
    hierarchy_eta: float = 0.0
    """Fraction of positions the Q1'/Q2' hierarchy examines (0: no hierarchy)."""
    hand_mask: bool = False
    """Only picks with an empty hand and places holding (qmodels.hand_keep)."""
    cell_search: bool = False
    """A cell value Q'_c of its own ranks the lattice, and Q' scores exact poses
    (qmodels.CellQ)."""

    def check(self) -> None:
        """ValueError (one line) when the settings cannot make a model."""
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; choose from {ALGOS}")
        if self.k not in (1, 2):
            raise ValueError(f"k must be 1 or 2, got {self.k}")
        if self.algo == "dqn":
            if self.k != 1:
                raise ValueError("the flat DQN baseline sees the whole image; use k = 1")
            if self.min_patch_height > 0 or self.hierarchy_eta > 0:
                raise ValueError(
                    "the height heuristic and the hierarchy need deictic patches; "
                    "the flat DQN has none"
                )
            if self.network.fovea:
                raise ValueError("a foveated patch is a deictic patch; the flat DQN has none")
            if self.network.symmetric:
                raise ValueError("gripper symmetry turns deictic patches; the flat DQN has none")
        if self.cell_search and (self.algo != "deictic" or self.hierarchy_eta > 0):
            raise ValueError("the cell search is a deictic Q's, without the Q1'/Q2' hierarchy")
        if self.hierarchy_eta > 0 and self.network.fovea:
            raise ValueError("the Q1'/Q2' hierarchy does not take a foveated patch")

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (checkpoint metadata keys)."""
        return {
            "algo": self.algo,
            "lattice": self.lattice.to_dict(),
            "heightmap": self.heightmap.to_dict(),
            "crop_size": self.crop_size,
            "k": self.k,
            "network": self.network.to_dict(),
            "min_patch_height": self.min_patch_height,
            "hierarchy_eta": self.hierarchy_eta,
            "hand_mask": self.hand_mask,
            "cell_search": self.cell_search,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelSpec:
        """The spec a JSON object describes; ValueError (one line) when it cannot."""
        try:
            spec = cls(**d)
        except ValidationError as e:
            raise ValueError(
                "; ".join(f"{'.'.join(map(str, x['loc']))}: {x['msg']}" for x in e.errors())
            ) from None
        except TypeError as e:
            raise ValueError(str(e)) from None
        spec.check()
        return spec

    def same_as(self, other: ModelSpec) -> bool:
        """Both describe the same model (lattices compared action by action)."""
        return all(
            getattr(self, f.name) == getattr(other, f.name)
            for f in fields(self)
            if f.name != "lattice"
        ) and self.lattice.same_as(other.lattice)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ModelSpec) and self.same_as(other)

    def __hash__(self) -> int:
        return hash((self.algo, self.heightmap, self.crop_size, self.k, self.lattice.size))

    def on(self, lattice: Lattice, heightmap: HeightmapContract) -> ModelSpec:
        """The same model on another lattice and heightmap grid (a curriculum stage)."""
        return replace(self, lattice=lattice, heightmap=heightmap)

    def build(self) -> QFunction:
        """A fresh, trainable Q-function with random weights."""
        self.check()
        n_eff = len(self.lattice.effectors)
        if self.algo == "dqn":
            return FlatQ(self.lattice, self.heightmap, self.network, self.hand_mask)
        net = DeicticQNet(self.crop_size, self.k, n_eff, self.network)
        q = DeicticQ(
            net, self.lattice, self.heightmap, self.crop_size, self.min_patch_height, self.hand_mask
        )
        if self.hierarchy_eta > 0:
            q1 = DeicticQNet(self.crop_size, self.k, n_eff, self.network)
            return HierarchicalQ(q, q1, self.hierarchy_eta)
        if self.cell_search:
            return CellQ(q, DeicticQNet(self.crop_size, self.k, n_eff, self.network))
        return q


def evaluator(model: QFunction) -> Evaluator:
    """The fastest exact evaluator of ``model`` on its lattice.

    A deictic Q' with valid convolutions on a rotated-grid lattice is scored by
    dense convolution (the same values, :mod:`shared.learning.dense`); anything
    else is scored by the model itself (crop-and-batch, or the flat network).
    """
    if isinstance(model, DeicticQ) and DenseDeicticQ.applies(model):
        return DenseDeicticQ(model)
    if isinstance(model, CellQ) and DenseDeicticQ.applies(model.cell):
        model.search_with(DenseDeicticQ(model.cell))
    return model


def trainable(model: Evaluator) -> QFunction:
    """The Q-function behind an evaluator: what holds the weights and is saved."""
    return model.q if isinstance(model, DenseDeicticQ) else model


def evaluation_name(model: Evaluator) -> Literal["dense", "crop-and-batch", "flat"]:
    """'dense', 'crop-and-batch' or 'flat': how ``model`` scores its lattice."""
    if isinstance(model, DenseDeicticQ) or (
        isinstance(model, CellQ) and isinstance(model.search, DenseDeicticQ)
    ):
        return "dense"
    return "flat" if isinstance(model, FlatQ) else "crop-and-batch"
