"""Real service processes for the tests: ``modnn serve`` on a free port and ``modnn scheduler``.

The one copy of "start the service as a child process, wait until it answers, stop it":

    env = service_env(db_url, ADMIN_TOKEN, MODNN_SCHEDULER_IN_PROCESS="false")
    with ServeProcess(env, tmp_path / "serve.log") as api:      # free port, waits for /healthz
        httpx.get(f"{api.base}/readyz")
    worker = start_scheduler(env, tmp_path / "worker.log")       # `modnn scheduler`
    stop_process(worker)

Each child's stdout and stderr go to its log file (appended), which the failure messages quote.
The child's environment is this one without any ``MODNN_*`` variable, plus the given ones, so a
developer's own settings never leak into a test.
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

REPO = Path(__file__).resolve().parents[1]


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


def _tail(log_path: Path, chars: int = 4000) -> str:
    try:
        return log_path.read_text(errors="replace")[-chars:]
    except OSError:
        return ""


def wait_answering(
    base: str, proc: subprocess.Popen[bytes], log_path: Path, *, path: str = "/healthz", timeout_s: float = 60.0
) -> float:
    """Wait until ``GET base+path`` answers 200; return the seconds it took (AssertionError if it exits or times out)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if proc.poll() is not None:
            raise AssertionError(f"modnn serve exited with {proc.returncode}:\n{_tail(log_path)}")
        try:
            if httpx.get(f"{base}{path}", timeout=2.0).status_code == 200:
                return time.monotonic() - t0
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    raise AssertionError(f"modnn serve did not answer {path} within {timeout_s:g} s:\n{_tail(log_path)}")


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
    """``modnn serve`` on 127.0.0.1 (a free port unless given); ``start()`` waits until ``ready_path`` answers."""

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
        self.proc: subprocess.Popen[bytes] | None = None

    def spawn(self) -> ServeProcess:
        """Start the process without waiting (start several, then ``wait()`` for each)."""
        args = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port),
                "--log-level", self.log_level, *self.extra_args]
        if not self.access_log:
            args.append("--no-access-log")
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(args, cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        return self

    def wait(self) -> float:
        """Wait until the process answers ``ready_path``; return the seconds it took."""
        assert self.proc is not None, "spawn() first"
        try:
            return wait_answering(self.base, self.proc, self.log_path, path=self.ready_path, timeout_s=self.timeout_s)
        except BaseException:
            self.stop()
            raise

    def start(self) -> ServeProcess:
        """Spawn and wait."""
        self.spawn().wait()
        return self

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """Stop the process (SIGTERM, then SIGKILL); return its exit code (None if never started)."""
        return stop_process(self.proc, timeout_s) if self.proc is not None else None

    def log(self) -> str:
        """Return the process's log so far."""
        return _tail(self.log_path, 1_000_000)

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
