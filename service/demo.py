"""`modnn demo`: the closed-loop virtual testbed, the product's proof (issue 7).

One command runs a summer of an EnergyPlus house controlled by the service:

1. a fresh embedded SQLite database and a real ``modnn serve`` process (with its
   in-process scheduler and training worker) on a free loopback port;
2. a building created through the API, in the weather file's standard-time zone;
3. ``modnn-bridge run --controller service --wait-for-training`` as a separate
   process: every 15 simulated minutes it posts the reading that just ended and
   asks for the next decision, over HTTP only. Until a champion exists the
   service answers with its fallback; the data trigger queues the first training
   run after ``first_training_days`` of readings and then every
   ``retrain_every_days``, and the bridge waits for each run (the simulated
   building does not run ahead while the model trains);
4. the same seed with the local baseline controller, in parallel, and with full
   airflow all the time (the comfort the air system can reach at best, and
   what that costs: the bound against which the control goals are read);
5. a comparison on the days after the first champion, and a report
   (``report.md``, ``kpis.json``, PNG figures in the spirit of the paper).

The harness reads the bridge's output files and the service's JSON API; it uses
the bridge's pure KPI function so both runs are scored by the same code.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx

from service.procs import ServeProcess

logger = logging.getLogger(__name__)

PAPER = {
    "models": {
        "modnn": {"mae_c": 0.75, "mape_pct": 2.87, "trv_plus_ch": 0.0, "trv_minus_ch": 0.0, "mmd": 0.05},
        "lstm": {"mae_c": 0.36, "mape_pct": 1.32, "trv_plus_ch": 5.4, "trv_minus_ch": 38.0, "mmd": 0.14},
    },
    "control": {"baseline_example_day_ch": 14.0, "modnn_example_day_ch": 0.57, "lstm_example_day_ch": 89.0,
                "peak_reduction_pct": 78.0},
}


FULL_AIRFLOW_M3S = 0.16  # the reference run's airflow: the testbed house's largest (DESIGN.md)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="out/demo", help="output folder (default out/demo); replaced")
    parser.add_argument("--start", default="2017-06-01", help="first simulated day (default 2017-06-01)")
    parser.add_argument("--end", default="2017-08-31", help="last simulated day, inclusive (default 2017-08-31)")
    parser.add_argument("--seed", type=int, default=0, help="occupancy draws (default 0)")
    parser.add_argument("--weather", default="usa_co_denver", help="bundled TMY3 climate (default usa_co_denver)")
    parser.add_argument("--first-training-days", type=int, default=14, help="days of readings before the first run")
    parser.add_argument("--retrain-every-days", type=int, default=7, help="retrain after this many new days")
    parser.add_argument("--kinds", default="modnn", help="model kinds of the loop's training runs (default modnn)")
    parser.add_argument(
        "--challenger",
        default="lstm",
        help="after the loop, train this kind on the first champion's data window through the API, for the "
        "paper's comparison (default lstm; 'none' to skip)",
    )
    parser.add_argument("--max-epochs", type=int, default=None, help="cap training epochs (default: the service's)")
    # Twelve runs over a summer: the per-run budgets keep the whole job near 15 minutes on 2 cores.
    # 20 s: on 56 days of the summer ModNN reached MAE 0.195 / MMD 0.013 in 20 s (18 epochs) and
    # 0.213 / 0.014 in 15 s, and 30 s was spent in every run from 21 days on (measured, load ~2).
    parser.add_argument("--max-train-seconds", type=float, default=20.0,
                        help="training wall-time budget per model, s (default 20)")
    # The control law's epochs (60) bound it; the wall budget is only a guard, so a loaded machine does
    # not cut its training short and change the result (a 90-day run takes ~10-30 s).
    parser.add_argument("--policy-max-seconds", type=float, default=90.0,
                        help="control-law training wall-time guard per run, s (default 90)")
    parser.add_argument("--port", type=int, default=0, help="service port (default: a free one)")
    parser.add_argument("--no-report-figures", action="store_true", help="skip the PNG figures")


def _etc_zone(utc_offset_h: float) -> str:
    """The IANA fixed-offset zone of a standard-time offset (POSIX sign: UTC-7 is Etc/GMT+7)."""
    if utc_offset_h != int(utc_offset_h):
        raise ValueError(f"weather file offset {utc_offset_h} h is not a whole hour")
    return f"Etc/GMT{-int(utc_offset_h):+d}"


def _bridge_cmd(args: argparse.Namespace, controller: str, out: Path) -> list[str]:
    return [
        sys.executable, "-m", "simulator_bridge.cli", "run", "--controller", controller, "--out", str(out),
        "--start", args.start, "--end", args.end, "--seed", str(args.seed), "--weather", args.weather,
    ]


def _check(response: httpx.Response) -> Any:
    if response.status_code >= 400:
        raise RuntimeError(f"{response.request.method} {response.request.url.path}: {response.status_code} {response.text}")
    return response.json()


def run(args: argparse.Namespace) -> int:
    from simulator_bridge import kpis as bridge_kpis
    from simulator_bridge.weather import read_epw, resolve_weather

    # A SIGTERM must still stop the service and bridge processes this harness started (finally blocks).
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    started = time.monotonic()
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    weather = read_epw(resolve_weather(args.weather))
    tz_name = _etc_zone(weather.location.utc_offset_h)
    admin = secrets.token_urlsafe(32)
    env = dict(os.environ)
    env.update(
        {
            "MODNN_ENV": "development",
            "MODNN_DATABASE_URL": f"sqlite:///{(out / 'modnn.db').resolve()}",
            "MODNN_ADMIN_TOKEN": admin,
            "MODNN_FIRST_TRAINING_DAYS": str(args.first_training_days),
            "MODNN_RETRAIN_EVERY_DAYS": str(args.retrain_every_days),
            "MODNN_TRAINING_KINDS": args.kinds,
            "MODNN_SCHEDULER_IN_PROCESS": "true",
            # Simulated time is 2017: the wall-clock cron must not add runs the data trigger did not ask for.
            "MODNN_RETRAIN_CRON": "off",
            # The report rebuilds the FIRST champion's views (jacobian, consistency) after the summer's
            # two dozen versions: keep every artifact (retention would empty v1's past 10 promotions).
            "MODNN_MODEL_KEEP_ARTIFACTS": "0",
        }
    )
    if args.max_epochs is not None:
        env["MODNN_TRAINING_MAX_EPOCHS"] = str(args.max_epochs)
    if args.max_train_seconds is not None:
        env["MODNN_TRAINING_MAX_SECONDS"] = str(args.max_train_seconds)
    if args.policy_max_seconds is not None:
        env["MODNN_POLICY_MAX_SECONDS"] = str(args.policy_max_seconds)
    admin_h = {"Authorization": f"Bearer {admin}"}

    print(f"modnn demo: {args.weather} {args.start}..{args.end} seed {args.seed} -> {out}", file=sys.stderr)
    baseline = subprocess.Popen(  # noqa: SIM115 (waited for below)
        [*_bridge_cmd(args, "baseline", out / "baseline"), "--quiet"],
        stdout=subprocess.DEVNULL,
        stderr=(out / "baseline.log").open("w"),
    )
    full_airflow = subprocess.Popen(  # noqa: SIM115 (waited for below)
        [*_bridge_cmd(args, "constant", out / "full_airflow"), "--airflow", str(FULL_AIRFLOW_M3S), "--quiet"],
        stdout=subprocess.DEVNULL,
        stderr=(out / "full_airflow.log").open("w"),
    )
    # `modnn serve` with its own defaults (log level info, access log on), the environment above as it
    # is, and the caller's cwd (a .env there applies); up to 90 s for /readyz, SIGKILL 30 s after SIGTERM.
    service = ServeProcess(env, out / "service.log", port=args.port or None, log_level="info", access_log=True,
                           ready_path="/readyz", timeout_s=90.0, stop_timeout_s=30.0, cwd=Path.cwd())
    with service, httpx.Client(base_url=service.base, timeout=30) as api:
        url = service.base
        building = _check(
            api.post(
                "/v1/buildings",
                json={"name": f"testbed house {args.weather} seed {args.seed}", "timezone": tz_name},
                headers=admin_h,
            )
        )
        bid, token = building["id"], building["gateway_token"]
        print(f"building {bid} ({tz_name}); service at {url}", file=sys.stderr)
        controlled = subprocess.run(
            [
                *_bridge_cmd(args, "service", out / "modnn"),
                "--service-url", url, "--building-id", bid, "--token", token, "--wait-for-training",
            ],
            env=env,
        )
        if controlled.returncode != 0:
            print(f"modnn demo: the service-controlled run failed (exit {controlled.returncode})", file=sys.stderr)
            return 1
        if args.challenger != "none":
            _train_challenger(api, bid, admin_h, args.challenger)
        state = _collect(api, bid, admin_h, weather.location.tzinfo)
        if not args.no_report_figures:
            state["figures"] = _figures(api, bid, admin_h, state, out)
    if baseline.wait() != 0:
        print(f"modnn demo: the baseline run failed; see {out / 'baseline.log'}", file=sys.stderr)
        return 1
    if full_airflow.wait() != 0:
        print(f"modnn demo: the full-airflow run failed; see {out / 'full_airflow.log'}", file=sys.stderr)
        return 1

    base_rows = bridge_kpis.read_readings_csv(out / "baseline" / "readings.csv")
    ctrl_rows = bridge_kpis.read_readings_csv(out / "modnn" / "readings.csv")
    full_rows = bridge_kpis.read_readings_csv(out / "full_airflow" / "readings.csv")
    first_policy = state["first_policy_day"]
    after = (lambda d: d > first_policy) if first_policy else (lambda d: False)
    comparison = {
        "baseline": bridge_kpis.compute_kpis(base_rows, days=after),
        "modnn": bridge_kpis.compute_kpis(ctrl_rows, days=after),
        "full_airflow": bridge_kpis.compute_kpis(full_rows, days=after),
        "baseline_whole_period": bridge_kpis.compute_kpis(base_rows),
        "modnn_whole_period": bridge_kpis.compute_kpis(ctrl_rows),
    }
    if not args.no_report_figures and first_policy:
        state["figures"]["control_day"] = _control_day_figure(base_rows, ctrl_rows, comparison, out)
    wall_s = time.monotonic() - started
    report = _kpis_json(args, state, comparison, wall_s)
    (out / "kpis.json").write_text(json.dumps(report, indent=2))
    (out / "report.md").write_text(_report_md(args, report, state))
    print(_summary(report), file=sys.stderr)
    print(f"report: {out / 'report.md'}; kpis: {out / 'kpis.json'}; wall {wall_s / 60:.1f} min", file=sys.stderr)
    return 0


def _reference_modnn(models: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The ModNN the paper's table shows: the first one promoted, else the newest one."""
    modnn = sorted((m for m in models if m.get("kind") == "modnn"), key=lambda m: m["version"])
    promoted = [m for m in modnn if m.get("promoted_at")]
    return promoted[0] if promoted else (modnn[-1] if modnn else None)


