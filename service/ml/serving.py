"""The decision's fast path: the champion's control law and its ModNN for one window at a time.

``ServingPlanner(policy)`` is built once, when a champion is loaded (service.domain.decisions), and
``plan(...)`` then returns what ``TrainedPolicy.plan`` returns (the reference, float64) for one
decision, faster:

- the policy network runs as ``NumpyMLP``, float64 numpy from its weights (the reference runs it in
  float32 torch: the same plan to float32 rounding; a network that is not PolicyNet's plain MLP stays
  a frozen torch copy under ``torch.inference_mode``);
- the ModNN runs as ``FastModNN``: the same equations as ``ModNN.forward`` (service.ml.models), with
  the external and internal modules' GRUs merged into ONE GRU per stage (encoder, current cell,
  decoder) with block-diagonal weights (two independent GRUs are exactly one GRU of twice the width
  whose gates see only their own block; the column positions are service.ml.layout's), and the
  envelope's impulse-response matrices built once per model by ``ModNN.response_matrices``;
- the merged GRUs run as ``NumpyGRU``, float64: a numba kernel (``_gru_steps``, compiled with
  ``nogil``, so the API's event loop and other requests run while a plan computes, and without
  fastmath) when numba imports, else a numpy loop (also the kernel's oracle in the tests).
  ``MODNN_NO_NUMBA=1`` (read at import) forces the numpy loop. The kernel is compiled, or loaded
  from numba's on-disk cache, once per process when the first champion is loaded (``kernel_ready``),
  so no decision pays the JIT. The cache goes where numba puts it: ``NUMBA_CACHE_DIR`` if set (the
  Docker image sets /tmp/numba: its venv is read-only to the service user), else the package's
  ``__pycache__`` if writable, else the user's cache directory; with none writable the kernel
  compiles in every process (a warning in the log), and if it cannot compile at all the numpy loop
  serves;
- the rest of the ModNN (heads, softplus, HVAC term, the envelope integration with the cached
  matrices) is float64 numpy as well: no torch op and no tensor conversion on the ModNN's path.

A decision's plan (``plan`` with the band and price given, as the decision gives them) is ONE compiled
call when the kernels compile: ``_plan_kernel`` (``_plan_steps``) builds the policy's inputs from the raw
history and forecast columns, runs the policy net, the three GRU stages (each merged GRU as its two
halves: the merge's zero blocks left out, the result _gru_steps' to the bit), the heads and the
envelope, after the checks of ``future_windows`` in Python (the same DataErrors) and a cached table of
the time features per local start of the history (the values build_features / future_windows compute,
to the bit). It is compared with the generic path at load (``fused_check``; not used if they disagree);
without numba, or for another policy net, ``plan`` is ``plan_generic`` (future_windows + plan_windows).
What each part costs: docs/benchmarks.md, "Inside the control law's plan".

The monotonicity argument of service.ml.models still holds for the fast ModNN: u enters only
through ``q = q_ext + q_int + u * W_h`` (W_h > 0), ``dT = sum(q * b)`` (b > 0) and products with the
response matrices, whose entries are >= 0; every one of these is non-decreasing in u in floating
point too (numpy's float64 sums and products, in an order fixed by the shapes), and the recurrences,
compiled or not, never see u, so raising any planned u never lowers any predicted temperature
(tests/ml/test_serving.py).

At construction the fast ModNN is compared with the reference float64 model on a few random
windows; if they disagree by more than ``SELF_CHECK_TOL_C`` (a model this module does not know how
to merge, say), the planner serves through the reference model instead and says so in the log.
"""

from __future__ import annotations

import copy
import logging
import math
import os
import threading
import time
from typing import Any

import numpy as np
import torch
from torch import nn

from service.ml import metrics as M
from service.ml.data import STEP, DataError, ReadingsFrame, Windows, time_features
from service.ml.layout import DEC_EXT_COLS, DEC_INT_COLS, ENC_EXT_COLS, ENC_INT_COLS, N_EXT, N_INT
from service.ml.models import ModNN
from service.ml.policy import PolicyNet, TrainedPolicy, plan_windows_with, torch_fraction

log = logging.getLogger(__name__)

# MODNN_NO_NUMBA=1 (read at import): NumpyGRU runs its numpy loop, never the numba kernel (the fallback
# when numba does not import is the same loop).
NO_NUMBA_ENV = "MODNN_NO_NUMBA"
try:
    if os.environ.get(NO_NUMBA_ENV, "").strip().lower() not in ("", "0", "false", "no"):
        raise ImportError(f"{NO_NUMBA_ENV} is set")
    import numba
except ImportError:
    numba = None  # type: ignore[assignment]
USE_NUMBA = numba is not None  # NumpyGRU's default; a test may set it False before building a planner

# Intra-op threads of the thread that runs a plan. torch.set_num_threads acts on the calling thread and
# on threads that have not run a torch op yet (OpenMP keeps a per-thread setting: a thread that ran an
# op before another thread set 1 keeps 2), so the planner sets it in each thread it runs in. One: a
# batch-1 plan is a chain of tiny ops that a second thread does not speed up, and on a loaded machine
# an op waiting for its second OpenMP thread stalls.
INTRA_OP_THREADS = 1
_thread_state = threading.local()

SELF_CHECK_TOL_C = 1e-3  # largest |fast - reference| predicted temperature accepted at load, degC
FUSED_CHECK_TOL_W = 1e-6  # largest |fused - generic| planned power accepted at load, W (they differ by ~1e-12)
_STEP_S = int(STEP.total_seconds())
_DAY_S = 86400
_TIME_TABLES_MAX = 512  # cached time-feature tables per planner (96 start slots on the 15-minute grid)
_SELF_CHECK_WINDOWS = 4

# Merged encoder input [hist_ext, hist_int, temp, u] and decoder input [fut_ext, fut_int]: each module's
# columns in them (service.ml.layout; _plan_steps writes the same positions).
_ENC_EXT_COLS, _ENC_INT_COLS = list(ENC_EXT_COLS), list(ENC_INT_COLS)
_DEC_EXT_COLS, _DEC_INT_COLS = list(DEC_EXT_COLS), list(DEC_INT_COLS)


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


# exp(x) in arithmetic LLVM vectorises (the gates' loops call it per element; libm's exp is a scalar call):
# x = n ln2 + r with |r| <= ln2 / 2 (Cody-Waite, ln2 in two parts), e^r by its Taylor series to r^12
# (truncation < 2e-16 relative), times 2^n built in the exponent bits. Within a few ulp of libm's exp;
# x is clamped to +-708 (below: ~3e-308 instead of a smaller number or 0; above: no overflow to inf, which
# the gates never need), and NaN stays NaN. Plain Python (the kernels' oracle runs) uses math.exp.
_EXP_SHIFT = 6755399441055744.0  # 1.5 * 2**52: x / ln2 + this rounds to an integer held in the low bits
_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10


