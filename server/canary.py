"""The canary: each policy version's live success from the outcomes the cell reports, and
the rule by which the server rolls a worse new version back by itself.

The cell reports how each episode ended (``shared.api.OutcomeReport``) with its next
``/v1/act`` or to ``POST /v1/outcome``. One policy's :class:`OutcomeBook` keeps, per
version, the episodes and successes reported (each episode id counted once among the
last :data:`SEEN_EPISODES` ids), its last ``window`` outcomes, and the canary's verdict.
A version's record outlives its serving: a late report for a replaced or rolled-back
version still counts toward it.

**The rule** (:class:`CanaryRule`). When an upload replaces a version that stays kept
(the one a rollback would serve again), the new version, the *candidate*, is compared
with it, the *baseline*:

- after each of the candidate's first ``window`` outcomes from its ``min_episodes``-th
  on, while the baseline's record holds at least ``min_episodes`` outcomes, a one-sided
  Fisher exact test of "the candidate succeeds less often" compares the candidate's s
  successes of n with the baseline's b of its last m <= ``window`` outcomes:
  p = P(X <= s), X hypergeometric (m + n outcomes, b + s successes, n drawn)
  (:func:`fisher_worse`);
- p <= ``alpha``: the candidate is rolled back (``ServerState.settle``, through the one
  install path) and the reason recorded;
- ``window`` outcomes without that: it has passed, and is never tested again, so a good
  version cannot be rolled back by noise later in a long stream.

**The defaults** (window 50, min_episodes 10, alpha 0.005). Fisher's test is exact and
conservative; the 41 looks (n = 10..50) make the chance of a false rollback larger than
alpha. :func:`rollback_chance` computes it exactly for a candidate as good as its
baseline (same true rate p, a baseline of 50 outcomes): at most 1.3 % over all p
(1.3 % at p = 0.5, 0.75 % at 0.9, 0.36 % at 0.95; less with a shorter baseline).
A real drop is caught within the window: 0.9 to 0.5 with 98 % chance, 0.8 to 0.5
with 76 %, and a version that fails every episode after a 0.9 one at its 10th
outcome (tests/test_canary.py checks these).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Annotated, Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationError

from shared.api import (
    EPISODE_ID,
    VERSION_DIGEST,
    CanaryRollback,
    CanaryVerdict,
    LiveRecord,
    OutcomeReport,
)
from shared.stats import wilson

log = logging.getLogger("deictic.server")

SEEN_EPISODES = 4096
"""Episode ids a policy remembers for idempotency: a report whose id is among the last
this many is a duplicate (days of one cell's episodes; persisted with the records)."""
RECORDS_KEPT = 32
"""Versions whose records a policy keeps, the most recently serving ones."""
Result = Literal["counted", "duplicate", "unknown_version"]
"""What became of an outcome report (``shared.api.OutcomeReceipt.result``)."""


def fisher_worse(s: int, n: int, b: int, m: int) -> float:
    """One-sided Fisher exact p of "s of n succeed less often than b of m":
    P(X <= s) for X hypergeometric with m + n outcomes, b + s successes and n drawn."""
    total, good = m + n, b + s
    lo = max(0, n - (total - good))
    tail = sum(math.comb(good, x) * math.comb(total - good, n - x) for x in range(lo, s + 1))
    return tail / math.comb(total, n)


@dataclass(frozen=True)
class CanaryRule:
    """When a new version counts as worse than the one it replaced (``ServerSettings``'
    ``canary*`` settings document each)."""

    enabled: bool
    window: int
    min_episodes: int
    alpha: float

    def p_value(self, s: int, n: int, b: int, m: int) -> float | None:
        """:func:`fisher_worse` of a candidate's s of n against a baseline's b of m, or None
        while either has fewer than ``min_episodes`` outcomes."""
        if n < self.min_episodes or m < self.min_episodes:
            return None
        return fisher_worse(s, n, b, m)


def rollback_chance(
    rule: CanaryRule, p_baseline: float, p_candidate: float, baseline: int | None = None
) -> float:
    """The exact chance that the rule rolls back, within its window, a candidate of true
    success rate ``p_candidate`` compared with ``baseline`` (default: ``window``) outcomes
    of a version of rate ``p_baseline``; with equal rates, its false-rollback rate.

    Over each baseline count b (binomial), the candidate's successes are carried look by
    look (n = 1..window), the paths the test rejects removed as they are.
    """
    m = rule.window if baseline is None else baseline
    total = 0.0
    for b in range(m + 1):
        weight = math.comb(m, b) * p_baseline**b * (1 - p_baseline) ** (m - b)
        paths = np.zeros(rule.window + 1)
        paths[0] = 1.0
        rejected = 0.0
        for n in range(1, rule.window + 1):
            paths[1 : n + 1] = paths[1 : n + 1] * (1 - p_candidate) + paths[:n] * p_candidate
            paths[0] *= 1 - p_candidate
            for s in range(n + 1):  # p grows with s: reject s = 0, 1, ... while p <= alpha
                p = rule.p_value(s, n, b, m)
                if p is None or p > rule.alpha:
                    break
                rejected += paths[s]
                paths[s] = 0.0
        total += weight * rejected
    return total


class Due(NamedTuple):
    """A candidate the canary found worse, not yet rolled back."""

    candidate: str
    baseline: str
    reason: str


@dataclass
class Record:
    """One version's outcomes."""

    version: str
    window: int
    episodes: int = 0
    successes: int = 0
    recent: deque[bool] = field(default_factory=deque)
    """Its last ``window`` outcomes, oldest first."""
    labels: dict[str, int] = field(default_factory=dict)
    """Episodes by label source."""
    canary: CanaryVerdict | None = None
    """Its comparison with the version it replaced, if it was compared."""

    def __post_init__(self) -> None:
        self.recent = deque(self.recent, maxlen=self.window)

    def add(self, success: bool, label: str) -> None:
        self.episodes += 1
        self.successes += int(success)
        self.recent.append(success)
        self.labels[label] = self.labels.get(label, 0) + 1

    def live(self) -> LiveRecord:
        """Its ``GET /v1/policy`` view."""
        n = self.episodes
        return LiveRecord(
            version=self.version,
            episodes=n,
            successes=self.successes,
            rate=self.successes / n if n else None,
            interval=wilson(self.successes, n),
            recent_episodes=len(self.recent),
            recent_successes=sum(self.recent),
            labels=dict(self.labels),
            canary=self.canary,
        )


class _KeptRecord(BaseModel):
    """A record as ``outcomes.json`` keeps it."""

    model_config = ConfigDict(extra="forbid")

    version: str = Field(pattern=VERSION_DIGEST)
    episodes: int = Field(ge=0)
    successes: int = Field(ge=0)
    recent: str = Field(pattern=r"^[01]*$", description="its last outcomes, 1 a success")
    labels: dict[str, int]
    canary: CanaryVerdict | None


class _KeptBook(BaseModel):
    """``outcomes.json``: a policy's records, remembered episode ids and last canary rollback."""

    model_config = ConfigDict(extra="forbid")

    format: Literal[1]
    records: list[_KeptRecord]
    seen: list[Annotated[str, StringConstraints(pattern=EPISODE_ID)]] = Field(
        max_length=SEEN_EPISODES
    )
    rollback: CanaryRollback | None


class OutcomeBook:
    """One policy's live records and its canary; thread-safe.

    Reports come from requests (:meth:`report`); the store tells it what serves
    (:meth:`swapped`, :meth:`rolled_back`, :meth:`restored`), under the server's swap lock.
    """

    def __init__(self, rule: CanaryRule) -> None:
        self.rule = rule
        self._lock = threading.Lock()
        self._records: OrderedDict[str, Record] = OrderedDict()
        """By version, the most recently serving last."""
        self._seen: OrderedDict[str, None] = OrderedDict()
        self._candidate: str | None = None
        """The version the canary watches (state watching or rollback_due), if any."""
        self._rollback: CanaryRollback | None = None
        self.generation = 0
        """Counts changes, so the store writes only a changed book."""

    def report(self, outcome: OutcomeReport) -> Result:
        """Count ``outcome`` toward its version's record (once per episode id), and test the
        candidate if it is the candidate's; what became of it."""
        with self._lock:
            rec = self._records.get(outcome.policy_version)
            if rec is None:
                return "unknown_version"
            if outcome.episode in self._seen:
                return "duplicate"
            self._seen[outcome.episode] = None
            if len(self._seen) > SEEN_EPISODES:
                self._seen.popitem(last=False)
            rec.add(outcome.success, outcome.label_source)
            if rec.version == self._candidate:
                self._judge(rec, outcome.success)
            self.generation += 1
            return "counted"

    def _judge(self, rec: Record, success: bool) -> None:
        """Count one outcome of the candidate and test it (the rule in the module docstring)."""
        w = rec.canary
        if w is None or w.state != "watching":
            return
        n, s = w.episodes + 1, w.successes + int(success)
        update: dict[str, object] = {"episodes": n, "successes": s}
        base = self._records.get(w.baseline)
        if base is not None:
            m, b = len(base.recent), sum(base.recent)
            p = self.rule.p_value(s, n, b, m)
            if p is not None:
                update |= {"baseline_episodes": m, "baseline_successes": b, "p_value": p}
                if p <= self.rule.alpha:
                    update |= {
                        "state": "rollback_due",
                        "reason": (
                            f"canary: {s}/{n} successes against {b}/{m} of {w.baseline} (the "
                            f"last {m} outcomes of the version it replaced); one-sided Fisher "
                            f"exact p = {p:.3g} <= alpha {self.rule.alpha}"
                        ),
                        "decided_at": time.time(),
                    }
        if n >= self.rule.window and update.get("state") is None:
            tested = update.get("p_value", w.p_value) is not None
            update |= {"state": "passed" if tested else "unjudged", "decided_at": time.time()}
            if not tested:
                update["reason"] = (
                    f"{w.baseline} had fewer than {self.rule.min_episodes} outcomes to compare with"
                )
            self._candidate = None
        rec.canary = w.model_copy(update=update)

    def _due(self) -> Due | None:
        rec = self._records.get(self._candidate) if self._candidate is not None else None
        w = rec.canary if rec is not None else None
        if rec is None or w is None or w.state != "rollback_due":
            return None
        return Due(rec.version, w.baseline, w.reason or "")

    def due(self) -> Due | None:
        """The serving candidate the canary found worse, if one awaits its rollback."""
        with self._lock:
            return self._due()

    def _ensure(self, version: str) -> Record:
        """The record of ``version`` (made if new), moved to the most recent end."""
        rec = self._records.get(version)
        if rec is None:
            rec = self._records[version] = Record(version, self.rule.window)
        self._records.move_to_end(version)
        while len(self._records) > RECORDS_KEPT:
            self._records.popitem(last=False)
        return rec

    def _end(self, reason: str, state: Literal["rolled_back", "replaced"]) -> None:
        """End the watch of the candidate, if any, with ``state`` and ``reason``."""
        rec = self._records.get(self._candidate) if self._candidate is not None else None
        self._candidate = None
        if rec is None or rec.canary is None:
            return
        update: dict[str, object] = {"state": state, "decided_at": time.time()}
        if state == "replaced" or rec.canary.reason is None:
            update["reason"] = reason
        rec.canary = rec.canary.model_copy(update=update)

    def end(self, reason: str) -> None:
        """End the watch without a rollback (its baseline can no longer be served)."""
        with self._lock:
            self._end(reason, "replaced")
            self.generation += 1

    def swapped(self, new: str, old: str | None, old_kept: bool) -> None:
        """``new`` serves, replacing ``old`` (None: nothing served); the canary watches it
        if ``old`` stays kept (the version a rollback would serve)."""
        with self._lock:
            self._end(f"replaced by {new} before a decision", "replaced")
            rec = self._ensure(new)
            if self.rule.enabled and old is not None and old_kept and old != new:
                self._ensure(old)
                self._records.move_to_end(new)
                rec.canary = CanaryVerdict(
                    state="watching",
                    baseline=old,
                    episodes=0,
                    successes=0,
                    baseline_episodes=0,
                    baseline_successes=0,
                    p_value=None,
                    reason=None,
                    decided_at=None,
                )
                self._candidate = new
            self.generation += 1

    def rolled_back(self, dropped: str, serving: str, reason: str | None) -> None:
        """``dropped`` no longer serves, ``serving`` does again: by the canary (``reason``)
        or by a management call (None)."""
        with self._lock:
            if reason is None:
                if dropped == self._candidate:
                    self._end("rolled back by a management call before a decision", "replaced")
            else:
                if dropped == self._candidate:
                    self._end(reason, "rolled_back")
                self._rollback = CanaryRollback(
                    from_version=dropped, to_version=serving, reason=reason, at=time.time()
                )
            self._ensure(serving)
            self.generation += 1

    def restored(self, kept: list[str]) -> None:
        """A restart serves ``kept`` (oldest first, the last serving): each gets a record,
        and a watch of another version than the serving one ends."""
        with self._lock:
            for version in kept:
                self._ensure(version)
            if self._candidate is not None and self._candidate != kept[-1]:
                self._end("the server restarted serving another version", "replaced")
            self.generation += 1

    def record(self, version: str) -> LiveRecord | None:
        """The live record of ``version``, if the book keeps one."""
        with self._lock:
            rec = self._records.get(version)
            return rec.live() if rec is not None else None

    def live(self) -> list[LiveRecord]:
        """Every kept record, the most recently serving last."""
        with self._lock:
            return [rec.live() for rec in self._records.values()]

    def last_rollback(self) -> CanaryRollback | None:
        """The last rollback the canary made, and why."""
        with self._lock:
            return self._rollback

    def dump(self) -> tuple[int, bytes]:
        """(the generation, ``outcomes.json``'s bytes) of the book as it is."""
        with self._lock:
            doc = _KeptBook(
                format=1,
                records=[
                    _KeptRecord(
                        version=r.version,
                        episodes=r.episodes,
                        successes=r.successes,
                        recent="".join("1" if x else "0" for x in r.recent),
                        labels=r.labels,
                        canary=r.canary,
                    )
                    for r in self._records.values()
                ],
                seen=list(self._seen),
                rollback=self._rollback,
            )
            return self.generation, doc.model_dump_json().encode()

    def load(self, raw: bytes) -> None:
        """Start from ``outcomes.json``'s bytes; one that does not read is logged and
        ignored (statistics never stop a start)."""
        try:
            doc = _KeptBook.model_validate_json(raw)
        except ValidationError as e:
            log.error("outcome records unreadable; starting without them", extra={"error": str(e)})
            return
        with self._lock:
            for kept in doc.records[-RECORDS_KEPT:]:
                recent = deque((c == "1" for c in kept.recent), maxlen=self.rule.window)
                self._records[kept.version] = Record(
                    kept.version,
                    self.rule.window,
                    kept.episodes,
                    min(kept.successes, kept.episodes),
                    recent,
                    dict(kept.labels),
                    kept.canary,
                )
                if kept.canary is not None and kept.canary.state in ("watching", "rollback_due"):
                    self._candidate = kept.version
            self._seen = OrderedDict.fromkeys(doc.seen)
            self._rollback = doc.rollback
