"""Consistency checks beyond the recorded data: an adversarial search of dT/du and TRV under probe HVAC sequences.

TRV and MMD (service.ml.metrics) run the model only on the test windows'
inputs and on sequences made of recorded u. A model can be consistent there
and wrong elsewhere inside the actuator's range (the unconstrained LSTM can be).
These two checks look there, seeded, so a version's verdict is reproducible.

Bounds (``ProbeBounds.fit``, from the training rows): u in
[-max cooling, max(0, largest training heating)] (scaled by the Scalers'
constant), max cooling being the actuator's (full airflow into a zone at the
comfort band's unoccupied bound, ``TrainConfig.actuator_max_cooling_w``) or
the largest training cooling if that is more, so the search reaches powers
the data never recorded but a controller may command; outdoor temperature,
solar and occupancy each within their training minimum and maximum. The clock features and the measured history
stay as recorded.

``jacobian_min`` (degC per kW): the most negative causal entry
dT_{t+k}/du_{t+j} (j <= k) found by a projected sign-gradient search.

- Start: ``windows`` test windows (seeded choice); the first half from their
  recorded inputs, the second half with u drawn uniformly within its bounds.
- Targets: window i searches the entries whose lag k - j lies in one band of
  LAG_BANDS (0-1, 2-7, 8-31, >= 32 steps, by turns), so a small but positive
  diagonal does not hold every window's search.
- Selection: every ``reselect`` steps the Jacobian (autograd, float32) of each
  window picks the ``columns`` columns j holding its most negative entries in
  its band.
- Step: the objective is the sum over windows of the smallest in-band entry of
  those columns, by forward differences (``fd_step`` in scaled u, float32); each
  variable moves by ``step`` times its range against the gradient's sign and is
  clipped into its bounds; ``step`` falls from STEP_FIRST (0.3) to STEP_LAST
  (0.03) of the range.
- Value: the Jacobian in float64 (autograd) at the worst inputs (smallest
  entry seen) of the window with the smallest float32 value; its smallest
  causal entry.

For ModNN every causal entry is (A^(k-j))_00 * b.W_h, and autograd computes it
as sums of products of non-negative factors, so it is >= 0 in any floating
point: the gate's threshold is 0 with no tolerance.

``trv_probe_ch`` (degC*h): TRV under HVAC sequences the data need not contain.
For ``windows`` test windows (seeded) three probe sequences u': random on/off
(1-8 switches at random steps between 0 and a random cooling level in
[0.3, 1] x max cooling), a single step at a random time (off to that level or
back) and another test window's recorded u (the MMD's permuted sequence).
Each u' is compared with u_less = u' + c (u_hi - u') (less cooling) and
u_more = u' + c' (u_lo - u') (more cooling), c, c' in [0, 1] per step
(``comparison_weights``: by turns 1 everywhere, uniform per step, or a pulse of
1-4 steps at a random time). Then

    trv_probe_ch = sum max(0, T(u') - T(u_less)) * 0.25 h + sum max(0, T(u_more) - T(u')) * 0.25 h

over windows, probes and steps, in degC (float64, the three runs with identical
batch shapes, as TRV). ModNN's prediction is monotone in u even in floating
point (service.ml.models), so it is exactly 0 there.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from service.ml import metrics as M
from service.ml.data import STEP_HOURS, Features, Scalers, Windows

JACOBIAN_WINDOWS = 8  # windows the search starts from
JACOBIAN_STEPS = 16  # sign-gradient steps
JACOBIAN_COLUMNS = 4  # Jacobian columns per window in the differentiated objective
JACOBIAN_RESELECT = 8  # steps between two choices of the columns
# Sign-gradient step as a share of each variable's range, falling geometrically over the steps (larger
# first steps found negative entries that 0.1 -> 0.01 missed in 16 steps: docs/benchmarks.md).
STEP_FIRST, STEP_LAST = 0.3, 0.03
LAG_BANDS = ((0, 1), (2, 7), (8, 31), (32, 10**6))  # lags k - j each window's search targets, in turn
FINAL_WINDOWS = 1  # windows whose worst inputs get the float64 Jacobian
FD_STEP = 1e-3  # forward-difference step in scaled u (0.1 % of the scale constant)
PROBE_WINDOWS = 64  # test windows of the TRV probe (three probe sequences each)


@dataclass
class ProbeBounds:
    """Where the probes may move the inputs, in scaled units (see the module docstring)."""

    u_lo: float  # -max cooling
    u_hi: float  # largest training heating, or 0
    ext_lo: np.ndarray  # (2,) outdoor temperature, solar
    ext_hi: np.ndarray
    occ_lo: float
    occ_hi: float

    @classmethod
    def fit(cls, features: Features, rows: slice, sc: Scalers, actuator_max_cooling_w: float | None = None) -> ProbeBounds:
        """Bounds from the training rows ``rows`` of ``features``; u down to the larger of the maximum
        cooling of ``sc`` and the actuator's (W, when given)."""
        u = features.u[rows]
        ext = features.ext[rows, :2]
        occ = features.int_[rows, 0]
        cooling = max(sc.max_cooling_w, actuator_max_cooling_w or 0.0)
        return cls(u_lo=-sc.u(cooling), u_hi=max(0.0, float(np.max(u))) if u.size else 0.0,
                   ext_lo=ext.min(axis=0), ext_hi=ext.max(axis=0), occ_lo=float(occ.min()), occ_hi=float(occ.max()))


