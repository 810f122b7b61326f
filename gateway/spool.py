"""The spool: readings the gateway (or the bridge) could not deliver, kept on disk until a later run or a replay sends them.

One JSON object a line, oldest first, each naming its building (the readings body of
POST /v1/buildings/{id}/readings, one row a line):

    {"building_id": "3f2c...", "reading": {"timestamp": "2017-07-01T00:15:00-07:00", "zone_temp_c": ...}}

Appends go to the end of the file and are fsync'ed, so a crash in the middle of one can
tear only the last line, which `read()` skips with a warning; the lines before it stay
whole. Removing delivered lines rewrites the file through a temporary file and an atomic
rename. Both happen under an exclusive lock on the spool's directory (flock, so no lock
file is left behind), so a run and a replay on the same spool do not lose each other's lines. Re-sending a line is harmless: the service's ingestion is an
idempotent upsert keyed by building and timestamp.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
from collections import Counter
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

SPOOL_NAME = "unsent_readings.jsonl"  # the default spool, next to the run's readings.csv


@dataclass(frozen=True)
class SpoolEntry:
    """One spooled reading and the line that holds it (the line is its identity for removal)."""

    building_id: str
    reading: dict[str, Any]
    line: str  # without the newline


def encode(building_id: str, reading: dict[str, Any]) -> str:
    """Return the spool line of one reading (no newline)."""
    return json.dumps({"building_id": str(building_id), "reading": reading}, separators=(",", ":"), allow_nan=False)


class Spool:
    """An append-only JSON-lines file of unsent readings with locked, atomic removal."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"Spool({str(self.path)!r})"

    @contextmanager
    def _locked(self) -> Iterator[None]:
        # The directory, not the file: the file is replaced by a rename, which a lock on it would not survive.
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path.parent, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # releases the lock

    def _read_unlocked(self) -> list[SpoolEntry]:
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return []
        entries: list[SpoolEntry] = []
        lines = text.split("\n")
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
                entry = SpoolEntry(str(obj["building_id"]), dict(obj["reading"]), line)
            except (ValueError, KeyError, TypeError):
                torn = number == len(lines) and not text.endswith("\n")
                logger.warning(
                    "%s line %d: %s, skipped", self.path, number, "torn last line" if torn else "not a spooled reading"
                )
                continue
            entries.append(entry)
        return entries

    def read(self) -> list[SpoolEntry]:
        """Return every readable entry, oldest first ([] when the file does not exist)."""
        if not self.path.exists():
            return []
        with self._locked():
            return self._read_unlocked()

    def append(self, building_id: str, readings: Iterable[dict[str, Any]]) -> int:
        """Append readings of one building (in the given order) and fsync; return how many."""
        lines = [encode(building_id, r) for r in readings]
        if not lines:
            return 0
        with self._locked():
            self._append_unlocked(lines)
        return len(lines)

    def _append_unlocked(self, lines: list[str]) -> None:
        with open(self.path, "a+b") as fh:
            fh.seek(0, os.SEEK_END)
            if fh.tell() > 0:
                fh.seek(-1, os.SEEK_END)
                if fh.read(1) != b"\n":
                    fh.write(b"\n")  # after a torn last line: never glue a new line onto it
            fh.write(("\n".join(lines) + "\n").encode())
            fh.flush()
            os.fsync(fh.fileno())

    def update(self, *, remove: Iterable[str] = (), append: tuple[str, Iterable[dict[str, Any]]] | None = None) -> int:
        """Drop the given lines (once each), then append ``(building_id, readings)``; return the lines left.

        The file is rewritten through a temporary file and renamed over the old one; when nothing
        is left it is removed.
        """
        to_remove = Counter(remove)
        new_lines = [encode(append[0], r) for r in append[1]] if append is not None else []
        with self._locked():
            if not to_remove:
                if new_lines:
                    self._append_unlocked(new_lines)
                return len(self._read_unlocked())
            kept: list[str] = []
            for entry in self._read_unlocked():
                if to_remove[entry.line] > 0:
                    to_remove[entry.line] -= 1
                else:
                    kept.append(entry.line)
            kept.extend(new_lines)
            if not kept:
                self.path.unlink(missing_ok=True)
                return 0
            tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
            with open(tmp, "wb") as fh:
                fh.write(("\n".join(kept) + "\n").encode())
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
            _fsync_dir(self.path.parent)
            return len(kept)


def _fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable (best effort: not every file system allows it)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
