"""`gateway` runs on a BMS host without the testbed, the service, torch, numba or EnergyPlus.

Each test runs a fresh interpreter whose import system refuses those top-level packages (a
``sys.meta_path`` finder that raises ImportError and records the attempt): every gateway module
imports, ``modnn-gateway --help`` works, and ``check`` reads the simulated house's BACnet device
(started here, in the test's own process) through a credentials file.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

from gateway.house import simulated_house_toml
from tests.procs import REPO

from .harness import House, free_udp_port

BLOCKED = ("simulator_bridge", "service", "torch", "numba", "pyenergyplus")

# Prepended to every child's program: the finder, then the program, then what was refused.
GUARD = f"""
import importlib.abc, json, sys

BLOCKED = {BLOCKED!r}
refused = []

class Refuse(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            refused.append(name)
            raise ImportError(f"{{name}} is not installed on a BMS host")
        return None

sys.meta_path.insert(0, Refuse())
"""
REPORT = """
loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
print("GUARD " + json.dumps({"refused": refused, "loaded": loaded}))
"""


def _run(program: str, timeout_s: float = 120) -> tuple[str, str]:
    """Run ``program`` under the guard; return (stdout without the report, stderr); fail on any refusal."""
    code = GUARD + textwrap.dedent(program) + REPORT
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout_s)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out, _, report = proc.stdout.rpartition("GUARD ")
    guard = json.loads(report)
    assert guard == {"refused": [], "loaded": []}, (guard, proc.stderr[-3000:])
    return out, proc.stderr


def test_every_gateway_module_imports_without_the_bridge_the_service_or_torch() -> None:
    out, _ = _run("""
        import pkgutil
        import gateway

        names = sorted(m.name for m in pkgutil.iter_modules(gateway.__path__, "gateway."))
        for name in names:
            __import__(name)
        import bacpypes3.app, bacpypes3.local.device, bacpypes3.primitivedata  # what gateway.bacnet uses at run time
        print(" ".join(names))
    """)
    names = set(out.split())
    expected = {f"gateway.{p.stem}" for p in (REPO / "gateway").glob("*.py") if p.stem != "__init__"}
    assert names == expected and {"gateway.client", "gateway.spool", "gateway.credentials"} <= names, names


def test_help_of_modnn_gateway_and_of_check() -> None:
    out, _ = _run("""
        from gateway.cli import main

        for argv in (["--help"], ["check", "--help"], ["run", "--help"]):
            try:
                main(argv)
            except SystemExit as exc:
                assert exc.code == 0, (argv, exc.code)
            else:
                raise AssertionError(f"{argv}: no exit")
    """)
    assert "usage: modnn-gateway" in out and "{check,run}" in out
    assert "usage: modnn-gateway check" in out and "--config FILE" in out
    assert "usage: modnn-gateway run" in out and "--max-intervals" in out


def test_check_reads_the_simulated_house_through_a_credentials_file(tmp_path: Path) -> None:
    house = House()
    house.set_points()
    try:
        (tmp_path / "creds.json").write_text(json.dumps(
            {"building_id": "b1", "gateway_token": "t", "service_url": "http://127.0.0.1:9"}))
        config = tmp_path / "gateway.toml"
        config.write_text(simulated_house_toml(
            device_address=house.address, gateway_address=f"127.0.0.2:{free_udp_port('127.0.0.2')}",
            credentials="creds.json"))
        out, err = _run(f"""
            from gateway.cli import main

            rc = main(["check", "--config", {str(config)!r}, "--log-level", "error"])
            assert rc == 0, rc
        """)
    finally:
        house.close()
    assert "10 of 10 points ok" in out, out + err
    assert "readings.outdoor_temp_c" in out and "31.25" in out, out
    assert "commands.supply_airflow_m3s" in out and "priority 10: null" in out, out
