"""The decision endpoint with a real control law on the fast path (service.ml.serving).

An untrained ModNN and policy network (no training: seconds matter on the shared machine) behind
``decisions.make_controller``, the function the champion cache's loader uses: the served plan equals
the reference ``TrainedPolicy.plan`` on the same inputs, the air conversion of the champion is used,
and a non-finite model output still gives the fallback.
"""

from __future__ import annotations

from datetime import timedelta

import numpy as np
import pytest
import torch

from service.domain.decisions import ChampionCache, make_controller
from service.ml.data import Scalers
from service.ml.models import ModelConfig, ModNN
from service.ml.policy import PolicyConfig, TrainedPolicy, _build_net
from service.ml.serving import ServingPlanner
from service.ml.train import TrainConfig, TrainedModel
from tests.conftest import T0, readings_series

AT = T0 + timedelta(days=1)


def _policy(*, air_heat_capacity_j_m3k: float | None = None) -> TrainedPolicy:
    torch.manual_seed(0)
    cfg = TrainConfig(model=ModelConfig())
    tm = TrainedModel(model=ModNN(cfg.model).eval(), kind="modnn", config=cfg, scalers=Scalers(), metrics={},
                      history=[], data_window={})
    pcfg = PolicyConfig(air_heat_capacity_j_m3k=air_heat_capacity_j_m3k)
    net = _build_net(tm, pcfg).eval()
    return TrainedPolicy(net=net, model=tm, config=pcfg, history=[], evaluation={})


def _serve(app, controller) -> None:
    app.state.champions = ChampionCache(lookup=lambda _s, _b: (11, controller.version), loader=lambda _id: controller)


def _decide(client, building):
    _rows = readings_series(96, start=T0 + timedelta(minutes=15), zone_temp_c=25.0, occupancy=1.0)
    r = client.post(building.url("/readings"), json={"readings": _rows}, headers=building.headers)
    assert r.status_code == 200, r.text
    r = client.get(building.url("/decision"), params={"at": AT.isoformat()}, headers=building.headers)
    assert r.status_code == 200, r.text
    return r.json()


def test_served_plan_is_the_reference_plan(client, make_building, app) -> None:
    policy = _policy()
    controller = make_controller(policy, version=4)
    seen = {}
    fast_plan = controller.plan

    def plan(inputs):
        seen["inputs"] = inputs
        return fast_plan(inputs)

    controller.plan = plan
    _serve(app, controller)
    body = _decide(client, make_building(control={"mode": "policy"}))
    assert body["source"] == "policy" and body["model_version"] == 4, body["reason"]
    i = seen["inputs"]
    u_ref, t_ref = policy.plan(i.history, outdoor_temp_c=i.outdoor_temp_c, solar_w_m2=i.solar_w_m2,
                               occupancy=i.occupancy, upper_c=i.comfort_upper_c, price=i.price)
    served_u = np.array([s["hvac_power_w"] for s in body["plan"]])
    served_t = np.array([s["predicted_zone_temp_c"] for s in body["plan"]])
    assert np.abs(served_u - u_ref).max() <= 1.0  # W
    assert np.abs(served_t - t_ref).max() <= 1e-3  # degC
    assert (served_u < 0).all()  # the untrained policy cools a little everywhere: a real comparison


def test_the_champions_air_conversion_is_used(client, make_building, app) -> None:
    controller = make_controller(_policy(air_heat_capacity_j_m3k=990.0), version=5)
    assert controller.air_heat_capacity_j_m3k == 990.0
    _serve(app, controller)
    body = _decide(client, make_building(control={"mode": "policy"}))
    first = body["plan"][0]
    # airflow = -P / (rho*cp * (T_zone - T_supply)) with the champion's rho*cp, zone 25 C, supply 13 C
    assert first["supply_airflow_m3s"] == pytest.approx(-first["hvac_power_w"] / (990.0 * 12.0))


@pytest.mark.parametrize("poison", [float("nan"), float("inf")])
def test_non_finite_model_output_falls_back(client, make_building, app, poison) -> None:
    policy = _policy()
    planner = ServingPlanner(policy)
    assert planner.fast
    planner.model.head_ext.bias.fill(poison)  # the loaded fast model now predicts non-finite temperatures
    _serve(app, make_controller(policy, version=6, planner=planner))
    body = _decide(client, make_building(control={"mode": "policy"}))
    assert body["source"] == "fallback"
    assert body["reason"].startswith("invalid_output"), body["reason"]
    assert 0.0 <= body["supply_airflow_m3s"] <= 0.16


def _gru(batch: int, cell: bool, with_h0: bool):
    """A float64 GRU (or GRUCell) of the merged width 48 with saturating gates, inputs and h0."""
    torch.manual_seed(batch + 2 * cell + 4 * with_h0)
    gru = (torch.nn.GRUCell(9, 48) if cell else torch.nn.GRU(9, 48, batch_first=True)).double()
    with torch.no_grad():
        for p in gru.parameters():
            p.mul_(3.0)  # saturating gates too, not only the linear region
    steps = 1 if cell else 47
    x = torch.randn(batch, steps, 9, dtype=torch.float64)
    h0 = torch.randn(batch, 48, dtype=torch.float64) if with_h0 else None
    return gru, x, h0


