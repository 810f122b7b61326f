"""Accuracy and physical-consistency metrics (paper section 2.3) and the CheckRecord.

Accuracy (paper section 3.1): from EVERY test window, a 96-step-ahead
prediction (encoder on the measured history, decoder on the measured HVAC
power and disturbances); MAE and RMSE in degC and MAPE in % over all
(window, step) pairs.

TRV (DESIGN.md, paper Eq. 4): at every test window, predict with the
recorded u, with "HVAC off" u_off = max(u, 0) (no cooling; never more
heating than recorded) and with "maximum cooling" u_max = min(u, -max_cooling)
(never less cooling than recorded) from the decision point on.

    TRV+ = sum over windows and steps of max(0, T_orig - T_off) * 0.25 h   [degC*h]
    TRV- = sum over windows and steps of max(0, T_max - T_orig) * 0.25 h   [degC*h]

It is a TOTAL over all test windows (not normalised; ``*_per_window`` is
also reported). Predictions are made in float64 with identical batch shapes
for the three runs; the gate needs exactly 0 (no epsilon): for ModNN every
u-dependent operation is non-decreasing, so floating-point rounding cannot
create a violation (see service.ml.models).

MMD (paper Eq. 5-6), defined here once:

- Q: measured one-step pairs (delta u [W], delta T [degC]) between
  consecutive readings of the test split (never across a gap).
- P: the same pairs from the model's predictions under a random HVAC test
  sequence: each test window gets the measured horizon u of another test
  window (seeded permutation), so the sequence has the on-off character of
  real operation but is decorrelated from that window's weather; pairs are
  taken between consecutive horizon steps (the first against the measured
  u and T at the decision point).
- Standardisation: both P and Q divided by Q's per-column standard deviation.
- Kernel: Gaussian k(x, y) = exp(-|x - y|^2 / (2 sigma^2)), sigma = 1 after
  standardisation.
- Estimator: unbiased U-statistic of MMD^2 (diagonal terms left out);
  reported MMD = sqrt(max(MMD^2, 0)).
- Size: each of P and Q subsampled to at most 2000 points with a seeded
  numpy generator.

Jacobian: torch.autograd.functional.jacobian of the F predicted
temperatures with respect to the F future u for one window, in degC per kW.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from service.ml import shards
from service.ml.data import STEP_HOURS, Scalers, Windows

MMD_SIGMA = 1.0  # kernel bandwidth after standardisation by Q's per-column std
MMD_MAX_POINTS = 2000  # subsample size of each of P and Q
_INPUTS = ("hist_ext", "hist_int", "hist_temp", "hist_u", "fut_ext", "fut_int", "fut_u")


@dataclass
class CheckRecord:
    """One consistency check or gate check, the same object the registry stores and the dashboard shows."""

    name: str  # e.g. "trv_plus_ch"
    value: float | None  # measured value (None if missing)
    threshold: float | None  # the limit it was compared with
    passed: bool
    reason: str  # one sentence: why it passed or failed

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------- running a model on windows


def _tensors(w: Windows, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(np.ascontiguousarray(getattr(w, k)), dtype=dtype) for k in _INPUTS}


def as_float64(model: nn.Module) -> nn.Module:
    """Return an evaluation copy of ``model`` in float64."""
    return copy.deepcopy(model).double().eval()


@torch.no_grad()
def predict_scaled(model: nn.Module, w: Windows, batch_size: int = 2048, dtype=torch.float64) -> np.ndarray:
    """Run ``model`` (already in ``dtype``) over windows; returns (B, F) scaled temperatures as float64."""
    out = []
    for i in range(0, len(w), batch_size):
        batch = w.take(slice(i, i + batch_size))
        # as shards in threads inside shards.threads() (a training run); each window's prediction is its own
        out.extend(shards.map_parts(lambda part, b=batch: model(**_tensors(b.take(part), dtype)).double().numpy(),
                                    len(batch)))
    if not out:
        return np.zeros((0, w.fut_u.shape[1]))
    return np.concatenate(out, axis=0)


@torch.no_grad()
def predict_scaled_many(model: nn.Module, w: Windows, us: list[np.ndarray], batch_size: int = 2048,
                        dtype=torch.float64) -> list[np.ndarray]:
    """``[predict_scaled(model, w.with_u(u)) for u in us]``, the same numbers: a model with ``encode``
    and ``decode`` (ModNN) runs its part without u once per batch and only the rest per sequence."""
    if not (hasattr(model, "encode") and hasattr(model, "decode")):
        return [predict_scaled(model, w.with_u(u), batch_size, dtype) for u in us]
    us = [np.broadcast_to(u, w.fut_u.shape) for u in us]
    out: list[list[np.ndarray]] = [[] for _ in us]
    for i in range(0, len(w), batch_size):
        rows = slice(i, i + batch_size)
        batch = w.take(rows)

        def shard(part: slice, batch: Windows = batch, rows: slice = rows) -> list[np.ndarray]:
            t = _tensors(batch.take(part), dtype)
            lat = model.encode(**{k: v for k, v in t.items() if k != "fut_u"})
            return [model.decode(lat, torch.tensor(u[rows][part], dtype=dtype)).double().numpy()
                    for u in us]

        for preds in shards.map_parts(shard, len(batch)):
            for k, p in enumerate(preds):
                out[k].append(p)
    return [np.concatenate(o, axis=0) if o else np.zeros((0, w.fut_u.shape[1])) for o in out]


# --------------------------------------------------------------------------- accuracy


def accuracy(pred_c: np.ndarray, meas_c: np.ndarray) -> dict[str, float]:
    """Return MAE/RMSE (degC), MAPE (%) over all entries and MAE of the last horizon step."""
    err = pred_c - meas_c
    return {
        "mae_c": float(np.mean(np.abs(err))),
        "rmse_c": float(np.sqrt(np.mean(err**2))),
        "mape_pct": float(100.0 * np.mean(np.abs(err) / np.abs(meas_c))),
        "mae_last_step_c": float(np.mean(np.abs(err[:, -1]))),
    }


# --------------------------------------------------------------------------- TRV


def trv_scenarios(w: Windows, sc: Scalers) -> tuple[np.ndarray, np.ndarray]:
    """Return (u_off, u_maxcool) scaled what-if sequences for windows ``w`` (see module docstring)."""
    u_off = np.maximum(w.fut_u, 0.0)
    u_max = np.minimum(w.fut_u, -sc.u(sc.max_cooling_w))
    return u_off, u_max


def trv(model64: nn.Module, w: Windows, sc: Scalers) -> dict[str, float]:
    """Return TRV+ and TRV- (degC*h, totals over windows and steps) of a float64 model on windows ``w``."""
    u_off, u_max = trv_scenarios(w, sc)
    t_orig, t_off, t_max = predict_scaled_many(model64, w, [w.fut_u, u_off, u_max])
    return trv_from_predictions(t_orig, t_off, t_max, sc)


def trv_from_predictions(t_orig, t_off, t_max, sc: Scalers) -> dict[str, float]:
    """TRV+/- from scaled predictions with the recorded u, with HVAC off and with maximum cooling."""
    plus = float(np.sum(np.maximum(0.0, t_orig - t_off)) * sc.temp_scale_c * STEP_HOURS)
    minus = float(np.sum(np.maximum(0.0, t_max - t_orig)) * sc.temp_scale_c * STEP_HOURS)
    n = max(1, t_orig.shape[0])
    return {"trv_plus_ch": plus, "trv_minus_ch": minus,
            "trv_plus_ch_per_window": plus / n, "trv_minus_ch_per_window": minus / n}


# --------------------------------------------------------------------------- MMD


def mmd_gaussian(p: np.ndarray, q: np.ndarray, sigma: float = MMD_SIGMA, unbiased: bool = True) -> float:
    """Return MMD^2 between samples p (n, d) and q (m, d) with a Gaussian kernel of bandwidth sigma.

    Unbiased U-statistic (diagonals left out) by default; the biased V-statistic with unbiased=False.
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    assert p.ndim == 2 and q.ndim == 2 and p.shape[1] == q.shape[1], "p and q must be (n, d) and (m, d)"
    n, m = len(p), len(q)
    assert n >= 2 and m >= 2, "MMD needs at least 2 points per sample"

    def gram(a, b):
        d2 = np.sum(a**2, 1)[:, None] + np.sum(b**2, 1)[None, :] - 2.0 * a @ b.T
        return np.exp(-np.maximum(d2, 0.0) / (2.0 * sigma**2))

    kpp, kqq, kpq = gram(p, p), gram(q, q), gram(p, q)
    if unbiased:
        spp = (kpp.sum() - np.trace(kpp)) / (n * (n - 1))
        sqq = (kqq.sum() - np.trace(kqq)) / (m * (m - 1))
    else:
        spp, sqq = kpp.mean(), kqq.mean()
    return float(spp + sqq - 2.0 * kpq.mean())


