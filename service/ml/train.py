"""Training with early stopping, evaluation on the test split, and the self-describing checkpoint.

``train_and_evaluate(frame, kind, cfg, progress=None)`` splits the readings
by time (service.ml.data.time_split), fits the scalers on the training rows,
trains on windows whose horizon lies in the training days (Adam, MSE on the
scaled horizon, early stopping on the validation days, a max epoch count and
a wall-time budget), restores the best epoch's weights and computes the
metrics of service.ml.metrics on every test window.

Linear prior of ModNN (``TrainConfig.linear_prior``, on by default). Before
training, an ARX least-squares fit on the training rows (scaled units, inside
contiguous segments)

    T_t - T_{t-1} ~ c_u u_t + c_lag u_{t-1} + c_out (Tout_t - T_{t-1}) + solar_t + occupancy_t + sin/cos hour + 1

gives the one-step HVAC gain c_u and the share of it the zone gives back in
the next step, r = -c_lag / c_u. ModNN starts from b.W_h = c_u (its Jacobian
diagonal) and a_am = r - a_out (a 2-node envelope returns a_out + a_am of an
impulse in the next step). On closed-loop data u_t is decided from readings
up to t-1, so it is uncorrelated with the step's own disturbance and the
least-squares estimate is consistent. Why: with the default init (b.W_h 0.08
degC/kW) and 14-21 days (3-5 optimiser steps per epoch, early stopping after
20-30 epochs) ModNN ended at 0.12-0.19 degC/kW while the data says 0.45-0.49
(ARX c_u on 14, 21, 30 and 92 days of the EnergyPlus summer: stable), and
its MMD was 0.13-0.19. The prior only sets initial values: the sign
structure, and hence TRV = 0, is unchanged. If c_u is not > 0 (no HVAC
activity, too few rows) the defaults of ModelConfig stay.
"""

from __future__ import annotations

import io
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from service.control import rules
from service.ml import metrics as M
from service.ml import probes as P
from service.ml import shards
from service.ml.data import (
    STEP,
    DataError,
    Features,
    ReadingsFrame,
    Scalers,
    Split,
    Windows,
    build_features,
    make_windows,
    time_features,
    time_split,
    window_starts,
)
from service.ml.models import MODEL_KINDS, ModelConfig, build_model

log = logging.getLogger(__name__)

# ModNN's few positive parameters tolerate a larger step; the LSTM's cumulative sum over 96 steps
# diverges at 1e-2 and trains well at 3e-3 (on the RC fake and the EnergyPlus summer).
DEFAULT_LEARNING_RATE = {"modnn": 1e-2, "lstm": 3e-3}
CHECKPOINT_FORMAT = "modnn-checkpoint"
CHECKPOINT_VERSION = 1
ProgressFn = Callable[[int, float, float], None]  # (epoch, train_loss degC^2, val_loss degC^2)