def _train_challenger(api: httpx.Client, bid: str, admin_h: dict[str, str], kind: str) -> None:
    """Train ``kind`` on the reference ModNN's data window (same data, same test days) and wait for it."""
    models = _check(api.get(f"/v1/buildings/{bid}/models", headers=admin_h))["models"]
    ref = _reference_modnn(models)
    if ref is None:
        print("no ModNN version to compare a challenger with", file=sys.stderr)
        return
    run = _check(
        api.post(
            f"/v1/buildings/{bid}/training-runs",
            json={"kinds": [kind], "data_start": ref["data_start"], "data_end": ref["data_end"]},
            headers=admin_h,
        )
    )
    print(f"challenger: training {kind} on the data of ModNN v{ref['version']} (run {run['id']})", file=sys.stderr)
    deadline = time.monotonic() + 1800
    while time.monotonic() < deadline:
        status = _check(api.get(f"/v1/training-runs/{run['id']}", headers=admin_h))["status"]
        if status in ("succeeded", "failed"):
            print(f"challenger run {status}", file=sys.stderr)
            return
        time.sleep(1)


def _collect(api: httpx.Client, bid: str, admin_h: dict[str, str], tz: dt.tzinfo) -> dict[str, Any]:
    """Read what the service did: models, runs, decisions (all over the API)."""
    models = _check(api.get(f"/v1/buildings/{bid}/models", headers=admin_h))
    models = models.get("models", models) if isinstance(models, dict) else models
    runs = _check(api.get(f"/v1/buildings/{bid}/training-runs", headers=admin_h))
    runs = runs.get("training_runs", runs.get("runs", runs)) if isinstance(runs, dict) else runs
    decisions: list[dict[str, Any]] = []
    start: str | None = None
    while True:
        params = {"limit": 10000, **({"start": start} if start else {})}
        page = _check(api.get(f"/v1/buildings/{bid}/decisions", params=params, headers=admin_h))
        decisions += page["decisions"]
        start = page.get("next_start")
        if not start:
            break
    sources = Counter(d["source"] for d in decisions)
    first_policy = next((d for d in decisions if d["source"] == "policy"), None)
    first_policy_day = None
    if first_policy is not None:
        # the day (building local date) of the first interval the policy controlled
        ts = dt.datetime.fromisoformat(first_policy["timestamp"].replace("Z", "+00:00"))
        first_policy_day = ts.astimezone(tz).date()
    return {
        "models": models,
        "runs": runs,
        "decisions": decisions,
        "sources": dict(sources),
        "first_policy_day": first_policy_day,
        "first_policy_timestamp": first_policy["timestamp"] if first_policy else None,
    }


