"""A loopback TCP proxy that the fault tests break on purpose, and helpers to run a real `modnn serve`.

``FaultProxy`` listens on a fixed 127.0.0.1 port and pipes every connection to an upstream
port. The tests put it between the service and Postgres (the database "goes away" when the
proxy is stopped, and comes back when it is started again on the same port, without touching
the shared Postgres server) and between the bridge and the service (so that, while the service
is gone, each failed connection costs the bridge ``hold_s`` as it would against a real remote
host, instead of an instant "connection refused" that would let the faster-than-real-time
simulation run to its end during the restart).

Faults:

- ``stop()`` / ``start()``: nothing listens / listening again; ``stop`` also cuts every open
  connection (as a crashed database host or a failed-over address would).
- ``frozen.set()``: new connections are accepted and then get no answer at all (until cleared).
- ``cut_on(marker, before=True)``: the next connection whose client sends ``marker`` is cut
  just before (or just after) that chunk is forwarded, once, e.g. ``b"COMMIT"`` to lose a
  Postgres transaction in flight, or its acknowledgement.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path

from tests.procs import free_port, service_env, stop_process, wait_answering  # noqa: F401 (re-exported)

REPO = Path(__file__).resolve().parents[2]


class FaultProxy:
    """A TCP proxy from 127.0.0.1:``port`` to 127.0.0.1:``upstream_port`` with switchable faults."""

    def __init__(self, upstream_port: int, *, port: int | None = None, hold_s: float = 0.0) -> None:
        self.upstream_port = upstream_port
        self.port = port or free_port()
        self.hold_s = hold_s  # how long a client waits while the upstream refuses, before being cut
        self.connections = 0  # accepted client connections
        self.cuts = 0  # connections cut by a fault
        self._listener: socket.socket | None = None
        self._socks: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._cut: tuple[bytes, bool] | None = None
        self.frozen = threading.Event()  # set: new connections are accepted and then never answered

    # -- control ------------------------------------------------------------------------------
    def start(self) -> FaultProxy:
        """Listen (again) on the proxy's port."""
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        deadline = time.monotonic() + 10
        while True:
            try:
                listener.bind(("127.0.0.1", self.port))
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        listener.listen(128)
        self._listener = listener
        threading.Thread(target=self._accept_loop, args=(listener,), daemon=True).start()
        return self

    def stop(self) -> None:
        """Stop listening and cut every open connection."""
        listener, self._listener = self._listener, None
        if listener is not None:
            _close(listener)
        with self._lock:
            socks, self._socks = self._socks, set()
        for s in socks:
            _close(s)

    def cut_on(self, marker: bytes, *, before: bool = True) -> None:
        """Cut the next connection whose client sends ``marker`` (before or after forwarding it), once."""
        self._cut = (marker, before)

    def __enter__(self) -> FaultProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- plumbing -------------------------------------------------------------------------------
    def _accept_loop(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return  # stopped
            self.connections += 1
            threading.Thread(target=self._serve, args=(client,), daemon=True).start()

    def _track(self, *socks: socket.socket) -> bool:
        with self._lock:
            if self._listener is None:
                return False
            self._socks.update(socks)
            return True

    def _serve(self, client: socket.socket) -> None:
        if not self._track(client):
            _close(client)
            return
        while self.frozen.is_set() and self._listener is not None:
            time.sleep(0.05)  # a host that accepts the connection and never says a word
        deadline = time.monotonic() + self.hold_s
        while True:
            try:
                upstream = socket.create_connection(("127.0.0.1", self.upstream_port), timeout=2)
                upstream.settimeout(None)
                break
            except OSError:
                if time.monotonic() >= deadline or self._listener is None:
                    _close(client)
                    return
                time.sleep(0.02)
        if not self._track(upstream):
            _close(client)
            _close(upstream)
            return
        muted = threading.Event()  # set: the upstream's answers are dropped (a lost acknowledgement)
        threading.Thread(target=self._pipe, args=(upstream, client, False, muted), daemon=True).start()
        self._pipe(client, upstream, True, muted)

    def _pipe(self, src: socket.socket, dst: socket.socket, from_client: bool, muted: threading.Event) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                if not from_client and muted.is_set():
                    continue
                cut = self._cut if from_client else None
                if cut is not None and cut[0] in data:
                    self._cut = None
                    if not cut[1]:
                        muted.set()
                        dst.sendall(data)
                        time.sleep(0.3)  # the upstream acts on it; its answer is dropped
                    self.cuts += 1
                    break
                dst.sendall(data)
        except OSError:
            pass
        finally:
            _close(src)
            _close(dst)


def _close(s: socket.socket) -> None:
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    s.close()


# --- a real `modnn serve` ----------------------------------------------------------------------


def serve_env(database_url: str, admin_token: str, **extra: str) -> dict[str, str]:
    """Return the environment of a `modnn serve` child: tests.procs.service_env, with no scheduler or
    retraining behind the test's back, plus ``extra``."""
    return service_env(database_url, admin_token, **{
        "MODNN_SCHEDULER_IN_PROCESS": "false",
        "MODNN_FIRST_TRAINING_DAYS": "3650",
        **extra,
    })


def start_serve(
    port: int, env: Mapping[str, str], log_path: Path, *, log_level: str = "warning", access_log: bool = False
) -> subprocess.Popen[bytes]:
    """Start `modnn serve` on 127.0.0.1:``port`` with stdout/stderr appended to ``log_path``."""
    args = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
            "--log-level", log_level]
    if not access_log:
        args.append("--no-access-log")
    with open(log_path, "ab") as log:
        return subprocess.Popen(args, cwd=REPO, env=dict(env), stdout=log, stderr=subprocess.STDOUT)


def wait_ready(base: str, proc: subprocess.Popen[bytes], log_path: Path, timeout_s: float = 60.0) -> float:
    """Wait until ``/readyz`` answers 200; return the seconds it took."""
    return wait_answering(base, proc, log_path, path="/readyz", timeout_s=timeout_s)
