"""Episode audit: the workers' ledgers against the learner's ``episodes.csv``.

Each worker started with ``--ledger`` writes one row per episode it published
(``shared.episode_writer.LEDGER_FIELDS``); the learner writes one row per episode it
decoded and what became of it (``workers.learner_status.EPISODE_FIELDS``), appended
across restarts. :func:`audit` matches the two by (worker id, incarnation, seq):
an episode is *lost* when it was published and never reached any learner, a
*duplicate* when one learner process accepted it more than once. An episode a
restarted learner accepts again was lost with the dead one's replay (taken
after its last checkpoint, which holds what its replay had) and sent again by
its worker: *recovered*, not a duplicate. A publish within
``grace_s`` of a fault (:class:`Fault`) may die with it: just before, in the
sockets of a killed process; just after a learner or router went, until the
workers notice its control has stopped (``FollowConfig.control_stale_s``) and
hold their episodes. Such losses are counted apart as *in flight*; every other
loss is a fault of the system.
"""

from __future__ import annotations

import csv
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

EpisodeId = tuple[str, int, int]
"""(worker id, incarnation, seq): names one published episode."""


@dataclass(frozen=True)
class Fault:
    """A kill or restart at Unix time ``time``; ``worker`` None: it hit every worker's
    episodes (the learner or the router)."""

    time: float
    worker: str | None = None
    what: str = ""


@dataclass(frozen=True)
class Published:
    """One row of a worker's ledger."""

    id: EpisodeId
    time: float
    steps: int


@dataclass
class AuditReport:
    """What the audit counted."""

    published: int = 0
    """Episodes in the workers' ledgers."""
    received: int = 0
    """Of those, episodes some learner decoded (any outcome)."""
    outcomes: dict[str, int] = field(default_factory=dict)
    """Learner rows by outcome ('accepted', 'stale', 'duplicates', ...)."""
    accepted_twice: int = 0
    """Episodes one learner process accepted more than once (0 when dedup works)."""
    recovered: int = 0
    """Episodes a later learner process accepted again (resent after a restart)."""
    lost_in_flight: int = 0
    """Published within ``grace_s`` of a fault that could take them, never received."""
    lost: int = 0
    """Published, never received, and no fault to explain it."""
    lost_ids: list[EpisodeId] = field(default_factory=list)
    """The first few unexplained losses, for the log."""


def read_ledgers(paths: Iterable[Path]) -> list[Published]:
    """Every complete row of the worker ledgers (a row cut short by kill -9 is skipped)."""
    rows = []
    for path in paths:
        with path.open(newline="") as f:
            for r in csv.DictReader(f):
                try:
                    ident = (r["worker_id"], int(r["incarnation"]), int(r["seq"]))
                    rows.append(Published(ident, float(r["time"]), int(r["steps"])))
                except (KeyError, TypeError, ValueError):
                    continue  # the last line of a killed worker
    return rows


def read_learner(path: Path) -> list[tuple[EpisodeId, str, str]]:
    """(episode id, outcome, learner id) of every complete row of ``episodes.csv``."""
    rows = []
    with path.open(newline="") as f:
        for r in csv.DictReader(f):
            try:
                ident = (r["worker_id"], int(r["incarnation"]), int(r["seq"]))
            except (KeyError, TypeError, ValueError):
                continue
            if r.get("outcome"):
                rows.append((ident, r["outcome"], r.get("learner_id") or ""))
    return rows


def audit(
    published: list[Published],
    learner: list[tuple[EpisodeId, str, str]],
    faults: Iterable[Fault] = (),
    grace_s: float = 3.0,
) -> AuditReport:
    """Match published against received episodes; see the module docstring."""
    faults = list(faults)
    seen = {ident for ident, _, _ in learner}
    taken = [(ident, who) for ident, outcome, who in learner if outcome == "accepted"]
    by_learner = Counter(taken)
    learners: dict[EpisodeId, set[str]] = {}
    for ident, who in taken:
        learners.setdefault(ident, set()).add(who)
    rep = AuditReport(
        published=len(published),
        received=sum(p.id in seen for p in published),
        outcomes=dict(Counter(outcome for _, outcome, _ in learner)),
        accepted_twice=sum(n > 1 for n in by_learner.values()),
        recovered=sum(len(w) - 1 for w in learners.values()),
    )
    for p in published:
        if p.id in seen:
            continue
        hit = any(
            (f.worker is None or f.worker == p.id[0]) and abs(f.time - p.time) <= grace_s
            for f in faults
        )
        if hit:
            rep.lost_in_flight += 1
        else:
            rep.lost += 1
            if len(rep.lost_ids) < 10:
                rep.lost_ids.append(p.id)
    return rep
