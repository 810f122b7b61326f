"""The decision's fast path (service.ml.serving) against the reference TrainedPolicy.plan (float64).

Tolerances: plans within 1 W and predicted temperatures within 1e-3 degC of the reference (measured:
0 W and ~1e-14 degC on the RC fake's windows, the fast model being float64 throughout; ~1e-6 degC
when its heads were float32 torch). Monotonicity of the fast ModNN is checked exactly (no
tolerance): raising any planned u never lowers any predicted temperature. Each check is also run on
something that must fail it (a wrongly merged model, an unconstrained LSTM), so the checks can fail.
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import service.ml.serving as serving
from service.ml.data import build_features, make_windows, window_starts
from service.ml.models import ModelConfig, ModNN, Seq2SeqLSTM
from service.ml.policy import PolicyConfig, TrainedPolicy, _build_net, comfort_and_price
from service.ml.serving import SELF_CHECK_TOL_C, FastModNN, ServingPlanner, _random_windows

PLAN_TOL_W = 1.0
TEMP_TOL_C = 1e-3


@pytest.fixture(scope="module")
def policy(trained_modnn):
    """The trained RC-fake ModNN with an untrained control-law network (random plans, same code path)."""
    torch.manual_seed(1)
    cfg = PolicyConfig()
    net = _build_net(trained_modnn, cfg)
    with torch.no_grad():
        net.net[-1].bias.normal_(0.0, 2.0)  # plans spread over the whole (-u_max, 0) range
    net.eval()
    return TrainedPolicy(net=net, model=trained_modnn, config=cfg, history=[], evaluation={})


@pytest.fixture(scope="module")
def planner(policy):
    return ServingPlanner(policy)


@pytest.fixture(scope="module")
def windows(policy, rc_frame):
    tm = policy.model
    rows = window_starts(rc_frame, 48, 96, stride=53)
    return make_windows(build_features(rc_frame, tm.scalers), rows, 48, 96)


def test_fast_plan_equals_reference_on_real_windows(policy, planner, rc_frame):
    assert planner.fast, "the ModNN champion must take the fast path"
    for t0 in (100, 333, 500, 777):
        fut = slice(t0 + 1, t0 + 97)
        kw = dict(outdoor_temp_c=rc_frame.outdoor_temp_c[fut], solar_w_m2=rc_frame.solar_w_m2[fut],
                  occupancy=rc_frame.occupancy[fut],
                  upper_c=np.where(rc_frame.occupancy[fut] > 0, 24.0, 32.0),
                  price=np.where(np.arange(96) % 24 < 6, 3.0, 1.0))
        u_ref, t_ref = policy.plan(rc_frame.slice(0, t0 + 1), **kw)
        u, t = planner.plan(rc_frame.slice(0, t0 + 1), **kw)
        assert u.shape == t.shape == (96,)
        assert np.abs(u - u_ref).max() <= PLAN_TOL_W
        assert np.abs(t - t_ref).max() <= TEMP_TOL_C
        assert np.ptp(u_ref) > 100.0 and np.ptp(t_ref) > 0.05  # the comparison is on non-trivial plans


def test_fast_batch_equals_reference_windows(policy, planner, windows):
    up, pr = comfort_and_price(windows, policy.config)
    u_ref, t_ref = policy.plan_windows(windows, up, pr)
    u, t = planner.plan_windows(windows, up, pr)
    assert len(windows) >= 10
    assert np.abs(u - u_ref).max() <= PLAN_TOL_W
    assert np.abs(t - t_ref).max() <= TEMP_TOL_C
    # The same comparison of the fast model alone, with measured u (not the policy's).
    assert np.abs(planner.predict_windows(windows) - policy.model.predict_windows(windows)).max() <= TEMP_TOL_C


def _random_model(seed: int, scale: float, nodes: int) -> ModNN:
    gen = torch.Generator().manual_seed(seed)
    model = ModNN(ModelConfig(envelope_nodes=nodes))
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * scale)
    return model.eval()


def _inputs(seed: int, b: int, dtype) -> dict[str, torch.Tensor]:
    x = _random_windows(np.random.default_rng(seed), b, 48, 96)
    return {k: torch.as_tensor(v, dtype=dtype) for k, v in x.items()}


@pytest.mark.parametrize("compiled", [True, False], ids=["numba", "numpy"])
@pytest.mark.parametrize("seed, scale, nodes", [(0, 0.3, 2), (1, 1.0, 2), (2, 1.0, 1), (3, 1.0, 0)])
def test_fast_model_equals_forward_for_random_weights(seed, scale, nodes, compiled):
    # The merge itself is exact and the fast model is float64 throughout: it is the forward up to
    # summation order and libm rounding (relative: random weights predict up to ~1000 degC).
    if compiled:
        _require_numba()
    model = _random_model(seed, scale, nodes)
    ref = copy.deepcopy(model).double()
    fast = FastModNN(model, 96, compiled=compiled)
    assert fast.compiled is compiled
    with torch.inference_mode():
        want = ref(**_inputs(seed, 3, torch.float64)).numpy()
        got = fast(**_inputs(seed, 3, torch.float64)).numpy()
        got_from_float32 = fast(**_inputs(seed, 3, torch.float32)).numpy()  # inputs rounded to float32
    assert got.dtype == np.float64
    assert np.abs(got - want).max() <= 1e-9 * max(1.0, np.abs(want).max())
    assert np.abs(got_from_float32 - want).max() <= 1e-3 * max(1.0, np.abs(want).max())


def _require_numba() -> None:
    """Skip when numba is switched off (MODNN_NO_NUMBA); fail when it is missing: it is a dependency."""
    if os.environ.get(serving.NO_NUMBA_ENV, "").strip().lower() not in ("", "0", "false", "no"):
        pytest.skip(f"{serving.NO_NUMBA_ENV} is set")
    assert serving.USE_NUMBA and serving.kernel_ready(), "numba (a declared dependency) must import and compile"


def test_the_planner_uses_the_compiled_kernel(planner):
    _require_numba()
    assert planner.fast and planner.compiled
    for gru in (planner.model.enc_np, planner.model.cur_np, planner.model.dec_np):
        assert gru.compiled
    assert serving._gru_kernel.targetoptions["nogil"]  # plans run in a thread pool beside the event loop
    assert not serving._gru_kernel.targetoptions.get("fastmath")
    # compiled at load: the decision's signature is already there (one signature: float64, C order)
    assert len(serving._gru_kernel.signatures) == 1


@pytest.mark.parametrize("how", ["flag", "argument"])
def test_the_numpy_fallback_plans_the_reference_plan(policy, planner, rc_frame, monkeypatch, how):
    if how == "flag":
        monkeypatch.setattr(serving, "USE_NUMBA", False)  # what MODNN_NO_NUMBA=1 or a missing numba sets
        slow = ServingPlanner(policy)
    else:
        slow = ServingPlanner(policy, compiled=False)
    assert slow.fast and not slow.compiled and not slow.fused  # the numpy loop: the generic path
    assert not any(g.compiled for g in (slow.model.enc_np, slow.model.cur_np, slow.model.dec_np))
    t0 = 400
    fut = slice(t0 + 1, t0 + 97)
    kw = dict(outdoor_temp_c=rc_frame.outdoor_temp_c[fut], solar_w_m2=rc_frame.solar_w_m2[fut],
              occupancy=rc_frame.occupancy[fut], upper_c=np.full(96, 24.0), price=np.ones(96))
    u_ref, t_ref = policy.plan(rc_frame.slice(0, t0 + 1), **kw)
    u, t = slow.plan(rc_frame.slice(0, t0 + 1), **kw)
    assert np.abs(u - u_ref).max() <= PLAN_TOL_W
    assert np.abs(t - t_ref).max() <= TEMP_TOL_C
    u_fast, t_fast = planner.plan(rc_frame.slice(0, t0 + 1), **kw)
    # The same policy net on the same inputs: NumpyMLP (BLAS) there, the fused kernel's loops here.
    assert np.abs(u_fast - u).max() <= (1e-9 if planner.fused else 0.0)
    assert np.abs(t_fast - t).max() <= 1e-9  # kernel and numpy loop: summation order and libm rounding


def test_the_fused_free_response_is_the_models_prediction_with_the_hvac_off(policy, planner, rc_frame):
    # The MPC's free response through the fused kernel (policy skipped, u = 0) against the reference
    # float64 model on future_windows, whose HVAC input is zero.
    _require_numba()
    assert planner.fused
    for t0 in (400, 777):
        fut = slice(t0 + 1, t0 + 97)
        kw = dict(outdoor_temp_c=rc_frame.outdoor_temp_c[fut], solar_w_m2=rc_frame.solar_w_m2[fut],
                  occupancy=rc_frame.occupancy[fut])
        history = rc_frame.slice(0, t0 + 1)
        w = policy.model.future_windows(history, **kw)
        assert not np.asarray(w.fut_u).any()
        want = policy.model.predict_windows(w)[0]
        got = planner.free_response(history, **kw)
        assert np.abs(got - want).max() <= TEMP_TOL_C
        assert np.abs(got - planner.free_response_generic(history, **kw)).max() <= 1e-9
        # and the plan's own prediction is not the free one (the kernel's flag is per call)
        _, planned = planner.plan(history, **kw, upper_c=np.full(96, 24.0), price=np.ones(96))
        assert np.abs(planned - got).max() > 1e-3


def test_modnn_no_numba_env_switches_the_kernel_off():
    code = ("import service.ml.serving as s, torch; "
            "g = s.NumpyGRU(torch.nn.GRU(3, 4, batch_first=True)); "
            "print(s.USE_NUMBA, s._gru_kernel is None, g.compiled)")
    env = {**os.environ, serving.NO_NUMBA_ENV: "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parents[2], check=True).stdout.split()
    assert out == ["False", "True", "False"]


def test_warm_up_compiles_every_kernel_a_champion_load_runs():
    # A fresh process: after warm_up, the GRU kernel and the fused plan kernel each hold the signature a
    # champion's planner calls, so the first load compiles nothing (the fused kernel alone takes seconds
    # to compile on a fresh install).
    _require_numba()
    code = ("import service.ml.serving as s; "
            "print(len(s._gru_kernel.signatures), len(s._plan_kernel.signatures)); "
            "s.warm_up(); "
            "print(len(s._gru_kernel.signatures), len(s._plan_kernel.signatures))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parents[2], check=True).stdout.split()
    assert out == ["0", "0", "1", "1"]


def test_a_wrong_merge_is_caught_by_the_comparison_and_the_self_check(policy, monkeypatch):
    # Swap the external and internal modules' input columns: the comparison must see it.
    monkeypatch.setattr(serving, "_DEC_EXT_COLS", list(range(3, 7)))
    monkeypatch.setattr(serving, "_DEC_INT_COLS", list(range(0, 3)))
    bad = ServingPlanner(policy, self_check=False)
    assert bad.self_check() > SELF_CHECK_TOL_C
    guarded = ServingPlanner(policy)  # with the self check: falls back to the reference model
    assert not guarded.fast


def _monotone_violations(predict, u0: np.ndarray, delta: float) -> tuple[int, float]:
    """Raise each u_j of ``u0`` (F,) by ``delta`` in turn; return (count of T_k that went DOWN, largest rise).

    ``predict(u (F,)) -> T (F,)`` is called with batch 1, as a decision runs it (rows of a larger batch
    may be summed in another order by the BLAS, which would blur a comparison this fine).
    """
    base = predict(u0)
    down, rise = 0, -np.inf
    for j in range(u0.shape[0]):
        u = u0.copy()
        u[j] += delta
        diff = predict(u) - base
        down += int((diff < 0).sum())
        rise = max(rise, float(diff.max()))
    return down, rise


def test_fast_model_is_monotone_in_u(planner, windows):
    rng = np.random.default_rng(0)
    for i in (0, len(windows) - 1):
        w = windows.take([i])
        u0 = -rng.uniform(0.0, 1.0, 96)  # scaled u in (-1, 0]: a cooling plan

        def predict(u, w=w):
            return planner.predict_windows(w.with_u(u[None]))[0]

        for delta in (1e-6, 0.3):  # down to ~16 float32 ulps of u (the float64 model: ~1e10 ulps)
            down, rise = _monotone_violations(predict, u0, delta)
            assert down == 0
            assert rise > 0  # the harness sees a response at all


@pytest.mark.parametrize("seed", [0, 1])
def test_fast_model_is_monotone_for_random_weights_and_an_lstm_is_not(seed):
    fast = FastModNN(_random_model(seed, 1.0, 2), 96)
    lstm = Seq2SeqLSTM(ModelConfig()).eval()
    with torch.no_grad():
        for p in lstm.parameters():
            p.copy_(torch.randn(p.shape, generator=torch.Generator().manual_seed(seed)))
    x = _inputs(seed, 1, torch.float32)
    u0 = x.pop("fut_u")[0].numpy().astype(np.float64)

    def runner(model):
        def predict(u):
            with torch.inference_mode():
                return model(**x, fut_u=torch.as_tensor(u[None], dtype=torch.float32))[0].double().numpy()
        return predict

    assert _monotone_violations(runner(fast), u0, 0.3)[0] == 0
    assert _monotone_violations(runner(fast), u0, 1e-6)[0] == 0
    assert _monotone_violations(runner(lstm), u0, 0.3)[0] > 0  # the check can fail


def test_serving_uses_one_intra_op_thread_in_any_thread(planner, rc_frame):
    import concurrent.futures

    kw = dict(outdoor_temp_c=rc_frame.outdoor_temp_c[201:297], solar_w_m2=rc_frame.solar_w_m2[201:297],
              occupancy=rc_frame.occupancy[201:297], upper_c=np.full(96, 24.0), price=np.ones(96))

    def run():
        torch.set_num_threads(2)  # a thread that already runs with two
        torch.zeros(4) + 1  # and has run an op
        planner.plan(rc_frame.slice(0, 201), **kw)
        return torch.get_num_threads()

    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        assert pool.submit(run).result() == 1


def test_the_policy_net_runs_as_numpy_and_equals_torch(planner, policy):
    """The planner's control-law network is the float64 numpy copy (NumpyMLP); it gives torch's
    float32 answer to float32 rounding, over inputs of the scale the service sees and saturating ones."""
    from service.ml.policy import torch_fraction

    assert isinstance(planner.fraction, serving.NumpyMLP)
    n_in = policy.net.net[0].in_features
    rng = np.random.default_rng(3)
    for scale in (0.5, 3.0, 50.0):
        x = rng.normal(0.0, scale, (5, n_in))
        got, want = planner.fraction(x), torch_fraction(policy.net)(x)
        assert got.shape == want.shape == (5, policy.net.net[-1].out_features)
        assert np.abs(got - want).max() < 1e-5
        assert np.all((got >= 0.0) & (got <= 1.0))


def test_a_net_that_is_not_the_plain_mlp_stays_in_torch():
    assert serving.NumpyMLP.of(torch.nn.Sequential(torch.nn.Linear(3, 2))) is None


# --------------------------------------------------------------------------- the fused batch-1 plan


def _decision_kw(frame, t0: int) -> dict:
    fut = slice(t0 + 1, t0 + 97)
    return dict(outdoor_temp_c=frame.outdoor_temp_c[fut], solar_w_m2=frame.solar_w_m2[fut],
                occupancy=frame.occupancy[fut], upper_c=np.where(frame.occupancy[fut] > 0, 24.0, 32.0),
                price=np.where(np.arange(96) % 24 < 6, 3.0, 1.0))


def test_the_fused_plan_is_the_reference_and_the_generic_plan(policy, planner, rc_frame):
    _require_numba()
    assert planner.fused  # a decision's plan is one compiled call
    for t0 in (100, 333, 500, 777):
        kw = _decision_kw(rc_frame, t0)
        hist = rc_frame.slice(0, t0 + 1)
        u, t = planner.plan(hist, **kw)
        u_ref, t_ref = policy.plan(hist, **kw)
        u_gen, t_gen = planner.plan_generic(hist, **kw)
        assert u.shape == t.shape == (96,) and u.dtype == t.dtype == np.float64
        assert np.abs(u - u_ref).max() <= PLAN_TOL_W and np.abs(t - t_ref).max() <= TEMP_TOL_C
        # float64 throughout: the generic path up to summation order and libm rounding
        assert np.abs(u - u_gen).max() <= 1e-9 and np.abs(t - t_gen).max() <= 1e-9
        assert np.ptp(u_ref) > 100.0 and np.ptp(t_ref) > 0.05
    assert len(serving._plan_kernel.signatures) == 1  # compiled at load, never again in a decision


def test_the_fused_plan_takes_the_inputs_the_generic_path_accepts(planner, rc_frame):
    """Lists, float32, read-only and strided forecasts, scalar band and price: the one compiled signature."""
    _require_numba()
    kw = _decision_kw(rc_frame, 400)
    hist = rc_frame.slice(0, 401)
    ro = np.array(kw["solar_w_m2"])
    ro.flags.writeable = False
    odd = dict(outdoor_temp_c=list(kw["outdoor_temp_c"]), solar_w_m2=ro,
               occupancy=np.repeat(kw["occupancy"], 2)[::2].astype(np.float32), upper_c=24.0, price=np.ones((1, 96)))
    u, t = planner.plan(hist, **odd)
    u_gen, t_gen = planner.plan_generic(hist, **odd)
    assert np.abs(u - u_gen).max() <= 1e-9 and np.abs(t - t_gen).max() <= 1e-9
    assert len(serving._plan_kernel.signatures) == 1
    with pytest.raises(ValueError):  # a band of the wrong length fails as in plan_windows_with
        planner.plan(hist, **{**kw, "upper_c": np.full(95, 24.0)})


def _with_offsets(frame, offsets_min: np.ndarray):
    out = copy.copy(frame)
    out.utc_offset_min = np.asarray(offsets_min, dtype=np.int64)
    return out


@pytest.mark.parametrize("how", ["uniform", "odd_offset", "dst_change"])
def test_the_fused_time_features_are_future_windows(policy, planner, rc_frame, how):
    """The kernel's time table holds the time features future_windows builds, to the bit (cached or not)."""
    n = 401
    offs = np.full(len(rc_frame), -360)
    if how == "odd_offset":
        offs[:] = 345  # +05:45
    elif how == "dst_change":
        offs[n - 10 :] = -300  # the offset changes inside the history
    frame = _with_offsets(rc_frame, offs).slice(0, n)
    kw = _decision_kw(rc_frame, n - 1)
    w = policy.model.future_windows(frame, outdoor_temp_c=kw["outdoor_temp_c"], solar_w_m2=kw["solar_w_m2"],
                                    occupancy=kw["occupancy"])
    for _ in range(2):  # computed, then (one offset) from the cache
        tt = planner._times(frame)
        assert np.array_equal(tt[:48], w.hist_ext[0, :, 2:4]) and np.array_equal(tt[:48], w.hist_int[0, :, 1:3])
        assert np.array_equal(tt[48:], w.fut_ext[0, :, 2:4]) and np.array_equal(tt[48:], w.fut_int[0, :, 1:3])
    if planner.fused:
        u, t = planner.plan(frame, **kw)
        u_gen, t_gen = planner.plan_generic(frame, **kw)
        assert np.abs(u - u_gen).max() <= 1e-9 and np.abs(t - t_gen).max() <= 1e-9


