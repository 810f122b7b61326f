"""The record of served decisions, written behind the answers, in batches, on a thread of its own.

A decision's answer does not wait for its record (``GET /decision``), and neither does the next
decision: a record written per request in the thread pool right after each answer costs the next
back-to-back request the write's CPU and GIL time. :class:`DecisionRecorder` queues each served decision with the time
it was served and writes what has queued within ``max_delay_s`` in one transaction (one upsert per
decision; a later answer for the same interval replaces an earlier one).

What it keeps of the guarantees (docs/reliability.md): every decision served is stored, unless the
database refuses the write (then it is logged, as before) or the process dies within ``max_delay_s``
of serving it (the building got its answer; the same window as Postgres' asynchronous commit of the
record). A reader in this process sees every decision served before it asked (``GET /decisions``
and the dashboard's views call :meth:`flush` before their first read: api.deps.RecordedDecisionsDep);
another replica sees it ``max_delay_s`` later at most. A full queue (a
database that stopped taking writes under load) makes :meth:`submit` write in the caller's thread
instead of growing without bound. ``max_delay_s`` 0 (``MODNN_DECISION_RECORD_DELAY_MS=0``) writes every
record in the caller's thread, before the answer leaves: nothing is lost to a kill, for the write's
time in every answer.
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
import time
from collections.abc import Callable

from sqlalchemy.orm import Session

from service.domain import decisions
from service.storage.base import utcnow

logger = logging.getLogger(__name__)


class DecisionRecorder:
    """Queue of served decisions and the thread that writes them (``close`` writes what is left)."""

    def __init__(
        self,
        sessionmaker: Callable[[], Session],
        *,
        is_unavailable: Callable[[BaseException], bool],
        max_delay_s: float = 0.02,
        max_batch: int = 500,
        max_pending: int = 10_000,
    ) -> None:
        self._sessionmaker = sessionmaker
        self._is_unavailable = is_unavailable  # a database that cannot take writes now: logged as a warning
        self._max_delay_s = max_delay_s
        self._max_batch = max_batch
        self._max_pending = max_pending
        self._pending: list[tuple[decisions.DecisionResult, dt.datetime]] = []
        self._cond = threading.Condition()
        self._submitted = 0  # decisions queued so far
        self._done = 0  # of those, written (or lost and logged)
        self._hurry = False  # a flush is waiting: write without the delay
        self._closed = False
        self._thread: threading.Thread | None = None  # started by the first submit, stopped by close

    def submit(self, decision: decisions.DecisionResult) -> None:
        """Queue a decision that has been served (now) for its record (or write it now: ``max_delay_s`` 0)."""
        served = (decision, utcnow())
        if self._max_delay_s <= 0:
            self._write([served])
            return
        with self._cond:
            if not self._closed and len(self._pending) < self._max_pending:
                self._pending.append(served)
                self._submitted += 1
                if self._thread is None:
                    self._thread = threading.Thread(target=self._run, name="modnn-decision-recorder", daemon=True)
                    self._thread.start()
                # Wake the writer only when it waits for a first record or the batch is full: while it
                # gathers, a wake-up per decision costs the deciding thread a GIL hand-over, for nothing.
                if len(self._pending) == 1 or len(self._pending) >= self._max_batch:
                    self._cond.notify_all()
                return
        self._write([served])  # closed, or the queue is full: write it here

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Wait until every decision queued before the call is written (or lost and logged)."""
        with self._cond:
            target = self._submitted
            if self._done >= target:
                return True
            self._hurry = True
            self._cond.notify_all()
            return self._cond.wait_for(lambda: self._done >= target, timeout_s)

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued and stop the thread (a later submit starts another)."""
        with self._cond:
            self._closed = True
            thread = self._thread
            self._cond.notify_all()
        if thread is not None:
            thread.join(timeout_s)
        with self._cond:
            self._thread = None
            self._closed = False

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending or self._closed)
                if not self._pending:
                    return  # closed, nothing left
                # Gather what arrives within the delay (a flush or close cuts it short).
                deadline = time.monotonic() + self._max_delay_s
                while not (self._closed or self._hurry) and len(self._pending) < self._max_batch:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0 or not self._cond.wait(remaining):
                        break
                batch, self._pending = self._pending[: self._max_batch], self._pending[self._max_batch :]
            self._write(batch)
            with self._cond:
                self._done += len(batch)
                if not self._pending:
                    self._hurry = False
                self._cond.notify_all()

    def _write(self, batch: list[tuple[decisions.DecisionResult, dt.datetime]]) -> None:
        """Write ``batch``; a failure loses only these records (the buildings have their answers)."""
        try:
            with self._sessionmaker() as session:
                try:
                    decisions.record_many(session, batch)
                except BaseException:
                    session.rollback()
                    raise
        except Exception as exc:
            served = ", ".join(f"{d.building_id} at {d.timestamp.isoformat()}" for d, _ in batch[:5])
            more = f" and {len(batch) - 5} more" if len(batch) > 5 else ""
            if self._is_unavailable(exc):
                # The database reads but does not take writes (read-only, disk full, unwritable file):
                # the buildings got their decisions; only the records are lost (docs/reliability.md).
                logger.warning("%d decision(s) served but not recorded (%s%s): %s", len(batch), served, more, exc)
            else:
                logger.exception("%d decision(s) served but not recorded (%s%s)", len(batch), served, more)