@dataclass
class TrainConfig:
    """Training hyperparameters; ``model`` holds the architecture."""

    model: ModelConfig = field(default_factory=ModelConfig)  # architecture (history/horizon, sizes)
    max_epochs: int = 80  # the budget of a fresh model: epochs (early stopping may end it sooner)
    # Warm start (train_and_evaluate's ``init``, the champion of the same kind and architecture): its
    # weights and scalers, then a fine-tune on the new window. Off by default: a fraction of the CPU of
    # a fresh fit, but a less accurate version on the same days (docs/benchmarks.md, "Where a demo's
    # time goes"); the demo turns it on.
    warm_start: bool = False
    # The fine-tune's budget in optimiser steps (batches of batch_size windows drawn over all the
    # training days), so a retrain costs the same whatever the days so far; validation every
    # fine_tune_eval_steps steps, the best kept (the champion's weights included). None (the default):
    # fine_tune_epochs passes over all the training windows instead (why: docs/benchmarks.md, "A
    # retrain's cost by steps").
    fine_tune_steps: int | None = None
    fine_tune_eval_steps: int = 10
    # Share of each fine-tune batch drawn from the windows of the newest fine_tune_recent_days training
    # days (the rest uniformly from all); 0 = uniform over all the training windows.
    fine_tune_recent_share: float = 0.0
    fine_tune_recent_days: float = 7.0
    fine_tune_epochs: int = 10
    batch_size: int = 128  # windows per optimiser step
    learning_rate: float | None = None  # Adam step size; None = per kind (DEFAULT_LEARNING_RATE)
    weight_decay: float = 0.0  # Adam L2 penalty
    grad_clip: float = 1.0  # max global gradient norm
    patience: int = 10  # epochs without validation improvement before stopping
    short_horizon_steps: int = 4  # first steps of the horizon that get the extra loss weight below
    # Extra MSE weight on the first steps: they identify the one-step response to u best (closed-loop
    # data); 4 brings ModNN's MMD close to the data's own at about the same MAE (docs/benchmarks.md,
    # "Measurements behind the design").
    short_horizon_weight: float = 4.0
    lr_decay_patience: int = 3  # epochs without improvement before the step size is halved
    min_delta: float = 1e-4  # relative improvement of validation loss that counts
    # A safety bound on the epoch loop's wall time, far above a normal run: the epochs decide, so a
    # version does not depend on the machine's load (evaluation comes on top).
    max_train_seconds: float = 900.0
    train_stride: int = 2  # step between training windows' decision points
    val_stride: int = 4  # step between validation windows
    test_stride: int = 1  # step between test windows (1 = every test window, as the paper)
    test_fraction: float = 0.2  # last share of the days held out as test
    val_fraction: float = 0.15  # last share of the remaining days used for early stopping
    max_cooling_w: float | None = None  # |u| of maximum cooling for TRV; None = largest training cooling
    # The air system's largest cooling power, W (rules.full_airflow_cooling_w; the training worker sets it
    # from the building): the checks beyond the data move u up to it, or to the largest training cooling
    # if that is more. None = the largest training cooling only.
    actuator_max_cooling_w: float | None = None
    mmd_max_points: int = M.MMD_MAX_POINTS  # subsample size of P and Q
    # Checks beyond the recorded data (service.ml.probes): windows and steps of the dT/du search,
    # windows of the TRV probe. Sized to cost at most ~10 % of a default training (docs/benchmarks.md).
    jacobian_windows: int = P.JACOBIAN_WINDOWS
    jacobian_steps: int = P.JACOBIAN_STEPS
    probe_windows: int = P.PROBE_WINDOWS
    # ModNN: start the HVAC gain and the air <- mass rate from the training rows' ARX fit (module docstring)
    linear_prior: bool = True
    seed: int = 0  # torch and numpy seed (weights, shuffling, MMD test sequence)
    # torch intra-op threads during the run (restored after). 1 by default: on a busy machine two
    # OpenMP threads make a GRU batch many times slower under contention, one thread never does.
    num_threads: int | None = 1
    # A batch's windows (the gradient steps, the evaluations' predictions) as this many shards, one
    # thread each (service.ml.shards): a second core's help when one is free; the result depends on
    # this number, not on the load.
    shard_threads: int = 1

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        model = ModelConfig(**d.pop("model", {}))
        return cls(model=model, **d)