def mmd_closed_form_gaussians(mu1, s1: float, mu2, s2: float, sigma: float = MMD_SIGMA) -> float:
    """Exact MMD^2 between N(mu1, s1^2 I) and N(mu2, s2^2 I) with the Gaussian kernel of bandwidth sigma.

    E k(X, Y) for X - Y ~ N(m, v I_d) is (sigma^2 / (sigma^2 + v))^(d/2) exp(-|m|^2 / (2 (sigma^2 + v))).
    """
    mu1, mu2 = np.atleast_1d(np.asarray(mu1, float)), np.atleast_1d(np.asarray(mu2, float))
    d = mu1.shape[0]
    s2_ = sigma**2

    def ek(mdiff2, v):
        return (s2_ / (s2_ + v)) ** (d / 2) * math.exp(-mdiff2 / (2 * (s2_ + v)))

    dm2 = float(np.sum((mu1 - mu2) ** 2))
    return ek(0.0, 2 * s1**2) + ek(0.0, 2 * s2**2) - 2 * ek(dm2, s1**2 + s2**2)


def measured_pairs(temp_c: np.ndarray, power_w: np.ndarray, segments: list[tuple[int, int]]) -> np.ndarray:
    """Return Q: (n, 2) pairs (delta u W, delta T degC) between consecutive rows inside each segment."""
    out = []
    for a, b in segments:
        if b - a >= 2:
            out.append(np.stack([np.diff(power_w[a:b]), np.diff(temp_c[a:b])], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 2))


