"""Closed-loop control study in one process: EnergyPlus with the exact MPC on a ModNN trained here.

The service's loop (``modnn demo``) goes through HTTP, the database and the scheduler; this study
drives the same model, the same MPC (service.control.mpc) and the same horizon inputs (typical-day
occupancy, the weather forecast the bridge posts) directly, so that controller designs can be
compared on several climates and seeds in minutes. The first ``--train-days`` run the on-off
baseline (as the service's fallback does before its first champion); then the model is trained
and retrained every ``--retrain-every`` days on what has been recorded, as the service does.

    python -m benchmarks.control_study --weather usa_co_denver --seed 0 --out out/study
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import date, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

from service.control import forecast as fc
from service.control import mpc, rules
from service.domain.frames import frame_from_columns
from service.ml.data import NUMERIC_COLUMNS, frame_from_records
from service.ml.mpc_planner import MpcPlanner
from service.ml.policy import PolicyConfig, TrainedPolicy, _build_net
from service.ml.serving import ServingPlanner
from service.ml.train import TrainConfig, TrainedModel, train_and_evaluate
from simulator_bridge import kpis as bridge_kpis
from simulator_bridge.building import MAX_AIRFLOW_M3S
from simulator_bridge.controllers import BaselineController, Decision, StepContext
from simulator_bridge.engine import SUPPLY_AIR_TEMP_C, SimulationConfig, run_simulation
from simulator_bridge.weather import read_epw, resolve_weather

HIST = 48
HORIZON = 96


class MpcStudyController:
    """MPC on a ModNN retrained from the recorded readings; the on-off baseline until the first model."""

    def __init__(self, args: argparse.Namespace, weather) -> None:
        self.args = args
        self.weather = weather
        self.readings: list[dict[str, Any]] = []
        self.baseline = BaselineController()
        self.model: TrainedModel | None = None
        self.gain: np.ndarray | None = None
        self.k_air = rules.DEFAULT_AIR_HEAT_CAPACITY_J_M3K
        self.next_train: date | None = None
        self.weights = mpc.MpcWeights(comfort_weight=args.comfort_weight, demand_weight=args.demand_weight,
                                      comfort_margin_c=args.margin)
        self.first_model_day: date | None = None
        self.log: list[dict[str, Any]] = []
        self.solve_s: list[float] = []
        self.trainings: list[dict[str, Any]] = []
        self.failures: list[str] = []  # steps whose LP failed (the baseline decided)

    # -- model ---------------------------------------------------------------------------
    def _train(self, day: date) -> None:
        if self.first_model_day is not None:  # the KPIs so far, for a long run's progress
            first = self.first_model_day
            k = bridge_kpis.compute_kpis(self.readings, days=lambda d: d > first)
            if k["days"]:
                print(f"  so far ({k['days']} days): {k['occupied_violation_ch'] / k['days']:.2f} degC*h/day, "
                      f"{k['cooling_energy_kwh']:.0f} kWh, mean daily peak {1000 * k['peak_cooling_kw_daily_mean']:.0f} W, "
                      f"solve p50 {1000 * np.median(self.solve_s):.1f} ms", file=sys.stderr)
        frame = frame_from_records(self.readings)
        cfg = TrainConfig(max_train_seconds=self.args.train_seconds, seed=self.args.train_seed)
        t0 = time.monotonic()
        tm = train_and_evaluate(frame, "modnn", cfg)
        k = rules.estimate_air_heat_capacity(frame.zone_temp_c, frame.supply_airflow_m3s, frame.hvac_power_w,
                                             supply_temp_c=SUPPLY_AIR_TEMP_C)
        self.k_air = k or self.k_air
        pcfg = PolicyConfig(air_heat_capacity_j_m3k=self.k_air)
        policy = TrainedPolicy(net=_build_net(tm, pcfg).eval(), model=tm, config=pcfg, history=[], evaluation={})
        self.planner = MpcPlanner(ServingPlanner(policy))  # the decision path's MPC (the net is not used)
        self.gain = self.planner.gain_c_per_w
        self.model = tm
        self.trainings.append({"day": day.isoformat(), "readings": len(frame), "mae": tm.metrics.get("mae_c"),
                               "seconds": time.monotonic() - t0, "k_air": self.k_air})
        print(f"  trained on {len(frame)} readings by {day}: MAE {tm.metrics.get('mae_c', float('nan')):.3f} "
              f"({time.monotonic() - t0:.0f} s), k_air {self.k_air:.0f}", file=sys.stderr)

    def _typical_day(self) -> np.ndarray:
        rows = self.readings[-14 * 96 :]
        slots = np.array([fc.slot_of_interval_end(datetime.fromisoformat(r["timestamp"]), self.weather.location.tzinfo)
                          for r in rows])
        return fc.typical_day_occupancy(slots, np.array([r["occupancy"] for r in rows]))

    # -- controller ----------------------------------------------------------------------
    def decide(self, ctx: StepContext) -> Decision:
        day = ctx.interval_start.date()
        if self.next_train is None:
            self.next_train = day + timedelta(days=self.args.train_days)
        if day >= self.next_train and ctx.interval_start.hour == 0 and ctx.interval_start.minute == 0:
            self._train(day)
            self.next_train = day + timedelta(days=self.args.retrain_every)
            self.first_model_day = self.first_model_day or day
            self._prob = self._typical_day()
        if self.model is None or len(self.readings) < HIST:
            return self.baseline.decide(ctx)
        if ctx.interval_start.hour == 0 and ctx.interval_start.minute == 0:
            self._prob = self._typical_day()
        return self._mpc(ctx)

    def _mpc(self, ctx: StepContext) -> Decision:
        tm, a = self.model, self.args
        assert tm is not None and self.gain is not None
        hist = self._history()
        pts = self.weather.forecast_points(ctx.interval_start, HORIZON)
        tout = np.array([p["outdoor_temp_c"] for p in pts])
        solar = np.array([p["solar_w_m2"] for p in pts])
        tz = self.weather.location.tzinfo
        ends = [ctx.interval_start + timedelta(minutes=15 * (k + 1)) for k in range(HORIZON)]
        slots = np.array([fc.slot_of_interval_end(e, tz) for e in ends])
        prob = np.nan_to_num(self._prob[slots], nan=1.0)
        price = np.array([a.peak_price if 15 <= (e - timedelta(minutes=15)).hour < 18 else 1.0 for e in ends])
        peak = price > 1.0
        free = self.planner.free_response(hist, outdoor_temp_c=tout, solar_w_m2=solar, occupancy=prob)
        problem = self.planner.problem(
            hist, outdoor_temp_c=tout, solar_w_m2=solar, occupancy=prob, occupied_upper_c=24.0,
            unoccupied_upper_c=32.0, lower_c=20.0, price=price, peak=peak, supply_temp_c=SUPPLY_AIR_TEMP_C,
            airflow_max_m3s=MAX_AIRFLOW_M3S, air_heat_capacity_j_m3k=self.k_air, free_temp_c=free)
        try:
            plan = mpc.solve(problem, self.weights)
        except mpc.MpcError as err:  # as the service does: the on-off fallback decides this step
            self.failures.append(f"{ctx.interval_start.isoformat()}: {err}")
            return self.baseline.decide(ctx, reason=str(err))
        self.solve_s.append(plan.solve_s)
        c0 = float(plan.cooling_w[0])
        delta = ctx.zone_temp_c - SUPPLY_AIR_TEMP_C
        airflow = min(MAX_AIRFLOW_M3S, c0 / (self.k_air * delta)) if delta > 0.5 and c0 > 1.0 else 0.0
        # The prediction of the next reading under what is applied (what the airflow delivers).
        applied = np.zeros(HORIZON)
        applied[0] = -self.k_air * airflow * delta
        t1 = float(free[0] + self.gain[0, 0] * applied[0])
        self.log.append({"t": ctx.interval_start.isoformat(), "zone": ctx.zone_temp_c, "pred1": t1,
                         "plan_c0": c0, "pred4": float(plan.temp_c[3])})
        return Decision(airflow, 24.0 if ctx.occupied else 32.0, "service-policy", "mpc")

    def _history(self):
        rows = self.readings[-HIST:]
        secs = np.array([int(datetime.fromisoformat(r["timestamp"]).timestamp()) for r in rows])
        cols = {c: np.array([float(r[c]) for r in rows]) for c in NUMERIC_COLUMNS}
        return frame_from_columns(secs, self.weather.location.tzinfo, cols)

    def on_reading(self, reading: dict[str, Any]) -> None:
        self.readings.append(reading)

    def close(self) -> None:
        pass


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weather", default="usa_co_denver")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start", default="2017-06-01")
    p.add_argument("--end", default="2017-08-31")
    p.add_argument("--train-days", type=int, default=14)
    p.add_argument("--retrain-every", type=int, default=7)
    p.add_argument("--train-seconds", type=float, default=20.0)
    p.add_argument("--train-seed", type=int, default=0)
    p.add_argument("--comfort-weight", type=float, default=50.0)
    p.add_argument("--demand-weight", type=float, default=0.0)
    p.add_argument("--peak-price", type=float, default=3.0)
    p.add_argument("--margin", type=float, default=0.3)
    p.add_argument("--out", type=Path, default=Path("out/study"))
    a = p.parse_args(argv)
    weather = read_epw(resolve_weather(a.weather))
    ctrl = MpcStudyController(a, weather)
    t0 = time.monotonic()
    res = run_simulation(SimulationConfig(out_dir=None, controller="baseline", controller_instance=ctrl,
                                          start=date.fromisoformat(a.start), end=date.fromisoformat(a.end),
                                          seed=a.seed, weather=a.weather))
    first = ctrl.first_model_day
    k = bridge_kpis.compute_kpis(res.readings, days=(lambda d: d > first) if first else None)
    solve = np.array(ctrl.solve_s) * 1000
    log = ctrl.log
    err1 = np.array([0.0])
    if len(log) > 1:
        zone_next = np.array([r["zone"] for r in log[1:]])
        pred = np.array([r["pred1"] for r in log[:-1]])
        err1 = zone_next - pred
    out = {"args": {k2: (str(v) if isinstance(v, Path) else v) for k2, v in vars(a).items()},
           "first_model_day": first.isoformat() if first else None, "kpis": k,
           "solve_ms_p50": float(np.median(solve)) if len(solve) else None,
           "solve_ms_p99": float(np.percentile(solve, 99)) if len(solve) else None,
           "one_step_error_mean_c": float(err1.mean()), "one_step_error_mae_c": float(np.abs(err1).mean()),
           "trainings": ctrl.trainings, "lp_failures": ctrl.failures, "wall_s": time.monotonic() - t0}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "result.json").write_text(json.dumps(out, indent=2, default=str))
    bridge_kpis_rows = res.readings
    with (a.out / "readings.csv").open("w") as fh:
        cols = list(bridge_kpis_rows[0])
        fh.write(",".join(cols) + "\n")
        for r in bridge_kpis_rows:
            fh.write(",".join(str(r[c]) for c in cols) + "\n")
    (a.out / "log.json").write_text(json.dumps(log))
    days = k["days"] or 1
    print(json.dumps({"occ_viol_per_day": round(k["occupied_violation_ch"] / days, 3), "kwh": k["cooling_energy_kwh"],
                      "peak_daily_mean_w": round(1000 * k["peak_cooling_kw_daily_mean"]),
                      "solve_ms_p50": out["solve_ms_p50"], "err1_mean": round(out["one_step_error_mean_c"], 4),
                      "err1_mae": round(out["one_step_error_mae_c"], 4), "wall_s": round(out["wall_s"])}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
