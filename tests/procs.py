"""Real service processes for the tests: the shipped helpers of :mod:`service.procs`, under their old names.

    env = service_env(db_url, ADMIN_TOKEN, MODNN_SCHEDULER_IN_PROCESS="false")
    with ServeProcess(env, tmp_path / "serve.log") as api:      # free port, waits for /healthz
        httpx.get(f"{api.base}/readyz")
    worker = start_scheduler(env, tmp_path / "worker.log")       # `modnn scheduler`
    stop_process(worker)

A child that exits before it answers, or does not answer in time, raises ``ServiceProcessError``
(a ``RuntimeError``) whose message ends with the tail of the child's log.
"""

from __future__ import annotations

from service.procs import (
    REPO,
    ServeProcess,
    ServiceProcessError,
    free_port,
    log_tail,
    service_env,
    start_scheduler,
    stop_process,
    wait_answering,
)

__all__ = [
    "REPO",
    "ServeProcess",
    "ServiceProcessError",
    "free_port",
    "log_tail",
    "service_env",
    "start_scheduler",
    "stop_process",
    "wait_answering",
    "around_traceback",
]


def around_traceback(log: str, before: int = 1500, after: int = 4000) -> str:
    """The part of ``log`` around its first traceback (what an assertion on a clean log should show)."""
    at = log.find("Traceback")
    if at < 0:
        return log[-after:]
    return log[max(0, at - before):at + after]
