"""One servable policy: a validated checkpoint, its evaluator and the act computation.

Validation happens before a policy can be swapped in: the file loads with no
unpickling (shared.learning.checkpoint), its metadata is a consistent lattice
and heightmap contract, and a probe forward pass gives finite values. /v1/act
scores every lattice action with the exact dense evaluation
(shared.learning.dense) when the checkpoint allows it and says so otherwise,
then poses the best actions and mints the state tokens they would leave.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray

from server.batching import Batcher
from server.state_token import HandState, StateTokenCodec, contract_id
from shared.abstraction import SUPPORTED_K, action_patch
from shared.api import (
    MAX_SIDE,
    ActionChoice,
    ActResponse,
    ApiError,
    CanaryRollback,
    LiveRecord,
    OutcomeReport,
    PolicyInfo,
)
from shared.footprint import Footprint, held_below, pick_height, place_height
from shared.heightmap import Heightmap
from shared.lattice import ON_LATTICE, Action, Lattice, index_to_action, pose_offset
from shared.learning.checkpoint import (
    CheckpointError,
    CheckpointMeta,
    load_model,
    read_checkpoint,
)
from shared.learning.configs import RefineConfig
from shared.learning.dense import DenseDeicticQ
from shared.learning.qmodels import ALGOS, CellQ, DeicticQ, FlatQ, QFunction, StateBatch
from shared.learning.refine import Refined, deictic_of, refine
from shared.learning.spec import Evaluator, evaluation_name, evaluator

log = logging.getLogger("deictic.server")

Evaluation = Literal["dense", "crop-and-batch", "flat"]
_DECLARED = ("algo", "task", "k", "crop_size", "step", "episodes", "code_version")
"""Checkpoint metadata that ``GET /v1/policy`` reports as the file declares it."""


class PolicyRejected(ApiError):
    """A checkpoint that must not be served: bad_checkpoint, bad_contract or probe_failed."""


class ActInputError(ApiError):
    """A request that does not fit the serving policy: contract_mismatch, state_token_*."""


@dataclass(frozen=True)
class ActInput:
    """A parsed /v1/act request, whichever its encoding."""

    image: NDArray[np.float32]
    pixel_size: float
    origin: tuple[float, float]
    holding: bool
    state_token: str | None
    top_k: int
    outcome: OutcomeReport | None = None
    """How the cell's previous episode ended, if the request reports it (the canary's)."""


@dataclass(frozen=True)
class Runtime:
    """Where and how every version the server loads computes."""

    device: torch.device
    gate: threading.Semaphore
    """Forward passes allowed at once, over all policies (``inference_concurrency``)."""
    max_batch: int = 1
    """Most concurrent requests scored in one forward pass (1: none batched;
    server.batching)."""
    on_pass: Callable[[int], None] | None = None
    """Told the size of each forward pass (metrics)."""
    refine: RefineConfig | None = None
    """The best answer searched between lattice poses (shared.learning.refine); None
    answers the lattice's best."""


