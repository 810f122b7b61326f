"""Control-law network trained against the frozen ModNN (paper section 2.4, Eq. 7-8).

The policy maps what the service knows at a decision point to a 96-step plan
of HVAC power; the served decision is the plan's first step.

Inputs (scaled as the ModNN sees them): the measured history of zone
temperature and HVAC power (history_steps each), forecasts over the horizon
of outdoor temperature, solar and occupancy, the comfort band's upper bound
per step, the price per step and the time of day of the decision point.

Output: ``u_k = -u_max * sigmoid(z_k)``, so the actuator bound
``-u_max <= u_k <= 0`` (cooling only) holds by construction. The actuator's real
limit is an airflow: full airflow delivers ``k * V_max * (T - T_supply)``, more in
a warm zone than in a cool one (k = rho * cp of the supply air, estimated from the
building's readings: ~990 J/(m3 K) in Denver, not the sea-level 1206). So u_max is
the delivery at the band's unoccupied bound, and the loss's actuator term (Eq. 8's
p1, here state-dependent) charges planned cooling above the delivery at each step's
predicted starting temperature. The served decision converts the plan with the
same k (service.domain.decisions).

Loss per window (Eq. 8, comfort and energy weighted, means over the horizon), c_k = price_k * |u_k|[kW] / COP:

    w_energy * mean_k c_k^2  +  w_energy_linear * mean_k c_k
  + w_comfort * mean_k (max(0, T_k - upper_k)^2 + max(0, lower_k - T_k)^2)

with T the frozen ModNN's prediction under the plan (the plant, with the realised occupancy). The loss's
upper bound is 24 degC where the realised occupancy is > 0, 32 degC otherwise; price ``peak_price`` in
the peak window (15:00-18:00 local, interval start) and 1 elsewhere, times ``peak_loss_weight`` in the
loss only.

Served inputs (``forecast_inputs``, default): the policy sees what the served decision builds
(service.domain.decisions._horizon_inputs): occupancy = the typical-day probability of the training
days, the comfort bound of the conservative mask (probability >= 0.2, 2 lead steps), the price signal.
Since the loss uses the realised occupancy, the policy minimises the EXPECTED discomfort given what it
is told (the served decision never knows the true future occupancy and band).

The loss's default weights, and the closed-loop runs that chose them: docs/control.md, "How the
control law's defaults were chosen".

Because ModNN's prediction is affine in u with an input-independent Jacobian
(service.ml.models), training uses T = T(u=0) + J u with T(u=0) precomputed
per (augmented) window and J computed once; this is checked numerically on
the training windows and otherwise the model is run in the loop.

Evaluation (``evaluate_policy``): closed loop on the frozen model over the
test days (each day from local midnight, 96 steps; the model is the plant,
re-encoding its own simulated history every step), for the policy, the
baseline on-off rule (24/32 degC, 0.5 degC deadband, full airflow) and
doing nothing. Reported per controller: violation above the upper bound
(degC*h, all and occupied), cooling energy (kWh thermal), mean and max
cooling power in the peak window, mean cooling power in the 3 h before it.
"""

from __future__ import annotations

import copy
import dataclasses
import io
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from service.control import forecast as fc
from service.control import rules
from service.ml import metrics as M
from service.ml import shards
from service.ml.data import (
    STEP_HOURS,
    ReadingsFrame,
    Windows,
    build_features,
    make_windows,
    time_split,
    window_starts,
)
from service.ml.layout import EXT_COS, EXT_OUTDOOR, EXT_SIN, EXT_SOLAR, INT_OCCUPANCY, policy_input_size
from service.ml.train import TrainedModel, air_heat_capacity, load_checkpoint

log = logging.getLogger(__name__)

POLICY_FORMAT = "modnn-policy"
POLICY_VERSION = 1