def _exp(x):
    return math.exp(x)


if numba is not None:
    from llvmlite import ir as _llvm_ir
    from numba.core import types as _nb_types
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _f64_bits(typingctx, x):
        """The IEEE-754 bits of a float64 as an int64 (a bitcast)."""
        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], _llvm_ir.IntType(64))
        return _nb_types.int64(_nb_types.float64), codegen

    @_intrinsic
    def _bits_f64(typingctx, x):
        """The float64 of IEEE-754 bits held in an int64 (a bitcast)."""
        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], _llvm_ir.DoubleType())
        return _nb_types.float64(_nb_types.int64), codegen

    def _exp(x):  # noqa: F811  (the compiled kernels' exp; the plain one above for plain Python)
        x = 708.0 if x > 708.0 else x
        x = -708.0 if x < -708.0 else x
        t = x * 1.4426950408889634 + _EXP_SHIFT
        n = t - _EXP_SHIFT
        r = (x - n * _LN2_HI) - n * _LN2_LO
        p = 1.0 / 479001600.0
        p = p * r + 1.0 / 39916800.0
        p = p * r + 1.0 / 3628800.0
        p = p * r + 1.0 / 362880.0
        p = p * r + 1.0 / 40320.0
        p = p * r + 1.0 / 5040.0
        p = p * r + 1.0 / 720.0
        p = p * r + 1.0 / 120.0
        p = p * r + 1.0 / 24.0
        p = p * r + 1.0 / 6.0
        p = p * r + 0.5
        p = p * r + 1.0
        p = p * r + 1.0
        return p * _bits_f64((_f64_bits(t) + 1023) << 52)


def _add_product(x, w_t, out):
    """out += x @ w_t[:n] for a vector ``x`` (n,): four rows of ``w_t`` per pass over ``out``'s columns
    (vectorised by LLVM over them; no reassociation: fastmath off), then the n % 4 rows left one at a time."""
    n, m = x.shape[0], out.shape[0]
    k4 = n - n % 4
    for k in range(0, k4, 4):
        a0, a1, a2, a3 = x[k], x[k + 1], x[k + 2], x[k + 3]
        for j in range(m):
            out[j] += (a0 * w_t[k, j] + a1 * w_t[k + 1, j]) + (a2 * w_t[k + 2, j] + a3 * w_t[k + 3, j])
    for k in range(k4, n):
        a0 = x[k]
        for j in range(m):
            out[j] += a0 * w_t[k, j]


def _gru_step(gi, w_hh_t, h, gh):
    """One GRU step in place, the recurrence of both kernels (``_gru_steps``, ``_halves_gru_run``).

    ``gi`` (3h,) the step's input-gate pre-activations ``x @ w_ih_t + b_ih``, ``w_hh_t`` (h + 1, 3h) the
    recurrent weights with the recurrent bias as the last row (NumpyGRU's arrays: r and z halved), ``h``
    (h,) the hidden state, updated in place; ``gh`` (3h,) scratch. gh = [h, 1] @ w_hh_t (the bias row,
    then ``_add_product``: four rows of ``w_hh_t`` per pass over the 3h gates), then
    ``sigmoid(2 a) = 1 / (1 + exp(-2 a))`` for [r, z], ``tanh(y) = sign(y) (1 - e) / (1 + e)`` with
    ``e = exp(-2 |y|)`` for n, and ``h' = n + z * (h - n)``. Compiled (``_jit``) as a function the
    kernels call once a step: as fast as the recurrence written out in each.
    """
    hh = h.shape[0]
    h2, h3 = 2 * hh, 3 * hh
    for j in range(h3):  # gh = [h, 1] @ w_hh_t: the recurrent bias is the last row, then h's rows
        gh[j] = w_hh_t[hh, j]
    _add_product(h, w_hh_t, gh)
    for j in range(h2):  # [r, z]
        gh[j] = 1.0 / (1.0 + _exp(-2.0 * (gi[j] + gh[j])))
    for j in range(hh):
        y = gh[j] * gh[h2 + j] + gi[h2 + j]  # W_in x + b_in + r * (W_hn h + b_hn)
        e = _exp(-2.0 * abs(y))
        n = math.copysign((1.0 - e) / (1.0 + e), y)
        h[j] = (h[j] - n) * gh[hh + j] + n  # n + z * (h - n)


def _gru_steps(x, h0, w_ih_t, b_ih, w_hh_t):
    """NumpyGRU's recurrence as one loop nest, compiled by numba (``_gru_kernel``); plain Python otherwise.

    ``x`` (B, T, in), ``h0`` (B, h) and NumpyGRU's prepared arrays, all float64 and C-ordered; returns
    (outputs (B, T, h), last hidden (B, h)). The input projection of all steps first, then one
    ``_gru_step`` per step: the same equations as the numpy loop, with the r and z pre-activations already
    halved (a): ``sigmoid(2 a) = 1 / (1 + exp(-2 a))``, and ``tanh(y) = sign(y) (1 - e) / (1 + e)`` with
    ``e = exp(-2 |y|)`` (never overflows): one libm exp per gate instead of a dearer libm tanh
    (numba calls the scalar one, numpy a SIMD one). Differs from the numpy loop by summation order and
    libm rounding only: ~1e-15 (tests/decisions/test_serving.py: 1e-12).
    """
    bsz, steps, n_in = x.shape
    hh = h0.shape[1]
    h3 = 3 * hh
    out = np.empty((bsz, steps, hh))
    h_last = np.empty((bsz, hh))
    h = np.empty(hh)
    gi = np.empty((steps, h3))
    gh = np.empty(h3)
    for b in range(bsz):
        for t in range(steps):  # input projection of all steps: gi[t] = x[b, t] @ w_ih_t + b_ih
            for j in range(h3):
                gi[t, j] = 0.0
            for k in range(n_in):
                xk = x[b, t, k]
                for j in range(h3):
                    gi[t, j] += xk * w_ih_t[k, j]
            for j in range(h3):
                gi[t, j] += b_ih[j]
        for j in range(hh):
            h[j] = h0[b, j]
        for t in range(steps):
            _gru_step(gi[t], w_hh_t, h, gh)
            for j in range(hh):
                out[b, t, j] = h[j]
        for j in range(hh):
            h_last[b, j] = h[j]
    return out, h_last


