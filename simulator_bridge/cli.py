"""`modnn-bridge`: run the EnergyPlus virtual house with a local or a service controller.

    modnn-bridge run --controller baseline --out out/baseline
    modnn-bridge run --controller service --out out/svc --service-url http://127.0.0.1:8000 \\
        --building-id 1 --token GATEWAY_TOKEN [--timeout 2.0] [--wait-for-training]
    modnn-bridge run --controller constant --airflow 0.08 --out out/const --start 2017-07-01 --end 2017-07-07
    modnn-bridge run --controller thermostat --setpoint 23.5 --out out/thermostat
    modnn-bridge run --controller pi --setpoint 23.75 [--kp 0.16] [--ki 0.16] --out out/pi
    modnn-bridge run --controller bacnet --bacnet-address 127.0.0.1:47808 --out out/bacnet \\
        [--bacnet-step-timeout 10] [--bacnet-pause-at 2017-07-01T12:00]    (the house as a BACnet device)
    modnn-bridge provision --service-url http://127.0.0.1:8000 --admin-token-env MODNN_ADMIN_TOKEN \\
        --name "house A" --timezone Etc/GMT+7 --credentials data/credentials.json
    modnn-bridge run --controller service --service-url http://127.0.0.1:8000 \\
        --credentials data/credentials.json --out out/svc [--flush-timeout 60]
    modnn-bridge replay --spool out/svc/unsent_readings.jsonl --service-url http://127.0.0.1:8000 \\
        --building-id 1 --token GATEWAY_TOKEN        (or --credentials data/credentials.json)

Exit codes: 0 done (every reading delivered), 1 the run failed (a controller raised, EnergyPlus
failed; replay: the spool cannot be read), 2 bad arguments, 3 readings left unsent: retried for
--flush-timeout s and written to the spool (run: <out>/unsent_readings.jsonl), which the next run
of the building into the same --out, or `replay`, delivers.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
import time
from collections.abc import Sequence
from datetime import date, datetime
from pathlib import Path
from typing import Any

from .building import HouseConfig
from .controllers import PI_KI_M3S_PER_KH, PI_KP_M3S_PER_K
from .weather import bundled_weather_names


def _date(text: str) -> date:
    try:
        return date.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a date (YYYY-MM-DD): {text!r}") from None


def _datetime(text: str) -> datetime:
    try:
        return datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a date and time (YYYY-MM-DDTHH:MM): {text!r}") from None


def _house_option(text: str) -> tuple[str, float]:
    key, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"house option {key!r}: not a number: {value!r}") from None


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser (exposed for tests and docs)."""
    parser = argparse.ArgumentParser(prog="modnn-bridge", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser(
        "run", help="simulate the house for a period and write readings.csv, kpis.json, a plot"
    )
    run.add_argument(
        "--controller",
        default="baseline",
        help="baseline | service | bacnet | constant | thermostat | pi (default baseline)",
    )
    run.add_argument("--out", type=Path, help="output directory (required)")
    run.add_argument("--start", type=_date, default=date(2017, 6, 1), help="first day (default 2017-06-01)")
    run.add_argument(
        "--end", type=_date, default=date(2017, 8, 31), help="last day, inclusive (default 2017-08-31)"
    )
    run.add_argument("--seed", type=int, default=0, help="occupancy draws (default 0)")
    run.add_argument(
        "--weather",
        default="usa_co_denver",
        help="bundled TMY3 climate or an .epw path (default usa_co_denver; see --list-weather)",
    )
    run.add_argument("--list-weather", action="store_true", help="print the bundled weather names and exit")
    run.add_argument(
        "--house",
        action="append",
        type=_house_option,
        default=[],
        metavar="KEY=VALUE",
        help=f"envelope/gain option, repeatable; keys: {', '.join(HouseConfig.field_names())}",
    )
    run.add_argument(
        "--airflow", type=float, default=0.08, help="m3/s for --controller constant (default 0.08)"
    )
    run.add_argument(
        "--setpoint",
        type=float,
        default=24.0,
        help="degC, the constant setpoint of --controller thermostat / pi, all day (default 24.0)",
    )
    run.add_argument(
        "--deadband",
        type=float,
        default=0.5,
        help="degC, on-off band centred on the setpoint (baseline, thermostat; default 0.5)",
    )
    run.add_argument(
        "--kp",
        type=float,
        default=PI_KP_M3S_PER_K,
        help=f"m3/s per K, proportional gain of --controller pi (default {PI_KP_M3S_PER_K})",
    )
    run.add_argument(
        "--ki",
        type=float,
        default=PI_KI_M3S_PER_KH,
        help=f"m3/s per K*h, integral gain of --controller pi (default {PI_KI_M3S_PER_KH})",
    )
    run.add_argument("--service-url", help="service base URL (service controller)")
    run.add_argument("--building-id", help="building id in the service (service controller)")
    run.add_argument("--token", help="gateway bearer token (service controller)")
    run.add_argument(
        "--credentials",
        type=Path,
        metavar="FILE",
        help="building id and gateway token from this file (written by 'provision'); "
        "replaces --building-id/--token, and gives the --service-url default",
    )
    run.add_argument(
        "--timeout",
        type=float,
        default=2.0,
        help="per-request timeout in s before the local baseline decides (default 2.0)",
    )
    run.add_argument(
        "--batch-size", type=int, default=1000, help="readings per POST, at most 1000 (default 1000)"
    )
    run.add_argument(
        "--flush-timeout",
        type=float,
        default=60.0,
        metavar="SECONDS",
        help="at the end, retry unsent readings with exponential backoff this long, then spool them "
        "and exit 3 (default 60)",
    )
    run.add_argument(
        "--spool",
        type=Path,
        metavar="FILE",
        help="unsent readings file, sent first by the next run (default <out>/unsent_readings.jsonl)",
    )
    run.add_argument(
        "--wait-for-training",
        action="store_true",
        help="pause the simulation while a training run reported by the readings response is queued/running",
    )
    run.add_argument(
        "--training-wait-max",
        type=float,
        default=3600.0,
        help="with --wait-for-training: give up waiting for one training run after this many s (default 3600)",
    )
    run.add_argument(
        "--bacnet-address",
        metavar="IP:PORT",
        help="bacnet controller: the house's BACnet/IP address (e.g. 127.0.0.1:47808; IP/prefix:port also)",
    )
    run.add_argument(
        "--bacnet-device-instance", type=int, default=599, help="bacnet controller: device instance (default 599)"
    )
    run.add_argument(
        "--bacnet-step-timeout",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="bacnet controller: run an interval after this long without the gateway's acknowledgement (default 10)",
    )
    run.add_argument(
        "--bacnet-pause-at",
        action="append",
        type=_datetime,
        default=[],
        metavar="YYYY-MM-DDTHH:MM",
        help="bacnet controller: hold the simulation before this interval (local standard time; repeatable) "
        "until binary-value,1 is written inactive",
    )
    run.add_argument(
        "--plot-day", type=_date, help="day of the one-day plot (default: the middle of the period)"
    )
    run.add_argument(
        "--design-day",
        action="store_true",
        help="also simulate the EPW cooling design day first (never recorded)",
    )
    run.add_argument("--quiet", action="store_true", help="no progress display")

    prov = sub.add_parser(
        "provision",
        help="create the building in the service once and write its credentials file (reused if present)",
    )
    prov.add_argument("--service-url", required=True, help="service base URL")
    prov.add_argument(
        "--admin-token-env",
        default="MODNN_ADMIN_TOKEN",
        metavar="VAR",
        help="environment variable holding the admin token (default MODNN_ADMIN_TOKEN; "
        "never on the command line, where a process list would show it)",
    )
    prov.add_argument("--name", required=True, help="building name")
    prov.add_argument(
        "--timezone",
        help="IANA time zone of the building (default: the fixed standard-time zone of --weather, "
        "e.g. Etc/GMT+7 for Denver, as the simulation's timestamps use)",
    )
    prov.add_argument(
        "--weather",
        default="usa_co_denver",
        help="climate whose time zone is the default (default usa_co_denver)",
    )
    prov.add_argument(
        "--credentials", type=Path, required=True, metavar="FILE", help="credentials file (JSON)"
    )
    prov.add_argument(
        "--wait", type=float, default=120.0, help="wait this many s for the service to be ready (default 120)"
    )
    prov.add_argument("--timeout", type=float, default=10.0, help="per-request timeout in s (default 10)")

    rpl = sub.add_parser(
        "replay",
        help="deliver the readings a run left in its spool; keep what still cannot be sent (exit 3)",
    )
    rpl.add_argument("--spool", type=Path, required=True, metavar="FILE", help="the spool (unsent_readings.jsonl)")
    rpl.add_argument("--service-url", help="service base URL")
    rpl.add_argument("--building-id", help="building id in the service (its lines are sent; others kept)")
    rpl.add_argument("--token", help="gateway bearer token")
    rpl.add_argument(
        "--credentials",
        type=Path,
        metavar="FILE",
        help="building id and gateway token from this file (written by 'provision'); "
        "replaces --building-id/--token, and gives the --service-url default",
    )
    rpl.add_argument("--timeout", type=float, default=10.0, help="per-request timeout in s (default 10)")
    rpl.add_argument(
        "--flush-timeout",
        type=float,
        default=60.0,
        metavar="SECONDS",
        help="retry with exponential backoff this long while the service is away (default 60)",
    )
    rpl.add_argument(
        "--batch-size", type=int, default=1000, help="readings per POST, at most 1000 (default 1000)"
    )
    return parser


class _Progress:
    """One status line on stderr: simulated day, steps, controller counts."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr is not None
        self.tty = self.enabled and sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self.last_print = 0.0

    def day(self, event: dict[str, Any]) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        counts = " ".join(f"{k}={v}" for k, v in sorted(event["counts"].items()))
        line = f"{event['day']}  steps={event['steps']}  {counts}  ({now - self.t0:.1f} s)"
        if self.tty:
            sys.stderr.write("\r" + line.ljust(100))
            sys.stderr.flush()
        elif now - self.last_print >= 1.0 or event["day"].day == 1:
            sys.stderr.write(line + "\n")
        self.last_print = now

    def message(self, text: str) -> None:
        if self.enabled:
            sys.stderr.write(("\n" if self.tty else "") + text + "\n")
            sys.stderr.flush()

    def done(self) -> None:
        if self.tty:
            sys.stderr.write("\n")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `modnn-bridge`; returns the exit code."""
    from .engine import SimulationConfig, run_simulation

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.command == "provision":
        return _provision(parser, args)
    if args.command == "replay":
        return _replay(parser, args)
    if args.list_weather:
        print("\n".join(bundled_weather_names()))
        return 0
    if args.out is None:
        parser.error("--out DIR is required")
    if args.credentials is not None:
        _apply_credentials(parser, args)
    progress = _Progress(not args.quiet)
    try:
        house = HouseConfig().with_overrides(dict(args.house))
        config = SimulationConfig(
            out_dir=args.out,
            controller=args.controller,
            start=args.start,
            end=args.end,
            seed=args.seed,
            weather=args.weather,
            house=house,
            airflow_m3s=args.airflow,
            setpoint_c=args.setpoint,
            deadband_c=args.deadband,
            kp_m3s_per_k=args.kp,
            ki_m3s_per_kh=args.ki,
            service_url=args.service_url,
            building_id=args.building_id,
            token=args.token,
            timeout_s=args.timeout,
            batch_size=args.batch_size,
            flush_timeout_s=args.flush_timeout,
            spool_path=args.spool,
            wait_for_training=args.wait_for_training,
            training_wait_max_s=args.training_wait_max,
            plot_day=args.plot_day,
            design_day=args.design_day,
            progress=progress.day,
            progress_message=progress.message,
            bacnet_address=args.bacnet_address,
            bacnet_device_instance=args.bacnet_device_instance,
            bacnet_step_timeout_s=args.bacnet_step_timeout,
            bacnet_pause_at=tuple(args.bacnet_pause_at),
        )
        config.validate()
    except ValueError as exc:
        parser.error(str(exc))  # exits 2 with usage
    try:
        result = run_simulation(config)
    except KeyboardInterrupt:
        progress.done()
        print("modnn-bridge: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - one clear line, non-zero exit
        progress.done()
        print(f"modnn-bridge: run failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    progress.done()
    k = result.kpis
    summary = {
        key: k[key]
        for key in (
            "steps",
            "occupied_violation_ch",
            "total_violation_ch",
            "cooling_energy_kwh",
            "peak_cooling_kw",
            "peak_cooling_kw_daily_mean",
            "controller_counts",
            "wall_time_s",
        )
    }
    for key in ("service", "bacnet"):
        if key in k:
            summary[key] = k[key]
    print(json.dumps(summary, indent=2))
    print(f"wrote {', '.join(sorted(result.files.values()))}", file=sys.stderr)
    unsent = (result.service_stats or {}).get("readings_unsent", 0)
    if unsent:
        spool = result.service_stats.get("spool") if result.service_stats.get("readings_spooled") else None
        if spool is None:
            print(f"modnn-bridge: {unsent} readings were not sent to the service and could not be spooled",
                  file=sys.stderr)
        else:
            print(f"modnn-bridge: {unsent} readings were not sent to the service; spooled to {spool}; "
                  f"deliver them with: {_replay_command(args, spool)}", file=sys.stderr)
        return EXIT_UNSENT
    return 0


EXIT_UNSENT = 3  # readings left unsent (spooled): `modnn-bridge replay` or the next run delivers them


def _replay_command(args: argparse.Namespace, spool: str) -> str:
    """The `modnn-bridge replay` command line for this run's spool (the token as a placeholder)."""
    who = (["--credentials", str(args.credentials)] if args.credentials is not None
           else ["--building-id", str(args.building_id), "--token", "TOKEN"])
    return shlex.join(["modnn-bridge", "replay", "--spool", spool, "--service-url", str(args.service_url), *who])


def _apply_credentials(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Fill --building-id/--token (and a missing --service-url) from the credentials file."""
    from gateway.credentials import CredentialsError, load_credentials

    if getattr(args, "controller", "service") != "service":
        parser.error("--credentials goes with --controller service")
    if args.building_id or args.token:
        parser.error("--credentials replaces --building-id and --token: give one or the other")
    try:
        credentials = load_credentials(args.credentials)
    except CredentialsError as exc:
        parser.error(str(exc))
    args.building_id, args.token = credentials.building_id, credentials.gateway_token
    args.service_url = args.service_url or credentials.service_url or None


def _provision(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """`modnn-bridge provision`: create the building once, write (or reuse) the credentials file."""
    import os

    from gateway.credentials import CredentialsError

    from .provision import etc_zone, provision
    from .weather import read_epw, resolve_weather

    admin_token = os.environ.get(args.admin_token_env, "")
    if not admin_token.strip():
        parser.error(f"the admin token variable {args.admin_token_env} is not set")
    if args.wait < 0 or args.timeout <= 0:
        parser.error("--wait must be >= 0 and --timeout > 0")
    timezone = args.timezone
    if timezone is None:
        try:
            timezone = etc_zone(read_epw(resolve_weather(args.weather)).location.utc_offset_h)
        except ValueError as exc:
            parser.error(str(exc))

    def say(text: str) -> None:
        print(f"modnn-bridge provision: {text}", file=sys.stderr, flush=True)

    try:
        result = provision(
            service_url=args.service_url,
            admin_token=admin_token,
            name=args.name,
            timezone=timezone,
            credentials_path=args.credentials,
            wait_s=args.wait,
            timeout_s=args.timeout,
            progress=say,
        )
    except CredentialsError as exc:  # ProvisionError, or an existing file that is unusable
        say(str(exc))
        return 1
    creds = result.credentials
    say(
        f"{'created' if result.created else 'reusing'} building {creds.building_id} "
        f"({creds.name!r}, {creds.timezone}); credentials in {args.credentials}"
    )
    # The token stays in the file: never printed.
    print(
        json.dumps(
            {
                "building_id": creds.building_id,
                "created": result.created,
                "credentials": str(args.credentials),
            }
        )
    )
    return 0


def _replay(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """`modnn-bridge replay`: deliver a spool's readings of one building; keep the rest."""
    from gateway.client import Backoff, ServiceClient
    from gateway.spool import Spool

    from .service_client import replay

    if args.credentials is not None:
        _apply_credentials(parser, args)
    missing = [f"--{n.replace('_', '-')}" for n in ("service_url", "building_id", "token") if not getattr(args, n)]
    if missing:
        parser.error(f"replay needs {', '.join(missing)} (or --credentials FILE)")
    if args.timeout <= 0 or not 0 <= args.flush_timeout < float("inf") or not 1 <= args.batch_size <= 1000:
        parser.error("--timeout must be > 0, --flush-timeout >= 0 and --batch-size within 1..1000")

    def say(text: str) -> None:
        print(f"modnn-bridge replay: {text}", file=sys.stderr, flush=True)

    spool = Spool(args.spool)
    client = ServiceClient(args.service_url, args.building_id, args.token, timeout_s=args.timeout)
    try:
        result = replay(spool, client, backoff=Backoff(total_s=args.flush_timeout), batch_size=args.batch_size)
    except OSError as exc:
        say(f"cannot use the spool {args.spool}: {exc}")
        return 1
    print(json.dumps({
        "spool": str(args.spool), "building_id": args.building_id, "taken": result.taken,
        "delivered": result.delivered, "rejected": result.rejected, "unsent": result.unsent,
        "other_buildings": result.other_buildings, "attempts": result.attempts,
    }))
    if result.other_buildings:
        say(f"{result.other_buildings} lines of other buildings left in {args.spool}")
    if result.unsent:
        say(f"{result.unsent} readings still not sent; kept in {args.spool}; run again: "
            f"{_replay_command(args, str(args.spool))}")
        return EXIT_UNSENT
    say(f"delivered {result.delivered} of {result.taken} readings"
        + (f" ({result.rejected} rejected by the service, dropped)" if result.rejected else ""))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