@dataclass
class PolicyConfig:
    """Control-law hyperparameters, comfort band, price signal and actuator."""

    hidden_size: int = 128  # MLP width
    occupied_upper_c: float = 24.0  # comfort upper bound when occupancy forecast > 0, degC
    unoccupied_upper_c: float = 32.0  # upper bound otherwise, degC
    lower_c: float | None = 20.0  # lower bound (over-cooling), degC; None = no lower bound
    # The loss's upper bound is the band's minus this margin (model error and forecast error; the KPIs
    # keep the band itself): the frozen model is the policy's only plant, EnergyPlus runs warmer.
    comfort_margin_c: float = 0.3
    peak_start_h: float = 15.0  # local hour the peak price starts (interval start)
    peak_end_h: float = 18.0  # local hour it ends
    peak_price: float = 3.0  # price multiplier in the peak window (1 elsewhere): the signal the policy sees
    # Extra weight of the energy cost in the peak window in the LOSS only (the served price signal stays
    # peak_price, so the policy's input is unchanged): the effective peak price of training is 6.
    peak_loss_weight: float = 2.0
    cop: float = 3.0  # coefficient of performance turning thermal into electric power
    u_max_w: float | None = None  # max cooling power, W; None = the model's max_cooling_w
    w_energy: float = 1.0  # weight of the energy cost term (price * kW / COP)^2
    w_energy_linear: float = 1.0  # weight of the linear energy cost term price * kW / COP (see the docstring)
    # Weight of the squared comfort violation term (degC^2): the comfort/energy knob (docs/control.md,
    # "How the control law's defaults were chosen").
    w_comfort: float = 10.0
    epochs: int = 60  # passes over the training windows (the budget; the best validation epoch is kept)
    # Warm start (train_policy's ``init``: the champion's control law, same input scaling and size): its
    # weights, then fine_tune_steps optimiser steps on a pool of fine_tune_windows training windows drawn
    # uniformly over all the training days (each with its n_augment copies), validation every
    # fine_tune_eval_steps steps: a retrain's cost, the frozen model's set-up on the pool included, does
    # not grow with the days so far. None: fine_tune_epochs passes over all the training windows.
    fine_tune_steps: int | None = 200
    fine_tune_windows: int = 1024
    fine_tune_eval_steps: int = 20
    fine_tune_epochs: int = 20
    # The closed-loop evaluation (evaluate_policy) runs on the newest this many test days (None: all):
    # a report of the control law, not a gate, whose cost otherwise grows with the test days.
    eval_days: int | None = 7
    batch_size: int = 256  # windows per step
    learning_rate: float = 1e-3  # Adam step size
    # Penalty on the squared sigmoid logits: keeps the output off the flat ends of the sigmoid, where the
    # gradient vanishes (without it the plan saturates at full cooling everywhere).
    logit_penalty: float = 1e-3
    max_train_seconds: float = 600.0  # a safety bound on the wall time, far above a normal run: the epochs decide
    stride: int = 2  # step between training windows
    n_augment: int = 3  # augmented copies of the training windows (plus the original)
    temp_shift_c: float = 1.0  # std of the shift of the initial (history) temperature, degC
    outdoor_shift_c: float = 1.0  # std of the outdoor temperature offset per window, degC
    solar_scale: float = 0.15  # solar multiplied by U(1 - s, 1 + s) per window
    supply_temp_c: float = 13.0  # supply air temperature, degC (the building's)
    airflow_max_m3s: float = 0.16  # largest supply airflow, m3/s (the building's; the baseline's when on)
    # rho * cp of the supply air, J/(m3 K): None = estimated from the training readings
    # (service.control.rules.estimate_air_heat_capacity) and stored with the policy, which serves its
    # plans' power -> airflow conversion with it. The actuator's limit is an airflow, so the cooling it
    # can deliver grows with the zone temperature: ``air_heat_capacity * airflow_max * (T - T_supply)``.
    air_heat_capacity_j_m3k: float | None = None
    # Weight of the squared excess of planned cooling over what the airflow limit delivers at the
    # predicted zone temperature (kW^2; the paper's actuator penalty, here state-dependent). The hard
    # bound u_max is the delivery at the warmest zone temperature the band allows.
    w_actuator: float = 10.0
    deadband_c: float = 0.5  # baseline rule deadband, degC
    seed: int = 0  # torch / numpy seed
    # Train and evaluate the policy on the inputs the served decision builds (service.control.forecast):
    # occupancy = the typical-day probability of the training days, comfort upper bound from the
    # conservative mask. The comfort loss is always on the realised occupancy (expected discomfort).
    forecast_inputs: bool = True
    occupied_threshold: float = fc.OCCUPIED_PROB_THRESHOLD  # as the served mask
    lead_steps: int = fc.CONSERVATIVE_LEAD_STEPS  # as the served mask

    @classmethod
    def from_dict(cls, d: dict) -> PolicyConfig:
        return cls(**d)


class PolicyNet(nn.Module):
    """MLP from (history, forecasts, band, price, time) to a bounded 96-step cooling plan (scaled units)."""

    def __init__(self, n_in: int, horizon: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                 nn.Linear(hidden, horizon))
        nn.init.constant_(self.net[-1].bias, -2.0)  # start near "off" (sigmoid(-2) = 12 % of u_max)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)  # (B, F)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(x))  # (B, F) in (0, 1): fraction of u_max of cooling


def _future_hours(w: Windows) -> np.ndarray:
    """Local hour of the START of each horizon interval, (B, F), from the sin/cos features (interval end)."""
    end = np.mod(np.arctan2(w.fut_ext[..., 2], w.fut_ext[..., 3]) * 24 / (2 * np.pi), 24.0)
    return np.mod(np.round(end * 4) / 4 - 0.25, 24.0)