@dataclass
class TrainedModel:
    """A trained model with everything needed to rebuild it (see to_bytes / load_checkpoint)."""

    model: nn.Module
    kind: str
    config: TrainConfig
    scalers: Scalers
    metrics: dict[str, float]
    history: list[dict]  # per epoch: epoch, train_loss, val_loss (MSE degC^2), seconds
    data_window: dict  # start/end ISO, n_readings, split boundaries (ISO and rows)

    @property
    def model_config(self) -> ModelConfig:
        return self.config.model

    def to_bytes(self) -> bytes:
        """Serialise config, weights, scalers, metrics, data window and history (torch.save to bytes)."""
        buf = io.BytesIO()
        torch.save(
            {
                "format": CHECKPOINT_FORMAT,
                "format_version": CHECKPOINT_VERSION,
                "kind": self.kind,
                "train_config": asdict(self.config),
                "state_dict": {k: v.detach().cpu().float() for k, v in self.model.state_dict().items()},
                "scalers": self.scalers.to_dict(),
                "metrics": dict(self.metrics),
                "data_window": dict(self.data_window),
                "history": list(self.history),
            },
            buf,
        )
        return buf.getvalue()

    def windows(self, frame: ReadingsFrame, t0: np.ndarray) -> Windows:
        """Build model windows of ``frame`` at decision rows ``t0`` with this model's scalers."""
        mc = self.model_config
        return make_windows(build_features(frame, self.scalers), np.asarray(t0), mc.history_steps, mc.horizon_steps)

    def predict_windows(self, w: Windows) -> np.ndarray:
        """Predict (B, F) zone temperatures in degC for windows ``w`` (float64)."""
        return self.scalers.t_inv(M.predict_scaled(self.eval_model64(), w))

    def eval_model64(self) -> nn.Module:
        """Return the float64 evaluation copy of the model, made once (a deepcopy per prediction would
        cost more than the prediction); the trained model is not modified after training."""
        cached = self.__dict__.get("_model64")
        if cached is None:
            cached = self.__dict__["_model64"] = M.as_float64(self.model)
        return cached

    def predict(self, history: ReadingsFrame, *, outdoor_temp_c, solar_w_m2, occupancy, hvac_power_w) -> np.ndarray:
        """Predict zone temperature (degC) over the horizon after the last row of ``history``.

        ``history``: at least history_steps contiguous rows ending at the decision point.
        Forecasts: (F,) arrays for the F steps after it. ``hvac_power_w``: (F,) or (S, F)
        for S scenarios (W, + heating / - cooling). Returns (F,) or (S, F) degC.
        """
        w = self.future_windows(history, outdoor_temp_c=outdoor_temp_c, solar_w_m2=solar_w_m2, occupancy=occupancy)
        u = np.atleast_2d(np.asarray(hvac_power_w, dtype=np.float64))
        w = w.take(np.zeros(u.shape[0], dtype=np.int64)).with_u(self.scalers.u(u))
        out = self.predict_windows(w)
        return out[0] if np.ndim(hvac_power_w) == 1 else out

    def future_windows(self, history: ReadingsFrame, *, outdoor_temp_c, solar_w_m2, occupancy) -> Windows:
        """One window from measured history plus forecasts (fut_u zero, target NaN)."""
        mc, sc = self.model_config, self.scalers
        h, f = mc.history_steps, mc.horizon_steps
        if len(history) < h:
            raise DataError(f"need {h} history rows, got {len(history)}")
        hist = history.slice(len(history) - h, len(history))
        if len(hist.segments()) != 1:
            raise DataError("the last history rows are not contiguous 15-minute readings")
        fc = {k: np.asarray(v, dtype=np.float64) for k, v in
              {"outdoor_temp_c": outdoor_temp_c, "solar_w_m2": solar_w_m2, "occupancy": occupancy}.items()}
        for k, v in fc.items():
            if v.shape != (f,) or not np.all(np.isfinite(v)):
                raise DataError(f"forecast {k} must be {f} finite values", column=k)
        feat = build_features(hist, sc)
        last = hist.timestamps_utc[-1].astype("datetime64[s]").astype(np.int64)
        off = int(hist.utc_offset_min[-1])
        local = last + off * 60 + np.arange(1, f + 1) * int(STEP.total_seconds())
        s, c = time_features((local % 86400) / 3600.0)
        fut_ext = np.stack([sc.t(fc["outdoor_temp_c"]), fc["solar_w_m2"] / sc.solar_scale_w_m2, s, c], axis=1)
        fut_int = np.stack([fc["occupancy"], s, c], axis=1)
        return Windows(
            hist_ext=feat.ext[None], hist_int=feat.int_[None], hist_temp=feat.temp[None], hist_u=feat.u[None],
            fut_ext=fut_ext[None], fut_int=fut_int[None], fut_u=np.zeros((1, f)), target=np.full((1, f), np.nan),
            decision_index=np.array([h - 1]),
        )