class ServedModel:
    """A validated checkpoint ready to answer /v1/act; immutable once built."""

    def __init__(
        self, model: QFunction, meta: CheckpointMeta, digest: str, serial: int, runtime: Runtime
    ) -> None:
        self.meta = meta
        self.version = digest
        """Content digest of the checkpoint bytes: equal on every replica serving them."""
        self.serial = serial
        self.device = runtime.device
        self.footprint = Footprint()
        self.loaded_at = time.time()
        self.lattice: Lattice = model.lattice
        self.heightmap = meta.spec.heightmap
        """The grid every request's heightmap must be on."""
        self.k, self.crop_size = meta.spec.k, meta.spec.crop_size
        self.contract = contract_id(self.k, self.crop_size, meta.spec.heightmap.to_dict())
        """What this policy's state tokens are bound to (k, crop size, grid)."""
        self._gate = runtime.gate
        self.evaluator: Evaluator = evaluator(model).to(self.device).eval()
        self.evaluation: Evaluation = evaluation_name(self.evaluator)
        self.evaluation_note = _evaluation_note(self.evaluator)
        self.batcher = Batcher(self._forward, self.device, runtime.max_batch, runtime.on_pass)
        """Gathers concurrent requests' states into one pass (server.batching)."""
        self.refine = runtime.refine if deictic_of(self.evaluator) is not None else None
        """The local search /v1/act runs about the lattice's best (None: none, or a model
        without a deictic Q', the flat baseline)."""

    def _forward(self, states: StateBatch) -> torch.Tensor:
        """Q of every action of a batch of states: one gated forward pass."""
        with torch.inference_mode(), self._gate:
            return self.evaluator.all_q(states)

    def info(
        self,
        history: list[str],
        live: list[LiveRecord] | None = None,
        canary_rollback: CanaryRollback | None = None,
    ) -> PolicyInfo:
        """``GET /v1/policy`` of this version, with the store's kept ``history``, the
        versions' ``live`` records and the canary's last rollback."""
        declared = {name: getattr(self.meta, name) for name in _DECLARED}
        lat = self.lattice
        return PolicyInfo(
            **declared,
            version=self.version,
            serial=self.serial,
            evaluation=self.evaluation,
            evaluation_note=self.evaluation_note,
            task_options=dict(self.meta.task_options),
            n_actions=lat.size,
            n_positions=lat.n_positions,
            n_orientations=lat.n_orientations,
            effectors=list(lat.effectors),
            heightmap=self.heightmap,
            loaded_at=self.loaded_at,
            history=history,
            card=self.meta.card,
            refine=self.refine.spec() if self.refine is not None else "off",
            live=live or [],
            canary_rollback=canary_rollback,
        )

    def answer(
        self, inp: ActInput, codec: StateTokenCodec, timing: dict[str, float] | None = None
    ) -> ActResponse:
        """The /v1/act answer: contract checked, hand read from the token, ranked and posed.

        ``timing``, if given, gets the milliseconds of the forward pass (``forward``,
        waiting for the inference gate or a batch included) and of the rest
        (``answer``: contract check, token, top-k, footprint z, minting)."""
        t0 = time.perf_counter()
        if timing is None:
            timing = {}
        h, w = inp.image.shape
        off = self.heightmap.mismatch((int(h), int(w)), inp.pixel_size, inp.origin)
        if off is not None:
            raise ActInputError("contract_mismatch", off)
        hand = None if inp.state_token is None else codec.read(inp.state_token, self.contract)
        ranked = self.act(
            inp.image,
            inp.holding,
            hand,
            inp.top_k,
            lambda s: codec.mint(self.contract, s),
            timing,
        )
        best: dict[str, Any] = ranked[0].model_dump()
        out = ActResponse(**best, policy_version=self.version, top_k=ranked)
        timing["answer"] = (time.perf_counter() - t0) * 1000.0 - timing.get("forward", 0.0)
        return out

    def _arrays(
        self, image: NDArray[np.float32], held: NDArray[np.float32] | None
    ) -> tuple[NDArray[np.float32], NDArray[np.float32] | None]:
        """The image and the held patch a pass reads, contiguous float32; a k = 2 policy
        with nothing held reads an empty patch, a k = 1 one none."""
        h = None
        if self.k == 2:
            h = held if held is not None else np.zeros((self.crop_size,) * 2, np.float32)
            h = np.ascontiguousarray(h, np.float32)
        return np.ascontiguousarray(image, np.float32), h

    def _state(
        self, image: NDArray[np.float32], hand: float, held: NDArray[np.float32] | None
    ) -> StateBatch:
        """One state as a batch of one on the policy's device."""
        return StateBatch(
            torch.from_numpy(image)[None].to(self.device),
            torch.tensor([hand], dtype=torch.float32, device=self.device),
            None if held is None else torch.from_numpy(held)[None].to(self.device),
        )

    def q_values(
        self,
        image: NDArray[np.float32],
        hand: float,
        held: NDArray[np.float32] | None,
        gated: bool = True,
    ) -> torch.Tensor:
        """(n_actions,) Q of every lattice action; masked actions read -inf.

        ``gated`` passes count against the server's inference concurrency; the
        validation probe of a policy not yet serving does not queue behind traffic.
        """
        image, h = self._arrays(image, held)
        if gated and self.batcher.max_batch > 1:
            return self.batcher(image, hand, h)
        states = self._state(image, hand, h)
        if gated:  # unbatched: up to inference_concurrency passes at once
            return self._forward(states)[0].float().cpu()
        with torch.inference_mode():
            return self.evaluator.all_q(states)[0].float().cpu()

    def act(
        self,
        image: NDArray[np.float32],
        holding: bool,
        hand: HandState | None,
        top_k: int,
        mint: Callable[[HandState], str],
        timing: dict[str, float] | None = None,
    ) -> list[ActionChoice]:
        """The ``top_k`` best actions for a checked heightmap, best first (at least one).

        Each carries ``mint`` of the hand state it would leave once executed; the
        forward pass's milliseconds go to ``timing["forward"]`` if given.
        """
        if hand is not None and hand.held is not None and hand.held.shape != (self.crop_size,) * 2:
            raise ActInputError(
                "state_token_mismatch", "state_token patch does not fit this policy"
            )
        if holding and self.k == 2 and (hand is None or hand.held is None):
            raise ActInputError(
                "state_token_required",
                "a k = 2 policy needs the state_token of the pick that filled the hand",
            )
        current = hand if holding and hand is not None else HandState(None, 0.0, self.version)
        held = current.held if holding else None
        t0 = time.perf_counter()
        q = self.q_values(image, 1.0 if holding else 0.0, held)
        if timing is not None:
            timing["forward"] = (time.perf_counter() - t0) * 1000.0
        n = min(top_k, int(q.numel()))
        vals, idx = torch.topk(q, n)
        hm = Heightmap(image, self.heightmap.pixel_size, self.heightmap.origin)
        out: list[ActionChoice] = []
        for v, i in zip(vals.tolist(), idx.tolist(), strict=True):
            if not math.isfinite(v) and out:
                break  # masked by the height heuristic
            a = index_to_action(self.lattice, int(i))
            out.append(self._choice(hm, a, float(v), int(i), holding, current, mint))
        if self.refine is not None and math.isfinite(out[0].q):
            t0 = time.perf_counter()
            found = self._refined(image, 1.0 if holding else 0.0, held, q)
            if timing is not None:
                timing["refine"] = (time.perf_counter() - t0) * 1000.0
            if found is not None:
                a, v, i = found.action, found.value, found.index
                out[0] = self._choice(hm, a, v, i, holding, current, mint, refined=True)
        return out

    def _refined(
        self,
        image: NDArray[np.float32],
        hand: float,
        held: NDArray[np.float32] | None,
        q: torch.Tensor,
    ) -> Refined | None:
        """The local search about the best lattice actions (shared.learning.refine), one
        gated forward pass over its poses."""
        assert self.refine is not None
        image, h = self._arrays(image, held)
        states = self._state(image, hand, h)
        with torch.inference_mode(), self._gate:
            return refine(self.evaluator, states, q.to(self.device), self.refine)

    def _choice(
        self,
        hm: Heightmap,
        a: Action,
        value: float,
        index: int,
        holding: bool,
        current: HandState,
        mint: Callable[[HandState], str],
        refined: bool = False,
    ) -> ActionChoice:
        """``a`` posed: its footprint z, and the token of the hand state it would leave.
        A refined pose's theta is answered in [0, pi) (the contract) while its held patch
        is cut at the theta that was scored."""
        if a.effector == "pick":
            z = pick_height(hm, a.x, a.y, a.theta, self.footprint)
            if holding:
                after = current  # Eq. 3: a pick with a full hand changes nothing held
            else:
                below = held_below(hm, a.x, a.y, a.theta, z, self.footprint)
                patch = action_patch(hm, a, self.crop_size) if self.k == 2 else None
                after = HandState(patch, below, self.version)
        else:
            z = place_height(hm, a.x, a.y, a.theta, current.held_below, self.footprint)
            after = current  # if the place fails the hand still holds the same object
        return ActionChoice(
            action="pick" if a.effector == "pick" else "place",
            x=a.x,
            y=a.y,
            z=float(z),
            theta=a.theta % math.pi,
            q=value,
            index=index,
            state_token=mint(after),
            refined=refined,
            offset=pose_offset(self.lattice, index, a) if refined else ON_LATTICE,
        )


