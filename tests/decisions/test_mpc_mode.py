"""The decision endpoint in the building's "mpc" control mode: the exact MPC on the champion's ModNN.

An untrained ModNN behind ``decisions.make_controller`` (as in test_serving.py): the served plan is the
LP's optimum for the decision's own inputs, within the actuator's bounds; the mode and the weights are
read at every decision (a change is served at once, through the gateway-token cache too); a model that
is not affine (the LSTM) serves its control law.
"""

from __future__ import annotations

from datetime import timedelta

import numpy as np
import pytest
import torch

from service.control import mpc
from service.domain.decisions import ChampionCache, make_controller
from service.ml.data import Scalers
from service.ml.models import ModelConfig, build_model
from service.ml.policy import PolicyConfig, TrainedPolicy, _build_net
from service.ml.train import TrainConfig, TrainedModel
from tests.conftest import T0, readings_series

AT = T0 + timedelta(days=1)


@pytest.fixture
def settings(settings_factory):
    # A budget no loaded CI machine runs out of: these tests are about which plan is served, not its time.
    return settings_factory(decision_budget_ms=20_000.0)


def _policy(kind: str = "modnn") -> TrainedPolicy:
    torch.manual_seed(0)
    cfg = TrainConfig(model=ModelConfig())
    tm = TrainedModel(model=build_model(kind, cfg.model).eval(), kind=kind, config=cfg, scalers=Scalers(),
                      metrics={}, history=[], data_window={})
    pcfg = PolicyConfig(air_heat_capacity_j_m3k=1000.0)
    return TrainedPolicy(net=_build_net(tm, pcfg).eval(), model=tm, config=pcfg, history=[], evaluation={})


def _serve(app, controller) -> dict:
    seen: dict = {}
    mpc_plan, plan = controller.mpc_plan, controller.plan

    def spy(name, fn):
        def wrapped(inputs):
            seen["inputs"], seen["by"] = inputs, name
            out = fn(inputs)
            seen["out"] = out
            return out
        return wrapped

    controller.plan = spy("policy", plan)
    if mpc_plan is not None:
        controller.mpc_plan = spy("mpc", mpc_plan)
    app.state.champions = ChampionCache(lookup=lambda _s, _b: (11, controller.version), loader=lambda _id: controller)
    return seen


def _post_day(client, building) -> None:
    rows = readings_series(96, start=T0 + timedelta(minutes=15), zone_temp_c=26.0, occupancy=1.0)
    r = client.post(building.url("/readings"), json={"readings": rows}, headers=building.headers)
    assert r.status_code == 200, r.text


def _decide(client, building) -> dict:
    r = client.get(building.url("/decision"), params={"at": AT.isoformat()}, headers=building.headers)
    assert r.status_code == 200, r.text
    return r.json()


def _set_control(client, building, admin_headers, **values) -> None:
    r = client.put(building.url("/control"), json={**values, "reason": "test"}, headers=admin_headers)
    assert r.status_code == 200, r.text


def test_mpc_mode_serves_the_lp_optimum_within_bounds(client, make_building, app, admin_headers) -> None:
    policy = _policy()
    controller = make_controller(policy, version=5)
    assert controller.mpc_plan is not None
    seen = _serve(app, controller)
    b = make_building(control={"mode": "policy"})
    _post_day(client, b)
    assert _decide(client, b)["reason"].startswith("champion v5 control law")
    assert seen["by"] == "policy"
    assert make_building().body["control"]["mode"] == "mpc"  # the default of a new building

    _set_control(client, b, admin_headers, mode="mpc", comfort_weight=200.0, demand_weight=2.0, peak_price=4.0)
    body = _decide(client, b)  # the same gateway token: its building row comes from the cache
    assert body["source"] == "policy" and body["reason"].startswith("champion v5 MPC"), body["reason"]
    assert seen["by"] == "mpc"
    inputs = seen["inputs"]
    assert inputs.control.mode == "mpc" and inputs.control.peak_price == 4.0
    assert set(np.unique(inputs.price)) <= {1.0, 4.0} and inputs.peak.any()
    # The plan is the optimum of the LP built from the decision's inputs.
    from service.ml.mpc_planner import MpcPlanner
    from service.ml.serving import ServingPlanner

    planner = MpcPlanner(ServingPlanner(policy))
    problem = planner.problem(
        inputs.history, outdoor_temp_c=inputs.outdoor_temp_c, solar_w_m2=inputs.solar_w_m2,
        occupancy=inputs.occupancy, occupied_upper_c=24.0, unoccupied_upper_c=32.0, lower_c=inputs.comfort.occupied_lower_c,
        price=inputs.price, peak=inputs.peak, supply_temp_c=13.0, airflow_max_m3s=0.16, air_heat_capacity_j_m3k=1000.0)
    weights = mpc.MpcWeights(comfort_weight=200.0, demand_weight=2.0, comfort_margin_c=0.3, cop=policy.config.cop)
    best = mpc.solve(problem, weights)
    power, temp = seen["out"]
    assert mpc.objective(problem, weights, -power) == pytest.approx(best.objective, rel=1e-6, abs=1e-9)
    np.testing.assert_allclose(temp, problem.free_temp_c - problem.gain_c_per_w @ (-power), atol=1e-9)
    plan = body["plan"]
    assert len(plan) == 96
    assert all(0.0 <= s["supply_airflow_m3s"] <= 0.16 for s in plan)
    assert all(s["hvac_power_w"] <= 0.0 for s in plan)

    _set_control(client, b, admin_headers, mode="policy")
    assert _decide(client, b)["reason"].startswith("champion v5 control law")


def test_a_model_that_is_not_affine_serves_its_control_law(client, make_building, app, admin_headers) -> None:
    controller = make_controller(_policy("lstm"), version=2)
    assert controller.mpc_plan is None
    seen = _serve(app, controller)
    b = make_building()
    _post_day(client, b)
    _set_control(client, b, admin_headers, mode="mpc")
    body = _decide(client, b)
    assert body["source"] == "policy" and body["reason"].startswith("champion v2 control law")
    assert seen["by"] == "policy"