def _best(models: list[dict[str, Any]], kind: str) -> dict[str, Any] | None:
    """The version of a kind the paper's table shows: the reference ModNN, and the newest LSTM
    (the challenger trained on the reference ModNN's data window)."""
    if kind == "modnn":
        return _reference_modnn(models)
    of_kind = [m for m in models if m.get("kind") == kind]
    return max(of_kind, key=lambda m: m["version"]) if of_kind else None


def _figures(api: httpx.Client, bid: str, admin_h: dict[str, str], state: dict[str, Any], out: Path) -> dict[str, str]:
    """Paper-style figures from the dashboard endpoints of the first ModNN and LSTM versions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    figs: dict[str, str] = {}
    scatter: dict[str, Any] = {}
    for kind in ("modnn", "lstm"):
        m = _best(state["models"], kind)
        if m is None:
            continue
        base = f"/v1/buildings/{bid}/models/{m['version']}"
        try:
            jac = _check(api.get(f"{base}/jacobian", headers=admin_h))
            cons = _check(api.get(f"{base}/consistency", headers=admin_h))
        except (RuntimeError, httpx.HTTPError) as exc:
            logger.warning("figures for %s v%s skipped: %s", kind, m["version"], exc)
            continue
        traj = cons["trajectories"]  # recorded u, max cooling and no cooling from the same decision point
        hours = np.arange(1, len(traj["measured_c"]) + 1) * 0.25
        fig, ax = plt.subplots(figsize=(8, 3.5))
        ax.plot(hours, traj["measured_c"], color="green", label="measured (EnergyPlus)")
        ax.plot(hours, traj["predicted_c"], color="gray", label=f"{kind} prediction, recorded u")
        ax.plot(hours, traj["max_cooling_c"], color="blue", label="max cooling")
        ax.plot(hours, traj["no_cooling_c"], color="red", label="no cooling")
        ax.set_xlabel(f"hours after {traj['decision_timestamp']}")
        ax.set_ylabel("zone temperature, degC")
        ax.set_title(f"{kind.upper()} v{m['version']}: 24 h ahead (paper Fig. {4 if kind == 'lstm' else 5})")
        ax.legend(fontsize=7)
        fig.tight_layout()
        name = f"predictions_{kind}.png"
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        figs[f"predictions_{kind}"] = name

        matrix = np.array(jac["matrix"], dtype=float)
        fig, ax = plt.subplots(figsize=(4.6, 4))
        lim = float(np.abs(matrix).max()) or 1.0
        im = ax.imshow(matrix.T, origin="lower", cmap="coolwarm", vmin=-lim, vmax=lim)
        ax.set_xlabel("output step k (temperature)")
        ax.set_ylabel("input step j (HVAC power)")
        ax.set_title(f"{kind.upper()} dT/du, {jac.get('units', '')} (Fig. {6 if kind == 'lstm' else 7})", fontsize=9)
        fig.colorbar(im, ax=ax)
        fig.tight_layout()
        name = f"jacobian_{kind}.png"
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        figs[f"jacobian_{kind}"] = name
        scatter[kind] = cons["mmd"]

    if scatter:
        fig, ax = plt.subplots(figsize=(6, 4))
        data = next(iter(scatter.values()))
        q = np.array(data["data_pairs"], dtype=float)
        ax.scatter(q[:, 0], q[:, 1], s=5, color="black", alpha=0.5, label="measured")
        for kind, color in (("modnn", "tab:blue"), ("lstm", "tab:red")):
            if kind in scatter:
                p = np.array(scatter[kind]["model_pairs"], dtype=float)
                ax.scatter(p[:, 0], p[:, 1], s=5, color=color, alpha=0.5,
                           label=f"{kind} (MMD {scatter[kind].get('mmd', float('nan')):.3f})")
        ax.set_xlabel("one-step HVAC power change, W")
        ax.set_ylabel("one-step zone temperature change, degC")
        ax.set_title("MMD scatter (paper Fig. 10)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "mmd_scatter.png", dpi=110)
        plt.close(fig)
        figs["mmd_scatter"] = "mmd_scatter.png"
    return figs


def _control_day_figure(base_rows: list[dict[str, str]], ctrl_rows: list[dict[str, str]],
                        comparison: dict[str, Any], out: Path) -> str:
    """One controlled day vs the baseline (paper Fig. 11): the baseline's worst day after the champion."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per_day = comparison["baseline"]["occupied_violation_ch_per_day"]
    day = max(per_day, key=per_day.get)

    def of_day(rows: list[dict[str, str]]) -> list[dict[str, str]]:
        sel = []
        for r in rows:
            start = dt.datetime.fromisoformat(r["timestamp"]) - dt.timedelta(minutes=15)
            if start.date().isoformat() == day:
                sel.append(r)
        return sel

    b, c = of_day(base_rows), of_day(ctrl_rows)
    hours = [i * 0.25 + 0.25 for i in range(len(b))]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    ax1.plot(hours, [float(r["zone_temp_c"]) for r in b], color="black", label="baseline on-off")
    ax1.plot(hours[: len(c)], [float(r["zone_temp_c"]) for r in c], color="red", label="ModNN control law")
    ax1.plot(hours, [24.0 if float(r["occupancy"]) > 0 else 32.0 for r in b], color="gray", ls="--",
             label="setpoint (occupied 24 / unoccupied 32)")
    ax1.set_ylabel("zone temperature, degC")
    ax1.set_ylim(20, 33)
    ax1.legend(fontsize=7)
    ax1.set_title(f"{day}: baseline {per_day[day]:.1f} degC*h vs ModNN "
                  f"{comparison['modnn']['occupied_violation_ch_per_day'].get(day, float('nan')):.2f} degC*h")
    ax2.plot(hours, [-float(r["hvac_power_w"]) / 1000 for r in b], color="black", label="baseline")
    ax2.plot(hours[: len(c)], [-float(r["hvac_power_w"]) / 1000 for r in c], color="red", label="ModNN")
    ax2.axvspan(15, 18, color="orange", alpha=0.15, label="peak 15:00-18:00")
    ax2.set_ylabel("cooling, kW")
    ax2.set_xlabel("hour of day")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "control_day.png", dpi=110)
    plt.close(fig)
    return "control_day.png"


