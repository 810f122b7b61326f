"""`modnn demo`: the closed-loop virtual testbed, the product's proof.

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
4. the same seed, weather and days with local controllers, EnergyPlus-only runs
   of a few seconds each, two at a time beside the service loop (``local_runs()``):
   the setback baseline (on-off 24 C occupied / 32 C away, the paper's baseline),
   full airflow all the time (the comfort the air system can reach at best, and
   what that costs), and the reference controllers an owner would install
   instead (``reference_runs()``: PI loops and on-off thermostats at constant
   setpoints);
5. a comparison on the days after the first champion (every controller in one
   table, dominance on comfort and energy by ``simulator_bridge.pareto``), and a
   report (``report.md``, ``kpis.json``, PNG figures in the spirit of the paper).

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
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx

from service.procs import ServeProcess

if TYPE_CHECKING:
    from simulator_bridge.pareto import ControlPoint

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
PI_SETPOINTS_C = (23.5, 23.75, 23.9)  # the reference PI loops
THERMOSTAT_SETPOINTS_C = (23.0, 23.5, 24.0)  # the reference on-off thermostats
LOCAL_RUNS_PARALLEL = 2  # local EnergyPlus runs at a time (a 2-core machine also runs the service loop)
MODNN_LABEL = "ModNN service"  # whatever the service serves: the control-law network or an MPC


@dataclass(frozen=True)
class LocalRun:
    """One EnergyPlus-only run of a local bridge controller beside the service loop."""

    name: str  # output folder under --out, key in kpis.json's comparison
    label: str  # the report's row label
    controller: str  # modnn-bridge run --controller
    args: tuple[str, ...] = ()  # further modnn-bridge run options
    short: str = ""  # the figure's point label (default: the label)


def reference_runs() -> list[LocalRun]:
    """The reference controllers the ModNN service is judged against: constant setpoints all day."""
    runs = [
        LocalRun(f"pi_{sp:g}", f"PI {sp:g} C all day", "pi", ("--setpoint", f"{sp:g}"), short=f"PI {sp:g}")
        for sp in PI_SETPOINTS_C
    ]
    runs += [
        LocalRun(f"thermostat_{sp:g}", f"on-off {sp:g} C all day", "thermostat", ("--setpoint", f"{sp:g}"),
                 short=f"on-off {sp:g}")
        for sp in THERMOSTAT_SETPOINTS_C
    ]
    return runs


def local_runs() -> list[LocalRun]:
    """Every local run of the demo: the setback baseline, full airflow, then the references."""
    return [
        LocalRun("baseline", "setback on-off 24 C occupied / 32 C away (the paper's baseline)", "baseline",
                 short="setback 24 / 32"),
        LocalRun("full_airflow", "full airflow every interval (the air system's comfort bound)", "constant",
                 ("--airflow", str(FULL_AIRFLOW_M3S)), short="full airflow"),
        *reference_runs(),
    ]


class LocalRunner:
    """Runs bridge commands as subprocesses, at most ``parallel`` at a time, from a background thread.

    ``start()`` returns at once (the runs overlap the service loop); ``wait()`` returns each run's
    exit code; ``stop()`` terminates what still runs and starts nothing more (the harness's finally).
    """

    def __init__(self, commands: dict[str, tuple[list[str], Path]], parallel: int = LOCAL_RUNS_PARALLEL) -> None:
        self.commands = commands  # name -> (argv, log file)
        self.parallel = max(1, parallel)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._lock = threading.Lock()
        self._stopping = False
        self._thread = threading.Thread(target=self._loop, name="demo-local-runs", daemon=True)

    def start(self) -> LocalRunner:
        self._thread.start()
        return self

    def _loop(self) -> None:
        pending = list(self.commands)
        while True:
            with self._lock:
                if self._stopping:
                    return
                running = sum(1 for p in self.procs.values() if p.poll() is None)
                while pending and running < self.parallel:
                    name = pending.pop(0)
                    argv, log = self.commands[name]
                    with log.open("w") as fh:
                        self.procs[name] = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=fh)
                    running += 1
                if not pending:
                    return
            time.sleep(0.1)

    def wait(self) -> dict[str, int]:
        """Wait for every run; return name -> exit code (-1 for a run never started)."""
        self._thread.join()
        return {name: (self.procs[name].wait() if name in self.procs else -1) for name in self.commands}

    def stop(self) -> None:
        with self._lock:
            self._stopping = True
            procs = list(self.procs.values())
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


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
    # Training budgets are epochs and steps (a fresh model up to TrainConfig.max_epochs; a retrain
    # fine-tunes the champion for TrainConfig.fine_tune_epochs and PolicyConfig.fine_tune_steps optimiser
    # steps unless --fresh-retrains), so the runs do not depend on the machine's load; the wall-time
    # options are only safety bounds (docs/benchmarks.md, "Where a demo's time goes").
    parser.add_argument("--max-train-seconds", type=float, default=None,
                        help="training wall-time safety bound per model, s (default: the service's)")
    parser.add_argument("--policy-max-seconds", type=float, default=None,
                        help="control-law training wall-time safety bound per run, s (default: the service's)")
    parser.add_argument("--fresh-retrains", action="store_true",
                        help="train every version afresh (the service's default) instead of fine-tuning the champion")
    parser.add_argument("--control-mode", choices=("policy", "mpc"), default=None,
                        help="the building's control mode (default: the service's default for a new building)")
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
            # A dozen runs in a row, the simulation waiting for each: start each run's child ahead.
            "MODNN_TRAINING_PRESTART": "true",
        }
    )
    # The simulation waits while a run trains, so a run has both cores: its batches as two shards, one
    # thread each (TrainConfig.shard_threads).
    config = {"shard_threads": 2, **json.loads(env.get("MODNN_TRAINING_CONFIG") or "{}")}
    if not args.fresh_retrains:
        # Each retrain fine-tunes the champion (TrainConfig.warm_start) for a fixed number of steps.
        config = {"warm_start": True, **config}
    env["MODNN_TRAINING_CONFIG"] = json.dumps(config)
    if args.max_epochs is not None:
        env["MODNN_TRAINING_MAX_EPOCHS"] = str(args.max_epochs)
    if args.max_train_seconds is not None:
        env["MODNN_TRAINING_MAX_SECONDS"] = str(args.max_train_seconds)
    if args.policy_max_seconds is not None:
        env["MODNN_POLICY_MAX_SECONDS"] = str(args.policy_max_seconds)
    admin_h = {"Authorization": f"Bearer {admin}"}

    print(f"modnn demo: {args.weather} {args.start}..{args.end} seed {args.seed} -> {out}", file=sys.stderr)
    runs = local_runs()
    local = LocalRunner(
        {r.name: ([*_bridge_cmd(args, r.controller, out / r.name), *r.args, "--quiet"], out / f"{r.name}.log")
         for r in runs}
    ).start()
    try:
        code, state = _service_loop(args, env, admin_h, weather, tz_name, out)
        if code != 0:
            return code
        exit_codes = local.wait()
    finally:
        local.stop()
    failed = [name for name, rc in exit_codes.items() if rc != 0]
    if failed:
        print(f"modnn demo: local run(s) {', '.join(failed)} failed; see {out}/<name>.log", file=sys.stderr)
        return 1

    rows = {r.name: bridge_kpis.read_readings_csv(out / r.name / "readings.csv") for r in runs}
    base_rows = rows["baseline"]
    ctrl_rows = bridge_kpis.read_readings_csv(out / "modnn" / "readings.csv")
    first_policy = state["first_policy_day"]
    after = (lambda d: d > first_policy) if first_policy else (lambda d: False)
    comparison = {name: bridge_kpis.compute_kpis(r, days=after) for name, r in rows.items()}
    comparison["modnn"] = bridge_kpis.compute_kpis(ctrl_rows, days=after)
    comparison["baseline_whole_period"] = bridge_kpis.compute_kpis(base_rows)
    comparison["modnn_whole_period"] = bridge_kpis.compute_kpis(ctrl_rows)
    wall_s = time.monotonic() - started
    report = _kpis_json(args, state, comparison, wall_s)
    # What the plans predicted against what the house then did, on the compared days (decisions.csv).
    report["closed_loop"] = bridge_kpis.prediction_errors(
        bridge_kpis.read_readings_csv(out / "modnn" / "decisions.csv"), ctrl_rows, days=after)
    if not args.no_report_figures and first_policy:
        state["figures"]["control_day"] = _control_day_figure(base_rows, ctrl_rows, comparison, out)
        state["figures"]["control_pareto"] = _pareto_figure(report, out)
    report["wall_seconds"] = round(time.monotonic() - started, 1)
    (out / "kpis.json").write_text(json.dumps(report, indent=2))
    (out / "report.md").write_text(_report_md(args, report, state))
    print(_summary(report), file=sys.stderr)
    print(f"report: {out / 'report.md'}; kpis: {out / 'kpis.json'}; wall {report['wall_seconds'] / 60:.1f} min",
          file=sys.stderr)
    return 0


def _service_loop(args: argparse.Namespace, env: dict[str, str], admin_h: dict[str, str], weather: Any,
                  tz_name: str, out: Path) -> tuple[int, dict[str, Any]]:
    """The service-controlled summer: serve, create the building, run the bridge, collect. (exit code, state)"""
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
        if args.control_mode is not None:
            _check(api.put(f"/v1/buildings/{bid}/control", json={"mode": args.control_mode, "reason": "modnn demo"},
                           headers=admin_h))
        mode = _check(api.get(f"/v1/buildings/{bid}/control", headers=admin_h)).get("mode")
        print(f"building {bid} ({tz_name}, control mode {mode}); service at {url}", file=sys.stderr)
        controlled = subprocess.run(
            [
                *_bridge_cmd(args, "service", out / "modnn"),
                "--service-url", url, "--building-id", bid, "--token", token, "--wait-for-training",
            ],
            env=env,
        )
        if controlled.returncode != 0:
            print(f"modnn demo: the service-controlled run failed (exit {controlled.returncode})", file=sys.stderr)
            return 1, {}
        if args.challenger != "none":
            _train_challenger(api, bid, admin_h, args.challenger)
        state = _collect(api, bid, admin_h, weather.location.tzinfo)
        if not args.no_report_figures:
            state["figures"] = _figures(api, bid, admin_h, state, out)
    return 0, state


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
    for m in models:  # the control law's evaluation (its optimality gap) is on the version's detail
        detail = api.get(f"/v1/buildings/{bid}/models/{m['version']}", headers=admin_h)
        if detail.status_code == 200:
            m["policy_metrics"] = detail.json().get("policy_metrics")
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
    ax1.plot(hours[: len(c)], [float(r["zone_temp_c"]) for r in c], color="red", label=MODNN_LABEL)
    ax1.plot(hours, [24.0 if float(r["occupancy"]) > 0 else 32.0 for r in b], color="gray", ls="--",
             label="setpoint (occupied 24 / unoccupied 32)")
    ax1.set_ylabel("zone temperature, degC")
    ax1.set_ylim(20, 33)
    ax1.legend(fontsize=7)
    ax1.set_title(f"{day}: baseline {per_day[day]:.1f} degC*h vs {MODNN_LABEL} "
                  f"{comparison['modnn']['occupied_violation_ch_per_day'].get(day, float('nan')):.2f} degC*h")
    ax2.plot(hours, [-float(r["hvac_power_w"]) / 1000 for r in b], color="black", label="baseline")
    ax2.plot(hours[: len(c)], [-float(r["hvac_power_w"]) / 1000 for r in c], color="red", label=MODNN_LABEL)
    ax2.axvspan(15, 18, color="orange", alpha=0.15, label="peak 15:00-18:00")
    ax2.set_ylabel("cooling, kW")
    ax2.set_xlabel("hour of day")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "control_day.png", dpi=110)
    plt.close(fig)
    return "control_day.png"


def _pareto_figure(report: dict[str, Any], out: Path) -> str:
    """Every controller as a point: occupied violation per day vs cooling energy (marker area: mean daily
    peak-window load), and a second panel with that load against the violation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullFormatter

    runs = {run.name: run for run in local_runs()}
    rows = [(n, k) for n, _, k in control_rows(report) if k.get("occupied_violation_ch_per_day_mean") is not None]
    colors = {"pi": "tab:blue", "thermostat": "tab:orange", "baseline": "black", "constant": "gray"}
    front = set((report.get("control_comparison") or {}).get("reference_front", []))
    peak_max = max((k["mean_daily_peak_15_18_w"] or 0.0 for _, k in rows), default=0.0) or 1.0
    floor = 0.01  # degC*h per day: a log axis cannot show 0
    dpi = 110
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 5), dpi=dpi)
    points: list[tuple[float, float, float, str, bool]] = []  # x, energy, peak, label, is the ModNN service
    for name, k in rows:
        run = runs.get(name)
        color = "red" if name == "modnn" else colors.get(run.controller if run else "", "gray")
        marker = "*" if name == "modnn" else ("s" if name in front else "o")
        x = max(floor, k["occupied_violation_ch_per_day_mean"])
        y, peak = k["cooling_energy_kwh"], k["mean_daily_peak_15_18_w"] or 0.0
        ax1.scatter([x], [y], s=30 + 200 * peak / peak_max, color=color, marker=marker, alpha=0.8,
                    edgecolors="black", linewidths=0.5, zorder=3)
        ax2.scatter([x], [peak], s=70, color=color, marker=marker, edgecolors="black", linewidths=0.5, zorder=3)
        points.append((x, y, peak, MODNN_LABEL if run is None else (run.short or run.label), name == "modnn"))
    refs = report.get("references") or {}
    pts = sorted((refs[n]["occupied_violation_ch_per_day_mean"], refs[n]["cooling_energy_kwh"]) for n in front
                 if n in refs)
    if len(pts) > 1:
        ax1.step([max(floor, p[0]) for p in pts], [p[1] for p in pts], where="post", color="tab:blue", ls="--",
                 lw=0.8, zorder=2)
    for ax, ys in ((ax1, [p[1] for p in points]), (ax2, [p[2] for p in points])):
        ax.set_xscale("log")
        ax.xaxis.set_major_locator(FixedLocator([0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50]))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("occupied violation, degC*h per day (mean, log scale)")
        ax.grid(alpha=0.3, which="both")
        _label_points(ax, [p[0] for p in points], ys, [p[3] for p in points], [p[4] for p in points])
    ax1.set_ylabel("cooling energy, kWh")
    ax1.set_title(f"{report['modnn']['days']} days after the first champion; marker area: mean daily peak "
                  "15:00-18:00", fontsize=9)
    ax2.set_ylabel("mean daily peak cooling 15:00-18:00, W")
    ax2.set_title("peak-window load", fontsize=9)
    legend = [Line2D([], [], marker="*", color="red", ls="", markersize=10, label=MODNN_LABEL),
              Line2D([], [], marker="o", color="tab:blue", ls="", label="PI, constant setpoint"),
              Line2D([], [], marker="o", color="tab:orange", ls="", label="on-off, constant setpoint"),
              Line2D([], [], marker="o", color="black", ls="", label="setback baseline"),
              Line2D([], [], marker="o", color="gray", ls="", label="full airflow"),
              Line2D([], [], marker="s", color="white", markeredgecolor="black", ls="--",
                     label="reference front (no other reference better on both)")]
    ax1.legend(handles=legend, fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(out / "control_pareto.png", dpi=dpi)
    plt.close(fig)
    return "control_pareto.png"


def _label_points(ax: Any, xs: list[float], ys: list[float], labels: list[str], bold: list[bool],
                  gap_px: float = 11.0) -> None:
    """Label each point to its right; labels closer than gap_px vertically are pushed apart (with a leader)."""
    import numpy as np

    ax.autoscale_view()
    disp = ax.transData.transform(np.column_stack([xs, ys]))
    placed: dict[int, float] = {}
    last = -np.inf
    for i in sorted(range(len(xs)), key=lambda i: disp[i][1]):  # bottom to top
        placed[i] = max(disp[i][1], last + gap_px)
        last = placed[i]
    for i, label in enumerate(labels):
        dy = placed[i] - disp[i][1]
        ax.annotate(label, (xs[i], ys[i]), xytext=(14, dy - 3), textcoords="offset pixels", fontsize=7,
                    fontweight="bold" if bold[i] else "normal",
                    arrowprops={"arrowstyle": "-", "lw": 0.4, "color": "gray"} if dy > 1 else None)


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
        "optimality_gap": (m.get("policy_metrics") or {}).get("optimality_gap"),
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
    references = {
        r.name: {"label": r.label, "controller": r.controller, "args": list(r.args), **slim(comparison[r.name])}
        for r in reference_runs()
        if r.name in comparison
    }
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
        # what an owner would install instead: PI loops and on-off thermostats at constant setpoints
        "references": references,
        "control_comparison": control_comparison(ctrl, references),
        "targets": control_targets(ctrl, references),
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


def _point(name: str, k: dict[str, Any]) -> ControlPoint | None:
    """A slimmed KPI record as a Pareto point (None when it covers no day)."""
    from simulator_bridge.pareto import ControlPoint

    if k.get("occupied_violation_ch_per_day_mean") is None:
        return None
    return ControlPoint(name, k["occupied_violation_ch_per_day_mean"], k["cooling_energy_kwh"],
                        k.get("mean_daily_peak_15_18_w"))


def control_comparison(modnn: dict[str, Any], references: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
    """The ModNN service against each reference controller (simulator_bridge.pareto), on slimmed KPIs."""
    from simulator_bridge.pareto import compare_with_references

    candidate = _point("modnn", modnn)
    if candidate is None:
        return None
    points = [p for p in (_point(name, k) for name, k in references.items()) if p is not None]
    return compare_with_references(candidate, points)


# Issue 17's targets, read against this run's own reference controllers.
TARGET_VIOLATION_CH_PER_DAY = 0.5
TARGET_ENERGY_REFERENCE = "pi_23.9"  # cooling energy at most this reference's
TARGET_PEAK_REFERENCE = "pi_23.9"  # mean daily peak-window load at least TARGET_PEAK_CUT below this one's
TARGET_PEAK_CUT = 0.30


def control_targets(modnn: dict[str, Any], references: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
    """Each target's threshold, the ModNN service's value and whether it is reached."""
    v = modnn.get("occupied_violation_ch_per_day_mean")
    energy_ref, peak_ref = references.get(TARGET_ENERGY_REFERENCE), references.get(TARGET_PEAK_REFERENCE)
    if v is None or energy_ref is None or peak_ref is None:
        return None
    energy_max = energy_ref["cooling_energy_kwh"]
    peak_max = round((1.0 - TARGET_PEAK_CUT) * peak_ref["mean_daily_peak_15_18_w"], 1)
    return {
        "occupied_violation_ch_per_day": {"max": TARGET_VIOLATION_CH_PER_DAY, "value": v,
                                          "reached": v <= TARGET_VIOLATION_CH_PER_DAY},
        "cooling_energy_kwh": {"max": energy_max, "of": TARGET_ENERGY_REFERENCE,
                               "value": modnn["cooling_energy_kwh"],
                               "reached": modnn["cooling_energy_kwh"] <= energy_max},
        "mean_daily_peak_15_18_w": {"max": peak_max, "of": f"{1 - TARGET_PEAK_CUT:.0%} of {TARGET_PEAK_REFERENCE}",
                                    "value": modnn["mean_daily_peak_15_18_w"],
                                    "reached": modnn["mean_daily_peak_15_18_w"] <= peak_max},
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
    c = r["modnn"]
    figs = state.get("figures", {})
    lines = [
        "# Closed-loop virtual testbed: the ModNN service against reference controllers",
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
    ]
    lines += _control_section(r, figs)
    lines += _closed_loop_section(r)
    lines += [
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


def _closed_loop_section(r: dict[str, Any]) -> list[str]:
    """The plans' prediction errors in the closed loop and the control law's gap to the exact MPC."""
    cl = r.get("closed_loop") or {}
    lines = ["## Closed loop: what the plans predicted against what the house did", "",
             "Error = measured - predicted (positive: the house was warmer than the plan said), on the "
             "compared days; delivery: the reading's power - the plan's power of the interval (positive: "
             "less cooling than planned).", "", "| lead | decisions | bias | mean absolute error |",
             "| --- | --- | --- | --- |"]
    for key, label in (("lead_1", "15 min"), ("lead_4", "1 h"), ("lead_16", "4 h")):
        e = cl.get(key) or {}
        lines.append(f"| {label} | {e.get('n', 0)} | {_fmt(e.get('bias_c'), 3)} degC | {_fmt(e.get('mae_c'), 3)} degC |")
    d = cl.get("delivery") or {}
    lines.append(f"| delivered power | {d.get('n', 0)} | {_fmt(d.get('bias_w'), 0)} W | {_fmt(d.get('mae_w'), 0)} W |")
    gaps = [(v["version"], v["optimality_gap"]) for v in r["models"]["versions"]
            if (v.get("optimality_gap") or {}).get("windows")]
    if gaps:
        lines += ["", "The control law's plans against the exact MPC on the same frozen model (test days of each "
                  "version; objective ratio policy / optimum; LP solve time):", "",
                  "| version | windows | ratio median | ratio p90 | solve ms median | solve ms p99 |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for version, g in gaps:
            lines.append(f"| {version} | {g['windows']} | {_fmt(g.get('ratio_median'))} | {_fmt(g.get('ratio_p90'))} | "
                         f"{_fmt(g.get('solve_ms_median'), 1)} | {_fmt(g.get('solve_ms_p99'), 1)} |")
    return [*lines, ""]


def control_rows(r: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    """(name, label, slimmed KPIs) of every controller of the report, the ModNN service first."""
    labels = {run.name: run.label for run in local_runs()}
    rows = [("modnn", MODNN_LABEL, r["modnn"])]
    rows += [(name, ref["label"], ref) for name, ref in (r.get("references") or {}).items()]
    rows += [(name, labels[name], r[name]) for name in ("baseline", "full_airflow") if r.get(name)]
    return rows


def _versus(comp: dict[str, Any] | None, name: str) -> str:
    """How the ModNN service stands against one reference: "better / worse / better"."""
    entry = next((e for e in (comp or {}).get("per_reference", []) if e["name"] == name), None)
    if entry is None:
        return ""
    return " / ".join(entry[k] or "-" for k in ("violation", "energy", "peak"))


def _control_section(r: dict[str, Any], figs: dict[str, str] | None = None) -> list[str]:
    """The report's control section: every controller in one table, the verdict, the targets."""
    c, b, red = r["modnn"], r["baseline"], r["reduction"]
    comp, targets = r.get("control_comparison"), r.get("targets")
    refs = r.get("references") or {}
    lines = [
        "## Control (days after the first champion)",
        "",
        f"Same house, weather, seed and days for every controller ({c['days']} days). Lower is better in every "
        f"column. The reference controllers hold one setpoint all day; the setback baseline is on-off at 24 C "
        f"occupied / 32 C away. The last column says how the {MODNN_LABEL} stands against each reference on "
        "occupied violation / cooling energy / mean daily peak.",
        "",
        "| controller | occupied violation, degC*h per day (mean) | cooling energy, kWh | mean daily peak "
        f"15:00-18:00, W | peak 15-min 15:00-18:00, W | {MODNN_LABEL} vs it |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, label, k in control_rows(r):
        shown = f"**{label}**" if name == "modnn" else label
        lines.append(f"| {shown} | {_fmt(k.get('occupied_violation_ch_per_day_mean'))} | "
                     f"{_fmt(k.get('cooling_energy_kwh'), 0)} | {_fmt(k.get('mean_daily_peak_15_18_w'), 0)} | "
                     f"{_fmt(k.get('peak_15_18_w'), 0)} | {_versus(comp, name) if name in refs else ''} |")
    lines.append("")
    if comp and comp.get("best_reference"):
        best = refs[comp["best_reference"]]
        lines.append(
            f"Best reference controller: **{best['label']}** (no other reference is better on both violation and "
            f"energy, and it is the nearest to the {MODNN_LABEL}'s point): {MODNN_LABEL} "
            f"{_fmt(c['occupied_violation_ch_per_day_mean'])} vs {_fmt(best['occupied_violation_ch_per_day_mean'])} "
            f"degC*h per day, {_fmt(c['cooling_energy_kwh'], 0)} vs {_fmt(best['cooling_energy_kwh'], 0)} kWh, "
            f"{_fmt(c['mean_daily_peak_15_18_w'], 0)} vs {_fmt(best['mean_daily_peak_15_18_w'], 0)} W mean daily "
            f"peak ({_versus(comp, comp['best_reference'])})."
        )
        lines.append("")
        better = comp["references_better_on_both"]
        if better:
            lines.append(f"Better than the {MODNN_LABEL} on both occupied violation and cooling energy: "
                         f"**{', '.join(refs[n]['label'] for n in better)}**.")
        else:
            lines.append(f"No reference controller is better than the {MODNN_LABEL} on both occupied violation "
                         "and cooling energy.")
        lines.append("")
    lines += [
        f"Against the setback baseline (the paper's baseline): occupied violation "
        f"{_less(red['occupied_violation_pct'])}, mean daily peak {_less(red['mean_daily_peak_15_18_pct'])}, "
        f"peak 15-min {_less(red['peak_15_18_pct'])}, cooling energy {_more(red['cooling_energy_change_pct'])} "
        f"({_fmt(b['occupied_violation_ch'], 1)} -> {_fmt(c['occupied_violation_ch'], 1)} degC*h in all; per day "
        f"median / max {_fmt(c['occupied_violation_ch_daily_median'])} / {_fmt(c['occupied_violation_ch_daily_max'])}"
        ").",
        "",
    ]
    if targets:
        t_v, t_e, t_p = (targets[k] for k in ("occupied_violation_ch_per_day", "cooling_energy_kwh",
                                              "mean_daily_peak_15_18_w"))
        lines += [
            "The product's targets: occupied violation at most "
            f"{_fmt(t_v['max'])} degC*h per day ({_fmt(t_v['value'])}: {'reached' if t_v['reached'] else 'not reached'}); "
            f"cooling energy at most {refs[t_e['of']]['label']}'s {_fmt(t_e['max'], 0)} kWh ({_fmt(t_e['value'], 0)}: "
            f"{'reached' if t_e['reached'] else 'not reached'}); mean daily 15:00-18:00 peak at most "
            f"{_fmt(t_p['max'], 0)} W, {TARGET_PEAK_CUT * 100:.0f} % below {refs[TARGET_PEAK_REFERENCE]['label']}'s "
            f"({_fmt(t_p['value'], 0)}: {'reached' if t_p['reached'] else 'not reached'}).",
            "",
        ]
    if figs and "control_pareto" in figs:
        lines += [f"![every controller: occupied violation, cooling energy, peak-window load]({figs['control_pareto']})",
                  ""]
    lines += [
        "Full airflow every interval is not a controller to use: it is the most comfort this air system can give "
        "and the energy that comfort costs, so the other rows can be read against what the house allows.",
        "",
        "Paper (section 3.5, one example day): baseline 14 degC*h, LSTM 89, ModNN 0.57; up to 78 % peak-load "
        "reduction against its setback baseline.",
        "",
    ]
    return lines


def _summary(r: dict[str, Any]) -> str:
    b, c = r["baseline"], r["modnn"]
    comp, refs = r.get("control_comparison") or {}, r.get("references") or {}
    best = refs.get(comp.get("best_reference") or "")
    versus = ""
    if best is not None:
        beaten = comp["references_better_on_both"]
        versus = (
            f"best reference {best['label']}: {best['occupied_violation_ch_per_day_mean']:.2f} degC*h/day, "
            f"{best['cooling_energy_kwh']:.0f} kWh vs ModNN {c['occupied_violation_ch_per_day_mean']:.2f}, "
            f"{c['cooling_energy_kwh']:.0f}; better on both: {', '.join(beaten) or 'none'}; "
        )
    return versus + (
        f"after the first champion ({c['days']} days): occupied violation baseline {b['occupied_violation_ch']:.1f} "
        f"vs ModNN {c['occupied_violation_ch']:.1f} degC*h; energy {b['cooling_energy_kwh']:.0f} vs "
        f"{c['cooling_energy_kwh']:.0f} kWh; mean daily peak 15-18 {b['mean_daily_peak_15_18_w']:.0f} vs "
        f"{c['mean_daily_peak_15_18_w']:.0f} W; decisions {r['decisions']['by_source']}"
    )
