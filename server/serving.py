"""The serving state: what the routes share, and the one path by which a policy comes to serve.

Start-up, ``PUT /v1/policy`` and ``POST /v1/policy/rollback`` all change the
serving policy through :meth:`ServerState.install`, under one lock: the store
moves (on disk first, with a store directory), the gauges follow and one log
line says what serves now. An upload is validate-then-swap: the checkpoint is
loaded, checked and probed (``server.scoring.load_policy``) and its heightmap
contract compared with the serving one before anything changes, so a refused
file, or one the store cannot write, leaves all as it was.

With a store directory, start-up serves what the store kept (each file
checked against its digest and validated again; one that fails is skipped
with a log line) and the start checkpoint only seeds an empty store.

The canary (``server.canary``) rolls a new version back by itself when the
cell's outcome reports show it worse than the one it replaced: a request counts
its report (:meth:`ServerState.report`) and, after its answer has gone,
:meth:`ServerState.settle` makes the rollback that is due through the same
install path, so no request in flight fails.

Several named policies may serve at once, each with its own store (versions,
swap, rollback); a request that names none gets the default one. The default
policy keeps the store directory's top level (the layout of a single-policy
server, so its stores stay readable) and each other policy ``NAME`` its own
``policies/NAME`` below it, found again at restart.
"""

from __future__ import annotations

import logging
import re
import secrets
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch

from server.canary import OutcomeBook, Result
from server.observability import Metrics
from server.scoring import PolicyRejected, Runtime, ServedModel, load_policy
from server.settings import ServerSettings
from server.state_token import StateTokenCodec
from server.store import NoPreviousVersion, PolicyStore, StoreError, VersionDir
from server.supervision import HealthMonitor
from shared.api import POLICY_NAME, ApiError, OutcomeReport, PolicyInfo, PolicyList
from shared.learning.device import resolve_device
from shared.procfs import keep_freed_memory

log = logging.getLogger("deictic.server")

Change = Literal["swapped", "rolled_back", "restored"]
POLICIES_DIR = "policies"
"""Subdirectory of the store directory that holds one directory per non-default policy."""


def policy_dir(root: Path, name: str, default: str) -> Path:
    """Where policy ``name`` keeps its versions under store directory ``root``."""
    return root if name == default else root / POLICIES_DIR / name


def kept_names(root: Path, default: str) -> list[str]:
    """The non-default policies a store directory keeps versions of, sorted."""
    sub = root / POLICIES_DIR
    if not sub.is_dir():
        return []
    return sorted(
        p.name
        for p in sub.iterdir()
        if p.is_dir() and p.name != default and re.fullmatch(POLICY_NAME, p.name)
    )