def _gap(frame, n: int):
    ts = frame.timestamps_utc.copy()
    ts[n - 5 :] += np.timedelta64(900, "s")  # one missing reading 5 rows before the decision
    out = copy.copy(frame)
    out.timestamps_utc = ts
    return out.slice(0, n)


@pytest.mark.parametrize("case", ["short", "gap", "forecast_length", "forecast_nan", "forecast_inf"])
def test_the_fused_plan_raises_the_errors_of_future_windows(policy, planner, rc_frame, case):
    """The same DataError (message and column) as the reference for what the decision may pass it."""
    from service.ml.data import DataError

    kw = _decision_kw(rc_frame, 400)
    hist = rc_frame.slice(0, 401)
    if case == "short":
        hist = rc_frame.slice(0, 47)
    elif case == "gap":
        hist = _gap(rc_frame, 401)
    elif case == "forecast_length":
        kw["solar_w_m2"] = kw["solar_w_m2"][:-1]
    else:
        kw["occupancy"] = kw["occupancy"].copy()
        kw["occupancy"][7] = np.nan if case == "forecast_nan" else np.inf
    with pytest.raises(DataError) as ref:
        policy.plan(hist, **kw)
    for plan in (planner.plan, planner.plan_generic):
        with pytest.raises(DataError) as got:
            plan(hist, **kw)
        assert str(got.value) == str(ref.value) and got.value.column == ref.value.column


