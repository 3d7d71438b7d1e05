"""The policy store: the last K validated versions, an atomic current reference, and
(with a store directory) the same versions on disk, so a restart serves them again.

A swap is a lock-protected reference assignment. A request reads the current
policy once and keeps that object to the end, so requests in flight finish
on the version they started with while new ones see the new version.

On disk (:class:`VersionDir`) each kept checkpoint is a file named by the
sha256 of its bytes, and ``versions.json`` lists the kept ones, oldest first,
the last serving. Every file is written to a temporary name, fsynced and
renamed, and the directory fsynced, so a crash (SIGKILL, power) leaves the old
or the new state, never half of one. A change is on disk before it serves.

The store also holds the policy's live records (``server.canary.OutcomeBook``): it
tells the book what serves at each change, and keeps the book in ``outcomes.json``
beside the versions, written after each change and each counted outcome (the records
are statistics, not what serves: a crash loses at most the last outcome's write).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import re
import threading
from collections import deque
from pathlib import Path
from typing import IO

from server.canary import OutcomeBook
from server.scoring import ServedModel
from shared.api import ApiError, PolicyInfo
from shared.atomic import atomic_write

log = logging.getLogger("deictic.server")

MANIFEST = "versions.json"
OUTCOMES = "outcomes.json"
"""The live records of the policy's versions (``server.canary.OutcomeBook.dump``)."""
SUFFIX = ".safetensors"
_NAME = re.compile(r"[0-9a-f]{64}")


class NoPreviousVersion(LookupError):
    """Rollback asked for with nothing older kept."""


class StoreError(ApiError):
    """The store directory cannot be written: kind ``store_unavailable`` (nothing changed)."""


def _durable_write(path: Path, data: bytes) -> None:
    """``path`` holds ``data`` or what it held before, whenever the process or the
    machine dies (``shared.atomic``, fsynced)."""
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data), 0o644, fsync=True)