def _evaluation_note(model: Evaluator) -> str:
    """Why ``model`` scores its lattice the way it does (``GET /v1/policy``)."""
    if isinstance(model, DenseDeicticQ):
        return "exact dense evaluation over the whole lattice"
    if isinstance(model, CellQ):
        how = "exact dense" if evaluation_name(model) == "dense" else "crop-and-batch"
        return f"cell values ranking the lattice ({how}); Q' at the refined poses"
    if isinstance(model, FlatQ):
        return "flat DQN baseline: one forward pass over the whole image"
    if not isinstance(model, DeicticQ):
        why = "Q1'/Q2' hierarchy"
    elif not model.net.cfg.valid:
        why = "padded convolutions (trained without --dense)"
    else:
        why = "the lattice is not a rotated grid whole pixels apart"
    return f"not dense-capable ({why}); crop-and-batch fallback"


def _check_meta(meta: CheckpointMeta, model: QFunction) -> None:
    """PolicyRejected unless the metadata is one consistent lattice + heightmap contract."""
    image = meta.spec.heightmap  # load_model built the model from it
    (h, w), ps, (ox, oy) = image.shape, image.pixel_size, image.origin
    problems = []
    if meta.algo not in ALGOS:
        problems.append(f"unknown algo {meta.algo!r}")
    if meta.k not in SUPPORTED_K:
        problems.append(f"k = {meta.k} not in {SUPPORTED_K}")
    if h < 1 or w < 1:
        problems.append(f"heightmap shape {image.shape} is empty")
    if not (math.isfinite(ps) and ps > 0):
        problems.append(f"pixel size {ps} is not a positive number")
    if not (math.isfinite(ox) and math.isfinite(oy)):
        problems.append(f"origin {image.origin} is not finite")
    if not 1 <= meta.crop_size <= min(h, w):
        problems.append(f"crop size {meta.crop_size} does not fit {image.shape}")
    lat = model.lattice
    if not (np.isfinite(lat.positions).all() and np.isfinite(lat.thetas).all()):
        problems.append("lattice holds non-finite poses")
    elif not lat.same_as(meta.spec.lattice):
        problems.append("model lattice differs from the metadata's")
    else:
        # The lattice must look at this heightmap: its mean position lies inside the grid.
        cx, cy = lat.positions.reshape(-1, 2).mean(axis=0)
        col, row = (cx - ox) / ps, (oy - cy) / ps
        if not (-0.5 <= col <= w - 0.5 and -0.5 <= row <= h - 0.5):
            problems.append("lattice lies outside the heightmap grid")
    if problems:
        raise PolicyRejected("bad_contract", "; ".join(problems))