def _jit(fn, error_model: str = "python", inline: str = "never"):
    """``fn`` compiled without the GIL, cached on disk (numba's cache: NUMBA_CACHE_DIR, else the package's
    __pycache__ if writable, else the user's cache directory); without a writable one, compiled per process.

    ``error_model="numpy"``: a float division by zero gives inf or NaN instead of raising, which leaves
    LLVM free to vectorise a loop that divides (the gates' sigmoid and tanh: their divisors are >= 1).
    ``inline="always"``: compiled into each caller (the exp, inside the loops LLVM vectorises)."""
    options = {"nogil": True, "fastmath": False, "error_model": error_model, "inline": inline}
    try:
        return numba.njit(cache=True, **options)(fn)
    except RuntimeError as err:  # "cannot cache function ...: no locator available" (no writable directory)
        log.warning("numba cannot cache %s (%s); it compiles at each process start", fn.__name__, err)
        return numba.njit(cache=False, **options)(fn)


# Without numba (or with MODNN_NO_NUMBA=1) _gru_step and the kernels stay plain Python and are not served:
# NumpyGRU runs numpy_call and plan is plan_generic.
if numba is not None:  # a compiled kernel's callees must be compiled functions when it compiles
    _exp = _jit(_exp, inline="always")
    _add_product = _jit(_add_product)
    _gru_step = _jit(_gru_step, error_model="numpy")
_gru_kernel = _jit(_gru_steps) if numba is not None else None
_kernel_lock = threading.Lock()
_kernel_state: dict[str, Any] = {}  # "ok" (bool), "seconds" (first call: compile or cache load), "error"


def kernel_ready() -> bool:
    """Compile (or load from numba's cache) the GRU kernel once per process; False if it cannot run.

    Called when a NumpyGRU is built (a champion load), so no decision pays the JIT. One signature
    (float64, C-ordered arrays: NumpyGRU.__call__ passes nothing else), so one compilation.
    """
    if _gru_kernel is None:
        return False
    with _kernel_lock:
        if "ok" not in _kernel_state:
            t0 = time.perf_counter()
            try:
                x, h0 = np.zeros((1, 2, 1)), np.zeros((1, 1))
                _gru_kernel(x, h0, np.zeros((1, 3)), np.zeros(3), np.zeros((2, 3)))
                _kernel_state["ok"] = True
            except Exception as err:  # a compiler or cache failure: the numpy loop serves instead
                _kernel_state.update(ok=False, error=f"{type(err).__name__}: {err}")
                log.warning("numba GRU kernel unavailable (%s); NumpyGRU runs its numpy loop", _kernel_state["error"])
            _kernel_state["seconds"] = time.perf_counter() - t0
            if _kernel_state["ok"]:
                log.info("numba GRU kernel ready in %.0f ms", 1e3 * _kernel_state["seconds"])
        return bool(_kernel_state["ok"])


def warm_up() -> float:
    """Compile (or load from numba's cache) every kernel a champion's planner runs, the fused plan
    kernel included, on a throwaway planner of an untrained default ModNN; return the seconds taken.

    For the process's start-up: the first champion load then builds only its own planner. The fused
    kernel's compilation alone takes seconds on a fresh install (no cache yet), longer than a day of
    a fast simulated house's decisions."""
    from service.ml.data import Scalers
    from service.ml.models import ModelConfig
    from service.ml.policy import PolicyConfig, _build_net
    from service.ml.train import TrainConfig, TrainedModel

    t0 = time.perf_counter()
    if not kernel_ready():
        return time.perf_counter() - t0
    cfg = TrainConfig(model=ModelConfig())
    with torch.random.fork_rng():
        torch.manual_seed(0)
        tm = TrainedModel(model=ModNN(cfg.model).eval(), kind="modnn", config=cfg, scalers=Scalers(), metrics={},
                          history=[], data_window={})
        pcfg = PolicyConfig()
        policy = TrainedPolicy(net=_build_net(tm, pcfg).eval(), model=tm, config=pcfg, history=[], evaluation={})
    planner = ServingPlanner(policy)
    seconds = time.perf_counter() - t0
    log.info("serving kernels ready in %.0f ms (fused plan kernel: %s)", 1e3 * seconds,
             "yes" if planner.fused else "no")
    return seconds


