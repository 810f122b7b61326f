"""The training worker: claims queued runs and supervises each one's child process.

One worker executes one run at a time. Each iteration it first re-queues (or fails) runs
whose lease expired anywhere (a worker that died), then claims the oldest queued run, starts
``python -m service.domain.training_worker <run_id>`` (settings as JSON on stdin) and, while
the child runs, renews the lease every ``lease_s / 3`` and enforces ``training_timeout_s``:

- the child exits having recorded the outcome itself (succeeded, or failed with its error);
- the child dies (crash, OOM kill, ``os._exit``) without recording it: the run is failed with
  the exit code or signal and the last line of its stderr;
- the timeout passes: the child is killed and the run failed "timed out after N s";
- the worker is asked to stop: the child is terminated and the run goes back to the queue
  (the attempt is not counted), so another worker takes it up;
- the lease is lost (another worker re-queued the run): the child is killed, nothing recorded.

The champion and its decisions are untouched by any of these: only a successful run's final
transaction changes the registry.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Sequence
from pathlib import Path

from sqlalchemy.orm import Session, sessionmaker

import service
from service.config import Settings
from service.domain import training
from service.procs import stop_process
from service.storage.models import ACTIVE_RUN_STATUSES, TrainingRun

logger = logging.getLogger(__name__)

KILL_GRACE_S = 5.0  # SIGTERM, then SIGKILL after this
STDERR_TAIL_CHARS = 2000


def settings_to_json(settings: Settings) -> str:
    """Serialise settings for the child (secrets included: this goes through a pipe, never argv or env)."""
    data = settings.model_dump(mode="json")
    data["admin_token"] = settings.admin_token.get_secret_value()
    if settings.admin_token_previous is not None:
        data["admin_token_previous"] = settings.admin_token_previous.get_secret_value()
    return json.dumps(data)


def new_owner_id() -> str:
    """Return a lease owner id unique to this worker (host, pid, random)."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def child_command(run_id: str, owner: str) -> list[str]:
    """Return the command line of the child process that executes a run."""
    return [sys.executable, "-m", "service.domain.training_worker", run_id, "--owner", owner,
            "--parent-pid", str(os.getpid())]


def spare_command() -> list[str]:
    """Return the command line of a spare child: it starts up, then waits for its run on stdin."""
    return [sys.executable, "-m", "service.domain.training_worker", "--spare", "--parent-pid", str(os.getpid())]