@dataclass
class ServerState:
    """What the routes share: settings, each policy's versions, metrics, token codec, secrets."""

    settings: ServerSettings
    stores: dict[str, PolicyStore]
    """Each policy's versions by name. Replaced whole (never changed in place) when a policy
    is added, so requests read it without a lock."""
    default: str
    """The policy of requests that name none (``default_policy``)."""
    metrics: Metrics
    codec: StateTokenCodec
    device: torch.device
    gate: threading.Semaphore
    """Forward passes allowed at once (``inference_concurrency``), over all policies."""
    management_token: str | None
    act_token: str | None
    swap_lock: threading.RLock = field(default_factory=threading.RLock)
    """Held from validation to swap, so uploads and rollbacks (of any policy) run one at a time."""
    health: HealthMonitor = field(default_factory=HealthMonitor)
    """Faults of the server's parts and its threads, for /readyz."""

    def store_of(self, name: str | None = None) -> PolicyStore:
        """The store of policy ``name`` (None: the default); ApiError ``unknown_policy`` if none."""
        stores = self.stores
        store = stores.get(self.default if name is None else name)
        if store is None:
            raise ApiError(
                "unknown_policy",
                f"no policy named {name!r} is served; served: {', '.join(sorted(stores))}",
            )
        return store

    def serving(self, name: str | None = None) -> ServedModel:
        """The serving version of policy ``name``; ApiError ``not_ready`` before its first load."""
        policy = self.store_of(name).current()
        if policy is None:
            raise ApiError("not_ready", f"policy {name or self.default!r} is not loaded yet")
        return policy

    def listing(self) -> PolicyList:
        """``GET /v1/policies``: every loaded policy's info, by name."""
        infos = {}
        for name, store in sorted(self.stores.items()):
            policy = store.current()
            if policy is not None:
                infos[name] = store.info(policy)
        return PolicyList(default=self.default, policies=infos)

    def load(self, raw: bytes, name: str | None = None) -> ServedModel:
        """Validate checkpoint bytes into a policy (not yet serving); PolicyRejected if bad."""
        serial = self.store_of(name).next_serial()
        runtime = Runtime(
            self.device,
            self.gate,
            self.settings.max_batch,
            self.metrics.batch_states.observe,
            self.settings.refine_config(),
        )
        return load_policy(raw, serial, runtime)

    def install(
        self,
        policy: ServedModel | None,
        raw: bytes | None = None,
        name: str | None = None,
        reason: str | None = None,
    ) -> PolicyInfo:
        """Make ``policy`` (checkpoint bytes ``raw``) serve as ``name``, or (None) its previous one.

        The one way a serving policy changes; returns what serves now. ``reason``: why the
        canary rolls back (None: an upload, or a management call's rollback).
        NoPreviousVersion when a rollback finds nothing older kept; StoreError
        (nothing changed) when the store directory cannot be written.
        """
        name = self.default if name is None else name
        change: Change
        with self.swap_lock:
            store = self.store_of(name)
            try:
                if policy is None:
                    policy, change = store.rollback(reason), "rolled_back"
                elif raw is None:
                    raise ValueError("a new policy is installed with its checkpoint bytes")
                else:
                    store.swap(policy, raw)
                    change = "swapped"
            except StoreError as e:
                self.health.fault("store", str(e.detail))
                raise
            if store.files is not None:
                self.health.clear("store")
            return self._serving(name, policy, change, reason)

    def _serving(
        self, name: str, policy: ServedModel, change: Change, reason: str | None = None
    ) -> PolicyInfo:
        store = self.store_of(name)
        history = store.history()
        self.metrics.changed(name, name == self.default, change)
        self.metrics.serving(
            name, name == self.default, policy.version, policy.serial, policy.evaluation
        )
        log.info(
            "policy serving",
            extra={
                "policy": name,
                "version": policy.version,
                "serial": policy.serial,
                "evaluation": policy.evaluation,
                "change": change,
                "history": history,
                **({"reason": reason} if reason is not None else {}),
            },
        )
        return store.info(policy)

    def report(self, outcome: OutcomeReport, name: str | None = None) -> Result:
        """Count an episode's outcome toward policy ``name``'s live records (once per
        episode id); cheap, so it runs on the event loop. :meth:`settle` follows it."""
        name = self.default if name is None else name
        result = self.store_of(name).outcomes.report(outcome)
        self.metrics.outcomes.labels(policy=name, result=result).inc()
        return result

    def settle(self, name: str | None = None) -> None:
        """After outcome reports: the canary's rollback of policy ``name`` if one is due,
        then its records written to the store directory.

        Runs in a worker thread once the answer that carried the report has gone, and
        never raises: a rollback that fails is logged and tried again after the next report.
        """
        name = self.default if name is None else name
        store = self.stores.get(name)
        if store is None:
            return
        if store.outcomes.due() is not None:
            with self.swap_lock:
                self._canary_rollback(name, store)
        store.save_outcomes()

    def _canary_rollback(self, name: str, store: PolicyStore) -> None:
        """Roll back the candidate the canary found worse, if it still serves with its
        baseline the version before it; the caller holds the swap lock."""
        due = store.outcomes.due()
        policy = store.current()
        if due is None or policy is None or policy.version != due.candidate:
            return
        history = store.history()
        if len(history) < 2 or history[-2] != due.baseline:
            store.outcomes.end(f"its baseline {due.baseline} is no longer the previous version")
            log.warning(
                "canary: no rollback, the baseline is no longer kept before the candidate",
                extra={"policy": name, "version": due.candidate, "baseline": due.baseline},
            )
            return
        try:
            info = self.install(None, name=name, reason=due.reason)
        except (NoPreviousVersion, StoreError) as e:
            log.error(
                "canary: rollback failed; tried again after the next outcome report",
                extra={"policy": name, "version": due.candidate, "error": str(e)},
            )
            return
        self.metrics.canary_rollbacks.labels(policy=name).inc()
        log.warning(
            "canary rolled back",
            extra={
                "policy": name,
                "from_version": due.candidate,
                "to_version": info.version,
                "reason": due.reason,
            },
        )

    def add(self, name: str) -> PolicyStore:
        """A new, empty policy ``name`` (its directory made with a store directory).

        ValueError if the directory cannot be used; the caller holds the swap lock
        or builds the state.
        """
        files = None
        root = self.settings.store_dir
        if root is not None:
            path = policy_dir(root, name, self.default)
            try:
                files = VersionDir(path, self.settings.keep_versions)
            except OSError as e:
                raise ValueError(f"cannot use store directory {path}: {e}") from e
        book = OutcomeBook(self.settings.canary_rule())
        store = PolicyStore(self.settings.keep_versions, files, book)
        self.stores = {**self.stores, name: store}
        return store

    def drop(self, name: str) -> None:
        """Serve ``name`` no longer (a policy added for an upload that was refused)."""
        store = self.stores[name]
        self.stores = {k: v for k, v in self.stores.items() if k != name}
        if store.files is not None:
            store.files.close()

    def upload(
        self, raw: bytes, allow_contract_change: bool = False, name: str | None = None
    ) -> PolicyInfo:
        """Validate-then-swap checkpoint bytes into policy ``name`` (new: added).

        ApiError (refused, nothing changes) if bad.
        """
        name = self.default if name is None else name
        with self.swap_lock:
            added = name not in self.stores
            if added:
                try:
                    self.add(name)
                except ValueError as e:
                    raise StoreError("store_unavailable", str(e)) from None
            try:
                return self._upload(raw, allow_contract_change, name)
            except BaseException:
                if added:
                    self.drop(name)
                raise

    def _upload(self, raw: bytes, allow_contract_change: bool, name: str) -> PolicyInfo:
        try:
            new = self.load(raw, name)
        except PolicyRejected as e:
            self.metrics.changed(name, name == self.default, "rejected")
            log.warning(
                "checkpoint refused", extra={"policy": name, "kind": e.kind, "detail": e.detail}
            )
            raise
        old = self.store_of(name).current()
        if old is not None and not allow_contract_change and old.heightmap != new.heightmap:
            self.metrics.changed(name, name == self.default, "rejected")
            a, b = new.heightmap, old.heightmap
            raise ApiError(
                "contract_change",
                f"new heightmap contract {a.shape} @ {a.pixel_size} m, origin {a.origin} "
                f"differs from the serving {b.shape} @ {b.pixel_size} m, origin {b.origin}; "
                "pass allow_contract_change=true",
            )
        return self.install(new, raw, name)

    def restore(self, name: str | None = None) -> bool:
        """Serve what policy ``name``'s store directory kept, skipping versions that fail.

        False if nothing valid was kept.
        """
        name = self.default if name is None else name
        store = self.store_of(name)
        files = store.files
        if files is None:
            return False
        kept = []
        for sha in files.listed():
            raw = files.read(sha)
            if raw is None:
                continue
            try:
                kept.append((self.load(raw, name), sha))
            except PolicyRejected as e:
                log.error(
                    "store: skipping invalid version",
                    extra={"policy": name, "sha256": sha, "kind": e.kind, "detail": e.detail},
                )
                files.quarantine(sha)
        if not kept:
            return False
        with self.swap_lock:
            store.restore(kept)
            self._serving(name, kept[-1][0], "restored")
        self.settle(name)  # a rollback the canary had found due before the restart
        return True

    def rollback(self, name: str | None = None) -> PolicyInfo:
        """Serve ``name``'s previous kept version; ApiError ``no_previous_version`` if none."""
        try:
            return self.install(None, name=name)
        except NoPreviousVersion as e:
            raise ApiError("no_previous_version", str(e)) from None

    def close(self) -> None:
        """Release every store directory."""
        for store in self.stores.values():
            if store.files is not None:
                store.files.close()