def _probe(policy: ServedModel) -> float:
    """Milliseconds of a probe pass; PolicyRejected unless Q is finite where defined."""
    rng = np.random.default_rng(0)
    shape = policy.heightmap.shape
    images = [np.zeros(shape, np.float32), (rng.random(shape) * 0.1).astype(np.float32)]
    held = (rng.random((policy.crop_size,) * 2) * 0.05).astype(np.float32)
    t0 = time.perf_counter()
    for image, hand in ((images[0], 0.0), (images[1], 0.0), (images[1], 1.0)):
        q = policy.q_values(image, hand, held if hand else None, gated=False)
        if q.numel() != policy.lattice.size:
            raise PolicyRejected(
                "probe_failed",
                f"probe gave {q.numel()} values for {policy.lattice.size} actions",
            )
        if (
            bool(torch.isnan(q).any())
            or bool(torch.isposinf(q).any())
            or not bool(torch.isfinite(q).any())
        ):
            raise PolicyRejected("probe_failed", "probe forward pass gave non-finite Q-values")
    return (time.perf_counter() - t0) * 1000.0


def _check_sizes(path: str) -> None:
    """Refuse, before any weights are allocated, metadata that declares what the file lacks.

    The declared network is built on the meta device (shapes, no memory) and its
    tensors compared with the file's, so a small file whose metadata names a huge
    network or heightmap cannot make the server allocate it.
    """
    tensors, meta = read_checkpoint(path)
    h, w = meta.spec.heightmap.shape
    if not (1 <= h <= MAX_SIDE and 1 <= w <= MAX_SIDE):
        raise PolicyRejected(
            "bad_contract", f"heightmap shape {(h, w)} has a side outside 1..{MAX_SIDE}"
        )
    try:
        with torch.device("meta"):
            declared = {k: tuple(v.shape) for k, v in meta.spec.build().state_dict().items()}
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise PolicyRejected(
            "bad_checkpoint", f"the network its metadata declares cannot be built: {e}"
        ) from None
    held = {k: tuple(v.shape) for k, v in tensors.items()}
    if declared != held:
        wrong = sorted(set(declared) ^ set(held)) or sorted(
            k for k in declared if declared[k] != held[k]
        )
        raise PolicyRejected(
            "bad_checkpoint",
            f"the checkpoint's tensors do not fit the network its metadata declares: {wrong[:4]}",
        )


def load_policy(
    raw: bytes, serial: int, runtime: Runtime, spool: Path | None = None
) -> ServedModel:
    """Validate checkpoint bytes and build the policy; PolicyRejected if anything is off."""
    if not raw:
        raise PolicyRejected("bad_checkpoint", "the checkpoint is empty")
    digest = hashlib.sha256(raw).hexdigest()[:16]
    fd, tmp = tempfile.mkstemp(prefix="deictic-upload-", suffix=".safetensors", dir=spool)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(raw)
        try:
            _check_sizes(tmp)
            model, meta = load_model(tmp, runtime.device)
        except CheckpointError as e:
            raise PolicyRejected("bad_checkpoint", str(e).replace(tmp, "the checkpoint")) from None
        except PolicyRejected:
            raise
        except Exception as e:  # untrusted bytes: any failure to load is the file's fault
            log.warning("checkpoint load failed", exc_info=True)
            raise PolicyRejected("bad_checkpoint", f"checkpoint does not load: {e}") from None
    finally:
        os.unlink(tmp)
    _check_meta(meta, model)
    try:
        policy = ServedModel(model, meta, digest, serial, runtime)
        probe_ms = _probe(policy)
    except PolicyRejected:
        raise
    except Exception as e:
        log.warning("probe failed", exc_info=True)
        raise PolicyRejected("probe_failed", f"probe forward pass failed: {e}") from None
    log.info(
        "policy validated",
        extra={"version": digest, "evaluation": policy.evaluation, "probe_ms": round(probe_ms, 1)},
    )
    return policy
