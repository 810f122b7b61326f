"""The decision's fast path: the champion's control law and its ModNN for one window at a time.

``ServingPlanner(policy)`` is built once, when a champion is loaded (service.domain.decisions), and
``plan(...)`` then returns what ``TrainedPolicy.plan`` returns (the reference, float64) for one
decision, faster:

- the policy network is a frozen copy (eval mode, no gradients), run under ``torch.inference_mode``;
  it is float32 in the reference too, so the plan is the same numbers;
- the ModNN runs as ``FastModNN``: the same equations as ``ModNN.forward`` (service.ml.models), with
  the external and internal modules' GRUs merged into ONE GRU per stage (encoder, current cell,
  decoder) with block-diagonal weights -- two independent GRUs are exactly one GRU of twice the
  width whose gates see only their own block, and a batch-1 GRU step costs the same at width 24 or
  48 (dispatch overhead, about 9 us per step, measured), so 4 recurrent passes over 47 + 96 steps
  become 2 -- and the envelope's impulse-response matrices (A^k in a Python loop on every call in
  ``forward``) built once per model by ``ModNN.response_matrices``;
- the merged GRUs run as ``NumpyGRU``: float64 numpy with the input projection of all steps in one
  product and one small product and seven ufuncs per step (~6 us a step against ~10 us for torch's
  batch-1 GRU; the recurrences are 1.4 of the ModNN's 1.6 ms with torch);
- the dtype of the rest of the ModNN copy (heads, integration) is a choice (``dtype``, default float32).

The monotonicity argument of service.ml.models still holds for the fast ModNN: u enters only
through ``q = q_ext + q_int + u * W_h`` (W_h > 0), ``dT = sum(q * b)`` (b > 0) and products with the
response matrices, whose entries are >= 0; every one of these is non-decreasing in u in floating
point too, so raising any planned u never lowers any predicted temperature (tests/ml/test_serving.py).

At construction the fast ModNN is compared with the reference float64 model on a few random
windows; if they disagree by more than ``SELF_CHECK_TOL_C`` (a model this module does not know how
to merge, say), the planner serves through the reference model instead and says so in the log.
"""

from __future__ import annotations

import copy
import logging
import threading

import numpy as np
import torch
from torch import nn

from service.ml import metrics as M
from service.ml.data import ReadingsFrame, Windows
from service.ml.models import N_EXT, N_INT, EnvelopeResponse, ModNN
from service.ml.policy import TrainedPolicy, plan_windows_with

log = logging.getLogger(__name__)

# Intra-op threads of the thread that runs a plan. torch.set_num_threads acts on the calling thread and
# on threads that have not run a torch op yet (OpenMP keeps a per-thread setting; measured: a thread
# that ran an op before another thread set 1 keeps 2), so the planner sets it in each thread it runs in.
# One: a batch-1 plan is a chain of tiny ops that a second thread does not speed up, and on a loaded
# 2-core machine an op waiting for its second OpenMP thread stalls (README "Decision latency").
INTRA_OP_THREADS = 1
_thread_state = threading.local()

SELF_CHECK_TOL_C = 1e-3  # largest |fast - reference| predicted temperature accepted at load, degC
_SELF_CHECK_WINDOWS = 4

# Merged encoder input: [hist_ext (4), hist_int (3), temp, u]. ModNN.forward feeds the external GRU
# [hist_ext, temp, u] and the internal one [hist_int, temp, u]: these are their columns in it.
_ENC_EXT_COLS = [*range(N_EXT), N_EXT + N_INT, N_EXT + N_INT + 1]
_ENC_INT_COLS = [*range(N_EXT, N_EXT + N_INT), N_EXT + N_INT, N_EXT + N_INT + 1]
# Merged decoder input: [fut_ext (4), fut_int (3)].
_DEC_EXT_COLS = list(range(N_EXT))
_DEC_INT_COLS = list(range(N_EXT, N_EXT + N_INT))


def _frozen(module: nn.Module, dtype: torch.dtype) -> nn.Module:
    module = module.to(dtype).eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return module


