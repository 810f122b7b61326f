"""README.md's commands and snippets, run as a reader would run them, so the page cannot drift.

Each fenced block of the README is either the two `make` commands (checked with ``make -n``) or
marked by an HTML comment ``<!-- quickstart: NAME -->`` on the line before it:

- ``serve``: started as written (in a temporary directory, on a free port, with this environment's
  ``.venv``), a real ``modnn serve`` on a fresh SQLite file;
- ``curl``: run with bash against it; its four answers are checked;
- ``decision answer``: the decision answer the README shows, compared with the one the curl block got;
- ``python``: run with this interpreter against the same server; its output is checked.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from datetime import datetime, timedelta
from pathlib import Path

import httpx
import pytest

from service.procs import REPO, free_port, log_tail, wait_answering

README = REPO / "README.md"
BLOCK = re.compile(r"(?:<!-- quickstart: (?P<name>[a-z ]+) -->\n)?```(?P<lang>[a-z]*)\n(?P<body>.*?)```", re.S)
DOC_BASE = "http://127.0.0.1:8000"
VENV_BIN = ".venv/bin/"


def blocks() -> dict[str, str]:
    """The README's fenced blocks by marker name; unmarked ones under ``unmarked N``."""
    found: dict[str, str] = {}
    for i, m in enumerate(BLOCK.finditer(README.read_text(encoding="utf-8"))):
        name = m.group("name") or f"unmarked {i}"
        assert name not in found, f"two README blocks marked {name!r}"
        found[name] = m.group("body")
    return found


def test_every_readme_block_is_run_by_this_module() -> None:
    found = blocks()
    unmarked = [body for name, body in found.items() if name.startswith("unmarked")]
    assert unmarked == [make_block()], "every README block but the make commands needs a quickstart marker"
    assert {n for n in found if not n.startswith("unmarked")} == {"serve", "curl", "decision answer", "python"}
    assert len(README.read_text(encoding="utf-8").splitlines()) <= 250


def make_block() -> str:
    (body,) = [b for n, b in blocks().items() if n.startswith("unmarked")]
    return body


def test_the_make_commands_exist() -> None:
    commands = [line.split("#", 1)[0].split() for line in make_block().splitlines() if line.strip()]
    assert commands == [["make", "demo"], ["make", "test"]]
    want = {"demo": "modnn demo --out out/demo", "test": "python -m pytest -q"}
    for _, target in commands:
        dry = subprocess.run(["make", "-n", target], cwd=REPO, capture_output=True, text=True, timeout=60)
        assert dry.returncode == 0, dry.stderr
        assert want[target] in dry.stdout, dry.stdout


def _venv_bin() -> str:
    return str(Path(sys.executable).parent) + "/"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path, dict[str, str]]]:
    """The README's serve block, run as written: (base URL, its directory, the second shell's environment)."""
    serve = blocks()["serve"]
    assert "--port 8000" in serve and VENV_BIN in serve
    workdir = tmp_path_factory.mktemp("quickstart")
    port = free_port()
    script = serve.replace("--port 8000", f"--port {port}").replace(VENV_BIN, _venv_bin())
    # The reader's shell: no MODNN_* setting of this machine, so the service runs on its defaults.
    env = {k: v for k, v in os.environ.items() if not k.startswith("MODNN_")}
    log_path = workdir / "serve.log"
    with open(log_path, "ab") as log:
        proc = subprocess.Popen(["bash", "-e", "-c", script], cwd=workdir, env=env, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_answering(base, proc, log_path, path="/readyz", timeout_s=60.0)
        token = re.search(r"export MODNN_ADMIN_TOKEN=(\S+)", serve)
        assert token, serve
        yield base, workdir, env | {"MODNN_ADMIN_TOKEN": token.group(1)}
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)  # bash and the serve it started
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    assert "Traceback" not in log_tail(log_path, 1_000_000), log_tail(log_path)
    assert (workdir / "modnn.db").exists()  # the default SQLite file, migrated by serve