def test_a_finite_forecast_whose_sum_overflows_is_accepted_as_by_the_reference(planner, rc_frame):
    kw = _decision_kw(rc_frame, 400)
    kw["solar_w_m2"] = np.full(96, 1e308)  # finite values, infinite sum
    u, t = planner.plan(rc_frame.slice(0, 401), **kw)
    assert u.shape == t.shape == (96,)


def test_without_the_kernel_the_plan_is_the_generic_plan(policy, rc_frame):
    slow = ServingPlanner(policy, compiled=False)  # as with MODNN_NO_NUMBA=1
    assert not slow.fused
    kw = _decision_kw(rc_frame, 300)
    hist = rc_frame.slice(0, 301)
    for a, b in zip(slow.plan(hist, **kw), slow.plan_generic(hist, **kw), strict=True):
        assert np.array_equal(a, b)


def test_the_halves_kernel_is_the_merged_kernel_to_the_bit(planner):
    """Both kernels step with the same _gru_step; this checks the split (_split_halves' columns, the merge's
    zero blocks left out, the per-half input projection): the same bits as the merged GRU."""
    _require_numba()
    rng = np.random.default_rng(5)
    for gru, n_in, steps in ((planner.model.enc_np, 9, 47), (planner.model.dec_np, 7, 96)):
        x = rng.normal(0.0, 2.0, (steps, n_in))
        h0 = rng.normal(0.0, 0.5, gru.h)
        want_out, want_h = serving._gru_kernel(x[None].copy(), h0[None].copy(), gru.w_ih_t, gru.b_ih, gru.w_hh_t)
        h = h0.reshape(2, gru.h // 2).copy()
        out = np.empty((steps, 2, gru.h // 2))
        serving._halves_gru_run(x, h, *serving._split_halves(gru), out)
        assert np.array_equal(out.reshape(steps, gru.h), want_out[0]) and np.array_equal(h.ravel(), want_h[0])


def test_the_compiled_gru_step_is_its_python_to_the_bit(planner):
    """The recurrence both kernels share, compiled, is its Python body to the bit (fastmath off: no reassociation
    or fused multiply-add), at the merged width, the halves' width and a width not a multiple of 4 (tail rows)."""
    _require_numba()
    rng = np.random.default_rng(11)
    gru = planner.model.dec_np
    odd = serving.NumpyGRU(torch.nn.GRU(5, 7, batch_first=True))
    for w_hh_t in (gru.w_hh_t, serving._split_halves(gru)[2][1], odd.w_hh_t):
        hh = w_hh_t.shape[0] - 1
        gi, h0 = rng.normal(0.0, 2.0, 3 * hh), rng.normal(0.0, 0.5, hh)
        got, want = h0.copy(), h0.copy()
        serving._gru_step(gi, w_hh_t, got, np.empty(3 * hh))
        serving._gru_step.py_func(gi, w_hh_t, want, np.empty(3 * hh))
        assert np.array_equal(got, want) and not np.array_equal(got, h0)


@pytest.mark.parametrize("nodes, nonneg", [(2, True), (1, True), (0, True), (2, False)])
def test_the_fused_plan_for_random_weights_and_every_envelope(nodes, nonneg):
    """Random (saturating) weights, each envelope and without the softplus gains: fused = generic."""
    _require_numba()
    from service.ml.data import Scalers
    from service.ml.train import TrainConfig, TrainedModel
    from tests.ml.rc_fake import simulate

    gen = torch.Generator().manual_seed(nodes + 3 * nonneg)
    model = ModNN(ModelConfig(envelope_nodes=nodes, nonnegative_gains=nonneg))
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.5)
    cfg = TrainConfig(model=model.cfg)
    tm = TrainedModel(model=model.eval(), kind="modnn", config=cfg, scalers=Scalers(), metrics={}, history=[],
                      data_window={})
    pol = TrainedPolicy(net=_build_net(tm, PolicyConfig()).eval(), model=tm, config=PolicyConfig(), history=[],
                        evaluation={})
    p = ServingPlanner(pol)
    assert p.fast and p.fused
    frame = simulate(days=3, seed=nodes)
    kw = _decision_kw(frame, 150)
    u, t = p.plan(frame.slice(0, 151), **kw)
    u_gen, t_gen = p.plan_generic(frame.slice(0, 151), **kw)
    u_ref, t_ref = pol.plan(frame.slice(0, 151), **kw)
    assert np.abs(u - u_gen).max() <= 1e-9
    assert np.abs(t - t_gen).max() <= 1e-9 * max(1.0, np.abs(t_gen).max())
    assert np.abs(u - u_ref).max() <= PLAN_TOL_W
    assert np.abs(t - t_ref).max() <= TEMP_TOL_C * max(1.0, np.abs(t_ref).max() / 100.0)


def test_a_fused_kernel_that_disagrees_is_not_used(policy, monkeypatch, caplog):
    _require_numba()

    def wrong(*args):
        u, t = serving._plan_steps_compiled(*args)
        return u, t + 0.5

    monkeypatch.setattr(serving, "_plan_steps_compiled", serving._plan_kernel, raising=False)
    monkeypatch.setattr(serving, "_plan_kernel", wrong)
    p = ServingPlanner(policy)
    assert p.fast and p.compiled and not p.fused
    assert "fused plan kernel disagrees" in caplog.text