def child_env() -> dict[str, str]:
    """The child's environment: this process's, with the package importable."""
    env = dict(os.environ)
    package_root = str(Path(service.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH", "")) if p)
    return env


class Spare:
    """A training child started ahead of its run (``MODNN_TRAINING_PRESTART``): its imports are done
    when the worker claims the next run, which it then gets on stdin with the settings."""

    def __init__(self) -> None:
        self.stderr = tempfile.TemporaryFile(mode="w+b")
        self.proc = subprocess.Popen(spare_command(), stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                     stderr=self.stderr, env=child_env())

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        """Stop a spare that got no run (EOF on stdin ends it), and drop its stderr."""
        try:
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=KILL_GRACE_S)
        except subprocess.TimeoutExpired:
            _kill(self.proc)
        self.stderr.close()


class TrainingWorker:
    """Claims and executes queued runs, one at a time; ``run_forever`` until ``stop`` is set."""

    def __init__(
        self,
        settings: Settings,
        sm: sessionmaker[Session],
        *,
        owner: str | None = None,
        command: Sequence[str] | None = None,
    ) -> None:
        self.settings = settings
        self.sm = sm
        self.owner = owner or new_owner_id()
        # A fixed command replaces the training child (tests: a child that crashes or hangs).
        self.command = list(command) if command is not None else None
        self.stop_event = threading.Event()
        self.executed: list[str] = []  # run ids this worker executed, in order
        self._spare: Spare | None = None  # the next run's child, started ahead (settings.training_prestart)

    # --- the loop ------------------------------------------------------------------------------------

    def run_forever(self) -> None:
        """Poll for work until ``stop_event`` is set; one bad iteration never ends the loop."""
        logger.info("training worker %s started (poll %.1f s)", self.owner, self.settings.worker_poll_s)
        try:
            while not self.stop_event.is_set():
                try:
                    self._keep_spare()
                    worked = self.run_once()
                except Exception:
                    logger.exception("training worker %s: iteration failed; continuing", self.owner)
                    worked = False
                if not worked:
                    self.stop_event.wait(self.settings.worker_poll_s)
        finally:
            if self._spare is not None:
                self._spare.close()
                self._spare = None
        logger.info("training worker %s stopped", self.owner)

    def _keep_spare(self) -> None:
        """With ``training_prestart`` (and the real child), have a live spare child ready."""
        if not self.settings.training_prestart or self.command is not None:
            return
        if self._spare is not None and not self._spare.alive():
            self._spare.close()  # it died while waiting (its stderr says why): start another
            self._spare = None
        if self._spare is None:
            self._spare = Spare()

    def run_once(self) -> bool:
        """Reap expired leases, claim one queued run and execute it; return whether a run was executed."""
        with self.sm() as session:
            training.reap_expired(session, max_attempts=self.settings.training_max_attempts)
        with self.sm() as session:
            run = training.claim_next(session, owner=self.owner, lease_s=self.settings.lease_s)
        if run is None:
            return False
        self.executed.append(run.id)
        logger.info("training worker %s executing run %s of building %s", self.owner, run.id, run.building_id)
        self.supervise(run)
        return True

    # --- one run ------------------------------------------------------------------------------------------

    def supervise(self, run: TrainingRun) -> str:
        """Run the child for a claimed run to its end; return what happened (for logs and tests)."""
        s = self.settings
        spare, self._spare = self._spare, None
        if spare is not None and not spare.alive():
            spare.close()
            spare = None
        if spare is not None:
            proc, err = spare.proc, spare.stderr
            job = json.dumps({"run_id": run.id, "owner": self.owner, "settings": json.loads(settings_to_json(s))})
        else:
            command = self.command or child_command(run.id, self.owner)
            err = tempfile.TemporaryFile(mode="w+b")
            proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=err,
                                    env=child_env())
            job = settings_to_json(s)
        with err:
            started = time.monotonic()
            try:
                assert proc.stdin is not None
                proc.stdin.write(job.encode())
                proc.stdin.close()
            except BrokenPipeError:
                pass  # the child died at once; its exit code tells
            outcome = self._watch(proc, run.id, started)
            err.seek(0)
            tail = err.read().decode(errors="replace")[-STDERR_TAIL_CHARS:]
        if outcome == "exited":
            outcome = self._after_exit(run.id, proc.returncode, tail)
        if outcome not in ("succeeded", "recorded"):
            logger.info("training run %s child output (tail):\n%s", run.id, tail)
        return outcome

    def _watch(self, proc: subprocess.Popen[bytes], run_id: str, started: float) -> str:
        s = self.settings
        renew_every = max(0.2, s.lease_s / 3)
        next_renew = time.monotonic() + renew_every
        while True:
            try:
                proc.wait(timeout=0.2)
                return "exited"
            except subprocess.TimeoutExpired:
                pass
            now = time.monotonic()
            if self.stop_event.is_set():
                _kill(proc)
                with self.sm() as session:
                    training.release(session, run_id=run_id, owner=self.owner, note="worker shut down; re-queued")
                logger.info("training run %s re-queued: worker %s shutting down", run_id, self.owner)
                return "released"
            if now - started > s.training_timeout_s:
                _kill(proc)
                with self.sm() as session:
                    training.fail(session, run_id=run_id, owner=self.owner,
                                  error=f"timed out after {s.training_timeout_s:g} s")
                return "timed_out"
            if now >= next_renew:
                next_renew = now + renew_every
                try:
                    with self.sm() as session:
                        held = training.renew_lease(session, run_id=run_id, owner=self.owner, lease_s=s.lease_s)
                except Exception:
                    logger.exception("training run %s: lease renewal failed; retrying", run_id)
                    continue
                if not held:
                    if self._recorded(run_id) and _exits_within(proc, KILL_GRACE_S):
                        return "exited"  # the child stored its outcome (which ends the lease) and is exiting
                    _kill(proc)
                    logger.warning("training run %s: lease lost by %s; child killed", run_id, self.owner)
                    return "lease_lost"

    def _recorded(self, run_id: str) -> bool:
        """Whether the run is over: its child stored the outcome, which also ends the lease (False if the
        database cannot tell: the child is then killed as for a lost lease)."""
        try:
            with self.sm() as session:
                run = session.get(TrainingRun, run_id)
                return run is not None and run.status not in ACTIVE_RUN_STATUSES
        except Exception:
            logger.warning("training run %s: its status could not be read", run_id, exc_info=True)
            return False

    def _after_exit(self, run_id: str, returncode: int, stderr_tail: str) -> str:
        with self.sm() as session:
            run = session.get(TrainingRun, run_id)
            if run is None:
                return "vanished"
            if run.status == "succeeded":
                return "succeeded"
            if run.status != "running" or run.lease_owner != self.owner:
                return "recorded"  # the child failed it itself (or someone else owns it now)
            error = f"training process {_exit_description(returncode)}"
            last = _last_line(stderr_tail)
            if last:
                error += f": {last}"
            training.fail(session, run_id=run_id, owner=self.owner, error=error)
            return "crashed"


def _exit_description(returncode: int) -> str:
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f"signal {-returncode}"
        hint = " (out of memory?)" if -returncode == signal.SIGKILL else ""
        return f"was killed by {name}{hint}"
    return f"exited with code {returncode} without recording an outcome"


def _last_line(text: str) -> str:
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return lines[-1][:500] if lines else ""


def _exits_within(proc: subprocess.Popen[bytes], seconds: float) -> bool:
    try:
        proc.wait(timeout=seconds)
    except subprocess.TimeoutExpired:
        return False
    return True


def _kill(proc: subprocess.Popen[bytes]) -> None:
    """Terminate the child, then kill it if it does not exit within KILL_GRACE_S."""
    stop_process(proc, KILL_GRACE_S)
