"""CSV tables written the one way: a log appended row by row, and a whole table at once.

Every run log (metrics, evaluations, the learner's status and episodes, a worker's
ledger) is a :class:`CsvLog`; every summary table a benchmark or a command writes
goes through :func:`write_csv`.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any


class CsvLog:
    """A CSV file written row by row and flushed after each, so a killed run keeps its log.

    ``append``: continue an existing non-empty file (its header stays); otherwise the
    file starts afresh. Keys of a row that are not among ``fields`` are ignored.
    """

    def __init__(self, path: Path, fields: Sequence[str], append: bool = False) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        append = append and path.is_file() and path.stat().st_size > 0
        self.path = path
        self._file = open(path, "a" if append else "w", newline="")  # noqa: SIM115 (close())
        self._writer = csv.DictWriter(self._file, fieldnames=list(fields), extrasaction="ignore")
        if not append:
            self._writer.writeheader()
            self._file.flush()

    def write(self, row: Mapping[str, object]) -> None:
        self._writer.writerow(row)
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def _as_mapping(row: Any) -> Mapping[str, object]:
    if is_dataclass(row) and not isinstance(row, type):
        return asdict(row)
    return dict(row)


def write_csv(path: Path, rows: Iterable[Any], fieldnames: Sequence[str] | None = None) -> None:
    """Write ``rows`` (mappings or dataclass instances) as one CSV table.

    The columns are ``fieldnames``, else the first row's keys (a dataclass's fields).
    Without rows and without ``fieldnames`` nothing is written.
    """
    rows = [_as_mapping(r) for r in rows]
    if fieldnames is None:
        if not rows:
            return
        fieldnames = list(rows[0])
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fieldnames))
        w.writeheader()
        w.writerows(rows)


def read_csv(path: Path) -> list[dict[str, str]]:
    """A CSV table's rows ([] when the file is missing)."""
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))