def comfort_and_price(w: Windows, cfg: PolicyConfig) -> tuple[np.ndarray, np.ndarray]:
    """Return (upper_c, price) per horizon step (B, F) from the occupancy forecast and the local hour."""
    occupied = w.fut_int[..., 0] > 0
    upper = np.where(occupied, cfg.occupied_upper_c, cfg.unoccupied_upper_c)
    h = _future_hours(w)
    peak = (h >= cfg.peak_start_h - 1e-6) & (h < cfg.peak_end_h - 1e-6)
    return upper.astype(np.float64), np.where(peak, cfg.peak_price, 1.0)


def typical_occupancy(frame: ReadingsFrame, lo: int, hi: int) -> np.ndarray:
    """Typical-day occupancy probability per slot (96,) of rows [lo, hi), as the served decision learns it."""
    slots = np.round(np.mod(frame.local_hour()[lo:hi] - 0.25, 24.0) * 4).astype(int) % fc.SLOTS_PER_DAY
    return fc.typical_day_occupancy(slots, frame.occupancy[lo:hi])


def forecast_inputs(w: Windows, prob: np.ndarray, cfg: PolicyConfig) -> tuple[Windows, np.ndarray, np.ndarray]:
    """(windows with the expected occupancy, upper_c, price) per horizon step as the served decision builds them.

    Mirrors service.domain.decisions._horizon_inputs: conservative mask of the typical day (occupied where
    the probability >= threshold, plus lead steps, unseen slots occupied) and occupancy = the probability.
    """
    slots = np.round(_future_hours(w) * 4).astype(int) % fc.SLOTS_PER_DAY
    mask = np.stack([fc.occupied_mask(prob, row, threshold=cfg.occupied_threshold, lead_steps=cfg.lead_steps)
                     for row in slots])
    upper = fc.comfort_upper_c(mask, occupied_upper_c=cfg.occupied_upper_c, unoccupied_upper_c=cfg.unoccupied_upper_c)
    _, price = comfort_and_price(w, cfg)
    out = Windows(**w.__dict__)
    out.fut_int = w.fut_int.copy()
    out.fut_int[..., 0] = np.clip(np.nan_to_num(prob[slots], nan=1.0), 0.0, 1.0)
    return out, upper, price


def policy_inputs(w: Windows, upper_c: np.ndarray, price: np.ndarray, cfg: PolicyConfig,
                  temp_center_c: float, temp_scale_c: float) -> np.ndarray:
    """Stack the policy's features, (B, 2H + 5F + 2), in the blocks of layout.POLICY_INPUT_BLOCKS."""
    parts = [
        w.hist_temp, w.hist_u,  # measured history as the encoder sees it
        w.fut_ext[..., EXT_OUTDOOR], w.fut_ext[..., EXT_SOLAR], w.fut_int[..., INT_OCCUPANCY],  # forecasts
        (upper_c - temp_center_c) / temp_scale_c,  # comfort band
        price / cfg.peak_price,  # price signal
        w.hist_ext[:, -1, [EXT_SIN, EXT_COS]],  # time of day at the decision point
    ]
    return np.concatenate(parts, axis=1)