def build_state(settings: ServerSettings, metrics: Metrics | None = None) -> ServerState:
    """Settings to a ready state: secrets read, the start checkpoints validated and serving.

    Raises ValueError (bad settings or token file) or PolicyRejected (bad checkpoint).
    """
    device = resolve_device(settings.device)
    if device.type == "cpu":
        torch.set_num_threads(settings.torch_threads)
        keep_freed_memory()  # batched passes allocate past glibc's mmap threshold
    if settings.state_key is not None:
        key = settings.state_key.get_secret_value().encode()
    else:
        key = secrets.token_bytes(32)
    state = ServerState(
        settings=settings,
        stores={},
        default=settings.default_policy,
        metrics=metrics if metrics is not None else Metrics(),
        codec=StateTokenCodec(key, settings.state_token_ttl_s),
        device=device,
        gate=threading.Semaphore(settings.inference_concurrency),
        management_token=settings.management_secret(),
        act_token=settings.act_token.get_secret_value() if settings.act_token else None,
    )
    try:
        _start(state)
    except BaseException:
        state.close()
        raise
    if settings.state_key is None:
        log.warning("no state_key set: state tokens only verify on this process")
    if settings.store_dir is None:
        log.warning("no store_dir set: pushed policy versions live in memory only")
    return state


def _start(state: ServerState) -> None:
    """Serve each policy what its store kept, else its start checkpoint (the default first)."""
    settings = state.settings
    seeds = {state.default: settings.checkpoint, **settings.policies}
    kept = kept_names(settings.store_dir, state.default) if settings.store_dir else []
    for name in [state.default, *sorted(set(settings.policies) | set(kept))]:
        state.add(name)
        seed = seeds.get(name)
        if state.restore(name):
            if seed is not None:
                log.info(
                    "the store's versions serve; the start checkpoint only seeds an empty store",
                    extra={"policy": name, "checkpoint": str(seed)},
                )
            continue
        if seed is None:
            if name != state.default:
                state.drop(name)  # a kept directory with no valid version left
            continue
        try:
            raw = seed.read_bytes()
        except OSError as e:
            raise ValueError(f"cannot read checkpoint {seed}: {e}") from e
        # Not upload(): a refused start checkpoint is the command line's one-line error.
        try:
            state.install(state.load(raw, name), raw, name)
        except StoreError as e:
            raise ValueError(str(e.detail)) from None
        except PolicyRejected as e:
            if name == state.default:
                raise
            raise ValueError(f"policy {name!r}, {seed}: {e.detail}") from None