def _model_metrics(m: dict[str, Any] | None) -> dict[str, Any] | None:
    if m is None:
        return None
    gate = m.get("gate") or {}
    return {
        "version": m["version"],
        "kind": m.get("kind"),
        "status": m.get("status"),
        **(m.get("metrics") or {}),
        "gate_passed": gate.get("passed"),
        "failed_checks": [c["name"] for c in gate.get("checks", []) if not c.get("passed")],
    }


def _pct(new: float, old: float) -> float | None:
    return None if not old else round(100.0 * (old - new) / old, 1)


def _kpis_json(args: argparse.Namespace, state: dict[str, Any], comparison: dict[str, Any], wall_s: float) -> dict:
    def slim(k: dict[str, Any]) -> dict[str, Any]:
        return {
            "days": k["days"],
            "occupied_violation_ch": k["occupied_violation_ch"],
            "occupied_violation_ch_daily_median": k["occupied_violation_ch_daily_median"],
            "occupied_violation_ch_daily_max": k["occupied_violation_ch_daily_max"],
            "occupied_violation_ch_per_day_mean": round(k["occupied_violation_ch"] / k["days"], 3) if k["days"] else None,
            "cooling_energy_kwh": k["cooling_energy_kwh"],
            "peak_15_18_w": round(k["peak_cooling_kw"] * 1000, 1),
            "mean_daily_peak_15_18_w": round(k["peak_cooling_kw_daily_mean"] * 1000, 1),
            "zone_temp_at_arrival_c_mean": k.get("zone_temp_at_arrival_c_mean"),
        }

    base, ctrl = slim(comparison["baseline"]), slim(comparison["modnn"])
    full = slim(comparison["full_airflow"]) if "full_airflow" in comparison else None
    total = sum(state["sources"].values()) or 1
    models = state["models"]
    return {
        "config": {"weather": args.weather, "start": args.start, "end": args.end, "seed": args.seed,
                   "first_training_days": args.first_training_days, "retrain_every_days": args.retrain_every_days,
                   "kinds": args.kinds},
        "compared_days": f"after {state['first_policy_day']}" if state["first_policy_day"] else None,
        "first_policy_decision": state["first_policy_timestamp"],
        "baseline": base,
        "modnn": ctrl,
        # reference: full airflow in every interval (the comfort bound of the air system and its energy)
        "full_airflow": full,
        "reduction": {
            "occupied_violation_pct": _pct(ctrl["occupied_violation_ch"], base["occupied_violation_ch"]),
            "mean_daily_peak_15_18_pct": _pct(ctrl["mean_daily_peak_15_18_w"], base["mean_daily_peak_15_18_w"]),
            "peak_15_18_pct": _pct(ctrl["peak_15_18_w"], base["peak_15_18_w"]),
            "cooling_energy_change_pct": None if not base["cooling_energy_kwh"] else round(
                100.0 * (ctrl["cooling_energy_kwh"] - base["cooling_energy_kwh"]) / base["cooling_energy_kwh"], 1),
        },
        "decisions": {"by_source": state["sources"],
                      "share": {k: round(v / total, 4) for k, v in state["sources"].items()}},
        "models": {"modnn": _model_metrics(_best(models, "modnn")), "lstm": _model_metrics(_best(models, "lstm")),
                   "versions": [_model_metrics(m) for m in sorted(models, key=lambda m: m["version"])]},
        "training_runs": [{k: r.get(k) for k in ("id", "status", "trigger", "created_at", "started_at",
                                                  "finished_at", "error")} for r in state["runs"]],
        "whole_period": {"baseline": slim(comparison["baseline_whole_period"]),
                         "modnn": slim(comparison["modnn_whole_period"])},
        "paper": PAPER,
        "wall_seconds": round(wall_s, 1),
    }


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _less(pct: float | None) -> str:
    """A reduction in percent as words: "20.0 % less", or "37.5 % more" when it went up."""
    if pct is None:
        return "-"
    return f"{pct:.1f} % less" if pct >= 0 else f"{-pct:.1f} % more"