def plan_windows_with(w: Windows, cfg: PolicyConfig, sc, u_max_w: float, *,
                      fraction: Callable[[np.ndarray], np.ndarray],
                      predict: Callable[[Windows], np.ndarray], upper_c=None, price=None,
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Plans (B, F) W of the control law for windows ``w`` and ``predict``'s temperatures (B, F) degC under them.

    The one statement of serving a plan: the band and price per step (``upper_c`` / ``price``: optional
    (F,) overrides), the policy's inputs, ``u = -u_max * fraction(inputs)``. TrainedPolicy and the
    decision path's ServingPlanner (service.ml.serving) differ only in ``fraction`` (the network: torch
    here, :func:`torch_fraction`; float64 numpy there) and ``predict``.
    """
    if upper_c is None or price is None:
        up, pr = comfort_and_price(w, cfg)
    shape = w.fut_u.shape
    up = up if upper_c is None else np.broadcast_to(np.asarray(upper_c, float), shape)
    pr = pr if price is None else np.broadcast_to(np.asarray(price, float), shape)
    x = policy_inputs(w, up, pr, cfg, sc.temp_center_c, sc.temp_scale_c)
    u_w = -u_max_w * fraction(x)
    return u_w, predict(w.with_u(sc.u(u_w)))


def torch_fraction(net: nn.Module) -> Callable[[np.ndarray], np.ndarray]:
    """``net``'s fraction of u_max (B, F) for policy inputs (B, n) as float64, run in the net's own dtype."""
    dtype = next(net.parameters()).dtype

    def fraction(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return net(torch.as_tensor(x, dtype=dtype)).double().numpy()

    return fraction


@dataclass
class TrainedPolicy:
    """A policy with its frozen model; ``plan`` serves decisions, ``to_bytes`` carries both."""

    net: PolicyNet
    model: TrainedModel
    config: PolicyConfig
    history: list[dict]
    evaluation: dict

    @property
    def u_max_w(self) -> float:
        return self.config.u_max_w or self.model.scalers.max_cooling_w

    @property
    def air_heat_capacity_j_m3k(self) -> float:
        """rho * cp of this building's supply air the plans assume, J/(m3 K)."""
        return self.config.air_heat_capacity_j_m3k or rules.DEFAULT_AIR_HEAT_CAPACITY_J_M3K

    def plan_windows(self, w: Windows, upper_c=None, price=None) -> tuple[np.ndarray, np.ndarray]:
        """Plans (B, F) W and the model's predicted temperatures (B, F) degC for windows ``w``."""
        return plan_windows_with(w, self.config, self.model.scalers, self.u_max_w, fraction=torch_fraction(self.net),
                                 predict=self.model.predict_windows, upper_c=upper_c, price=price)

    def plan(self, history: ReadingsFrame, *, outdoor_temp_c, solar_w_m2, occupancy, upper_c=None,
             price=None) -> tuple[np.ndarray, np.ndarray]:
        """Return (u_plan_w (F,), predicted_T_c (F,)) after the last row of ``history``.

        ``upper_c`` / ``price``: optional (F,) overrides of the comfort upper bound and price.
        """
        w = self.model.future_windows(history, outdoor_temp_c=outdoor_temp_c, solar_w_m2=solar_w_m2,
                                      occupancy=occupancy)
        u, t = self.plan_windows(w, upper_c, price)
        return u[0], t[0]

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        torch.save({"format": POLICY_FORMAT, "format_version": POLICY_VERSION, "config": asdict(self.config),
                    "state_dict": self.net.state_dict(), "model": self.model.to_bytes(),
                    "history": self.history, "evaluation": self.evaluation}, buf)
        return buf.getvalue()


class PolicyError(ValueError):
    """Invalid policy bytes."""


def load_policy(data: bytes) -> TrainedPolicy:
    """Rebuild a TrainedPolicy (and its frozen model) from ``to_bytes`` output."""
    try:
        ck = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as err:
        raise PolicyError(f"not a readable policy: {type(err).__name__}: {err}") from None
    if not isinstance(ck, dict) or ck.get("format") != POLICY_FORMAT or ck.get("format_version") != POLICY_VERSION:
        raise PolicyError("not a modnn policy of a supported format version")
    try:
        model = load_checkpoint(ck["model"])
        cfg = PolicyConfig.from_dict(ck["config"])
        for name, t in ck["state_dict"].items():
            if not torch.isfinite(t).all():
                raise PolicyError(f"policy weight {name!r} is not finite")
        net = _build_net(model, cfg)
        net.load_state_dict(ck["state_dict"])
    except PolicyError:
        raise
    except Exception as err:
        raise PolicyError(f"policy does not rebuild: {type(err).__name__}: {err}") from None
    net.eval()
    return TrainedPolicy(net=net, model=model, config=cfg, history=list(ck.get("history", [])),
                         evaluation=dict(ck.get("evaluation", {})))


def _build_net(model: TrainedModel, cfg: PolicyConfig) -> PolicyNet:
    mc = model.model_config
    return PolicyNet(policy_input_size(mc.history_steps, mc.horizon_steps), mc.horizon_steps, cfg.hidden_size)


# --------------------------------------------------------------------------- training


def augment(w: Windows, cfg: PolicyConfig, temp_scale_c: float, solar_scale_w_m2: float,
            rng: np.random.Generator) -> Windows:
    """Shifted initial temperatures and perturbed weather (a copy; scaled units)."""
    a = copy.deepcopy(w)
    b = len(a)
    a.hist_temp = a.hist_temp + rng.normal(0, cfg.temp_shift_c, (b, 1)) / temp_scale_c
    dout = rng.normal(0, cfg.outdoor_shift_c, (b, 1)) / temp_scale_c
    a.hist_ext[..., 0] += dout
    a.fut_ext[..., 0] += dout
    k = rng.uniform(1 - cfg.solar_scale, 1 + cfg.solar_scale, (b, 1))
    a.hist_ext[..., 1] *= k
    a.fut_ext[..., 1] *= k
    return a


