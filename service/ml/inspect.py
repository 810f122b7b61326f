"""JSON-able views of a trained model for the dashboard: one test window's trajectories, its Jacobian,
and the MMD scatter.

The "test windows" of a frame are those whose horizon lies in the frame's
test split (service.ml.data.time_split with the model's TrainConfig); pass the
frame the model was trained on to see exactly the windows its metrics used.
"""

from __future__ import annotations

import numpy as np

from service.ml import metrics as M
from service.ml.data import ReadingsFrame, build_features, make_windows, time_split, window_starts
from service.ml.train import TrainedModel, test_measured_pairs


def test_decision_rows(tm: TrainedModel, frame: ReadingsFrame) -> np.ndarray:
    """Return the decision-point rows of every test window of ``frame``."""
    cfg, mc = tm.config, tm.model_config
    split = time_split(frame, cfg.test_fraction, cfg.val_fraction)
    return window_starts(frame, mc.history_steps, mc.horizon_steps, split.test_start, len(frame), 1)


def _pick(tm: TrainedModel, frame: ReadingsFrame, decision_row: int | None) -> int:
    rows = test_decision_rows(tm, frame)
    if decision_row is None:
        if len(rows) == 0:
            raise ValueError("the frame has no complete test window")
        return int(rows[-1])
    mc = tm.model_config
    if not any(a + mc.history_steps - 1 <= decision_row < b - mc.horizon_steps for a, b in frame.segments()):
        raise ValueError(f"row {decision_row} has no complete history and horizon without a gap")
    return int(decision_row)


def _floats(x) -> list:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(x, dtype=float).ravel()]


def window_trajectories(tm: TrainedModel, frame: ReadingsFrame, decision_row: int | None = None) -> dict:
    """Predictions vs measured for one window, with the max-cooling and HVAC-off what-ifs (degC, W)."""
    row = _pick(tm, frame, decision_row)
    w = tm.windows(frame, np.array([row]))
    u_off, u_max = M.trv_scenarios(w, tm.scalers)
    f = tm.model_config.horizon_steps
    sc = tm.scalers
    return {
        "decision_timestamp": frame.iso(row),
        "timestamps": [frame.iso(row + k) for k in range(1, f + 1)],
        "measured_c": _floats(frame.zone_temp_c[row + 1 : row + 1 + f]),
        "predicted_c": _floats(tm.predict_windows(w)[0]),
        "max_cooling_c": _floats(tm.predict_windows(w.with_u(u_max))[0]),
        "no_cooling_c": _floats(tm.predict_windows(w.with_u(u_off))[0]),
        "hvac_power_w": _floats(sc.u_inv(w.fut_u[0])),
        "max_cooling_power_w": _floats(sc.u_inv(u_max[0])),
        "no_cooling_power_w": _floats(sc.u_inv(u_off[0])),
        "history_timestamps": [frame.iso(row - k) for k in range(tm.model_config.history_steps - 1, -1, -1)],
        "history_measured_c": _floats(sc.t_inv(w.hist_temp[0])),
    }


def jacobian(tm: TrainedModel, frame: ReadingsFrame, decision_row: int | None = None) -> dict:
    """The (F, F) Jacobian dT_{t+k}/du_{t+j} (row k = output step, column j = input step), degC per kW."""
    row = _pick(tm, frame, decision_row)
    jac = M.jacobian_dT_du(tm.model, tm.windows(frame, np.array([row])), tm.scalers)
    lower = np.tril(np.ones_like(jac, dtype=bool))
    return {
        "decision_timestamp": frame.iso(row),
        "units": "degC per kW",
        "rows": "output step k (1..F)",
        "columns": "input step j (1..F)",
        "matrix": [[float(v) for v in r] for r in jac],
        "min_causal": float(jac[lower].min()),
        "max_abs_noncausal": float(np.abs(jac[~lower]).max()) if (~lower).any() else 0.0,
    }


def mmd_scatter(tm: TrainedModel, frame: ReadingsFrame, max_points: int = 500, seed: int | None = None) -> dict:
    """Model pairs P and data pairs Q of the MMD (delta u W, delta T degC) on the test split, subsampled."""
    cfg, mc = tm.config, tm.model_config
    seed = cfg.seed if seed is None else seed
    split = time_split(frame, cfg.test_fraction, cfg.val_fraction)
    rows = test_decision_rows(tm, frame)
    if len(rows) == 0:
        raise ValueError("the frame has no complete test window")
    w = make_windows(build_features(frame, tm.scalers), rows, mc.history_steps, mc.horizon_steps)
    rng = np.random.default_rng(seed)
    p = M.model_pairs(M.as_float64(tm.model), w, tm.scalers, M.random_hvac_sequences(w, rng))
    q = test_measured_pairs(frame, split)
    mmd, ps, qs = M.standardised_mmd(p, q, rng, cfg.mmd_max_points)
    show = np.random.default_rng(seed + 1)
    ps, qs = M.subsample(ps, max_points, show), M.subsample(qs, max_points, show)
    return {
        "units": {"delta_u": "W", "delta_t": "degC"},
        "model_pairs": [[float(a), float(b)] for a, b in ps],
        "data_pairs": [[float(a), float(b)] for a, b in qs],
        "mmd": mmd,
    }