# --------------------------------------------------------------------------- Jacobian search


def _model_copy(model: nn.Module, dtype: torch.dtype) -> nn.Module:
    m = copy.deepcopy(model).to(dtype).eval()
    for p in m.parameters():
        p.requires_grad_(False)
    return m


def batch_jacobian(model: nn.Module, x: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B, F, F) Jacobians dT_k/du_j of each window of batch ``x`` (autograd, ``x``'s dtype), row k, column j."""
    u = x["fut_u"].detach().clone().requires_grad_(True)
    with torch.enable_grad():
        y = model(**{**x, "fut_u": u})
        b, f = y.shape
        if not y.requires_grad:  # the prediction does not depend on anything differentiable
            return torch.zeros(b, f, u.shape[1], dtype=y.dtype)
        eye = torch.eye(f, dtype=y.dtype)[:, None, :].expand(f, b, f)
        (g,) = torch.autograd.grad(y, u, grad_outputs=eye, is_grads_batched=True, allow_unused=True)
    if g is None:  # the prediction does not depend on u
        return torch.zeros(b, f, u.shape[1], dtype=y.dtype)
    return g.permute(1, 0, 2)  # g[k, b, j] -> (b, k, j)


def _lag_bands(b: int, f: int) -> torch.Tensor:
    """(B, F, F) masks: window i searches the causal entries whose lag k - j lies in LAG_BANDS[i % 4]."""
    lag = torch.arange(f)[:, None] - torch.arange(f)[None, :]
    masks = [(lag >= lo) & (lag <= hi) for lo, hi in LAG_BANDS]
    return torch.stack([masks[i % len(masks)] for i in range(b)])


def jacobian_search(model: nn.Module, w: Windows, bounds: ProbeBounds, sc: Scalers, seed: int,
                    windows: int = JACOBIAN_WINDOWS, steps: int = JACOBIAN_STEPS,
                    columns: int = JACOBIAN_COLUMNS, reselect: int = JACOBIAN_RESELECT,
                    fd_step: float = FD_STEP) -> dict[str, float]:
    """Return {"jacobian_min" (degC/kW), "jacobian_min_lag_steps" (k - j)} of the search (module docstring)."""
    rng = np.random.default_rng([seed, 1])
    b = min(windows, len(w))
    sub = w.take(np.sort(rng.choice(len(w), size=b, replace=False)))
    x = M._tensors(sub, torch.float32)
    f = x["fut_u"].shape[1]
    u = x["fut_u"].clone()
    n_rand = b // 2
    u[b - n_rand:] = torch.as_tensor(rng.uniform(bounds.u_lo, bounds.u_hi, size=(n_rand, f)), dtype=torch.float32)
    lo = [torch.tensor(bounds.u_lo), torch.as_tensor(bounds.ext_lo, dtype=torch.float32), torch.tensor(bounds.occ_lo)]
    hi = [torch.tensor(bounds.u_hi), torch.as_tensor(bounds.ext_hi, dtype=torch.float32), torch.tensor(bounds.occ_hi)]
    var = [u.clamp(lo[0], hi[0]), torch.minimum(torch.maximum(x["fut_ext"][..., :2], lo[1]), hi[1]),
           x["fut_int"][..., :1].clamp(lo[2], hi[2])]
    span = [h - lo_ for lo_, h in zip(lo, hi, strict=True)]

    def inputs(v):
        return {**x, "fut_u": v[0], "fut_ext": torch.cat([v[1], x["fut_ext"][..., 2:]], dim=-1),
                "fut_int": torch.cat([v[2], x["fut_int"][..., 1:]], dim=-1)}

    m32 = _model_copy(model, torch.float32)
    band = _lag_bands(b, f)  # (B, F, F) row k, column j
    best_val = torch.full((b,), torch.inf)
    best = [t.clone() for t in var]

    def keep(vals: torch.Tensor, v: list[torch.Tensor]) -> None:
        better = vals < best_val
        best_val[better] = vals[better]
        for t, t_new in zip(best, v, strict=True):
            t[better] = t_new.detach()[better]

    cols = torch.zeros((b, 0), dtype=torch.long)
    for it in range(steps):
        if it % reselect == 0:
            jac = batch_jacobian(m32, inputs(var)).masked_fill(~band, torch.inf)
            keep(jac.flatten(1).min(dim=1).values, var)
            cols = torch.argsort(jac.min(dim=1).values, dim=1)[:, :columns]  # (B, C) columns with the smallest
        v = [t.detach().clone().requires_grad_(True) for t in var]
        c = cols.shape[1]
        rep = {k: t.repeat_interleave(c + 1, dim=0) for k, t in inputs(v).items()}
        bump = torch.zeros(b, c + 1, f)
        bump[torch.arange(b)[:, None], torch.arange(1, c + 1)[None, :], cols] = fd_step
        rep["fut_u"] = rep["fut_u"] + bump.reshape(b * (c + 1), f)
        with torch.enable_grad():
            y = m32(**rep).reshape(b, c + 1, f)
            d = (y[:, 1:] - y[:, :1]) / fd_step  # (B, C, F): column cols[b, i] of window b, rows k
            in_band = torch.gather(band.transpose(1, 2), 1, cols[..., None].expand(b, c, f))  # (B, C, F)
            vals = d.masked_fill(~in_band, torch.inf).flatten(1).min(dim=1).values  # (B,)
            grads = torch.autograd.grad(vals.sum(), v, allow_unused=True) if vals.requires_grad else [None] * 3
        keep(vals.detach(), v)
        if it < steps - 1:
            frac = STEP_FIRST * (STEP_LAST / STEP_FIRST) ** (it / max(1, steps - 2))
            var = [torch.minimum(torch.maximum(t.detach() - frac * s * (g.sign() if g is not None else 0.0), lo_), hi_)
                   for t, g, s, lo_, hi_ in zip(v, grads, span, lo, hi, strict=True)]
    if steps == 0:
        best = var  # no search: the start is what is evaluated

    # float64 Jacobian of the windows with the smallest float32 values (the float32 search ranks them)
    worst = torch.argsort(best_val)[:FINAL_WINDOWS] if steps else torch.arange(b)
    m64 = _model_copy(model, torch.float64)
    lower = torch.tril(torch.ones(f, f, dtype=torch.bool))
    x64 = {k: t[worst].double() for k, t in inputs(best).items()}
    jac = batch_jacobian(m64, x64).masked_fill(~lower, torch.inf)
    flat = int(torch.argmin(jac))
    _, k, j = np.unravel_index(flat, jac.shape)
    value = float(jac.flatten()[flat])
    return {"jacobian_min": value * sc.temp_scale_c / sc.u_scale_w * 1000.0, "jacobian_min_lag_steps": float(k - j)}


# --------------------------------------------------------------------------- TRV under probe sequences


def probe_sequences(w: Windows, bounds: ProbeBounds, rng: np.random.Generator) -> np.ndarray:
    """(3B, F) scaled probe HVAC sequences for windows ``w``: random on/off, one step, permuted (module docstring)."""
    b, f = w.fut_u.shape
    level = rng.uniform(0.3, 1.0, size=(b, 1)) * bounds.u_lo
    onoff = np.zeros((b, f))
    for i in range(b):
        n = int(rng.integers(1, 9))
        times = np.sort(rng.choice(np.arange(1, f), size=n, replace=False))
        state = np.zeros(f, dtype=np.int64)
        state[times] = 1
        on = (np.cumsum(state) + int(rng.integers(0, 2))) % 2 == 1
        onoff[i] = np.where(on, level[i, 0], 0.0)
    s = rng.integers(0, f, size=(b, 1))
    after = np.arange(f)[None, :] >= s
    up = rng.random((b, 1)) < 0.5
    step = np.where(after == up, level, 0.0)
    permuted = M.random_hvac_sequences(w, rng)
    return np.clip(np.concatenate([onoff, step, permuted]), bounds.u_lo, bounds.u_hi)


def comparison_weights(n: int, f: int, rng: np.random.Generator) -> np.ndarray:
    """(n, F) weights c in [0, 1] of the less/more-cooling comparisons: by row, 1 everywhere, uniform per
    step, or 1 on one block of 1-4 steps at a random time (a pulse) and 0 elsewhere."""
    kind = np.arange(n) % 3
    start = rng.integers(0, f, size=(n, 1))
    length = rng.integers(1, 5, size=(n, 1))
    k = np.arange(f)[None, :]
    pulse = ((k >= start) & (k < start + length)).astype(np.float64)
    return np.where((kind == 0)[:, None], 1.0, np.where((kind == 1)[:, None], rng.random((n, f)), pulse))


def trv_probe(model64: nn.Module, w: Windows, bounds: ProbeBounds, sc: Scalers, seed: int,
              windows: int = PROBE_WINDOWS) -> dict[str, float]:
    """Return {"trv_probe_ch", "trv_probe_plus_ch", "trv_probe_minus_ch"} (degC*h) of a float64 model."""
    rng = np.random.default_rng([seed, 2])
    sub = w.take(np.sort(rng.choice(len(w), size=min(windows, len(w)), replace=False)))
    probes = probe_sequences(sub, bounds, rng)
    n, f = probes.shape
    rep = sub.take(np.tile(np.arange(len(sub)), n // len(sub)))
    c_less, c_more = comparison_weights(n, f, rng), comparison_weights(n, f, rng)
    u_less = probes + c_less * (bounds.u_hi - probes)
    u_more = probes + c_more * (bounds.u_lo - probes)
    t, t_less, t_more = M.predict_scaled_many(model64, rep, [probes, u_less, u_more])
    plus = float(np.sum(np.maximum(0.0, t - t_less)) * sc.temp_scale_c * STEP_HOURS)
    minus = float(np.sum(np.maximum(0.0, t_more - t)) * sc.temp_scale_c * STEP_HOURS)
    return {"trv_probe_ch": plus + minus, "trv_probe_plus_ch": plus, "trv_probe_minus_ch": minus}
