"""The serving state: what the routes share, and the one path by which a policy comes to serve.

Start-up, ``PUT /v1/policy`` and ``POST /v1/policy/rollback`` all change the
serving policy through :meth:`ServerState.install`, under one lock: the store
moves (on disk first, with a store directory), the gauges follow and one log
line says what serves now. An upload is validate-then-swap: the checkpoint is
loaded, checked and probed (``server.policy.load_policy``) and its heightmap
contract compared with the serving one before anything changes, so a refused
file, or one the store cannot write, leaves all as it was.

With a store directory, start-up serves what the store kept (each file
checked against its digest and validated again; one that fails is skipped
with a log line) and the start checkpoint only seeds an empty store.
"""

from __future__ import annotations

import logging
import secrets
import threading
from dataclasses import dataclass, field
from typing import Literal

import torch

from server.observability import Metrics
from server.policy import LoadedPolicy, PolicyRejected, load_policy
from server.settings import ServerSettings
from server.state_token import StateTokenCodec
from server.store import NoPreviousVersion, PolicyStore, StoreError, VersionDir
from server.supervision import Supervisor
from shared.api import ApiError, PolicyInfo
from shared.learning.device import resolve_device

log = logging.getLogger("deictic.server")

Change = Literal["swapped", "rolled_back", "restored"]


@dataclass
class ServerState:
    """What the routes share: settings, versions, metrics, token codec, secrets."""

    settings: ServerSettings
    store: PolicyStore
    metrics: Metrics
    codec: StateTokenCodec
    device: torch.device
    gate: threading.Semaphore
    """Forward passes allowed at once (``inference_concurrency``)."""
    management_token: str | None
    act_token: str | None
    swap_lock: threading.RLock = field(default_factory=threading.RLock)
    """Held from validation to swap, so uploads and rollbacks run one at a time."""
    supervisor: Supervisor = field(default_factory=Supervisor)
    """Faults of the server's parts and its threads, for /readyz."""

    def load(self, raw: bytes) -> LoadedPolicy:
        """Validate checkpoint bytes into a policy (not yet serving); PolicyRejected if bad."""
        return load_policy(raw, self.store.next_serial(), self.device, self.gate)

    def install(self, policy: LoadedPolicy | None, raw: bytes | None = None) -> PolicyInfo:
        """Make ``policy`` (checkpoint bytes ``raw``) serve, or (None) the previous kept one.

        The one way the serving policy changes; returns what serves now.
        NoPreviousVersion when a rollback finds nothing older kept; StoreError
        (nothing changed) when the store directory cannot be written.
        """
        change: Change
        with self.swap_lock:
            try:
                if policy is None:
                    policy, change = self.store.rollback(), "rolled_back"
                elif raw is None:
                    raise ValueError("a new policy is installed with its checkpoint bytes")
                else:
                    self.store.swap(policy, raw)
                    change = "swapped"
            except StoreError as e:
                self.supervisor.fault("store", str(e.detail))
                raise
            if self.store.files is not None:
                self.supervisor.clear("store")
            return self._serving(policy, change)

    def _serving(self, policy: LoadedPolicy, change: Change) -> PolicyInfo:
        self.metrics.swaps.labels(outcome=change).inc()
        self.metrics.serving(policy.version, policy.serial, policy.evaluation)
        log.info(
            "policy serving",
            extra={
                "version": policy.version,
                "serial": policy.serial,
                "evaluation": policy.evaluation,
                "change": change,
                "history": self.store.history(),
            },
        )
        return policy.info(self.store.history())

    def upload(self, raw: bytes, allow_contract_change: bool = False) -> PolicyInfo:
        """Validate-then-swap checkpoint bytes; ApiError (refused, nothing changes) if bad."""
        with self.swap_lock:
            try:
                new = self.load(raw)
            except PolicyRejected as e:
                self.metrics.swaps.labels(outcome="rejected").inc()
                log.warning("checkpoint refused", extra={"kind": e.kind, "detail": e.detail})
                raise
            old = self.store.current()
            if old is not None and not allow_contract_change and old.heightmap != new.heightmap:
                self.metrics.swaps.labels(outcome="rejected").inc()
                a, b = new.heightmap, old.heightmap
                raise ApiError(
                    "contract_change",
                    f"new heightmap contract {a.shape} @ {a.pixel_size} m, origin {a.origin} "
                    f"differs from the serving {b.shape} @ {b.pixel_size} m, origin {b.origin}; "
                    "pass allow_contract_change=true",
                )
            return self.install(new, raw)

    def restore(self) -> bool:
        """Serve what the store directory kept, skipping versions that fail; False if none."""
        files = self.store.files
        if files is None:
            return False
        kept = []
        for sha in files.listed():
            raw = files.read(sha)
            if raw is None:
                continue
            try:
                kept.append((self.load(raw), sha))
            except PolicyRejected as e:
                log.error(
                    "store: skipping invalid version",
                    extra={"sha256": sha, "kind": e.kind, "detail": e.detail},
                )
                files.quarantine(sha)
        if not kept:
            return False
        with self.swap_lock:
            self.store.restore(kept)
            self._serving(kept[-1][0], "restored")
        return True

    def rollback(self) -> PolicyInfo:
        """Serve the previous kept version again; ApiError ``no_previous_version`` if none."""
        try:
            return self.install(None)
        except NoPreviousVersion as e:
            raise ApiError("no_previous_version", str(e)) from None


def build_state(settings: ServerSettings, metrics: Metrics | None = None) -> ServerState:
    """Settings to a ready state: secrets read, the start checkpoint validated and serving.

    Raises ValueError (bad settings or token file) or PolicyRejected (bad checkpoint).
    """
    device = resolve_device(settings.device)
    if device.type == "cpu":
        torch.set_num_threads(settings.torch_threads)
    if settings.state_key is not None:
        key = settings.state_key.get_secret_value().encode()
    else:
        key = secrets.token_bytes(32)
    files = None
    if settings.store_dir is not None:
        try:
            files = VersionDir(settings.store_dir, settings.keep_versions)
        except OSError as e:
            raise ValueError(f"cannot use store directory {settings.store_dir}: {e}") from e
    state = ServerState(
        settings=settings,
        store=PolicyStore(settings.keep_versions, files),
        metrics=metrics if metrics is not None else Metrics(),
        codec=StateTokenCodec(key, settings.state_token_ttl_s),
        device=device,
        gate=threading.Semaphore(settings.inference_concurrency),
        management_token=settings.management_secret(),
        act_token=settings.act_token.get_secret_value() if settings.act_token else None,
    )
    if state.restore():
        if settings.checkpoint is not None:
            log.info(
                "the store's versions serve; the start checkpoint only seeds an empty store",
                extra={"checkpoint": str(settings.checkpoint)},
            )
    elif settings.checkpoint is not None:
        try:
            raw = settings.checkpoint.read_bytes()
        except OSError as e:
            raise ValueError(f"cannot read checkpoint {settings.checkpoint}: {e}") from e
        # Not upload(): a refused start checkpoint is the command line's one-line error.
        try:
            state.install(state.load(raw), raw)
        except StoreError as e:
            raise ValueError(str(e.detail)) from None
    if settings.state_key is None:
        log.warning("no state_key set: state tokens only verify on this process")
    if files is None:
        log.warning("no store_dir set: pushed policy versions live in memory only")
    return state