def _more(pct: float | None) -> str:
    """A change in percent as words: "+55.8 %" / "-3.0 %"."""
    return "-" if pct is None else f"{pct:+.1f} %"


def _report_md(args: argparse.Namespace, r: dict[str, Any], state: dict[str, Any]) -> str:
    m, lstm = r["models"]["modnn"] or {}, r["models"]["lstm"] or {}
    b, c, red = r["baseline"], r["modnn"], r["reduction"]
    f = r.get("full_airflow") or {}
    figs = state.get("figures", {})
    lines = [
        "# Closed-loop virtual testbed: ModNN control vs the on-off baseline",
        "",
        f"Command: `modnn demo --seed {args.seed} --start {args.start} --end {args.end} --weather {args.weather}`"
        f" (wall time {r['wall_seconds'] / 60:.1f} min on this machine).",
        "",
        f"First policy decision: {r['first_policy_decision']}; compared days: {r['compared_days']} "
        f"({c['days']} days). Decisions by source: {r['decisions']['by_source']}.",
        "",
        "## Models (the first promoted ModNN, and the LSTM trained on its data window; 96-step-ahead on the "
        "held-out test days)",
        "",
        "| metric | ModNN (this run) | ModNN (paper) | LSTM (this run) | LSTM (paper) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for key, label in (("mae_c", "MAE, degC"), ("mape_pct", "MAPE, %"), ("trv_plus_ch", "TRV+, degC*h"),
                       ("trv_minus_ch", "TRV-, degC*h"), ("mmd", "MMD")):
        lines.append(f"| {label} | {_fmt(m.get(key), 3)} | {PAPER['models']['modnn'][key]} | "
                     f"{_fmt(lstm.get(key), 3)} | {PAPER['models']['lstm'][key]} |")
    lines += [
        f"| gate | {'passed' if m.get('gate_passed') else 'rejected ' + str(m.get('failed_checks'))} | | "
        f"{'passed' if lstm.get('gate_passed') else 'rejected ' + str(lstm.get('failed_checks'))} | |",
        "",
        "## Control (days after the first champion)",
        "",
        "| KPI | baseline on-off | ModNN control law | change | full airflow always (reference) |",
        "| --- | --- | --- | --- | --- |",
        f"| occupied violation, degC*h | {_fmt(b['occupied_violation_ch'], 1)} | {_fmt(c['occupied_violation_ch'], 1)} "
        f"| {_less(red['occupied_violation_pct'])} | {_fmt(f.get('occupied_violation_ch'), 1)} |",
        f"| per day: mean / median / max, degC*h | {_fmt(b['occupied_violation_ch_per_day_mean'])} / "
        f"{_fmt(b['occupied_violation_ch_daily_median'])} / {_fmt(b['occupied_violation_ch_daily_max'])} | "
        f"{_fmt(c['occupied_violation_ch_per_day_mean'])} / {_fmt(c['occupied_violation_ch_daily_median'])} / "
        f"{_fmt(c['occupied_violation_ch_daily_max'])} | | {_fmt(f.get('occupied_violation_ch_per_day_mean'))} / "
        f"{_fmt(f.get('occupied_violation_ch_daily_median'))} / {_fmt(f.get('occupied_violation_ch_daily_max'))} |",
        f"| cooling energy, kWh | {_fmt(b['cooling_energy_kwh'], 0)} | {_fmt(c['cooling_energy_kwh'], 0)} | "
        f"{_more(red['cooling_energy_change_pct'])} | {_fmt(f.get('cooling_energy_kwh'), 0)} |",
        f"| peak 15-min cooling in 15:00-18:00, W | {_fmt(b['peak_15_18_w'], 0)} | {_fmt(c['peak_15_18_w'], 0)} | "
        f"{_less(red['peak_15_18_pct'])} | {_fmt(f.get('peak_15_18_w'), 0)} |",
        f"| mean daily peak in 15:00-18:00, W | {_fmt(b['mean_daily_peak_15_18_w'], 0)} | "
        f"{_fmt(c['mean_daily_peak_15_18_w'], 0)} | {_less(red['mean_daily_peak_15_18_pct'])} | "
        f"{_fmt(f.get('mean_daily_peak_15_18_w'), 0)} |",
        "",
        "Full airflow always is not a controller to use: it is the most comfort this air system can give "
        "(every interval at the largest airflow) and the energy that comfort costs, so the goals below can "
        "be read against what the house allows.",
        "",
        "Paper (section 3.5, one example day): baseline 14 degC*h, LSTM 89, ModNN 0.57; up to 78 % peak-load "
        "reduction. Goals of this project: ModNN at or below 1 degC*h per day on average, at least 50 % less "
        "mean daily peak-window load, at most 10 % more cooling energy than the baseline.",
        "",
        "## Training runs",
        "",
        "| run | trigger | status | error |",
        "| --- | --- | --- | --- |",
    ]
    for run in r["training_runs"]:
        lines.append(f"| {run['id']} | {run.get('trigger')} | {run.get('status')} | {run.get('error') or ''} |")
    lines += ["", "| version | kind | status | MAE degC | TRV+ | TRV- | MMD | failed checks |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for v in r["models"]["versions"]:
        lines.append(f"| {v['version']} | {v.get('kind', '')} | {v.get('status')} | {_fmt(v.get('mae_c'), 3)} | "
                     f"{_fmt(v.get('trv_plus_ch'), 3)} | {_fmt(v.get('trv_minus_ch'), 3)} | {_fmt(v.get('mmd'), 3)} | "
                     f"{', '.join(v.get('failed_checks') or []) or '-'} |")
    lines += ["", "## Figures", ""]
    for key, title in (("predictions_modnn", "ModNN predictions vs measured (Fig. 5)"),
                       ("predictions_lstm", "LSTM predictions vs measured (Fig. 4)"),
                       ("jacobian_modnn", "ModNN Jacobian (Fig. 7)"), ("jacobian_lstm", "LSTM Jacobian (Fig. 6)"),
                       ("mmd_scatter", "MMD scatter (Fig. 10)"), ("control_day", "A controlled day vs baseline (Fig. 11)")):
        if key in figs:
            lines += [f"### {title}", "", f"![{title}]({figs[key]})", ""]
    return "\n".join(lines) + "\n"


def _summary(r: dict[str, Any]) -> str:
    b, c = r["baseline"], r["modnn"]
    return (
        f"after the first champion ({c['days']} days): occupied violation baseline {b['occupied_violation_ch']:.1f} "
        f"vs ModNN {c['occupied_violation_ch']:.1f} degC*h; energy {b['cooling_energy_kwh']:.0f} vs "
        f"{c['cooling_energy_kwh']:.0f} kWh; mean daily peak 15-18 {b['mean_daily_peak_15_18_w']:.0f} vs "
        f"{c['mean_daily_peak_15_18_w']:.0f} W; decisions {r['decisions']['by_source']}"
    )