class _Frozen:
    """T(u) of the frozen model in degC for a set of windows; affine fast path when the model is affine."""

    def __init__(self, tm: TrainedModel, w: Windows):
        self.tm, self.w = tm, w
        sc = tm.scalers
        self.model32 = copy.deepcopy(tm.model).float().eval()
        for p in self.model32.parameters():
            p.requires_grad_(False)
        # The HVAC-off prediction the affine path adds the gain to, in float32 like every tensor of the
        # policy's training (the float64 model's prediction rounded to float32 differs by a few ulps).
        base = M.predict_scaled(self.model32, w.with_u(np.zeros_like(w.fut_u)), dtype=torch.float32)
        self.base = torch.as_tensor(sc.t_inv(base), dtype=torch.float32)
        jac = M.jacobian_dT_du(tm.model, w, sc, index=0) / 1000.0  # (F, F) degC per W
        self.jac = torch.as_tensor(jac, dtype=torch.float32)
        # Check affinity on a few windows with random plans; otherwise run the model in the loop.
        rng = np.random.default_rng(0)
        idx = rng.choice(len(w), size=min(8, len(w)), replace=False)
        u = -rng.uniform(0, sc.max_cooling_w, (len(idx), w.fut_u.shape[1]))
        exact = tm.predict_windows(w.take(idx).with_u(sc.u(u)))
        approx = self.base[idx].double().numpy() + u @ jac.T
        self.affine = bool(np.max(np.abs(exact - approx)) < 1e-3)
        if not self.affine:
            log.warning("model is not affine in u; the policy trains through the model (slower)")
        self._t = M._tensors(w, torch.float32)
        self.temp0 = torch.as_tensor(sc.t_inv(w.hist_temp[:, -1]), dtype=torch.float32)  # (B,) degC

    def temps(self, idx: torch.Tensor, u_w: torch.Tensor) -> torch.Tensor:
        """(B, F) degC for windows ``idx`` under plans ``u_w`` (B, F) W, differentiable in u_w."""
        if self.affine:
            return self.base[idx] + u_w @ self.jac.T
        sc = self.tm.scalers
        t = {k: v[idx] for k, v in self._t.items() if k != "fut_u"}
        return self.model32(**t, fut_u=u_w / sc.u_scale_w) * sc.temp_scale_c + sc.temp_center_c


def deliverable_cooling_w(zone_temp_c, cfg: PolicyConfig):
    """Largest cooling power (W, >= 0) the airflow limit delivers into a zone at ``zone_temp_c``
    (numpy array or torch tensor)."""
    k = cfg.air_heat_capacity_j_m3k or rules.DEFAULT_AIR_HEAT_CAPACITY_J_M3K
    delta = zone_temp_c - cfg.supply_temp_c
    delta = torch.relu(delta) if isinstance(delta, torch.Tensor) else np.maximum(delta, 0.0)
    return k * cfg.airflow_max_m3s * delta


