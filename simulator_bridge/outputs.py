"""Files of a run: readings.csv, decisions.csv, the one-day plot (kpis.json is written by the engine)."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from datetime import date, datetime, time, timedelta
from pathlib import Path
from typing import Any

from .controllers import PREDICTION_LEADS
from .simulation import SimulationResult

READING_COLUMNS = (
    "timestamp",
    "zone_temp_c",
    "outdoor_temp_c",
    "solar_w_m2",
    "occupancy",
    "hvac_power_w",
    "supply_airflow_m3s",
)
DECISION_COLUMNS = (
    "timestamp",  # end of the interval: joins readings.csv
    "interval_start",  # the `at` of the decision request
    "source",
    "setpoint_c",
    "occupied",
    "zone_temp_start_c",
    "supply_airflow_command_m3s",
    "latency_ms",
    "reason",
    # the plan's predicted zone temperature at the end of this interval, 1 h and 4 h ahead, and its
    # planned power of this interval (the service's plans only; empty otherwise)
    *(f"predicted_{k}_zone_temp_c" for k in PREDICTION_LEADS),
    "planned_power_w",
)
STEP = timedelta(minutes=15)


def write_readings_csv(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """Write readings with exactly READING_COLUMNS."""
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=READING_COLUMNS, extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)


def _num(v: float | None) -> str | float:
    return "" if v is None else round(v, 4)


def write_outputs(result: SimulationResult, out_dir: Path) -> dict[str, str]:
    """Write readings.csv, decisions.csv and the plot; return their paths by name."""
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"readings": out_dir / "readings.csv", "decisions": out_dir / "decisions.csv"}
    write_readings_csv(result.readings, files["readings"])
    with open(files["decisions"], "w", newline="") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(DECISION_COLUMNS)
        for s in result.steps:
            end = (datetime.fromisoformat(s.interval_start) + STEP).isoformat()
            writer.writerow(
                [
                    end,
                    s.interval_start,
                    s.source,
                    s.setpoint_c,
                    int(s.occupied),
                    round(s.zone_temp_start_c, 4),
                    s.supply_airflow_command_m3s,
                    "" if s.latency_ms is None else round(s.latency_ms, 3),
                    s.reason,
                    *(_num(s.predicted_zone_temp_c[i] if i < len(s.predicted_zone_temp_c) else None)
                      for i in range(len(PREDICTION_LEADS))),
                    _num(s.planned_power_w),
                ]
            )
    cfg = result.config
    day = cfg.plot_day or cfg.start + (cfg.end - cfg.start) / 2
    if result.readings:
        plot_path = out_dir / f"day_{day.isoformat()}.png"
        plot_day(
            result.readings,
            day,
            plot_path,
            occupied_setpoint_c=cfg.occupied_setpoint_c,
            unoccupied_setpoint_c=cfg.unoccupied_setpoint_c,
            deadband_c=cfg.deadband_c,
            title=f"{result.weather.location.city}, {day.isoformat()}, controller: {result.kpis.get('controller')}",
        )
        files["plot"] = plot_path
    files["kpis"] = out_dir / "kpis.json"
    return {k: str(v) for k, v in files.items()}


def plot_day(
    rows: Sequence[Mapping[str, Any]],
    day: date,
    path: Path,
    *,
    occupied_setpoint_c: float = 24.0,
    unoccupied_setpoint_c: float = 32.0,
    deadband_c: float = 0.5,
    peak_start: time = time(15),
    peak_end: time = time(18),
    title: str = "",
) -> Path:
    """Plot one day like the paper's Figure 11: zone temperature and setpoint band, airflow, cooling power."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sel = [r for r in rows if (datetime.fromisoformat(str(r["timestamp"])) - STEP).date() == day]
    if not sel:
        raise ValueError(f"no readings on {day}")
    ts = [datetime.fromisoformat(str(r["timestamp"])) for r in sel]
    starts = [t - STEP for t in ts]
    hours = [(t - datetime.combine(day, time(0), tzinfo=t.tzinfo)).total_seconds() / 3600 for t in ts]
    start_h = [h - 0.25 for h in hours]
    temp = [float(r["zone_temp_c"]) for r in sel]
    occ = [float(r["occupancy"]) > 0 for r in sel]
    sp = [occupied_setpoint_c if o else unoccupied_setpoint_c for o in occ]
    flow = [float(r["supply_airflow_m3s"]) for r in sel]
    cool_kw = [max(0.0, -float(r["hvac_power_w"])) / 1000 for r in sel]
    outdoor = [float(r["outdoor_temp_c"]) for r in sel]
    half = deadband_c / 2

    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True, height_ratios=[2.2, 1, 1])
    ax = axes[0]
    # Zone temperature at the end of each interval; prepend the start of the first interval.
    ax.plot(hours, temp, color="black", lw=1.6, label="zone temperature")
    ax.plot(hours, outdoor, color="tab:gray", lw=0.9, ls=":", label="outdoor")
    ax.step(
        start_h + [start_h[-1] + 0.25], sp + [sp[-1]], where="post", color="tab:red", lw=1.0, label="setpoint"
    )
    lo = [s - half for s in sp]
    hi = [s + half for s in sp]
    ax.fill_between(
        start_h + [start_h[-1] + 0.25],
        lo + [lo[-1]],
        hi + [hi[-1]],
        step="post",
        color="tab:red",
        alpha=0.15,
        label=f"±{half:g} C band",
    )
    for i, o in enumerate(occ):
        if o:
            for a in axes:
                a.axvspan(start_h[i], start_h[i] + 0.25, color="tab:green", alpha=0.06, lw=0)
    ax.set_ylim(
        min(min(temp), min(outdoor), occupied_setpoint_c) - 1,
        max(max(temp), min(max(outdoor), 36), occupied_setpoint_c + 2) + 1,
    )
    ax.set_ylabel("temperature (C)")
    ax.legend(loc="upper left", fontsize=8, ncol=2)
    ax.set_title(title or day.isoformat(), fontsize=10)
    axes[1].step(start_h + [start_h[-1] + 0.25], flow + [flow[-1]], where="post", color="tab:blue")
    axes[1].set_ylabel("airflow (m3/s)")
    axes[1].set_ylim(-0.005, 0.17)
    axes[2].step(start_h + [start_h[-1] + 0.25], cool_kw + [cool_kw[-1]], where="post", color="tab:purple")
    pk0 = peak_start.hour + peak_start.minute / 60
    pk1 = peak_end.hour + peak_end.minute / 60
    axes[2].axvspan(pk0, pk1, color="tab:orange", alpha=0.15, label="peak hours")
    axes[2].set_ylabel("cooling (kW)")
    axes[2].legend(loc="upper left", fontsize=8)
    axes[2].set_xlabel(f"hour of {day.isoformat()} (local standard time, UTC{starts[0]:%z})")
    axes[2].set_xlim(0, 24)
    axes[2].set_xticks(range(0, 25, 3))
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