def random_hvac_sequences(w: Windows, rng: np.random.Generator) -> np.ndarray:
    """Return the random HVAC test sequence (scaled): each window gets another window's measured horizon u."""
    return w.fut_u[rng.permutation(len(w))]


def model_pairs(model64: nn.Module, w: Windows, sc: Scalers, u_test_scaled: np.ndarray,
                predicted: np.ndarray | None = None) -> np.ndarray:
    """Return P: (n, 2) pairs (delta u W, delta T degC) of the model's predictions under ``u_test_scaled``
    (``predicted``: those scaled predictions if already made)."""
    t = predict_scaled(model64, w.with_u(u_test_scaled)) if predicted is None else predicted  # (B, F)
    temp = sc.t_inv(np.concatenate([w.hist_temp[:, -1:], t], axis=1))  # (B, F+1) degC, T0 measured
    u = sc.u_inv(np.concatenate([w.hist_u[:, -1:], u_test_scaled], axis=1))  # (B, F+1) W
    return np.stack([np.diff(u, axis=1).ravel(), np.diff(temp, axis=1).ravel()], axis=1)


def subsample(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    return x if len(x) <= k else x[rng.choice(len(x), size=k, replace=False)]


def standardised_mmd(p: np.ndarray, q: np.ndarray, rng: np.random.Generator,
                     max_points: int = MMD_MAX_POINTS) -> tuple[float, np.ndarray, np.ndarray]:
    """Return (MMD, P_sub, Q_sub): subsample, standardise both by Q's per-column std, unbiased MMD, sqrt."""
    ps, qs = subsample(p, max_points, rng), subsample(q, max_points, rng)
    std = qs.std(axis=0)
    std = np.where(std > 0, std, 1.0)
    m2 = mmd_gaussian(ps / std, qs / std, sigma=MMD_SIGMA, unbiased=True)
    return math.sqrt(max(m2, 0.0)), ps, qs


# --------------------------------------------------------------------------- Jacobian


def jacobian_dT_du(model: nn.Module, w: Windows, sc: Scalers, index: int = 0) -> np.ndarray:
    """Return the (F, F) Jacobian dT_{t+k}/du_{t+j} (row k, column j) of one window, degC per kW."""
    model64 = as_float64(model)
    t = _tensors(w.take(slice(index, index + 1)), torch.float64)
    u0 = t.pop("fut_u")[0]

    def f(u):
        return model64(**t, fut_u=u[None])[0]

    jac = torch.autograd.functional.jacobian(f, u0).numpy()  # (F, F) scaled/scaled
    return jac * sc.temp_scale_c / sc.u_scale_w * 1000.0
