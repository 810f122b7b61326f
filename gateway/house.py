"""The gateway configuration of the simulated house (`modnn-bridge run --controller bacnet`).

The object map below is the device's (simulator_bridge.bacnet_device); tests, the benchmark and
deploy/gateway-house-c.toml use it, and docs/bacnet.md shows it as the example of a mapping.
"""

from __future__ import annotations

import json


def simulated_house_toml(
    *,
    device_address: str,
    gateway_address: str,
    service_url: str = "",
    credentials: str | None = None,
    building_id: str | None = None,
    token_env: str = "MODNN_GATEWAY_TOKEN",
    timezone: str = "Etc/GMT+7",
    priority: int = 10,
    on_fallback: str = "relinquish",
    spool: str = "gateway_unsent_readings.jsonl",
    record: str | None = None,
    timeout_s: float = 2.0,
    bacnet_timeout_s: float = 1.0,
    clock: str = "device",
    wait_for_training: bool = False,
) -> str:
    """The TOML text for one simulated house (clock "device": the simulation's time; "wall": real time)."""
    q = json.dumps  # TOML basic strings are JSON strings
    if credentials is not None:
        service = f"credentials = {q(credentials)}\n"
    else:
        service = f"building_id = {q(building_id or '')}\ntoken_env = {q(token_env)}\n"
    if service_url:
        service = f"url = {q(service_url)}\n" + service
    if clock == "device":
        clock_section = f"""# The simulation's time, not the wall clock: the device shows the end of its latest interval and
# waits until the gateway writes that time back (after its commands), so a summer runs as fast as
# the gateway answers.
[clock]
source = "device"
timezone = {q(timezone)}
point = {{ object = "characterstring-value,1" }}
ack = {{ object = "characterstring-value,2" }}
wait_for_training = {"true" if wait_for_training else "false"}
"""
    else:
        clock_section = f"""[clock]
source = "wall"
timezone = {q(timezone)}
"""
    return f"""# modnn-gateway for the simulated house (modnn-bridge run --controller bacnet): docs/bacnet.md
[service]
{service}timeout_s = {timeout_s}

[bacnet]
address = {q(gateway_address)}
device_instance = 4001
timeout_s = {bacnet_timeout_s}
retries = 1

[gateway]
spool = {q(spool)}
{"" if record is None else f"record = {q(record)}"}

{clock_section}
[devices.house]
address = {q(device_address)}

[readings.zone_temp_c]
object = "analog-input,1"
units = "degrees-celsius"

[readings.outdoor_temp_c]
object = "analog-input,2"
units = "degrees-celsius"

[readings.solar_w_m2]
object = "analog-input,3"
units = "watts-per-square-meter"

[readings.occupancy]
object = "binary-input,1"

[readings.hvac_power_w]
object = "analog-input,4"
units = "watts"

[readings.supply_airflow_m3s]
object = "analog-input,5"
units = "cubic-meters-per-second"

[commands]
priority = {priority}
on_fallback = {q(on_fallback)}

[commands.supply_airflow_m3s]
object = "analog-output,1"
units = "cubic-meters-per-second"
max = 0.16

[commands.setpoint_c]
object = "analog-value,1"
units = "degrees-celsius"
"""