def _json_lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def _check_fallback_decision(d: dict, building_id: str) -> None:
    at = datetime.fromisoformat("2024-07-01T14:45:00-06:00")
    assert d["building_id"] == building_id
    assert datetime.fromisoformat(d["timestamp"]) == at
    assert datetime.fromisoformat(d["valid_until"]) == at + timedelta(minutes=15)
    assert d["source"] == "fallback" and d["model_version"] is None
    assert d["reason"].startswith("no_champion")
    # 24.3 degC occupied: above the 0.5 degC band around 24, so the on-off rule cools at full airflow.
    assert d["setpoint_c"] == 24.0 and d["supply_airflow_m3s"] == 0.16
    assert d["hvac_power_w"] < 0 and len(d["plan"]) == 1


@pytest.mark.skipif(shutil.which("curl") is None, reason="the README's curl block needs curl")
def test_the_curl_quickstart(server: tuple[str, Path, dict[str, str]]) -> None:
    base, workdir, env = server
    curl = blocks()["curl"]
    assert f"BASE={DOC_BASE}" in curl
    script = curl.replace(f"BASE={DOC_BASE}", f"BASE={base}")
    done = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", script], cwd=workdir, env=env,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    building, reading, forecast, decision = _json_lines(done.stdout)
    assert building["name"] == "Main St. office" and building["timezone"] == "America/Denver"
    assert building["gateway_token"].startswith("mgw_") and building["control"]["mode"] == "mpc"
    assert reading == {"inserted": 1, "updated": 0, "unchanged": 0, "training_run": None}
    assert forecast == {"inserted": 2, "updated": 0, "unchanged": 0}
    _check_fallback_decision(decision, building["id"])
    # The answer the README shows is this one (the building id aside, the power rounded).
    shown = json.loads(blocks()["decision answer"])
    assert shown.pop("building_id") == "<id>" and decision.pop("building_id")
    assert json.dumps(shown, sort_keys=True) == json.dumps(_rounded(decision), sort_keys=True)
    # The reading's and the forecast's answers are quoted in the README's explanation, as they came.
    text = README.read_text(encoding="utf-8")
    assert '`{"inserted": 1, "updated": 0, "unchanged": 0, "training_run": null}`' in text
    assert '`{"inserted": 2, ...}`' in text


def _rounded(x):
    """``x`` with every ``hvac_power_w`` rounded to 0.1 W, as the README shows it."""
    if isinstance(x, dict):
        return {k: round(v, 1) if k == "hvac_power_w" else _rounded(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_rounded(v) for v in x]
    return x


def test_the_python_quickstart(server: tuple[str, Path, dict[str, str]], tmp_path: Path) -> None:
    base, workdir, env = server
    code = blocks()["python"]
    assert f'"{DOC_BASE}"' in code
    script = tmp_path / "quickstart.py"
    script.write_text(code.replace(f'"{DOC_BASE}"', f'"{base}"'))
    done = subprocess.run([sys.executable, str(script)], cwd=workdir, env=env, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.splitlines()
    assert lines[0] == "{'inserted': 1, 'updated': 0, 'unchanged': 0, 'training_run': None}"
    assert lines[1] == "{'inserted': 96, 'updated': 0, 'unchanged': 0}"
    assert lines[2] == "fallback no_champion: no model has passed the gate for this building yet"
    assert lines[3] == "0.16 m3/s, setpoint 24.0 C, until 2024-07-01T21:00:00Z"
    # The building the snippet created has the forecast it posted: the whole next day.
    with httpx.Client(base_url=base, timeout=10.0) as http:
        admin = {"Authorization": f"Bearer {env['MODNN_ADMIN_TOKEN']}"}
        (elm,) = [b for b in http.get("/v1/buildings", headers=admin).json()["buildings"] if b["name"] == "Elm St. house"]
        got = http.get(f"/v1/buildings/{elm['id']}/forecasts", headers=admin,
                       params={"start": "2024-07-01T20:45:00Z", "end": "2024-07-02T21:00:00Z"}).json()
        assert len(got["points"]) == 96
