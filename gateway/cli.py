"""`modnn-gateway`: the BACnet/IP gateway between a building's BMS and the service.

    modnn-gateway check --config site.toml      # read every mapped point once: value, units, status
    modnn-gateway run --config site.toml [--stats out/gateway.json] [--log-level info]

Exit codes: 0 done (check: every point answered), 1 check: a point failed, 2 bad configuration.
`run` runs until SIGTERM/SIGINT, then relinquishes its commands and exits 0.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .config import ConfigError, GatewayConfig, load


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (also read by tests/deploy)."""
    parser = argparse.ArgumentParser(prog="modnn-gateway", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, text in (("check", "read every mapped point once and print its value and units"),
                       ("run", "read, post, decide and command every 15-minute interval")):
        p = sub.add_parser(name, help=text)
        p.add_argument("--config", type=Path, required=True, metavar="FILE", help="the gateway's TOML file")
        p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"],
                       help="default info")
    run = sub.choices["run"]
    run.add_argument("--stats", type=Path, metavar="FILE", help="write the run's counters and costs (JSON) at exit")
    run.add_argument("--record", type=Path, metavar="FILE",
                     help="append one CSV line per interval (overrides gateway.record)")
    run.add_argument("--max-intervals", type=int, metavar="N", help="stop after N intervals (tests, benchmarks)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `modnn-gateway`; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper()),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("httpx").setLevel(logging.WARNING)
    try:
        cfg = load(args.config)
    except ConfigError as exc:
        print(f"modnn-gateway: {exc}", file=sys.stderr)
        return 2
    if args.command == "check":
        return asyncio.run(_check(cfg))
    if getattr(args, "record", None) is not None:
        from dataclasses import replace

        cfg = replace(cfg, record=args.record)
    return asyncio.run(_run(cfg, args.stats, args.max_intervals))


async def _run(cfg: GatewayConfig, stats_path: Path | None, max_intervals: int | None) -> int:
    from .runner import Gateway, install_signal_handlers, write_stats

    gateway = Gateway(cfg)
    install_signal_handlers(gateway)
    try:
        stats = await gateway.run(max_intervals=max_intervals)
    finally:
        if stats_path is not None:
            write_stats(stats_path, gateway)
    summary = stats.summary(0)
    logging.getLogger("gateway").info(
        "stopped after %d intervals: %d readings posted, %d rejected (points), %d refused (service), "
        "%d writes, %d relinquishes; cost per interval median %s ms, p99 %s ms",
        stats.intervals, stats.readings_posted, stats.readings_rejected_points, stats.readings_rejected_service,
        stats.writes, stats.relinquishes, summary.get("cost_ms_median"), summary.get("cost_ms_p99"))
    return 0


async def _check(cfg: GatewayConfig) -> int:
    from .bacnet import BacnetClient, PointError, Sample

    client = BacnetClient(cfg.bacnet_address, cfg.device_instance, timeout_s=cfg.bacnet_timeout_s,
                          retries=cfg.bacnet_retries)
    await client.start()
    failed = 0
    rows: list[tuple[str, ...]] = []
    try:
        for point in cfg.all_points():
            text = point.object_type == "characterstring-value"
            sample = (await client.read([point], status=not text))[point.key]
            units: Any = ""
            if point.units:
                try:
                    units = str(await client.read_property(point, "units"))
                except PointError as exc:
                    units = f"? ({exc.kind})"
            where = f"{point.device.name} {point.device.address} {point.object_id} {point.prop}"
            mismatch = bool(point.units) and not units.startswith("?") and units != point.units
            if isinstance(sample, Sample) and not mismatch:
                shown = repr(sample.value) if text else f"{sample.value:g}"
                extra = await _command_state(client, point, cfg.priority) if point.key.startswith("commands.") else ""
                rows.append((point.key, where, _raw(point, sample.raw), str(units), shown, "ok" + extra))
            else:
                failed += 1
                state = (f"UNITS: configured {point.units}, the device says {units}" if mismatch
                         else f"ERROR {sample.kind}: {sample}")  # type: ignore[union-attr]
                raw = _raw(point, sample.raw) if isinstance(sample, Sample) else "-"
                rows.append((point.key, where, raw, str(units), "-", state))
    finally:
        client.close()
    print(f"{'point':<30} {'where':<52} {'raw':>12} {'units':<26} {'service value':>14}  status")
    for key, where, raw, units, shown, state in rows:
        print(f"{key:<30} {where:<52} {raw:>12} {units:<26} {shown:>14}  {state}")
    print(f"{len(rows) - failed} of {len(rows)} points ok")
    return 1 if failed else 0


def _raw(point: Any, raw: Any) -> str:
    """The value as the device sent it (a REAL shown as the decimal it stands for)."""
    from .bacnet import real_value
    from .config import BINARY_TYPES

    if point.object_type == "characterstring-value" or point.object_type in BINARY_TYPES:
        return str(raw)
    try:
        return repr(real_value(float(raw)))
    except (TypeError, ValueError):
        return str(raw)


async def _command_state(client: Any, point: Any, priority: int) -> str:
    """', priority 10: null, active 16, relinquish default 0.16' for a commandable point."""
    from .bacnet import PointError, real_value

    try:
        array = await client.read_property(point, "priority-array")
        slot = array[priority - 1]
        mine = "null" if getattr(slot, "null", None) is not None else str(getattr(slot, slot._choice))
        default = await client.read_property(point, "relinquish-default")
        active = next((i + 1 for i, pv in enumerate(array) if getattr(pv, "null", None) is None), None)
        return (f"; priority {priority}: {mine}, active: {'relinquish default' if active is None else active}, "
                f"relinquish default {real_value(float(default)):g}")
    except (PointError, AttributeError, TypeError, IndexError) as exc:
        return f"; priority array unreadable ({exc})"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