@torch.no_grad()
def _merge_gates(wa: torch.Tensor, wb: torch.Tensor, cols_a, cols_b, n_cols: int, h: int) -> torch.Tensor:
    """Block weights (3*2h, n_cols) of two GRUs' (3h, .) gate weights (gate order r, z, n in both)."""
    out = torch.zeros(3 * 2 * h, n_cols, dtype=torch.float64)
    for g in range(3):
        src = slice(g * h, (g + 1) * h)
        out[g * 2 * h : g * 2 * h + h, cols_a] = wa[src].double()
        out[g * 2 * h + h : (g + 1) * 2 * h, cols_b] = wb[src].double()
    return out


@torch.no_grad()
def _merge_bias(ba: torch.Tensor, bb: torch.Tensor, h: int) -> torch.Tensor:
    return torch.cat([torch.cat([ba[g * h : (g + 1) * h], bb[g * h : (g + 1) * h]]) for g in range(3)]).double()


@torch.no_grad()
def merge_grus(a: nn.GRU | nn.GRUCell, b: nn.GRU | nn.GRUCell, cols_a, cols_b, n_in: int) -> nn.GRU | nn.GRUCell:
    """One GRU (or GRUCell) equivalent to ``a`` on input columns ``cols_a`` and ``b`` on ``cols_b``.

    The hidden state is [h_a, h_b]; every weight outside the two diagonal blocks is an exact zero,
    so each half evolves exactly as its own GRU (up to the summation order of the matrix products).
    """
    h = a.hidden_size
    assert b.hidden_size == h, "the two GRUs must have the same hidden size"
    suffix = "_l0" if isinstance(a, nn.GRU) else ""
    if isinstance(a, nn.GRU):
        assert a.num_layers == b.num_layers == 1 and not a.bidirectional and not b.bidirectional
        merged: nn.GRU | nn.GRUCell = nn.GRU(n_in, 2 * h, batch_first=True, dtype=torch.float64)
    else:
        merged = nn.GRUCell(n_in, 2 * h, dtype=torch.float64)

    def get(m, name):
        return getattr(m, name + suffix)

    hh_a = torch.zeros(3 * h, 2 * h, dtype=torch.float64)
    hh_b = torch.zeros(3 * h, 2 * h, dtype=torch.float64)
    hh_a[:, :h] = get(a, "weight_hh").double()
    hh_b[:, h:] = get(b, "weight_hh").double()
    get(merged, "weight_ih").copy_(_merge_gates(get(a, "weight_ih"), get(b, "weight_ih"), cols_a, cols_b, n_in, h))
    get(merged, "weight_hh").copy_(_merge_gates(hh_a, hh_b, slice(None), slice(None), 2 * h, h))
    get(merged, "bias_ih").copy_(_merge_bias(get(a, "bias_ih"), get(b, "bias_ih"), h))
    get(merged, "bias_hh").copy_(_merge_bias(get(a, "bias_hh"), get(b, "bias_hh"), h))
    return merged