def _c64(a: np.ndarray) -> np.ndarray:
    """``a`` as a writable C-ordered float64 array (the kernel's one compiled signature), copied only if needed."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    return a if a.flags.writeable else a.copy()


class NumpyGRU:
    """A batch-first ``nn.GRU`` (one layer) or ``nn.GRUCell``, evaluated in float64 without torch.

    The same equations as torch's (gate order r, z, n; ``n = tanh(W_in x + b_in + r * (W_hn h + b_hn))``,
    ``h' = n + z * (h - n)``), arranged for a batch-1 recurrence: the recurrent bias rides in the hidden
    state (a constant 1 appended to it) and sigmoid(x) = (1 + tanh(x / 2)) / 2 with the halving folded
    into the r and z weights. ``__call__`` runs the numba kernel ``_gru_steps`` (``compiled``: the module
    default ``USE_NUMBA`` unless given, and only if the kernel compiles) or ``numpy_call``, the numpy loop:
    the input projection of all steps in one product, then one (B, 2h+1) x (2h+1, 6h) product and
    seven ufuncs per step. Both equal torch's GRU and GRUCell within 1e-12.
    """

    def __init__(self, gru: nn.GRU | nn.GRUCell, *, compiled: bool | None = None) -> None:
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
        # The numba kernel (_gru_steps) when it compiles, else the numpy loop (numpy_call, also its oracle).
        self.compiled = (USE_NUMBA if compiled is None else compiled) and kernel_ready()

    def __call__(self, x: np.ndarray, h0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(outputs (B, T, h), last hidden (B, h)) for inputs ``x`` (B, T, in) from ``h0`` (B, h) or zeros."""
        if not self.compiled:
            return self.numpy_call(x, h0)
        x = _c64(x)
        h0 = np.zeros((x.shape[0], self.h)) if h0 is None else _c64(h0)
        return _gru_kernel(x, h0, self.w_ih_t, self.b_ih, self.w_hh_t)

    def numpy_call(self, x: np.ndarray, h0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``__call__`` as a numpy loop (the fallback without numba, and the kernel's oracle in the tests)."""
        b, steps, _ = x.shape
        hh, h2 = self.h, 2 * self.h
        if b == 1:  # a decision: 1-D rows are cheaper per step than (1, n) ones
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


class _Linear:
    """``nn.Linear`` in float64 numpy: ``x @ weight_t + bias``."""

    def __init__(self, lin: nn.Linear) -> None:
        self.weight_t = np.ascontiguousarray(lin.weight.detach().double().numpy().T)  # (in, out)
        self.bias = lin.bias.detach().double().numpy().copy()  # (out,)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return x @ self.weight_t + self.bias


def _softplus(x: np.ndarray) -> np.ndarray:
    """torch's softplus (beta 1, threshold 20): x above 20, else log1p(exp(x)); NaN stays NaN."""
    return np.where(x > 20.0, x, np.log1p(np.exp(np.minimum(x, 20.0))))


class NumpyMLP:
    """PolicyNet's ``sigmoid(L3(tanh(L2(tanh(L1(x))))))`` in float64 numpy from its (float32) weights.

    The reference runs it in float32 torch; float64 here differs from it by float32 rounding only
    (~1e-7 of u_max, far inside the planner's tolerance; tests/ml/test_serving.py).
    """

    def __init__(self, linears: list[nn.Linear]) -> None:
        self.layers = [_Linear(m) for m in linears]

    @classmethod
    def of(cls, net: nn.Module) -> NumpyMLP | None:
        """The numpy copy of ``net`` if it is a PolicyNet of Linear/Tanh layers, else None."""
        if not isinstance(net, PolicyNet):
            return None
        mods = list(net.net)
        if len(mods) % 2 != 1 or not all(isinstance(m, nn.Linear) for m in mods[::2]) or not all(
            isinstance(m, nn.Tanh) for m in mods[1::2]
        ):
            return None
        return cls(mods[::2])

    def __call__(self, x: np.ndarray) -> np.ndarray:
        h = np.asarray(x, dtype=np.float64)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < last:
                np.tanh(h, out=h)
        # sigmoid(h) = (1 + tanh(h / 2)) / 2: one ufunc, no overflow for large |h|
        h *= 0.5
        np.tanh(h, out=h)
        h += 1.0
        h *= 0.5
        return h


class FastModNN:
    """Evaluation-only ModNN in float64 numpy: merged GRUs, cached envelope responses (same math as forward).

    ``predict`` takes the arrays of ModNN.forward (batch B, any B; float64) and returns (B, F) scaled
    temperatures; ``__call__`` is the same on tensors (returns a float64 tensor), as the reference is called.
    """

    dtype = torch.float64

    def __init__(self, model: ModNN, horizon: int, *, compiled: bool | None = None) -> None:
        model = copy.deepcopy(model).double().eval()  # derived quantities (exp, sigmoid, A^k) in float64
        cfg = model.cfg
        self.cfg, self.horizon = cfg, horizon
        self.h = cfg.hidden_size
        n_enc = N_EXT + N_INT + 2
        # The merged GRUs (NumpyGRU: the numba kernel, or the numpy loop with ``compiled=False`` / no numba).
        self.enc_np = NumpyGRU(merge_grus(model.enc_ext, model.enc_int, _ENC_EXT_COLS, _ENC_INT_COLS, n_enc),
                               compiled=compiled)
        self.cur_np = NumpyGRU(merge_grus(model.cur_ext, model.cur_int, _ENC_EXT_COLS, _ENC_INT_COLS, n_enc),
                               compiled=compiled)
        self.dec_np = NumpyGRU(merge_grus(model.dec_ext, model.dec_int, _DEC_EXT_COLS, _DEC_INT_COLS, N_EXT + N_INT),
                               compiled=compiled)
        self.compiled = self.enc_np.compiled and self.cur_np.compiled and self.dec_np.compiled
        self.head_ext, self.head_int = _Linear(model.head_ext), _Linear(model.head_int)
        self.mass0 = self.head_mass = None
        if cfg.envelope_nodes == 2:
            self.mass0, self.head_mass = _Linear(model.mass0), _Linear(model.head_mass)
        with torch.no_grad():
            self.hvac_w = model.hvac_w().numpy().copy()  # (L,) > 0
            self.balance_b = model.balance_b().numpy().copy()  # (L,) > 0
            r = model.response_matrices(horizon, torch.float64)  # built once per model
        # The envelope as right-hand matrices: T = x0 @ free_t + air_drive @ m_air_t + mass_drive @ m_mass_t.
        self.m_air_t = np.ascontiguousarray(r.m_air.numpy().T)  # (F, F) upper triangular, >= 0
        self.m_mass_t = None if r.m_mass is None else np.ascontiguousarray(r.m_mass.numpy().T)
        self.free_t = np.ascontiguousarray(r.free.numpy().T)  # (n, F)
        self.a_out, self.a_mo = float(r.a_out), float(r.a_mo)

    def __call__(self, hist_ext, hist_int, hist_temp, hist_u, fut_ext, fut_int, fut_u) -> torch.Tensor:
        args = (hist_ext, hist_int, hist_temp, hist_u, fut_ext, fut_int, fut_u)
        return torch.from_numpy(self.predict(*(np.asarray(a, dtype=np.float64) for a in args)))

    def predict(self, hist_ext, hist_int, hist_temp, hist_u, fut_ext, fut_int, fut_u) -> np.ndarray:
        """ModNN.forward's (B, F) scaled temperatures, float64 numpy in and out."""
        hx = np.concatenate([hist_ext, hist_int, hist_temp[..., None], hist_u[..., None]], axis=-1)  # (B, H, 9)
        # The recurrences: they do not see the planned u (fut_u enters below).
        _, hc = self.enc_np(hx[:, :-1])  # (B, 2h)
        _, hc = self.cur_np(hx[:, -1:], hc)  # (B, 2h) = [he, hn]
        o, _ = self.dec_np(np.concatenate([fut_ext, fut_int], axis=-1), hc)  # (B, F, 2h) = [oe, on]
        # A non-finite value (a poisoned model) reaches the output silently, as in torch; the caller judges it
        # (service.domain.decisions: the invalid_output fallback).
        with np.errstate(invalid="ignore", over="ignore"):
            return self._heads_and_envelope(o, hc, hist_temp[:, -1], fut_ext[..., 0], fut_u)

    def _heads_and_envelope(self, o, hc, temp0, tout, fut_u) -> np.ndarray:
        """ModNN.forward after the decoder: the heat fluxes, the HVAC term and the cached envelope responses."""
        h = self.h
        oe = o[..., :h]
        q_ext, q_int = self.head_ext(oe), self.head_int(o[..., h:])  # (B, F, L)
        if self.cfg.nonnegative_gains:
            q_ext, q_int = _softplus(q_ext), _softplus(q_int)
        q = q_ext + q_int + fut_u[..., None] * self.hvac_w  # (B, F, L)
        d_temp = (q * self.balance_b).sum(-1)  # (B, F), the only path from u
        air = (self.a_out * tout + d_temp) @ self.m_air_t  # (B, F)
        if self.m_mass_t is None:
            return temp0[:, None] * self.free_t[0] + air
        mass = self.mass0(hc[:, :h])[:, 0] + temp0  # (B,) from history only
        mass_drive = self.head_mass(oe)[..., 0]  # (B, F)
        if self.cfg.nonnegative_gains:
            mass_drive = _softplus(mass_drive)
        x0 = np.stack([temp0, mass], axis=1)  # (B, 2)
        return x0 @ self.free_t + air + (self.a_mo * tout + mass_drive) @ self.m_mass_t


# --------------------------------------------------------------------------- the batch-1 plan in one kernel


def _tanh_e(y):
    """tanh(y) = sign(y) (1 - e) / (1 + e), e = exp(-2 |y|): one exp, never overflows (as _gru_steps)."""
    e = _exp(-2.0 * abs(y))
    return math.copysign((1.0 - e) / (1.0 + e), y)


def _softplus_s(x):
    """_softplus of one value: x above 20, else log1p(exp(x)); NaN stays NaN."""
    return x if x > 20.0 else math.log1p(math.exp(x))


def _dense(x, w_t, b, out):
    """out = x @ w_t + b for a vector ``x`` (n,) and ``w_t`` (n, m): ``_add_product`` from 0, then the bias."""
    m = w_t.shape[1]
    for j in range(m):
        out[j] = 0.0
    _add_product(x, w_t, out)
    for j in range(m):
        out[j] += b[j]


def _split_halves(gru: NumpyGRU) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A merged NumpyGRU's arrays per half, for _halves_gru_run: (w_ih (2, in, 3hh), b_ih (2, 3hh),
    w_hh (2, hh + 1, 3hh)), each half's gates [r, z, n] contiguous and its recurrent bias the last row.

    The merged arrays' columns are [r, z, n] x [half a, half b]; a half's recurrent rows reach only its
    own columns (the rest are the merge's exact zeros, left out here)."""
    hm = gru.h
    hh = hm // 2
    w_ih, b_ih, w_hh = [], [], []
    for p in range(2):
        cols = np.concatenate([np.arange(g * hm + p * hh, g * hm + (p + 1) * hh) for g in range(3)])
        w_ih.append(gru.w_ih_t[:, cols])
        b_ih.append(gru.b_ih[cols])
        w_hh.append(np.vstack([gru.w_hh_t[p * hh : (p + 1) * hh][:, cols], gru.w_hh_t[hm, cols][None]]))
    return (np.ascontiguousarray(np.stack(w_ih)), np.ascontiguousarray(np.stack(b_ih)),
            np.ascontiguousarray(np.stack(w_hh)))


def _halves_gru_run(x, h, w_ih, b_ih, w_hh, out):
    """A merged NumpyGRU as its two halves (_split_halves) over the rows of ``x`` (T, in) from ``h`` (2, hh).

    ``h`` is updated in place; ``out[t]`` (T, 2, hh) gets the state after step t if ``out`` has rows.
    The arithmetic of _gru_steps for each half (the same ``_gru_step`` at width hh), without the merge's
    zero blocks in the recurrent product (adding 0 * h_k changes nothing): with hh a multiple of 4 (rows
    are taken four at a time in both) the result is _gru_steps' to the bit (tests/ml/test_serving.py).
    """
    steps, n_in = x.shape
    hh = h.shape[1]
    g3 = 3 * hh
    gi = np.empty(g3)
    gh = np.empty(g3)
    for t in range(steps):
        for p in range(2):
            wi, wh, hp = w_ih[p], w_hh[p], h[p]
            for j in range(g3):
                gi[j] = 0.0
            for k in range(n_in):
                xk = x[t, k]
                for j in range(g3):
                    gi[j] += xk * wi[k, j]
            for j in range(g3):
                gi[j] += b_ih[p, j]
            _gru_step(gi, wh, hp, gh)
            if out.shape[0] > 0:
                for j in range(hh):
                    out[t, p, j] = hp[j]


def _plan_steps(zone, hvac, tout_h, solar_h, occ_h, tout_f, solar_f, occ_f, upper, price, tt, consts,
                w1_t, b1, w2_t, b2, w3_t, b3,
                enc_ih, enc_b, enc_hh, cur_ih, cur_b, cur_hh, dec_ih, dec_b, dec_hh,
                head_ext_t, head_ext_b, head_int_t, head_int_b, mass0_t, mass0_b, head_mass_t, head_mass_b,
                hvac_w, balance_b, m_air_t, m_mass_t, free_t):
    """One decision's plan, ``ServingPlanner.plan_windows`` of batch 1 in one compiled call (``_plan_kernel``).

    Inputs: the last H history rows' raw columns (zone temperature, HVAC power, outdoor temperature,
    solar, occupancy), the F forecast steps (outdoor temperature, solar, occupancy), the comfort upper
    bound and price per step, ``tt`` (H + F, 2) sin/cos of the local hour of the history rows and the
    horizon steps, ``consts`` (ServingPlanner._consts: scalers, u_max, envelope rates, flags) and the
    planner's arrays (NumpyMLP's layers, the FastModNN's heads, gains and envelope responses: the
    same arrays, so a change in place is seen; the merged GRUs' weights split per half, _split_halves). Returns (u_w (F,) W, predicted temperature (F,) degC).
    With ``consts[10]`` nonzero the policy is not run and u = 0: the model's free response (the MPC's
    prediction with the HVAC off), ``upper`` and ``price`` unused.

    The same steps as the generic path: policy_inputs, NumpyMLP (sigmoid = (1 + tanh(x/2)) / 2),
    ``u = -u_max * fraction``, FastModNN.predict with the merged GRUs run as their halves (_halves_gru_run) and
    _heads_and_envelope; the products are loops instead of BLAS calls, so sums run in another order
    (differences ~1e-15 relative; tests/ml/test_serving.py). u enters the model only through
    ``q = q_ext + q_int + u W_h``, ``dT = sum(q b)`` and products with the response matrices (entries
    >= 0, summed over j <= i: above the diagonal m_air_t and m_mass_t are exact zeros by construction,
    ModNN.response_matrices), so the plan's temperatures stay non-decreasing in u in floating point.
    """
    n_h, n_f = zone.shape[0], tout_f.shape[0]
    t_c, t_s, sol_s, u_s = consts[0], consts[1], consts[2], consts[3]
    peak_price, u_max, a_out, a_mo = consts[4], consts[5], consts[6], consts[7]
    two_nodes, nonneg, free = consts[8] != 0.0, consts[9] != 0.0, consts[10] != 0.0
    # The policy's inputs (policy.policy_inputs): [hist_temp, hist_u, outdoor, solar, occupancy, upper, price, sin, cos].
    n_x = 2 * n_h + 5 * n_f + 2
    x = np.empty(n_x)
    for i in range(n_h):
        x[i] = (zone[i] - t_c) / t_s
        x[n_h + i] = hvac[i] / u_s
    o = 2 * n_h
    for i in range(n_f):
        x[o + i] = (tout_f[i] - t_c) / t_s
        x[o + n_f + i] = solar_f[i] / sol_s
        x[o + 2 * n_f + i] = occ_f[i]
        x[o + 3 * n_f + i] = (upper[i] - t_c) / t_s
        x[o + 4 * n_f + i] = price[i] / peak_price
    x[n_x - 2] = tt[n_h - 1, 0]
    x[n_x - 1] = tt[n_h - 1, 1]
    u_w = np.zeros(n_f)
    fut_u = np.zeros(n_f)
    if not free:
        # The policy network (NumpyMLP): tanh, tanh, sigmoid.
        a1 = np.empty(w1_t.shape[1])
        _dense(x, w1_t, b1, a1)
        for j in range(a1.shape[0]):
            a1[j] = _tanh_e(a1[j])
        a2 = np.empty(w2_t.shape[1])
        _dense(a1, w2_t, b2, a2)
        for j in range(a2.shape[0]):
            a2[j] = _tanh_e(a2[j])
        z = np.empty(w3_t.shape[1])
        _dense(a2, w3_t, b3, z)
        for i in range(n_f):
            u_w[i] = -u_max * ((_tanh_e(0.5 * z[i]) + 1.0) * 0.5)
            fut_u[i] = u_w[i] / u_s
    # The ModNN's merged inputs: encoder rows [ext (4), int (3), temp, u], decoder rows [ext (4), int (3)].
    hx = np.empty((n_h, N_EXT + N_INT + 2))
    for i in range(n_h):
        hx[i, 0] = (tout_h[i] - t_c) / t_s
        hx[i, 1] = solar_h[i] / sol_s
        hx[i, 2] = tt[i, 0]
        hx[i, 3] = tt[i, 1]
        hx[i, 4] = occ_h[i]
        hx[i, 5] = tt[i, 0]
        hx[i, 6] = tt[i, 1]
        hx[i, 7] = x[i]
        hx[i, 8] = x[n_h + i]
    dx = np.empty((n_f, N_EXT + N_INT))
    for i in range(n_f):
        dx[i, 0] = x[o + i]
        dx[i, 1] = x[o + n_f + i]
        dx[i, 2] = tt[n_h + i, 0]
        dx[i, 3] = tt[n_h + i, 1]
        dx[i, 4] = occ_f[i]
        dx[i, 5] = tt[n_h + i, 0]
        dx[i, 6] = tt[n_h + i, 1]
    hh = enc_hh.shape[1] - 1
    h = np.zeros((2, hh))  # [external half, internal half]
    _halves_gru_run(hx[: n_h - 1], h, enc_ih, enc_b, enc_hh, np.empty((0, 2, hh)))
    _halves_gru_run(hx[n_h - 1 :], h, cur_ih, cur_b, cur_hh, np.empty((0, 2, hh)))
    temp0 = x[n_h - 1]
    mass = 0.0
    if two_nodes:  # mass0(he) + temp0, he the external half after the current cell
        acc = 0.0
        for k in range(hh):
            acc += h[0, k] * mass0_t[k, 0]
        mass = (acc + mass0_b[0]) + temp0
    oh = np.empty((n_f, 2, hh))
    _halves_gru_run(dx, h, dec_ih, dec_b, dec_hh, oh)
    # Heads, HVAC term and heat balance (_heads_and_envelope).
    lat = head_ext_t.shape[1]
    drive = np.empty(n_f)  # a_out * Tout + dT
    mdrive = np.empty(n_f)  # a_mo * Tout + q_mass
    for i in range(n_f):
        d_temp = 0.0
        for m in range(lat):
            qe = 0.0
            qi = 0.0
            for k in range(hh):
                qe += oh[i, 0, k] * head_ext_t[k, m]
                qi += oh[i, 1, k] * head_int_t[k, m]
            qe += head_ext_b[m]
            qi += head_int_b[m]
            if nonneg:
                qe = _softplus_s(qe)
                qi = _softplus_s(qi)
            d_temp += (qe + qi + fut_u[i] * hvac_w[m]) * balance_b[m]
        drive[i] = a_out * dx[i, 0] + d_temp
        if two_nodes:
            qm = 0.0
            for k in range(hh):
                qm += oh[i, 0, k] * head_mass_t[k, 0]
            qm += head_mass_b[0]
            if nonneg:
                qm = _softplus_s(qm)
            mdrive[i] = a_mo * dx[i, 0] + qm
    temp = np.empty(n_f)
    for i in range(n_f):
        temp[i] = temp0 * free_t[0, i] + mass * free_t[1, i] if two_nodes else temp0 * free_t[0, i]
    air = np.zeros(n_f)
    for j in range(n_f):  # drive @ m_air_t, over the nonzero (upper) triangle
        dj = drive[j]
        for i in range(j, n_f):
            air[i] += dj * m_air_t[j, i]
    for i in range(n_f):
        temp[i] += air[i]
    if two_nodes:
        md = np.zeros(n_f)
        for j in range(n_f):
            dj = mdrive[j]
            for i in range(j, n_f):
                md[i] += dj * m_mass_t[j, i]
        for i in range(n_f):
            temp[i] += md[i]
    temp_c = np.empty(n_f)
    for i in range(n_f):
        temp_c[i] = temp[i] * t_s + t_c
    return u_w, temp_c


if numba is not None:  # the kernel's helpers must be compiled functions when it compiles (calls, not globals)
    _tanh_e = _jit(_tanh_e, error_model="numpy")
    _softplus_s, _dense, _halves_gru_run = (_jit(f) for f in (_softplus_s, _dense, _halves_gru_run))
_plan_kernel = _jit(_plan_steps) if numba is not None else None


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

    def __init__(self, policy: TrainedPolicy, *, self_check: bool = True, compiled: bool | None = None) -> None:
        self.policy = policy
        tm = policy.model
        self.scalers, self.config = tm.scalers, policy.config
        mc = tm.model_config
        self.history_steps, self.horizon_steps = mc.history_steps, mc.horizon_steps
        self.u_max_w = float(policy.u_max_w)
        net = copy.deepcopy(policy.net)
        self.net_dtype = next(net.parameters()).dtype  # the reference runs the net in its own dtype (float32)
        self.net = _frozen(net, self.net_dtype)
        # The network as float64 numpy from its weights (NumpyMLP) when it is the plain MLP PolicyNet is:
        # three products and three ufuncs instead of torch module calls, whose dispatch dominates at batch 1.
        self.fraction = NumpyMLP.of(self.net) or torch_fraction(self.net)
        self.model: FastModNN | _Reference
        self.fast = isinstance(tm.model, ModNN)
        if self.fast:
            self.model = FastModNN(tm.model, self.horizon_steps, compiled=compiled)  # compiles the kernel once
            if self_check:
                err = self.self_check()
                if not err <= SELF_CHECK_TOL_C:  # also catches NaN
                    log.warning("fast ModNN disagrees with the reference by %.3g degC; serving the reference", err)
                    self.model, self.fast = _Reference(tm.eval_model64()), False
        else:
            self.model = _Reference(tm.eval_model64())
        self._time_tables: dict[int, np.ndarray] = {}
        self._fused: tuple[np.ndarray, ...] | None = None
        if self.compiled and _plan_kernel is not None:
            self._fused = self._fused_arrays()
            if self._fused is not None:
                err = self.fused_check()
                if not err <= FUSED_CHECK_TOL_W:  # also catches NaN (or a kernel that failed: inf)
                    log.warning("fused plan kernel disagrees with the generic plan by %.3g W; not used", err)
                    self._fused = None

    @property
    def fused(self) -> bool:
        """True if ``plan`` runs as the one compiled call ``_plan_kernel`` (else the generic path)."""
        return self._fused is not None

    def _fused_arrays(self) -> tuple[np.ndarray, ...] | None:
        """The arrays _plan_steps takes after the inputs: the planner's own (not copies), or None if it
        cannot take this planner (a policy net that is not PolicyNet's three layers)."""
        mlp, m = self.fraction, self.model
        if not isinstance(mlp, NumpyMLP) or len(mlp.layers) != 3 or not isinstance(m, FastModNN):
            return None
        sc, cfg, two = self.scalers, self.config, m.m_mass_t is not None
        self._consts = np.array([sc.temp_center_c, sc.temp_scale_c, sc.solar_scale_w_m2, sc.u_scale_w,
                                 cfg.peak_price, self.u_max_w, m.a_out, m.a_mo, float(two),
                                 float(m.cfg.nonnegative_gains), 0.0], dtype=np.float64)
        self._consts_free = self._consts.copy()
        self._consts_free[10] = 1.0  # the free response: no policy, u = 0 (_plan_steps)
        none2, none1 = np.zeros((1, 1)), np.zeros(1)
        mass0 = (m.mass0.weight_t, m.mass0.bias) if two else (none2, none1)
        head_mass = (m.head_mass.weight_t, m.head_mass.bias) if two else (none2, none1)
        arrays = (
            *(a for layer in mlp.layers for a in (layer.weight_t, layer.bias)),
            *(a for g in (m.enc_np, m.cur_np, m.dec_np) for a in _split_halves(g)),
            m.head_ext.weight_t, m.head_ext.bias, m.head_int.weight_t, m.head_int.bias,
            *mass0, *head_mass,
            m.hvac_w, m.balance_b, m.m_air_t, m.m_mass_t if two else none2, m.free_t,
        )
        if not all(a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable for a in arrays):
            return None  # another compiled signature: never compiled during a decision
        return arrays

    def fused_check(self) -> float:
        """Largest |fused - generic| planned power (W) on a random decision; inf if the kernel fails.

        The first call compiles the kernel (or loads it from numba's cache): at load, not in a decision.
        """
        assert self._fused is not None
        h, f = self.history_steps, self.horizon_steps
        rng = np.random.default_rng(0)
        t_end = np.datetime64("2024-06-01T12:00:00", "s")
        hist = ReadingsFrame(
            timestamps_utc=t_end - np.arange(h)[::-1] * np.timedelta64(_STEP_S, "s"),
            utc_offset_min=np.full(h, -360, dtype=np.int64), zone_temp_c=rng.uniform(20, 30, h),
            outdoor_temp_c=rng.uniform(15, 35, h), solar_w_m2=rng.uniform(0, 800, h),
            occupancy=rng.uniform(0, 1, h), hvac_power_w=-rng.uniform(0, 2000, h),
            supply_airflow_m3s=rng.uniform(0, 0.16, h))
        kw = dict(outdoor_temp_c=rng.uniform(15, 35, f), solar_w_m2=rng.uniform(0, 800, f),
                  occupancy=rng.uniform(0, 1, f), upper_c=rng.choice([24.0, 32.0], f),
                  price=rng.choice([1.0, self.config.peak_price], f))
        try:
            t0 = time.perf_counter()
            u, t = self.plan(hist, **kw)
            log.info("fused plan kernel ready in %.0f ms", 1e3 * (time.perf_counter() - t0))
        except Exception as err:  # a compiler or cache failure: the generic path serves
            log.warning("fused plan kernel unavailable (%s: %s)", type(err).__name__, err)
            return math.inf
        u_ref, t_ref = self.plan_generic(hist, **kw)
        err_t = float(np.max(np.abs(t - t_ref)))
        weather = {k: kw[k] for k in ("outdoor_temp_c", "solar_w_m2", "occupancy")}
        err_free = float(np.max(np.abs(self.free_response(hist, **weather)
                                       - self.free_response_generic(hist, **weather))))
        err_t = max(err_t, err_free)
        return max(float(np.max(np.abs(u - u_ref))), err_t * 1e3 if err_t > SELF_CHECK_TOL_C else 0.0)

    @property
    def compiled(self) -> bool:
        """True if the plan's GRUs run as the numba kernel (False: the numpy loop, or the reference model)."""
        return isinstance(self.model, FastModNN) and self.model.compiled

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
        if isinstance(self.model, FastModNN):
            out = self.model.predict(*(np.asarray(getattr(w, k), dtype=np.float64) for k in M._INPUTS))
        else:
            with torch.inference_mode():
                out = self.model(**M._tensors(w, self.model.dtype)).double().numpy()
        return self.scalers.t_inv(out)

    def plan_windows(self, w: Windows, upper_c=None, price=None) -> tuple[np.ndarray, np.ndarray]:
        """(plans (B, F) W, predicted temperatures (B, F) degC), as TrainedPolicy.plan_windows."""
        _use_serving_threads()
        return plan_windows_with(w, self.config, self.scalers, self.u_max_w, fraction=self.fraction,
                                 predict=self.predict_windows, upper_c=upper_c, price=price)

    def plan(self, history: ReadingsFrame, *, outdoor_temp_c, solar_w_m2, occupancy, upper_c=None,
             price=None) -> tuple[np.ndarray, np.ndarray]:
        """Return (u_plan_w (F,), predicted_T_c (F,)) after the last row of ``history`` (TrainedPolicy.plan).

        With the fused kernel (``fused``) and both ``upper_c`` and ``price`` given (the decision gives
        both), one compiled call after the checks of ``future_windows`` (the same DataErrors, in the
        same order); else ``plan_generic``.
        """
        if self._fused is None or upper_c is None or price is None:
            return self.plan_generic(history, outdoor_temp_c=outdoor_temp_c, solar_w_m2=solar_w_m2,
                                     occupancy=occupancy, upper_c=upper_c, price=price)
        cols = self._columns(history, outdoor_temp_c, solar_w_m2, occupancy)
        _use_serving_threads()
        return _plan_kernel(*cols, self._per_step(upper_c), self._per_step(price), self._times(history),
                            self._consts, *self._fused)

    def free_response(self, history: ReadingsFrame, *, outdoor_temp_c, solar_w_m2, occupancy) -> np.ndarray:
        """(F,) predicted zone temperature (degC) with the HVAC off after the last row of ``history``.

        With the fused kernel, one compiled call that skips the policy (u = 0); else
        ``free_response_generic``."""
        if self._fused is None:
            return self.free_response_generic(history, outdoor_temp_c=outdoor_temp_c, solar_w_m2=solar_w_m2,
                                              occupancy=occupancy)
        cols = self._columns(history, outdoor_temp_c, solar_w_m2, occupancy)
        _use_serving_threads()
        unused = cols[-1]  # upper and price: not read with the free flag
        return _plan_kernel(*cols, unused, unused, self._times(history), self._consts_free, *self._fused)[1]

    def free_response_generic(self, history: ReadingsFrame, *, outdoor_temp_c, solar_w_m2, occupancy) -> np.ndarray:
        """``free_response`` through TrainedModel.future_windows (its HVAC input zero) and ``predict_windows``."""
        w = self.policy.model.future_windows(history, outdoor_temp_c=outdoor_temp_c, solar_w_m2=solar_w_m2,
                                             occupancy=occupancy)
        return self.predict_windows(w)[0]

    def plan_generic(self, history: ReadingsFrame, *, outdoor_temp_c, solar_w_m2, occupancy, upper_c=None,
                     price=None) -> tuple[np.ndarray, np.ndarray]:
        """``plan`` through TrainedModel.future_windows and ``plan_windows`` (any batch-1 request)."""
        w = self.policy.model.future_windows(history, outdoor_temp_c=outdoor_temp_c, solar_w_m2=solar_w_m2,
                                             occupancy=occupancy)
        u, t = self.plan_windows(w, upper_c, price)
        return u[0], t[0]

    def _columns(self, history: ReadingsFrame, outdoor_temp_c, solar_w_m2, occupancy) -> tuple[np.ndarray, ...]:
        """The kernel's first eight inputs: the last H rows' columns and the F forecasts, checked as
        TrainedModel.future_windows checks them (same DataError messages and order)."""
        h, f = self.history_steps, self.horizon_steps
        n = len(history)
        if n < h:
            raise DataError(f"need {h} history rows, got {n}")
        secs = _epoch_seconds(history.timestamps_utc[n - h :])
        if ((secs[1:] - secs[:-1]) != _STEP_S).any():
            raise DataError("the last history rows are not contiguous 15-minute readings")
        fc = []
        for k, v in (("outdoor_temp_c", outdoor_temp_c), ("solar_w_m2", solar_w_m2), ("occupancy", occupancy)):
            a = np.asarray(v, dtype=np.float64)
            if a.shape != (f,) or not np.isfinite(a).all():
                raise DataError(f"forecast {k} must be {f} finite values", column=k)
            fc.append(_c64(a))
        rows = slice(n - h, n)
        return (_c64(history.zone_temp_c[rows]), _c64(history.hvac_power_w[rows]),
                _c64(history.outdoor_temp_c[rows]), _c64(history.solar_w_m2[rows]), _c64(history.occupancy[rows]),
                *fc)

    def _per_step(self, v) -> np.ndarray:
        """An upper bound or price override as (F,) float64 (broadcast as plan_windows_with broadcasts it)."""
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (self.horizon_steps,):
            a = np.broadcast_to(a, (1, self.horizon_steps))[0]
        return _c64(a)

    def _times(self, history: ReadingsFrame) -> np.ndarray:
        """(H + F, 2) sin/cos of the local hour of the last H rows and of the F steps after them.

        The values of build_features (history, each row's own UTC offset) and future_windows (horizon,
        the last row's offset). With one offset over the history (all but the DST days) they depend on
        the local time of day of the first row only: a table per start, computed the same way once.
        """
        h, f = self.history_steps, self.horizon_steps
        n = len(history)
        secs = _epoch_seconds(history.timestamps_utc[n - h :])
        offs = history.utc_offset_min[n - h :]
        off = int(offs[-1])
        if int(offs[0]) == off and (offs == off).all():
            start = (int(secs[0]) + off * 60) % _DAY_S
            table = self._time_tables.get(start)
            if table is None:
                local = start + np.arange(h + f, dtype=np.int64) * _STEP_S  # = the rows' and steps' local clock
                table = _time_table((local % _DAY_S) / 3600.0)
                if len(self._time_tables) >= _TIME_TABLES_MAX:
                    self._time_tables.clear()
                self._time_tables[start] = table
            return table
        hist_local = secs + offs.astype(np.int64) * 60  # ReadingsFrame.local_hour
        fut_local = secs[-1] + off * 60 + np.arange(1, f + 1, dtype=np.int64) * _STEP_S  # future_windows
        return _time_table(np.concatenate([(hist_local % _DAY_S) / 3600.0, (fut_local % _DAY_S) / 3600.0]))


def _epoch_seconds(ts: np.ndarray) -> np.ndarray:
    """int64 epoch seconds of datetime64 timestamps (ReadingsFrame.segments' conversion, without a copy if [s])."""
    if ts.dtype == np.dtype("datetime64[s]"):
        return ts.view(np.int64)
    return ts.astype("datetime64[s]").astype(np.int64)


def _time_table(local_hour: np.ndarray) -> np.ndarray:
    """(n, 2) [sin, cos] of ``local_hour`` (data.time_features), C-ordered float64."""
    s, c = time_features(local_hour)
    return np.ascontiguousarray(np.stack([s, c], axis=1))