def _numba_on() -> bool:
    from service.ml import serving

    return serving.USE_NUMBA and serving.kernel_ready()


@pytest.mark.parametrize("compiled", [True, False], ids=["numba", "numpy"])
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("cell", [False, True])
@pytest.mark.parametrize("with_h0", [False, True])
def test_numpy_gru_is_torchs_gru(batch, cell, with_h0, compiled) -> None:
    from service.ml.serving import NumpyGRU

    if compiled and not _numba_on():
        pytest.skip("numba switched off (MODNN_NO_NUMBA) or not importable")
    gru, x, h0 = _gru(batch, cell, with_h0)
    steps = x.shape[1]
    with torch.inference_mode():
        if cell:
            want_h = gru(x[:, 0], h0)
            want_out = want_h[:, None]
        else:
            want_out, want_h = gru(x, None if h0 is None else h0[None])
            want_h = want_h[0]
    g = NumpyGRU(gru, compiled=compiled)
    assert g.compiled is compiled
    got_out, got_h = g(x.numpy(), None if h0 is None else h0.numpy())
    assert got_out.shape == (batch, steps, 48) and got_h.shape == (batch, 48)
    np.testing.assert_allclose(got_out, want_out.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(got_h, want_h.numpy(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("steps", [1, 47, 96])
@pytest.mark.parametrize("with_h0", [False, True])
def test_numba_kernel_is_the_numpy_loop(batch, steps, with_h0) -> None:
    """The compiled kernel against its oracle, the numpy loop: random weights, batch 1 (a decision) and 3."""
    from service.ml.serving import NumpyGRU

    if not _numba_on():
        pytest.skip("numba switched off (MODNN_NO_NUMBA) or not importable")
    gru, _, h0 = _gru(batch, False, with_h0)
    x = np.random.default_rng(steps).normal(0.0, 2.0, (batch, steps, 9))
    g = NumpyGRU(gru)  # compiled by default when numba imports
    assert g.compiled
    h0 = None if h0 is None else h0.numpy()
    got_out, got_h = g(x, h0)
    want_out, want_h = g.numpy_call(x, h0)
    assert got_out.shape == want_out.shape == (batch, steps, 48) and got_h.shape == want_h.shape == (batch, 48)
    np.testing.assert_allclose(got_out, want_out, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got_h, want_h, rtol=0, atol=1e-12)
    # Non-contiguous, float32 and read-only inputs take the same (only) compiled signature.
    x_odd = np.asarray(np.concatenate([x, x], axis=-1)[..., ::2], dtype=np.float32)
    x_odd.flags.writeable = False
    np.testing.assert_allclose(g(x_odd, h0)[0], g.numpy_call(x_odd.astype(np.float64), h0)[0], rtol=0, atol=1e-12)


def test_the_kernels_exp_is_libms_within_a_few_ulp() -> None:
    """The compiled kernels' exp (arithmetic LLVM vectorises) against math.exp, over the clamp's range and
    past it, with NaN kept."""
    import math

    import numba

    from service.ml import serving

    if not _numba_on():
        pytest.skip("numba switched off (MODNN_NO_NUMBA) or not importable")

    @numba.njit(error_model="numpy")
    def each(x, out):
        for j in range(x.shape[0]):
            out[j] = serving._exp(x[j])

    x = np.concatenate([np.linspace(-708.0, 708.0, 200_001), np.random.default_rng(0).normal(0.0, 3.0, 10_000),
                        [0.0, -0.0, 1e-300, -1e-300, math.log(2.0) / 2, -math.log(2.0) / 2]])
    got = np.empty_like(x)
    each(x, got)
    want = np.array([math.exp(v) for v in x])
    assert np.max(np.abs(got - want) / want) < 4 * np.finfo(float).eps
    edge = np.array([709.0, 1e4, np.inf, -709.0, -1e4, -np.inf, np.nan, 708.0, -708.0])
    out = np.empty_like(edge)
    each(edge, out)
    assert (out[:3] == out[7]).all() and (out[3:6] == out[8]).all() and np.isnan(out[6])  # clamped to +-708


def test_numba_kernel_propagates_non_finite_values() -> None:
    from service.ml.serving import NumpyGRU

    if not _numba_on():
        pytest.skip("numba switched off (MODNN_NO_NUMBA) or not importable")
    gru, _, _ = _gru(1, False, False)
    x = np.zeros((1, 5, 9))
    x[0, 2, 0] = np.nan
    out, h = NumpyGRU(gru)(x)
    assert np.isfinite(out[0, :2]).all() and np.isnan(out[0, 2:]).all() and np.isnan(h).all()
    # Pre-activations of +-1e4: exp overflows to inf or underflows to 0, the gates saturate as in the numpy loop.
    big = np.random.default_rng(0).choice([-1e3, 1e3], (3, 20, 9))
    got, want = NumpyGRU(gru)(big), NumpyGRU(gru, compiled=False)(big)
    for a, b in zip(got, want, strict=True):
        assert np.isfinite(a).all()
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