def policy_loss(u_w: torch.Tensor, temp_c: torch.Tensor, upper_c: torch.Tensor, price: torch.Tensor,
                cfg: PolicyConfig, temp0_c: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 8: energy cost (price * kW / COP)^2 plus squared comfort violations, mean over batch and horizon,
    plus (with ``temp0_c``, the zone temperature at the decision point (B,)) the squared excess of the
    planned cooling over what the airflow limit delivers at each step's starting temperature."""
    cost = price * u_w.abs() / 1000.0 / cfg.cop
    energy = (cost**2).mean()
    comfort = (torch.relu(temp_c - (upper_c - cfg.comfort_margin_c)) ** 2).mean()
    if cfg.lower_c is not None:
        comfort = comfort + (torch.relu(cfg.lower_c - temp_c) ** 2).mean()
    loss = cfg.w_energy * energy + cfg.w_energy_linear * cost.mean() + cfg.w_comfort * comfort
    if temp0_c is not None and cfg.w_actuator > 0:
        start = torch.cat([temp0_c[:, None], temp_c[:, :-1]], dim=1)  # zone temp at each step's start
        excess = torch.relu(u_w.abs() - deliverable_cooling_w(start, cfg)) / 1000.0
        loss = loss + cfg.w_actuator * (excess**2).mean()
    return loss


def train_policy(trained_model: TrainedModel, frame: ReadingsFrame, policy_cfg: PolicyConfig | None = None,
                 progress: Callable[[int, float, float], None] | None = None,
                 init: TrainedPolicy | None = None) -> TrainedPolicy:
    """Train the control law on the training (and validation) days of ``frame`` against the frozen model.

    ``progress(epoch, train_loss, val_loss)``; the validation loss is on the validation days, unaugmented.
    ``init``: a control law (the champion's) to fine-tune for ``fine_tune_epochs`` when its inputs are
    scaled as this model's and its network has this size. The returned policy carries ``evaluation`` =
    evaluate_policy on the test days.
    """
    cfg = fit_actuator(policy_cfg or PolicyConfig(), trained_model, frame)
    if init is not None and (init.model.scalers != trained_model.scalers or init.config.hidden_size != cfg.hidden_size
                             or init.model.model_config != trained_model.model_config):
        init = None
    threads = torch.get_num_threads()
    if trained_model.config.num_threads:
        torch.set_num_threads(trained_model.config.num_threads)  # same reason as TrainConfig.num_threads
    try:
        with shards.threads(trained_model.config.shard_threads):
            return _train_policy(trained_model, frame, cfg, progress, init)
    finally:
        torch.set_num_threads(threads)


def fit_actuator(cfg: PolicyConfig, tm: TrainedModel, frame: ReadingsFrame) -> PolicyConfig:
    """Fill in what the readings say about the actuator: the supply air's rho * cp (if not given) and
    the hard cooling bound u_max (if not given): the larger of the model's training maximum and the
    delivery at full airflow into a zone at the band's unoccupied bound (or the warmest reading)."""
    k = cfg.air_heat_capacity_j_m3k
    if k is None:
        k = air_heat_capacity(frame, tm.config, cfg.supply_temp_c)
    u_max = cfg.u_max_w
    if u_max is None:
        u_max = max(tm.scalers.max_cooling_w, rules.full_airflow_cooling_w(
            frame.zone_temp_c, heat_capacity_j_m3k=k, airflow_max_m3s=cfg.airflow_max_m3s,
            supply_temp_c=cfg.supply_temp_c, upper_c=cfg.unoccupied_upper_c))
    return dataclasses.replace(cfg, air_heat_capacity_j_m3k=float(k), u_max_w=float(u_max))


def _train_policy(tm: TrainedModel, frame: ReadingsFrame, cfg: PolicyConfig,
                  progress: Callable[[int, float, float], None] | None, init: TrainedPolicy | None) -> TrainedPolicy:
    t_setup = time.monotonic()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    mc, sc = tm.model_config, tm.scalers
    split = time_split(frame, tm.config.test_fraction, tm.config.val_fraction)
    feat = build_features(frame, sc)
    h, f = mc.history_steps, mc.horizon_steps
    tr_rows = window_starts(frame, h, f, 0, split.val_start, cfg.stride)
    va_rows = window_starts(frame, h, f, split.val_start, split.test_start, cfg.stride * 2)
    if len(tr_rows) == 0 or len(va_rows) == 0:
        raise ValueError("no complete training/validation window for the policy")
    by_steps = init is not None and cfg.fine_tune_steps is not None
    if by_steps and len(tr_rows) > cfg.fine_tune_windows:  # the fine-tune's pool, over all the training days
        tr_rows = np.sort(rng.choice(tr_rows, size=cfg.fine_tune_windows, replace=False))
    base_w = make_windows(feat, tr_rows, h, f)
    copies = [base_w] + [augment(base_w, cfg, sc.temp_scale_c, sc.solar_scale_w_m2, rng) for _ in range(cfg.n_augment)]
    tr_w = _concat(copies)
    va_w = make_windows(feat, va_rows, h, f)
    net = _build_net(tm, cfg)
    if init is not None:
        net.load_state_dict(init.net.state_dict())
    u_max = cfg.u_max_w or sc.max_cooling_w
    prob = typical_occupancy(frame, 0, split.test_start)
    data = {}
    for name, w in (("train", tr_w), ("val", va_w)):
        up, pr = comfort_and_price(w, cfg)  # the loss: realised occupancy
        if cfg.forecast_inputs:
            w_in, up_in, pr_in = forecast_inputs(w, prob, cfg)
        else:
            w_in, up_in, pr_in = w, up, pr
        x = policy_inputs(w_in, up_in, pr_in, cfg, sc.temp_center_c, sc.temp_scale_c)
        pr = np.where(pr > 1.0, pr * cfg.peak_loss_weight, pr)  # loss price
        data[name] = (_Frozen(tm, w), torch.as_tensor(x, dtype=torch.float32),
                      torch.as_tensor(up, dtype=torch.float32), torch.as_tensor(pr, dtype=torch.float32))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate)
    gen = torch.Generator().manual_seed(cfg.seed)
    frozen, x, up, pr = data["train"]
    n = x.shape[0]
    best, best_state, history = math.inf, None, []
    t0 = time.monotonic()
    setup_s = t0 - t_setup  # windows, augmentation and the frozen model's set-up
    if by_steps:  # "epochs" of fine_tune_eval_steps steps through shuffled passes over the pool
        per_epoch = max(1, cfg.fine_tune_eval_steps)
        n_epochs = -(-cfg.fine_tune_steps // per_epoch)
    else:
        per_epoch = -(-n // cfg.batch_size)
        n_epochs = min(cfg.fine_tune_epochs, cfg.epochs) if init is not None else cfg.epochs
    batches = _batches(n, cfg.batch_size, gen)
    steps = 0
    for epoch in range(1, n_epochs + 1):
        net.train()
        tot, seen = 0.0, 0
        for _ in range(min(per_epoch, cfg.fine_tune_steps - steps) if by_steps else per_epoch):
            idx = next(batches)
            z = net.logits(x[idx])
            u_w = -u_max * torch.sigmoid(z)
            loss = policy_loss(u_w, frozen.temps(idx, u_w), up[idx], pr[idx], cfg, frozen.temp0[idx])
            loss = loss + cfg.logit_penalty * (z**2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(idx)
            seen += len(idx)
            steps += 1
        net.eval()
        vf, vx, vup, vpr = data["val"]
        with torch.no_grad():
            vu = -u_max * net(vx)
            val = float(policy_loss(vu, vf.temps(torch.arange(vx.shape[0]), vu), vup, vpr, cfg, vf.temp0))
        elapsed = time.monotonic() - t0
        history.append({"epoch": epoch, "steps": steps, "train_loss": tot / seen, "val_loss": val,
                        "seconds": elapsed})
        if progress is not None:
            progress(epoch, tot / seen, val)
        if val < best:
            best, best_state = val, copy.deepcopy(net.state_dict())
        if elapsed > cfg.max_train_seconds:
            break
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    tp = TrainedPolicy(net=net, model=tm, config=cfg, history=history, evaluation={})
    t_eval = time.monotonic()
    tp.evaluation = evaluate_policy(tp, frame)
    tp.evaluation["seconds"] = {"setup": round(setup_s, 2), "epochs": round(t_eval - t0, 2),
                                "evaluation": round(time.monotonic() - t_eval, 2)}
    tp.evaluation["steps"] = steps
    return tp


def _batches(n: int, batch_size: int, gen: torch.Generator):
    """Endless batches of indices: shuffled passes over ``n`` windows (one permutation a pass)."""
    while True:
        perm = torch.randperm(n, generator=gen)
        for i in range(0, n, batch_size):
            yield perm[i : i + batch_size]


def _concat(ws: list[Windows]) -> Windows:
    return Windows(**{k: np.concatenate([getattr(w, k) for w in ws], axis=0) for k in ws[0].__dict__})


# --------------------------------------------------------------------------- closed-loop evaluation


def _day_starts(frame: ReadingsFrame, lo: int, h: int, f: int) -> np.ndarray:
    """Decision rows at local midnight in [lo, N) with the history before and 2F rows after (no gap)."""
    hours = frame.local_hour()
    rows = window_starts(frame, h, 2 * f, lo, len(frame))
    return rows[np.isclose(hours[rows], 0.0)]


def simulate_closed_loop(tm: TrainedModel, frame: ReadingsFrame, starts: np.ndarray, controller: str,
                         policy: TrainedPolicy | None = None, cfg: PolicyConfig | None = None,
                         prob: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Run ``controller`` ("policy", "baseline", "off") for F steps from each start on the frozen model.

    The plant and the KPIs' comfort band use the realised occupancy; with ``prob`` (typical-day occupancy
    per slot) and ``cfg.forecast_inputs`` the policy sees the served inputs (forecast_inputs), else the truth.
    Returns arrays (D, F): temp_c, u_w, upper_c, price, hour (interval start).
    """
    cfg = cfg or (policy.config if policy is not None else PolicyConfig())
    mc, sc = tm.model_config, tm.scalers
    h, f = mc.history_steps, mc.horizon_steps
    feat = build_features(frame, sc)
    m64 = M.as_float64(tm.model)
    d = len(starts)
    temp = np.zeros((d, h + f))
    u = np.zeros((d, h + f))
    w0 = make_windows(feat, starts, h, f)
    temp[:, :h], u[:, :h] = w0.hist_temp, w0.hist_u
    on = w0.hist_u[:, -1] < 0
    fraction = torch_fraction(policy.net) if policy is not None else None
    out = {k: np.zeros((d, f)) for k in ("temp_c", "u_w", "upper_c", "price", "hour")}
    for s in range(f):
        w = make_windows(feat, starts + s, h, f)
        w.hist_temp, w.hist_u = temp[:, s : s + h].copy(), u[:, s : s + h].copy()
        upper, price = comfort_and_price(w, cfg)
        t_now = sc.t_inv(w.hist_temp[:, -1])
        if controller == "policy":
            assert policy is not None
            # The plan's first step only: its predicted temperatures (a whole-horizon run of the model) are
            # not needed here, the plant below predicts the step.
            w_in, upper_in, price_in = (forecast_inputs(w, prob, cfg) if prob is not None and cfg.forecast_inputs
                                        else (w, None, None))
            plan_w, _ = plan_windows_with(w_in, policy.config, policy.model.scalers, policy.u_max_w, fraction=fraction,
                                          predict=lambda _w: None, upper_c=upper_in, price=price_in)
            u_w = plan_w[:, 0]
        elif controller == "baseline":
            sp = upper[:, 0]
            on = np.where(t_now > sp + cfg.deadband_c / 2, True, np.where(t_now < sp - cfg.deadband_c / 2, False, on))
            u_w = np.where(on, -deliverable_cooling_w(t_now, cfg), 0.0)
        elif controller == "off":
            u_w = np.zeros(d)
        else:
            raise ValueError(f"unknown controller {controller!r}; valid: baseline, off, policy")
        u_w = np.maximum(u_w, -deliverable_cooling_w(t_now, cfg))  # what the airflow limit delivers
        # The plant's next step: the model over a one-step horizon (its decoder is causal, so the first
        # step is the one of the whole horizon; a sixth of the time of the 96-step prediction).
        step = Windows(**{**w.__dict__, "fut_ext": w.fut_ext[:, :1], "fut_int": w.fut_int[:, :1],
                          "fut_u": sc.u(u_w)[:, None], "target": w.target[:, :1]})
        nxt = M.predict_scaled(m64, step)[:, 0]
        temp[:, h + s], u[:, h + s] = nxt, sc.u(u_w)
        out["temp_c"][:, s] = sc.t_inv(nxt)
        out["u_w"][:, s] = u_w
        out["upper_c"][:, s] = upper[:, 0]
        out["price"][:, s] = price[:, 0]
        out["hour"][:, s] = _future_hours(w)[:, 0]
    return out


def kpis(sim: dict[str, np.ndarray], cfg: PolicyConfig) -> dict[str, float]:
    """Comfort and power KPIs of a closed-loop run (BOPTEST-style units)."""
    over = np.maximum(0.0, sim["temp_c"] - sim["upper_c"])
    occupied = sim["upper_c"] <= cfg.occupied_upper_c
    hour = sim["hour"]
    peak = (hour >= cfg.peak_start_h) & (hour < cfg.peak_end_h)
    pre = (hour >= cfg.peak_start_h - 3) & (hour < cfg.peak_start_h)
    cool = -np.minimum(sim["u_w"], 0.0)
    return {
        "violation_ch": float(over.sum() * STEP_HOURS),
        "violation_occupied_ch": float((over * occupied).sum() * STEP_HOURS),
        "cooling_kwh": float(cool.sum() * STEP_HOURS / 1000.0),
        "peak_mean_cooling_w": float(cool[peak].mean()) if peak.any() else 0.0,
        "peak_max_cooling_w": float(cool[peak].max()) if peak.any() else 0.0,
        # mean over days of the day's highest cooling power in the peak window (the demo report's "peak")
        "peak_daily_max_cooling_w": float(np.where(peak, cool, 0.0).max(axis=1).mean()) if peak.any() else 0.0,
        "precool_mean_cooling_w": float(cool[pre].mean()) if pre.any() else 0.0,
        "cost": float((sim["price"] * cool).sum() * STEP_HOURS / 1000.0 / cfg.cop),
    }


def evaluate_policy(tp: TrainedPolicy, frame: ReadingsFrame) -> dict:
    """Closed-loop KPIs on the frozen model over the test days (the newest ``config.eval_days`` of them):
    policy vs baseline on-off vs HVAC off."""
    tm = tp.model
    mc = tm.model_config
    split = time_split(frame, tm.config.test_fraction, tm.config.val_fraction)
    starts = _day_starts(frame, split.test_start, mc.history_steps, mc.horizon_steps)
    if tp.config.eval_days is not None:
        starts = starts[-tp.config.eval_days:] if tp.config.eval_days > 0 else starts[:0]
    if len(starts) == 0:
        return {"days": 0, "note": "no complete test day with a horizon of forecasts after it"}
    res: dict = {"days": int(len(starts)), "first_day": frame.iso(int(starts[0]))}
    prob = typical_occupancy(frame, 0, split.test_start)
    for name in ("policy", "baseline", "off"):
        res[name] = kpis(simulate_closed_loop(tm, frame, starts, name, tp, tp.config, prob), tp.config)
    b, p = res["baseline"]["peak_mean_cooling_w"], res["policy"]["peak_mean_cooling_w"]
    res["peak_reduction_pct"] = float(100.0 * (1 - p / b)) if b > 0 else 0.0
    return res
