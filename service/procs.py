"""``modnn serve`` and ``modnn scheduler`` as child processes: start, wait until answering, stop.

The one copy of it, for the demo (``modnn demo``), the benchmarks and the tests:

    env = service_env(db_url, admin_token, MODNN_SCHEDULER_IN_PROCESS="false")
    with ServeProcess(env, tmp / "serve.log") as api:            # free port, waits for /healthz
        httpx.get(f"{api.base}/readyz")
    worker = start_scheduler(env, tmp / "worker.log")              # `modnn scheduler`
    stop_process(worker)

Each child's stdout and stderr go to its log file (appended); a child that exits before it
answers, or does not answer in time, raises :class:`ServiceProcessError` with the log's tail.
:func:`service_env` is this process's environment without any ``MODNN_*`` variable plus the
given ones (so a developer's own settings never leak into a test or a benchmark);
:class:`ServeProcess` runs with whatever environment it is given.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType

import httpx

REPO = Path(__file__).resolve().parents[1]  # the directory holding the ``service`` package: the children's cwd


class ServiceProcessError(RuntimeError):
    """A child service process exited before it answered, or did not answer in time."""

    def __init__(self, message: str, log_path: Path, log_tail: str) -> None:
        super().__init__(f"{message} (log {log_path}):\n{log_tail}")
        self.log_path = log_path
        self.log_tail = log_tail


def free_port() -> int:
    """Return a port that is free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def service_env(database_url: str, admin_token: str, **extra: str) -> dict[str, str]:
    """Return a child's environment: this one without MODNN_*, the database and token, then ``extra``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MODNN_")}
    env.update(MODNN_DATABASE_URL=database_url, MODNN_ADMIN_TOKEN=admin_token, MODNN_ENV="production")
    env.update(extra)
    return env


def log_tail(log_path: Path, chars: int = 4000) -> str:
    """Return the last ``chars`` characters of a log file ("" if it cannot be read)."""
    try:
        return Path(log_path).read_text(errors="replace")[-chars:]
    except OSError:
        return ""


def wait_answering(
    base: str, proc: subprocess.Popen[bytes], log_path: Path, *, path: str = "/healthz", timeout_s: float = 60.0
) -> float:
    """Wait until ``GET base+path`` answers 200; return the seconds it took.

    Raises :class:`ServiceProcessError` (with the tail of ``log_path``) if the process exits first
    or nothing answers within ``timeout_s``.
    """
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if proc.poll() is not None:
            raise ServiceProcessError(f"modnn serve exited with {proc.returncode}", log_path, log_tail(log_path))
        try:
            if httpx.get(f"{base}{path}", timeout=2.0).status_code == 200:
                return time.monotonic() - t0
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    raise ServiceProcessError(
        f"modnn serve did not answer {path} within {timeout_s:g} s", log_path, log_tail(log_path)
    )


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int:
    """Terminate a child (SIGTERM, then SIGKILL after ``timeout_s``), reap it and return its exit code."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return int(proc.returncode)


class ServeProcess:
    """``modnn serve`` on 127.0.0.1 (a free port unless given); ``start()`` waits until ``ready_path`` answers.

    ``log_level`` and ``access_log`` become ``--log-level`` and ``--no-access-log``; pass
    ``log_level="info", access_log=True`` for the command's own defaults. ``stop()`` (and leaving
    the ``with`` block) waits ``stop_timeout_s`` after SIGTERM before it kills. ``cwd`` is the
    child's working directory (where it reads a ``.env``), by default :data:`REPO`.
    """

    def __init__(
        self,
        env: Mapping[str, str],
        log_path: Path,
        *,
        port: int | None = None,
        log_level: str = "warning",
        access_log: bool = False,
        extra_args: Sequence[str] = (),
        ready_path: str = "/healthz",
        timeout_s: float = 60.0,
        stop_timeout_s: float = 10.0,
        cwd: Path | str = REPO,
    ) -> None:
        self.env = dict(env)
        self.log_path = Path(log_path)
        self.port = port or free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log_level = log_level
        self.access_log = access_log
        self.extra_args = list(extra_args)
        self.ready_path = ready_path
        self.timeout_s = timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.cwd = cwd
        self.proc: subprocess.Popen[bytes] | None = None

    def spawn(self) -> ServeProcess:
        """Start the process without waiting (start several, then ``wait()`` for each)."""
        args = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port),
                "--log-level", self.log_level, *self.extra_args]
        if not self.access_log:
            args.append("--no-access-log")
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(args, cwd=self.cwd, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        return self

    def wait(self) -> float:
        """Wait until the process answers ``ready_path``; return the seconds it took (stopped if it fails)."""
        if self.proc is None:
            raise RuntimeError("ServeProcess.wait() before spawn()")
        try:
            return wait_answering(self.base, self.proc, self.log_path, path=self.ready_path, timeout_s=self.timeout_s)
        except BaseException:
            self.stop()
            raise

    def start(self) -> ServeProcess:
        """Spawn and wait."""
        self.spawn().wait()
        return self

    def stop(self, timeout_s: float | None = None) -> int | None:
        """Stop the process (SIGTERM, then SIGKILL); return its exit code (None if never started)."""
        if self.proc is None:
            return None
        return stop_process(self.proc, self.stop_timeout_s if timeout_s is None else timeout_s)

    def log(self) -> str:
        """Return the process's log so far."""
        return log_tail(self.log_path, 1_000_000)

    def __enter__(self) -> ServeProcess:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def start_scheduler(env: Mapping[str, str], log_path: Path, *args: str) -> subprocess.Popen[bytes]:
    """Start ``modnn scheduler`` (extra ``args``, e.g. ``--no-triggers``), output appended to ``log_path``."""
    with open(log_path, "ab") as log:
        return subprocess.Popen(
            [sys.executable, "-m", "service.cli", "scheduler", "--log-level", "info", *args],
            cwd=REPO, env=dict(env), stdout=log, stderr=subprocess.STDOUT,
        )