class VersionDir:
    """Kept checkpoints in a directory one server owns (an exclusive lock on ``lock``)."""

    def __init__(self, root: Path, keep: int) -> None:
        self.root = root
        self.keep = keep
        root.mkdir(parents=True, exist_ok=True)
        self._lock_file: IO[bytes] = open(root / "lock", "ab")  # noqa: SIM115 - held for life
        try:
            fcntl.flock(self._lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock_file.close()
            raise ValueError(f"store directory {root} is in use by another server") from None

    def close(self) -> None:
        """Release the directory."""
        self._lock_file.close()

    def path(self, sha: str) -> Path:
        return self.root / f"{sha}{SUFFIX}"

    def put(self, raw: bytes) -> str:
        """Store checkpoint bytes (once per content); their sha256. OSError if it cannot."""
        sha = hashlib.sha256(raw).hexdigest()
        path = self.path(sha)
        if not (path.is_file() and path.stat().st_size == len(raw)):
            _durable_write(path, raw)
        return sha

    def commit(self, shas: list[str]) -> None:
        """Make ``shas`` (oldest first) the kept list; drop files no longer listed."""
        doc = {"format": 1, "versions": shas}
        _durable_write(self.root / MANIFEST, json.dumps(doc, indent=1).encode())
        for p in self.root.glob(f"*{SUFFIX}"):
            if p.stem not in shas:
                p.unlink(missing_ok=True)

    def probe(self) -> None:
        """Write, fsync and remove a small file: OSError if the directory cannot be written."""
        _durable_write(self.root / ".probe", b"ok")
        (self.root / ".probe").unlink()

    def listed(self) -> list[str]:
        """The manifest's shas, oldest first; from the files' times if it is unreadable."""
        path = self.root / MANIFEST
        if not path.exists():
            return []
        try:
            doc = json.loads(path.read_bytes())
            shas = doc["versions"]
            if doc.get("format") != 1 or not all(
                isinstance(s, str) and _NAME.fullmatch(s) for s in shas
            ):
                raise ValueError("not a format-1 list of sha256 names")
            return list(shas)[-self.keep :]
        except (OSError, ValueError, KeyError, TypeError) as e:
            log.error(
                "store manifest unreadable; ordering its files by time", extra={"error": str(e)}
            )
            files = [p for p in self.root.glob(f"*{SUFFIX}") if _NAME.fullmatch(p.stem)]
            files.sort(key=lambda p: p.stat().st_mtime_ns)
            return [p.stem for p in files][-self.keep :]

    def read(self, sha: str) -> bytes | None:
        """The bytes of a kept version if its file is whole (its sha256 is its name), else None.

        A file that is not is renamed ``*.corrupt`` (kept for a look, never read again).
        """
        path = self.path(sha)
        try:
            raw = path.read_bytes()
        except OSError as e:
            log.error("store: skipping unreadable version", extra={"sha256": sha, "error": str(e)})
            return None
        if hashlib.sha256(raw).hexdigest() != sha:
            log.error("store: skipping corrupt version (digest mismatch)", extra={"sha256": sha})
            self.quarantine(sha)
            return None
        return raw

    def read_outcomes(self) -> bytes | None:
        """The kept live records, if any were written (and can be read)."""
        try:
            return (self.root / OUTCOMES).read_bytes()
        except FileNotFoundError:
            return None
        except OSError as e:
            log.error("store: outcome records unreadable", extra={"error": str(e)})
            return None

    def write_outcomes(self, raw: bytes) -> None:
        """Keep the live records; OSError if it cannot."""
        _durable_write(self.root / OUTCOMES, raw)

    def quarantine(self, sha: str) -> None:
        """Set a kept file aside as ``<sha>.corrupt``."""
        with contextlib.suppress(OSError):
            os.replace(self.path(sha), self.root / f"{sha}.corrupt")


class PolicyStore:
    """Up to ``keep`` versions, oldest first; the newest is serving.

    With ``files`` every change is written there first; a write that fails
    raises StoreError and changes nothing. Changes are serialized by the
    caller (``ServerState``'s swap lock); reads may come from any thread.
    """

    def __init__(self, keep: int, files: VersionDir | None, outcomes: OutcomeBook) -> None:
        if keep < 1:
            raise ValueError("keep at least one version")
        self.files = files
        self.outcomes = outcomes
        """The versions' live records and the canary (kept in ``files`` too)."""
        self._saved = -1
        """The generation of ``outcomes`` last written to ``files``."""
        self._save_lock = threading.Lock()
        self._lock = threading.Lock()
        self._versions: deque[ServedModel] = deque(maxlen=keep)
        self._shas: deque[str] = deque(maxlen=keep)
        self._serial = 0
        self._keep = keep

    def next_serial(self) -> int:
        """A fresh load number for a policy about to be validated."""
        with self._lock:
            self._serial += 1
            return self._serial

    def current(self) -> ServedModel | None:
        """The serving policy (None before the first load)."""
        with self._lock:
            return self._versions[-1] if self._versions else None

    def _write(self, shas: list[str], raw: bytes | None = None) -> None:
        if self.files is None:
            return
        try:
            if raw is not None:
                self.files.put(raw)
            self.files.commit(shas)
        except OSError as e:
            raise StoreError(
                "store_unavailable", f"the store directory cannot be written: {e}"
            ) from e

    def swap(self, policy: ServedModel, raw: bytes) -> ServedModel | None:
        """Make ``policy`` (from checkpoint ``raw``) serve; the one it replaced. Drops beyond K."""
        sha = hashlib.sha256(raw).hexdigest()
        self._write([*self._shas, sha][-self._keep :], raw)
        with self._lock:
            old = self._versions[-1] if self._versions else None
            self._versions.append(policy)
            self._shas.append(sha)
            old_kept = len(self._versions) > 1
        self.outcomes.swapped(policy.version, old.version if old else None, old_kept)
        self.save_outcomes()
        return old

    def rollback(self, reason: str | None = None) -> ServedModel:
        """Drop the serving version and serve the one before it; ``reason``: the canary's
        (None: a management call's)."""
        if len(self._shas) < 2:
            raise NoPreviousVersion("no previous version is kept")
        self._write(list(self._shas)[:-1])
        with self._lock:
            dropped = self._versions.pop()
            self._shas.pop()
            serving = self._versions[-1]
        self.outcomes.rolled_back(dropped.version, serving.version, reason)
        self.save_outcomes()
        return serving

    def restore(self, kept: list[tuple[ServedModel, str]]) -> None:
        """Start from versions read back from ``files`` (oldest first) and list only those,
        with the live records kept beside them."""
        self._write([sha for _, sha in kept])
        raw = self.files.read_outcomes() if self.files is not None else None
        if raw is not None:
            self.outcomes.load(raw)
        with self._lock:
            for policy, sha in kept:
                self._versions.append(policy)
                self._shas.append(sha)
        self.outcomes.restored([policy.version for policy, _ in kept])
        self.save_outcomes()

    def save_outcomes(self) -> None:
        """Write the live records to ``files`` if they changed since the last write; a
        failure is logged (the records stay in memory, the next change writes again)."""
        if self.files is None:
            return
        with self._save_lock:
            generation, raw = self.outcomes.dump()
            if generation == self._saved:
                return
            try:
                self.files.write_outcomes(raw)
            except OSError as e:
                log.warning("store: outcome records not written", extra={"error": str(e)})
                return
            self._saved = generation

    def info(self, policy: ServedModel) -> PolicyInfo:
        """``GET /v1/policy`` of ``policy`` (the serving one): its metadata, the kept
        history and the live records."""
        return policy.info(self.history(), self.outcomes.live(), self.outcomes.last_rollback())

    def history(self) -> list[str]:
        """Kept versions, oldest first."""
        with self._lock:
            return [p.version for p in self._versions]