class CheckpointError(ValueError):
    """The bytes are not a valid, finite checkpoint of a known kind."""


def load_checkpoint(data: bytes) -> TrainedModel:
    """Rebuild a TrainedModel from to_bytes() output; raises CheckpointError on anything invalid."""
    try:
        ck = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for corrupt archives
        raise CheckpointError(f"not a readable checkpoint: {type(err).__name__}: {err}") from None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError("not a modnn checkpoint (missing format marker)")
    if ck.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"unsupported checkpoint format_version {ck.get('format_version')!r}")
    kind = ck.get("kind")
    if kind not in MODEL_KINDS:
        raise CheckpointError(f"unknown model kind {kind!r}; valid kinds: {', '.join(sorted(MODEL_KINDS))}")
    try:
        cfg = TrainConfig.from_dict(ck["train_config"])
        scalers = Scalers.from_dict(ck["scalers"])
        model = build_model(kind, cfg.model)
        state = ck["state_dict"]
        for name, t in state.items():
            if not torch.is_tensor(t) or not torch.isfinite(t).all():
                raise CheckpointError(f"weight {name!r} is not finite")
        model.load_state_dict(state)
    except CheckpointError:
        raise
    except Exception as err:
        raise CheckpointError(f"checkpoint does not rebuild its model: {type(err).__name__}: {err}") from None
    model.eval()
    return TrainedModel(model=model, kind=kind, config=cfg, scalers=scalers, metrics=dict(ck.get("metrics", {})),
                        history=list(ck.get("history", [])), data_window=dict(ck.get("data_window", {})))


# --------------------------------------------------------------------------- training


@dataclass
class Prepared:
    """Everything derived from a frame before training: split, scalers, features and window rows."""

    split: Split
    scalers: Scalers
    features: Features
    train_t0: np.ndarray
    val_t0: np.ndarray
    test_t0: np.ndarray


def prepare(frame: ReadingsFrame, cfg: TrainConfig, scalers: Scalers | None = None) -> Prepared:
    """Split by time, fit scalers on the training rows (or keep ``scalers``), list the window decision
    rows of each split."""
    mc = cfg.model
    split = time_split(frame, cfg.test_fraction, cfg.val_fraction)
    sc = scalers or Scalers.fit(frame, rows=slice(0, split.val_start), max_cooling_w=cfg.max_cooling_w)
    feat = build_features(frame, sc)
    h, f = mc.history_steps, mc.horizon_steps
    tr = window_starts(frame, h, f, 0, split.val_start, cfg.train_stride)
    va = window_starts(frame, h, f, split.val_start, split.test_start, cfg.val_stride)
    te = window_starts(frame, h, f, split.test_start, len(frame), cfg.test_stride)
    for name, rows in (("training", tr), ("validation", va), ("test", te)):
        if len(rows) == 0:
            raise DataError(f"no complete {name} window (history {h} + horizon {f} steps without a gap); "
                            f"provide more contiguous days of readings")
    return Prepared(split, sc, feat, tr, va, te)


def arx_prior(frame: ReadingsFrame, prep: Prepared) -> dict[str, float] | None:
    """ARX least squares on the training rows (module docstring), scaled units.

    Returns {"hvac_gain": c_u, "giveback": -c_lag / c_u, "n_rows": n} or None if c_u is not finite and > 0
    or there are fewer rows than 10 per regressor.
    """
    f = prep.features
    idx = [np.arange(a + 1, min(b, prep.split.val_start)) for a, b in frame.segments()
           if min(b, prep.split.val_start) - a >= 2]
    i = np.concatenate(idx) if idx else np.zeros(0, dtype=np.int64)
    x = np.stack([f.u[i], f.u[i - 1], f.ext[i, 0] - f.temp[i - 1], f.ext[i, 1], f.int_[i, 0], f.ext[i, 2],
                  f.ext[i, 3], np.ones(len(i))], axis=1)
    if len(i) < 10 * x.shape[1]:
        return None
    c = np.linalg.lstsq(x, f.temp[i] - f.temp[i - 1], rcond=None)[0]
    if not (np.all(np.isfinite(c)) and c[0] > 0):
        return None
    return {"hvac_gain": float(c[0]), "giveback": float(-c[1] / c[0]), "n_rows": float(len(i))}