class NumpyGRU:
    """A batch-first ``nn.GRU`` (one layer) or ``nn.GRUCell``, evaluated in float64 numpy.

    The same equations as torch's (gate order r, z, n; ``n = tanh(W_in x + b_in + r * (W_hn h + b_hn))``,
    ``h' = n + z * (h - n)``), arranged for a batch-1 recurrence: the input projection of all steps is
    one matrix product, the recurrent bias rides in the hidden state (a constant 1 appended to it), and
    sigmoid(x) = (1 + tanh(x / 2)) / 2 with the halving folded into the r and z weights. A step is one
    (B, 2h+1) x (2h+1, 6h) product and seven ufuncs: ~6 us against ~10 us for a step of torch's GRU
    (dispatch-bound at batch 1; measured, 96 steps at width 48: 0.59 vs 0.95 ms), and float64.
    """

    def __init__(self, gru: nn.GRU | nn.GRUCell) -> None:
        suffix = "_l0" if isinstance(gru, nn.GRU) else ""
        h = self.h = gru.hidden_size
        w_ih = getattr(gru, "weight_ih" + suffix).detach().double().numpy()
        w_hh = getattr(gru, "weight_hh" + suffix).detach().double().numpy()
        b_ih = getattr(gru, "bias_ih" + suffix).detach().double().numpy()
        b_hh = getattr(gru, "bias_hh" + suffix).detach().double().numpy()
        scale = np.concatenate([np.full(2 * h, 0.5), np.ones(h)])  # r, z halved for the tanh form
        self.w_ih_t = np.ascontiguousarray(w_ih.T * scale)  # (in, 3h)
        self.b_ih = b_ih * scale
        self.w_hh_t = np.ascontiguousarray(np.vstack([w_hh.T, b_hh[None, :]]) * scale)  # (h + 1, 3h)

    def __call__(self, x: np.ndarray, h0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(outputs (B, T, h), last hidden (B, h)) for inputs ``x`` (B, T, in) from ``h0`` (B, h) or zeros."""
        b, steps, _ = x.shape
        hh, h2 = self.h, 2 * self.h
        if b == 1:  # a decision: 1-D rows are ~15 % cheaper per step than (1, n) ones
            gi = x[0] @ self.w_ih_t + self.b_ih  # (T, 3h)
            hb = np.ones(hh + 1)
            hb[:hh] = 0.0 if h0 is None else h0[0]
            rz, n = np.empty(h2), np.empty(hh)
        else:
            gi = np.moveaxis(x @ self.w_ih_t + self.b_ih, 1, 0)  # (T, B, 3h)
            hb = np.ones((b, hh + 1))
            hb[:, :hh] = 0.0 if h0 is None else h0
            rz, n = np.empty((b, h2)), np.empty((b, hh))
        h = hb[..., :hh]  # a view: updated in place, so hb is always [h, 1]
        out = np.empty((steps, *h.shape))
        gi_rz, gi_n = gi[..., :h2], gi[..., h2:]
        w_hh_t, tanh, add, mul = self.w_hh_t, np.tanh, np.add, np.multiply
        for t in range(steps):
            gh = hb @ w_hh_t
            add(gi_rz[t], gh[..., :h2], out=rz)
            tanh(rz, out=rz)
            rz *= 0.5
            rz += 0.5  # [r, z]
            mul(rz[..., :hh], gh[..., h2:], out=n)
            n += gi_n[t]
            tanh(n, out=n)
            h -= n
            h *= rz[..., hh:]
            h += n  # n + z * (h - n)
            out[t] = h
        if b == 1:
            return out[None], h[None].copy()
        return np.moveaxis(out, 0, 1), h.copy()


class FastModNN:
    """Evaluation-only ModNN with merged GRUs and cached envelope responses (same math as forward).

    ``__call__`` takes the tensors of ModNN.forward (batch B, any B) in ``dtype`` and returns (B, F)
    scaled temperatures; it must be called under ``torch.inference_mode`` or ``torch.no_grad``.
    """

    def __init__(self, model: ModNN, horizon: int, dtype: torch.dtype = torch.float32) -> None:
        model = copy.deepcopy(model).double().eval()  # derived quantities (exp, sigmoid, A^k) in float64
        cfg = model.cfg
        self.cfg, self.horizon, self.dtype = cfg, horizon, dtype
        self.h = cfg.hidden_size
        n_enc = N_EXT + N_INT + 2
        # The merged GRUs (float64 weights), run as NumpyGRUs in float64 whatever ``dtype`` is.
        self.enc_np = NumpyGRU(merge_grus(model.enc_ext, model.enc_int, _ENC_EXT_COLS, _ENC_INT_COLS, n_enc))
        self.cur_np = NumpyGRU(merge_grus(model.cur_ext, model.cur_int, _ENC_EXT_COLS, _ENC_INT_COLS, n_enc))
        self.dec_np = NumpyGRU(merge_grus(model.dec_ext, model.dec_int, _DEC_EXT_COLS, _DEC_INT_COLS, N_EXT + N_INT))
        self.head_ext = _frozen(copy.deepcopy(model.head_ext), dtype)
        self.head_int = _frozen(copy.deepcopy(model.head_int), dtype)
        self.mass0 = self.head_mass = None
        if cfg.envelope_nodes == 2:
            self.mass0 = _frozen(copy.deepcopy(model.mass0), dtype)
            self.head_mass = _frozen(copy.deepcopy(model.head_mass), dtype)
        with torch.no_grad():
            self.hvac_w = model.hvac_w().detach().to(dtype)  # (L,) > 0
            self.balance_b = model.balance_b().detach().to(dtype)  # (L,) > 0
            r = model.response_matrices(horizon, torch.float64)  # built in float64 once, then cast
        self.response = EnvelopeResponse(
            m_air=r.m_air.detach().to(dtype).contiguous(),
            m_mass=None if r.m_mass is None else r.m_mass.detach().to(dtype).contiguous(),
            free=r.free.detach().to(dtype).contiguous(),
            a_out=r.a_out.detach().to(dtype),
            a_mo=r.a_mo.detach().to(dtype),
        )
        self._integrate = model._integrate  # the reference integration (no weights of its own), fed the cached matrices

    def __call__(self, hist_ext, hist_int, hist_temp, hist_u, fut_ext, fut_int, fut_u) -> torch.Tensor:
        h = self.h
        hx = torch.cat([hist_ext, hist_int, hist_temp[..., None], hist_u[..., None]], dim=-1)  # (B, H, 9)
        hx64 = hx.double().numpy()
        # The recurrences in float64 numpy (NumpyGRU): they do not see the planned u (fut_u enters below).
        _, hc64 = self.enc_np(hx64[:, :-1])  # (B, 2h)
        _, hc64 = self.cur_np(hx64[:, -1:], hc64)  # (B, 2h) = [he, hn]
        o64, _ = self.dec_np(torch.cat([fut_ext, fut_int], dim=-1).double().numpy(), hc64)  # (B, F, 2h) = [oe, on]
        hc = torch.from_numpy(hc64).to(self.dtype)
        o = torch.from_numpy(o64).to(self.dtype)
        oe = o[..., :h]
        q_ext, q_int = self.head_ext(oe), self.head_int(o[..., h:])
        if self.cfg.nonnegative_gains:
            q_ext, q_int = nn.functional.softplus(q_ext), nn.functional.softplus(q_int)
        q = q_ext + q_int + fut_u[..., None] * self.hvac_w  # (B, F, L)
        d_temp = (q * self.balance_b).sum(-1)  # (B, F), the only path from u
        temp0 = hist_temp[:, -1]
        tout = fut_ext[..., 0]
        mass = mass_drive = None
        if self.cfg.envelope_nodes == 2:
            mass = self.mass0(hc[:, :h])[:, 0] + temp0
            mass_drive = self.head_mass(oe)[..., 0]
            if self.cfg.nonnegative_gains:
                mass_drive = nn.functional.softplus(mass_drive)
        return self._integrate(temp0, tout, d_temp, mass, mass_drive, response=self.response)


class _Reference:
    """The model as it is evaluated offline (the float64 copy of TrainedModel.eval_model64)."""

    def __init__(self, model: nn.Module) -> None:
        self.model, self.dtype = model, torch.float64

    def __call__(self, **t) -> torch.Tensor:
        return self.model(**t)


def _random_windows(rng: np.random.Generator, b: int, h: int, f: int) -> dict[str, np.ndarray]:
    """Scaled inputs in the ranges the service sees (temps ~ +-1, u in [-1.5, 0], time features)."""
    def tod(n):
        a = rng.uniform(0, 2 * np.pi) + np.arange(n) * 2 * np.pi / 96
        return np.sin(a), np.cos(a)

    out = {}
    for name, n in (("hist", h), ("fut", f)):
        s, c = tod(n)
        ext = np.stack([rng.normal(0.5, 0.5, (b, n)), rng.uniform(0, 1, (b, n)),
                        np.broadcast_to(s, (b, n)), np.broadcast_to(c, (b, n))], axis=-1)
        occ = rng.uniform(0, 1, (b, n))
        out[f"{name}_ext"] = ext
        out[f"{name}_int"] = np.stack([occ, np.broadcast_to(s, (b, n)), np.broadcast_to(c, (b, n))], axis=-1)
        out[f"{name}_u"] = -rng.uniform(0, 1.5, (b, n))
    out["hist_temp"] = rng.normal(0.4, 0.2, (b, h))
    return out


def _use_serving_threads() -> None:
    if getattr(_thread_state, "threads", None) != INTRA_OP_THREADS:
        torch.set_num_threads(INTRA_OP_THREADS)
        _thread_state.threads = INTRA_OP_THREADS


class ServingPlanner:
    """The champion's control law for one decision: ``plan`` = ``TrainedPolicy.plan``, faster (see module doc)."""

    def __init__(self, policy: TrainedPolicy, *, dtype: torch.dtype = torch.float32, self_check: bool = True) -> None:
        self.policy = policy
        tm = policy.model
        self.scalers, self.config = tm.scalers, policy.config
        mc = tm.model_config
        self.history_steps, self.horizon_steps = mc.history_steps, mc.horizon_steps
        self.u_max_w = float(policy.u_max_w)
        net = copy.deepcopy(policy.net)
        self.net_dtype = next(net.parameters()).dtype  # the reference runs the net in its own dtype (float32)
        self.net = _frozen(net, self.net_dtype)
        self.model: FastModNN | _Reference
        self.fast = isinstance(tm.model, ModNN)
        if self.fast:
            self.model = FastModNN(tm.model, self.horizon_steps, dtype)
            if self_check:
                err = self.self_check()
                if not err <= SELF_CHECK_TOL_C:  # also catches NaN
                    log.warning("fast ModNN disagrees with the reference by %.3g degC; serving the reference", err)
                    self.model, self.fast = _Reference(tm.eval_model64()), False
        else:
            self.model = _Reference(tm.eval_model64())

    def self_check(self) -> float:
        """Largest |fast - reference| predicted temperature (degC) on a few random windows."""
        rng = np.random.default_rng(0)
        x = _random_windows(rng, _SELF_CHECK_WINDOWS, self.history_steps, self.horizon_steps)
        ref = self.policy.model.eval_model64()
        with torch.inference_mode():
            want = ref(**{k: torch.as_tensor(v, dtype=torch.float64) for k, v in x.items()}).numpy()
            got = self.model(**{k: torch.as_tensor(v, dtype=self.model.dtype) for k, v in x.items()}).double().numpy()
        return float(np.max(np.abs(got - want)) * self.scalers.temp_scale_c)

    def predict_windows(self, w: Windows) -> np.ndarray:
        """(B, F) predicted zone temperatures in degC for windows ``w`` (TrainedModel.predict_windows)."""
        _use_serving_threads()
        t = M._tensors(w, self.model.dtype)
        with torch.inference_mode():
            out = self.model(**t).double().numpy()
        return self.scalers.t_inv(out)

    def plan_windows(self, w: Windows, upper_c=None, price=None) -> tuple[np.ndarray, np.ndarray]:
        """(plans (B, F) W, predicted temperatures (B, F) degC), as TrainedPolicy.plan_windows."""
        _use_serving_threads()
        return plan_windows_with(w, self.config, self.scalers, self.u_max_w, net=self.net,
                                 predict=self.predict_windows, upper_c=upper_c, price=price)

    def plan(self, history: ReadingsFrame, *, outdoor_temp_c, solar_w_m2, occupancy, upper_c=None,
             price=None) -> tuple[np.ndarray, np.ndarray]:
        """Return (u_plan_w (F,), predicted_T_c (F,)) after the last row of ``history`` (TrainedPolicy.plan)."""
        w = self.policy.model.future_windows(history, outdoor_temp_c=outdoor_temp_c, solar_w_m2=solar_w_m2,
                                             occupancy=occupancy)
        u, t = self.plan_windows(w, upper_c, price)
        return u[0], t[0]
