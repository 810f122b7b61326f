"""``modnn serve --no-scheduler`` keeps the scheduler and worker out of the API process."""

from __future__ import annotations

import argparse
from typing import Any

import pytest

from service.api import cli


@pytest.mark.parametrize(("flag", "expected"), [([], True), (["--no-scheduler"], False)])
def test_no_scheduler_flag_overrides_the_setting(monkeypatch: pytest.MonkeyPatch, tmp_path: Any,
                                                 flag: list[str], expected: bool) -> None:
    import uvicorn

    import service.api.app as app_module

    seen: dict[str, Any] = {}
    monkeypatch.setenv("MODNN_DATABASE_URL", f"sqlite:///{tmp_path / 'x.db'}")  # SQLite: in-process by default
    monkeypatch.setattr(app_module, "create_app", lambda settings: seen.setdefault("settings", settings))
    monkeypatch.setattr(uvicorn, "run", lambda *a, **k: None)
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    assert cli.run(parser.parse_args(["--no-migrate", *flag])) == 0
    assert seen["settings"].scheduler_in_process is expected