def _apply_prior(model: nn.Module, prior: dict[str, float] | None) -> None:
    if prior is None or not hasattr(model, "init_linear_prior"):
        return
    a_am = None
    if prior["giveback"] > 0:
        a_am = prior["giveback"] - model.init_envelope_rates()["a_out"]
    model.init_linear_prior(prior["hvac_gain"], a_am if a_am is not None and a_am > 0 else None)


def _batch_tensors(w: Windows) -> dict[str, torch.Tensor]:
    return M._tensors(w, torch.float32)


def fit(model: nn.Module, train_w: Windows, val_w: Windows, cfg: TrainConfig, temp_scale_c: float,
        progress: ProgressFn | None = None, learning_rate: float = 3e-3, max_epochs: int | None = None,
        keep_initial: bool = False, max_steps: int | None = None, eval_steps: int = 10,
        sample_weight: np.ndarray | None = None) -> list[dict]:
    """Train ``model`` in place; restores the best validation epoch. Returns the per-epoch history.

    ``keep_initial``: the weights before the first epoch count as a candidate (a warm start that no
    epoch improves on the validation days stays as it was).

    ``max_steps``: a budget of optimiser steps instead of epochs (the fine-tune): exactly that many
    batches, an "epoch" of the history being ``eval_steps`` steps (validation, early stopping and the
    step-size schedule as per epoch). The batches run through shuffled passes over the training
    windows, or with ``sample_weight`` (per training window) are drawn by those weights (without
    replacement within a batch).
    """
    gen = torch.Generator().manual_seed(cfg.seed)
    tr = _batch_tensors(train_w)
    tr_y = torch.as_tensor(train_w.target, dtype=torch.float32)
    va = _batch_tensors(val_w)
    va_y = torch.as_tensor(val_w.target, dtype=torch.float32)
    opt = torch.optim.Adam(model.parameters(), lr=learning_rate, weight_decay=cfg.weight_decay)
    to_c2 = temp_scale_c**2  # report MSE in degC^2
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=cfg.lr_decay_patience)
    best, best_state, bad = math.inf, None, 0
    steps_of = _Steps(model, tr, tr_y, cfg)
    if keep_initial:
        model.eval()
        best = steps_of.mse(va, va_y) * to_c2
        best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    history: list[dict] = []
    t_start = time.monotonic()
    n = tr_y.shape[0]
    # A round ends with a validation: an epoch (one shuffled pass), or eval_steps steps of the budget.
    batches = _batches(n, cfg.batch_size, gen, sample_weight if max_steps is not None else None)
    per_epoch = -(-n // cfg.batch_size)
    eval_steps = max(1, eval_steps)
    rounds = max_epochs or cfg.max_epochs if max_steps is None else -(-max_steps // eval_steps)
    steps = 0
    for epoch in range(1, rounds + 1):
        model.train()
        tot, seen = 0.0, 0
        for _ in range(per_epoch if max_steps is None else min(eval_steps, max_steps - steps)):
            idx = next(batches)
            opt.zero_grad(set_to_none=True)
            loss = steps_of.backward(idx)
            nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            tot += loss * len(idx)
            seen += len(idx)
            steps += 1
        model.eval()
        val = steps_of.mse(va, va_y)
        train_loss, val_loss = tot / seen * to_c2, val * to_c2
        elapsed = time.monotonic() - t_start
        entry = {"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss, "seconds": elapsed}
        history.append(entry if max_steps is None else {**entry, "steps": steps})
        if progress is not None:
            progress(epoch, train_loss, val_loss)
        log.debug("round %d (%d steps) train %.4f val %.4f (%.1fs)", epoch, steps, train_loss, val_loss, elapsed)
        if not math.isfinite(val_loss):
            log.warning("validation loss is not finite after round %d; stopping", epoch)
            break
        sched.step(val_loss)
        if val_loss < best * (1 - cfg.min_delta):
            best, bad = val_loss, 0
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            bad += 1
            if bad >= cfg.patience:
                break
        if elapsed > cfg.max_train_seconds:
            log.info("wall-time budget %.0fs reached after round %d", cfg.max_train_seconds, epoch)
            break
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return history


class _Steps:
    """The gradient of a batch's training loss and the validation error, each as shards of windows
    (service.ml.shards): a shard's loss is its windows' share of the batch loss (sums over the shard
    divided by the batch's counts), so the accumulated gradient is the whole batch's."""

    def __init__(self, model: nn.Module, tr: dict[str, torch.Tensor], tr_y: torch.Tensor, cfg: TrainConfig) -> None:
        self.model, self.tr, self.tr_y, self.cfg = model, tr, tr_y, cfg

    def backward(self, idx: torch.Tensor) -> float:
        """Accumulate the gradient of the batch ``idx``'s training loss; return the loss."""
        cfg, b, k = self.cfg, len(idx), self.cfg.short_horizon_steps

        def shard(part: slice) -> torch.Tensor:
            rows = idx[part]
            err2 = (self.model(**{key: v[rows] for key, v in self.tr.items()}) - self.tr_y[rows]) ** 2  # (b, F)
            if part.stop - part.start == b:  # the whole batch
                loss = err2.mean()
                if cfg.short_horizon_weight:
                    loss = loss + cfg.short_horizon_weight * err2[:, :k].mean()
            else:
                loss = err2.sum() / err2[0].numel() / b
                if cfg.short_horizon_weight:
                    loss = loss + cfg.short_horizon_weight * err2[:, :k].sum() / err2[0, :k].numel() / b
            loss.backward()
            return loss.detach()

        return float(sum(shards.map_parts(shard, b)))

    def mse(self, x: dict[str, torch.Tensor], y: torch.Tensor) -> float:
        """The mean squared error of the model on the windows ``x`` (targets ``y``), without gradients."""

        if len(shards.parts(len(y))) == 1:
            with torch.no_grad():
                return float(torch.mean((self.model(**x) - y) ** 2))

        def shard(part: slice) -> torch.Tensor:
            with torch.no_grad():
                return ((self.model(**{key: v[part] for key, v in x.items()}) - y[part]) ** 2).sum()

        return float(sum(shards.map_parts(shard, len(y)))) / y.numel()


def _batches(n: int, batch_size: int, gen: torch.Generator, weight: np.ndarray | None):
    """Endless batches of window indices: shuffled passes over ``n`` windows, or drawn by ``weight``."""
    if weight is not None:
        wt = torch.as_tensor(weight, dtype=torch.float64)
        k = min(batch_size, int((wt > 0).sum()))
        while True:
            yield torch.multinomial(wt, k, replacement=False, generator=gen)
    while True:
        perm = torch.randperm(n, generator=gen)
        for i in range(0, n, batch_size):
            yield perm[i : i + batch_size]


def recent_weights(t0: np.ndarray, frame: ReadingsFrame, end_row: int, days: float, share: float) -> np.ndarray | None:
    """Sampling weight per training window (decision rows ``t0``): ``share`` of the mass on the windows
    whose decision point lies in the newest ``days`` local days before row ``end_row``, the rest spread
    over the others. None when ``share`` is 0 or one of the two groups is empty (uniform)."""
    if share <= 0 or len(t0) == 0:
        return None
    day = frame.local_day()
    recent = day[t0] >= day[max(end_row - 1, 0)] - days + 1
    n_recent = int(recent.sum())
    if n_recent == 0 or n_recent == len(t0):
        return None
    share = min(share, 1.0)
    return np.where(recent, share / n_recent, (1.0 - share) / (len(t0) - n_recent))


def evaluate(model: nn.Module, frame: ReadingsFrame, prep: Prepared, cfg: TrainConfig) -> dict[str, float]:
    """Accuracy, TRV+/- and MMD of ``model`` on every test window (float64), then the checks beyond the
    recorded data (service.ml.probes: jacobian_min, trv_probe_ch; ``probe_seconds`` is their time)."""
    mc, sc = cfg.model, prep.scalers
    w = make_windows(prep.features, prep.test_t0, mc.history_steps, mc.horizon_steps)
    m64 = M.as_float64(model)
    u_off, u_max = M.trv_scenarios(w, sc)
    rng = np.random.default_rng(cfg.seed)
    u_test = M.random_hvac_sequences(w, rng)
    t_orig, t_off, t_max, t_test = M.predict_scaled_many(m64, w, [w.fut_u, u_off, u_max, u_test])
    out = M.accuracy(sc.t_inv(t_orig), sc.t_inv(w.target))
    out.update(M.trv_from_predictions(t_orig, t_off, t_max, sc))
    q = test_measured_pairs(frame, prep.split)
    p = M.model_pairs(m64, w, sc, u_test, predicted=t_test)
    out["mmd"], _, _ = M.standardised_mmd(p, q, rng, cfg.mmd_max_points)
    out["n_test_windows"] = float(len(w))
    t0 = time.monotonic()
    bounds = P.ProbeBounds.fit(prep.features, slice(0, prep.split.val_start), sc, cfg.actuator_max_cooling_w)
    out.update(P.jacobian_search(model, w, bounds, sc, cfg.seed, windows=cfg.jacobian_windows,
                                 steps=cfg.jacobian_steps))
    out.update(P.trv_probe(m64, w, bounds, sc, cfg.seed, windows=cfg.probe_windows))
    out["probe_seconds"] = time.monotonic() - t0
    return out


def test_measured_pairs(frame: ReadingsFrame, split: Split) -> np.ndarray:
    """Q of the MMD: measured (delta u, delta T) pairs inside the test split."""
    segs = [(max(a, split.test_start), b) for a, b in frame.segments() if b > split.test_start]
    return M.measured_pairs(frame.zone_temp_c, frame.hvac_power_w, segs)


def _data_window(frame: ReadingsFrame, split: Split, prep: Prepared) -> dict:
    n = len(frame)
    return {
        "start": frame.iso(0), "end": frame.iso(n - 1), "n_readings": n,
        "train": [frame.iso(0), frame.iso(split.val_start - 1)],
        "validation": [frame.iso(split.val_start), frame.iso(split.test_start - 1)],
        "test": [frame.iso(split.test_start), frame.iso(n - 1)],
        "split_rows": split.to_dict(),
        "n_windows": {"train": len(prep.train_t0), "validation": len(prep.val_t0), "test": len(prep.test_t0)},
    }


def air_heat_capacity(frame: ReadingsFrame, cfg: TrainConfig, supply_temp_c: float) -> float:
    """rho * cp of the supply air (J/(m3 K)) from the readings before the test days of ``cfg``'s split
    (rules.estimate_air_heat_capacity), or the default conversion if they are too few."""
    split = time_split(frame, cfg.test_fraction, cfg.val_fraction)
    rows = slice(0, split.test_start)
    k = rules.estimate_air_heat_capacity(frame.zone_temp_c[rows], frame.supply_airflow_m3s[rows],
                                         frame.hvac_power_w[rows], supply_temp_c=supply_temp_c)
    return k if k is not None else rules.DEFAULT_AIR_HEAT_CAPACITY_J_M3K


def actuator_cooling_w(frame: ReadingsFrame, cfg: TrainConfig, *, airflow_max_m3s: float, supply_temp_c: float,
                       upper_c: float) -> float:
    """An air system's largest cooling power, W (rules.full_airflow_cooling_w, rho * cp by
    :func:`air_heat_capacity`, as the control law's bound: policy.fit_actuator): the value of
    ``TrainConfig.actuator_max_cooling_w`` for a building with that air system and comfort bound."""
    return rules.full_airflow_cooling_w(
        frame.zone_temp_c, heat_capacity_j_m3k=air_heat_capacity(frame, cfg, supply_temp_c),
        airflow_max_m3s=airflow_max_m3s, supply_temp_c=supply_temp_c, upper_c=upper_c)


def warm_start_from(init: TrainedModel | None, kind: str, cfg: TrainConfig) -> TrainedModel | None:
    """``init`` if a model of ``kind`` under ``cfg`` can start from it (same kind and architecture,
    ``cfg.warm_start``), else None."""
    if init is None or not cfg.warm_start or init.kind != kind or init.model_config != cfg.model:
        return None
    return init


def train_and_evaluate(frame: ReadingsFrame, kind: str, cfg: TrainConfig | None = None,
                       progress: ProgressFn | None = None, init: TrainedModel | None = None) -> TrainedModel:
    """Train a model of ``kind`` on ``frame`` by time split and evaluate it on the test split.

    ``init``: a trained model (the champion) to fine-tune instead of starting afresh, when
    :func:`warm_start_from` allows it: its weights and scalers, then ``cfg.fine_tune_steps`` optimiser
    steps (or, with it None, at most ``cfg.fine_tune_epochs``).
    """
    cfg = cfg or TrainConfig()
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; valid kinds: {', '.join(sorted(MODEL_KINDS))}")
    threads = torch.get_num_threads()
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    try:
        with shards.threads(cfg.shard_threads):
            return _train_and_evaluate(frame, kind, cfg, progress, warm_start_from(init, kind, cfg))
    finally:
        torch.set_num_threads(threads)


def _train_and_evaluate(frame: ReadingsFrame, kind: str, cfg: TrainConfig, progress: ProgressFn | None,
                        init: TrainedModel | None) -> TrainedModel:
    torch.manual_seed(cfg.seed)
    prep = prepare(frame, cfg, scalers=init.scalers if init is not None else None)
    mc = cfg.model
    model = build_model(kind, mc)
    prior = None
    if init is not None:
        model.load_state_dict(init.model.state_dict())
    else:
        prior = arx_prior(frame, prep) if cfg.linear_prior and kind == "modnn" else None
        _apply_prior(model, prior)
    t0, c0 = time.monotonic(), time.process_time()
    by_steps = init is not None and cfg.fine_tune_steps is not None
    weight = (recent_weights(prep.train_t0, frame, prep.split.val_start, cfg.fine_tune_recent_days,
                             cfg.fine_tune_recent_share) if by_steps else None)
    history = fit(model, make_windows(prep.features, prep.train_t0, mc.history_steps, mc.horizon_steps),
                  make_windows(prep.features, prep.val_t0, mc.history_steps, mc.horizon_steps),
                  cfg, prep.scalers.temp_scale_c, progress,
                  learning_rate=cfg.learning_rate or DEFAULT_LEARNING_RATE[kind],
                  max_epochs=min(cfg.fine_tune_epochs, cfg.max_epochs) if init is not None else None,
                  keep_initial=init is not None, max_steps=cfg.fine_tune_steps if by_steps else None,
                  eval_steps=cfg.fine_tune_eval_steps, sample_weight=weight)
    fit_s, fit_cpu = time.monotonic() - t0, time.process_time() - c0
    metrics = evaluate(model, frame, prep, cfg)
    metrics["fit_seconds"] = fit_s
    metrics["fit_cpu_seconds"] = fit_cpu
    metrics["epochs"] = float(len(history))
    n_batches = -(-len(prep.train_t0) // cfg.batch_size)
    metrics["steps"] = float(history[-1]["steps"] if by_steps and history else len(history) * n_batches)
    metrics["warm_start"] = float(init is not None)
    if prior is not None:
        sc = prep.scalers
        metrics["prior_hvac_gain_c_per_kw"] = prior["hvac_gain"] * sc.temp_scale_c / sc.u_scale_w * 1000.0
        metrics["prior_giveback"] = prior["giveback"]
    if kind == "modnn":
        g = float((model.hvac_w() * model.balance_b()).sum().detach())
        metrics["hvac_gain_c_per_kw"] = g * prep.scalers.temp_scale_c / prep.scalers.u_scale_w * 1000.0
    return TrainedModel(model=model, kind=kind, config=cfg, scalers=prep.scalers, metrics=metrics,
                        history=history, data_window=_data_window(frame, prep.split, prep))
