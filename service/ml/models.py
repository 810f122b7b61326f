"""ModNN (paper section 2.2) and the unconstrained seq2seq LSTM baseline. Imports torch only.

Both models work in scaled units (see service.ml.data.Scalers): temperatures
``(T - 20) / 10``, HVAC power ``u / u_scale_w`` (0 W -> 0), and take the same
inputs::

    hist_ext  (B, H, 4)  outdoor temp, solar, sin/cos hour  (measured history, t0-H+1 .. t0)
    hist_int  (B, H, 3)  occupancy, sin/cos hour
    hist_temp (B, H)     measured zone temp; hist_temp[:, -1] is T0 at the decision point
    hist_u    (B, H)     measured HVAC power
    fut_ext   (B, F, 4)  disturbances over the horizon t0+1 .. t0+F
    fut_int   (B, F, 3)
    fut_u     (B, F)     HVAC power over the horizon (measured or planned)
    -> temp   (B, F)     predicted zone temp t0+1 .. t0+F

ModNN's whole-horizon guarantee. The decoder GRUs roll over future
disturbances only; predicted temperature never feeds a learned module. The
temperature update is

    T_k = T_{k-1} + a_out (Tout_k - T_{k-1}) + a_am (M_{k-1} - T_{k-1})
          + b . (q_ext_k + q_int_k + W_h * u_k)
    M_k = M_{k-1} + a_ma (T_{k-1} - M_{k-1}) + a_mo (Tout_k - M_{k-1}) + q_mass_k

(an optional linear envelope, ``envelope_nodes`` 0, 1 or 2: a positive RC
network with a hidden mass temperature M whose initial value comes from the
encoder), with the rates in (0, max) via sigmoids so the state matrix A is
elementwise >= 0 with a positive diagonal, and b > 0, W_h > 0 elementwise
(exp + floor, no clamping, no ReLU). Hence T is affine in u and

    dT_k / du_j = (A^(k - j))_00 * (b . W_h) > 0   for j <= k,   = 0 for j > k,

for ANY weights and inputs. Because every u-dependent operation is a
composition of non-decreasing operations (products with positive constants,
sums), the computed prediction is monotone in u even in floating point, so
TRV is exactly 0 without a tolerance (tests/ml/test_guarantee.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn

from service.ml.layout import ENCODER_EXTRAS, ENVELOPE_RATES, EXT_OUTDOOR, INIT_ENVELOPE_RATES, N_EXT, N_INT

_POS_FLOOR = 1e-6  # added to exp(raw) so positivity is strict even if exp underflows
_INIT_RATES = INIT_ENVELOPE_RATES  # initial a_out, a_am, a_ma, a_mo per step (layout.ENVELOPE_RATES)


def _pair_weights(a: nn.GRU, b: nn.GRU) -> list[torch.Tensor]:
    """The flat weights of one GRU that is ``a`` on the first inputs and ``b`` on the rest, with the
    hidden state [h_a, h_b]: per gate (r, z, n) block-diagonal, exact zeros elsewhere, built from (and
    differentiable in) a's and b's own weights, so the parameters and checkpoints stay the two GRUs'."""
    h = a.hidden_size

    def gates(wa: torch.Tensor, wb: torch.Tensor) -> torch.Tensor:
        return torch.cat([torch.block_diag(wa[k * h:(k + 1) * h], wb[k * h:(k + 1) * h]) for k in range(3)])

    def bias(ba: torch.Tensor, bb: torch.Tensor) -> torch.Tensor:
        return torch.cat([torch.cat([ba[k * h:(k + 1) * h], bb[k * h:(k + 1) * h]]) for k in range(3)])

    return [gates(a.weight_ih_l0, b.weight_ih_l0), gates(a.weight_hh_l0, b.weight_hh_l0),
            bias(a.bias_ih_l0, b.bias_ih_l0), bias(a.bias_hh_l0, b.bias_hh_l0)]


def gru_pair(a: nn.GRU, b: nn.GRU, x: torch.Tensor, h0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Run GRUs ``a`` and ``b`` (batch first, one layer) as one: ``x`` = [a's inputs, b's inputs] on the
    last axis, ``h0`` = (1, B, 2h) [a's, b's]; returns (outputs (B, T, 2h), last state (1, B, 2h)), each
    half exactly its own GRU's (up to the summation order of the products). One recurrence instead of
    two halves the per-step work of the training's backward and forward passes on a CPU."""
    return torch._VF.gru(x, h0, _pair_weights(a, b), True, 1, 0.0, a.training, False, True)


@dataclass
class ModelConfig:
    """Architecture hyperparameters (both kinds read the fields they need)."""

    history_steps: int = 48  # encoder window, 15-min steps (paper: 48 = 12 h)
    horizon_steps: int = 96  # decoder horizon, 15-min steps (paper: 96 = 24 h)
    hidden_size: int = 24  # ModNN: GRU hidden size of the external and internal modules
    latent_size: int = 8  # ModNN: dimension of the latent heat fluxes q_ext, q_int, q_hvac
    envelope_nodes: int = 2  # ModNN: linear envelope states: 0 none, 1 air (a (Tout - T)), 2 air + mass
    max_envelope_rate: float = 0.1  # ModNN: bound of the outdoor and mass-side coupling rates per step
    # ModNN: bound of the air <- mass coupling rate per step (diag of A >= 0.3); the EnergyPlus house
    # gives back about half of a one-step HVAC impulse in the next step, so the bound must exceed that.
    max_mass_rate: float = 0.6
    # ModNN: solar/internal/mass heat fluxes >= 0 (softplus); heat leaves only through the envelope
    # term and the HVAC. Without it the disturbance modules learn the controller's mean cooling
    # (closed-loop data) and the HVAC gain comes out too small (docs/models.md).
    nonnegative_gains: bool = True
    init_hvac_gain: float = 0.02  # ModNN: initial b.W_h, scaled-temp per scaled-u per step (TrainConfig.linear_prior
    # replaces it by the training data's least-squares estimate)
    lstm_hidden_size: int = 48  # LSTM: hidden size of encoder and decoder
    lstm_layers: int = 1  # LSTM: stacked layers

    def __post_init__(self) -> None:
        assert self.history_steps >= 2, "history_steps must be >= 2 (encoder + current cell)"
        assert self.horizon_steps >= 1, "horizon_steps must be >= 1"
        assert self.envelope_nodes in (0, 1, 2), "envelope_nodes must be 0, 1 or 2"
        assert 0 < self.max_envelope_rate and 0 < self.max_mass_rate, "envelope rates must be > 0"
        assert self.max_envelope_rate + self.max_mass_rate < 1 and 2 * self.max_envelope_rate < 1, (
            "envelope rate bounds must keep the diagonal of A positive")
        assert self.init_hvac_gain > 0, "init_hvac_gain must be > 0"


class ModNNLatent(NamedTuple):
    """What ModNN.encode computes from the history and the horizon's disturbances (scaled units)."""

    q_free: torch.Tensor  # (B, F, L) the latent heat fluxes of the disturbances, outside + inside
    temp0: torch.Tensor  # (B,) the measured zone temperature at the decision point
    tout: torch.Tensor  # (B, F) the outdoor temperature over the horizon
    mass: torch.Tensor | None  # (B,) the mass node's initial temperature (2-node envelope)
    mass_drive: torch.Tensor | None  # (B, F) the heat flux into the mass (2-node envelope)


class ModNN(nn.Module):
    """Modularised encoder / current cell / decoder network with positive HVAC and heat-balance modules."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        h, lat = cfg.hidden_size, cfg.latent_size
        n_extra = len(ENCODER_EXTRAS)  # the measured zone temp and HVAC power
        # Encoder: history of each module's disturbances plus the measured T and u (thermal inertia;
        # layout.ENCODER_EXTRAS).
        self.enc_ext = nn.GRU(N_EXT + n_extra, h, batch_first=True)
        self.enc_int = nn.GRU(N_INT + n_extra, h, batch_first=True)
        # Current cell: folds the measurement at the decision point into the latent state (paper Fig. 2).
        self.cur_ext = nn.GRUCell(N_EXT + n_extra, h)
        self.cur_int = nn.GRUCell(N_INT + n_extra, h)
        # Decoder: future disturbances only (no predicted T: keeps dT/du >= 0 over the horizon).
        self.dec_ext = nn.GRU(N_EXT, h, batch_first=True)
        self.dec_int = nn.GRU(N_INT, h, batch_first=True)
        self.head_ext = nn.Linear(h, lat)  # latent heat flux from outside (envelope, solar)
        self.head_int = nn.Linear(h, lat)  # latent heat flux from inside (people, equipment, lights)
        # HVAC module: q_hvac = W_h * u, W_h > 0, no bias (0 W -> no heat flux).
        # Heat balance: dT = b . q_all, b > 0, no ReLU (paper Eq. 3).
        per = math.sqrt(cfg.init_hvac_gain / lat)
        self.log_hvac_w = nn.Parameter(torch.full((lat,), math.log(per)))
        self.log_balance_b = nn.Parameter(torch.full((lat,), math.log(per)))
        # Linear envelope rates (per step) through sigmoids, in the order of layout.ENVELOPE_RATES.
        init = [_INIT_RATES[0] / cfg.max_envelope_rate, _INIT_RATES[1] / cfg.max_mass_rate,
                _INIT_RATES[2] / cfg.max_envelope_rate, _INIT_RATES[3] / cfg.max_envelope_rate]
        self.envelope_raw = nn.Parameter(torch.tensor([math.log(p / (1 - p)) for p in init]))
        if cfg.envelope_nodes == 2:
            self.mass0 = nn.Linear(h, 1)  # initial mass temperature offset from the encoder state
            self.head_mass = nn.Linear(h, 1)  # heat flux into the mass (absorbed solar), from disturbances only
        if cfg.nonnegative_gains:
            # Start the softplus gains small (~0.05 degC per step in all): with softplus(0) the initial
            # prediction drifts by ~3 degC per step and the first epochs are wasted.
            for head in (self.head_ext, self.head_int, getattr(self, "head_mass", None)):
                if head is not None:
                    nn.init.constant_(head.bias, -5.0)

    @torch.no_grad()
    def init_linear_prior(self, hvac_gain: float, air_mass_rate: float | None = None) -> None:
        """Set the initial one-step HVAC gain b.W_h (scaled temp per scaled u per step, > 0) and, with the
        2-node envelope, the initial air <- mass rate a_am (clipped into (0, 0.95 max_mass_rate)).

        Only initial values: the sign structure (exp, sigmoid) is unchanged, so the guarantee holds.
        """
        assert math.isfinite(hvac_gain) and hvac_gain > 0, "hvac_gain must be finite and > 0"
        per = math.log(math.sqrt(hvac_gain / self.cfg.latent_size))
        self.log_hvac_w.fill_(per)
        self.log_balance_b.fill_(per)
        if air_mass_rate is not None and self.cfg.envelope_nodes == 2 and math.isfinite(air_mass_rate):
            p = min(max(air_mass_rate / self.cfg.max_mass_rate, 0.01), 0.95)
            self.envelope_raw[1] = math.log(p / (1 - p))

    def init_envelope_rates(self) -> dict[str, float]:
        """The initial values of the envelope rates per step (before training), by name."""
        return dict(zip(ENVELOPE_RATES, _INIT_RATES, strict=True))

    def hvac_w(self) -> torch.Tensor:
        return torch.exp(self.log_hvac_w) + _POS_FLOOR  # (L,) > 0

    def balance_b(self) -> torch.Tensor:
        return torch.exp(self.log_balance_b) + _POS_FLOOR  # (L,) > 0

    def envelope(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Return (A, a_out, a_mo): the nonnegative state matrix (n, n) of the linear envelope
        (state 0 = zone air, 1 = mass) and the outdoor coupling rates of air and mass per step.

        1 node: A = [[1 - a_out]]. 2 nodes: A = [[1 - a_out - a_am, a_am], [a_ma, 1 - a_ma - a_mo]].
        Each rate is max_rate * sigmoid(raw), so every entry of A is >= 0 and its diagonal
        >= 1 - max_envelope_rate - max_mass_rate (0.3 by default) > 0.
        """
        n = self.cfg.envelope_nodes
        r = torch.sigmoid(self.envelope_raw)
        zero = torch.zeros((), dtype=r.dtype)
        if n == 0:
            return torch.ones((1, 1), dtype=r.dtype), zero, zero
        a_out = self.cfg.max_envelope_rate * r[0]
        if n == 1:
            return (1 - a_out).reshape(1, 1), a_out, zero
        a_am = self.cfg.max_mass_rate * r[1]  # air <- mass coupling per step
        a_ma = self.cfg.max_envelope_rate * r[2]  # mass <- air coupling per step
        a_mo = self.cfg.max_envelope_rate * r[3]  # mass <- outdoor per step
        a = torch.stack([torch.stack([1 - a_out - a_am, a_am]), torch.stack([a_ma, 1 - a_ma - a_mo])])
        return a, a_out, a_mo

    def forward(self, hist_ext, hist_int, hist_temp, hist_u, fut_ext, fut_int, fut_u):
        return self.decode(self.encode(hist_ext, hist_int, hist_temp, hist_u, fut_ext, fut_int), fut_u)

    def encode(self, hist_ext, hist_int, hist_temp, hist_u, fut_ext, fut_int) -> ModNNLatent:
        """The part of forward() that does not depend on the horizon's HVAC power: the GRUs and the
        disturbance heads. decode(encode(...), fut_u) is forward(), operation for operation, so the
        evaluation runs this once for several HVAC sequences (metrics.predict_scaled_many)."""
        hx = torch.cat([hist_ext, hist_temp[..., None], hist_u[..., None]], dim=-1)  # (B, H, 6)
        hi = torch.cat([hist_int, hist_temp[..., None], hist_u[..., None]], dim=-1)  # (B, H, 5)
        h = self.cfg.hidden_size
        zero = torch.zeros(1, hx.shape[0], 2 * h, dtype=hx.dtype)
        _, henc = gru_pair(self.enc_ext, self.enc_int, torch.cat([hx[:, :-1], hi[:, :-1]], dim=-1), zero)
        he = self.cur_ext(hx[:, -1], henc[0, :, :h])  # (B, h)
        hn = self.cur_int(hi[:, -1], henc[0, :, h:])
        o, _ = gru_pair(self.dec_ext, self.dec_int, torch.cat([fut_ext, fut_int], dim=-1),
                        torch.cat([he, hn], dim=-1)[None])  # (B, F, 2h)
        oe, on = o[..., :h], o[..., h:]
        q_ext, q_int = self.head_ext(oe), self.head_int(on)  # (B, F, L) latent heat fluxes
        if self.cfg.nonnegative_gains:
            q_ext, q_int = nn.functional.softplus(q_ext), nn.functional.softplus(q_int)
        temp0 = hist_temp[:, -1]
        mass = self.mass0(he)[:, 0] + temp0 if self.cfg.envelope_nodes == 2 else None  # (B,) from history only
        mass_drive = None
        if self.cfg.envelope_nodes == 2:
            mass_drive = self.head_mass(oe)[..., 0]  # (B, F)
            if self.cfg.nonnegative_gains:
                mass_drive = nn.functional.softplus(mass_drive)
        return ModNNLatent(q_free=q_ext + q_int, temp0=temp0, tout=fut_ext[..., EXT_OUTDOOR], mass=mass,
                           mass_drive=mass_drive)

    def decode(self, lat: ModNNLatent, fut_u: torch.Tensor) -> torch.Tensor:
        """(B, F) scaled zone temperatures under the horizon's HVAC power ``fut_u``: the HVAC module, the
        heat balance and the envelope (the only path from u, through positive constants)."""
        q = lat.q_free + fut_u[..., None] * self.hvac_w()  # (B, F, L)
        d_temp = (q * self.balance_b()).sum(-1)  # (B, F) scaled degC per step
        return self._integrate(lat.temp0, lat.tout, d_temp, lat.mass, lat.mass_drive)

    def response_matrices(self, horizon: int, dtype: torch.dtype = torch.float64) -> EnvelopeResponse:
        """The linear envelope's lower-triangular impulse responses over ``horizon`` steps (see _integrate).

        They depend on the envelope rates only, not on the inputs: an evaluation copy whose weights no
        longer change can build them once and reuse them (service.ml.serving); forward() builds them
        per call, so training differentiates through them. All entries are >= 0 (products of A >= 0).
        """
        a, a_out, a_mo = (t.to(dtype) for t in self.envelope())
        n = a.shape[0]
        pows = [torch.eye(n, dtype=a.dtype)]
        for _ in range(horizon):
            pows.append(a @ pows[-1])
        p = torch.stack(pows)  # (F+1, n, n) A^0 .. A^F
        k = torch.arange(horizon)
        lag = k[:, None] - k[None, :]  # (F, F) i - j
        lower = lag >= 0
        lag = lag.clamp(min=0)
        zero = torch.zeros((), dtype=a.dtype)
        m_air = torch.where(lower, p[lag, 0, 0], zero)  # (F, F) response of air to the air drive
        m_mass = torch.where(lower, p[lag, 0, 1], zero) if n == 2 else None  # response of air to the mass drive
        return EnvelopeResponse(m_air=m_air, m_mass=m_mass, free=p[1:, 0, :], a_out=a_out, a_mo=a_mo)

    def _integrate(self, temp0, tout, d_temp, mass0, mass_drive, response: EnvelopeResponse | None = None):
        """x_k = A x_{k-1} + drive_k, T = x[0], as lower-triangular products (exact zeros above the diagonal).

        Air drive: a_out * Tout_k + dT_k; mass drive: a_mo * Tout_k + q_mass_k. With A >= 0 the
        impulse response (A^(k-j))_00 of dT_j on T_k is > 0 (diagonal of A > 0). ``response``: the
        matrices of response_matrices(F, d_temp.dtype) if already built (the same values).
        """
        r = response if response is not None else self.response_matrices(d_temp.shape[1], d_temp.dtype)
        air = (r.a_out * tout + d_temp) @ r.m_air.T  # (B, F)
        if r.m_mass is None:
            return temp0[:, None] * r.free[:, 0] + air
        x0 = torch.stack([temp0, mass0], dim=1)  # (B, 2)
        free = x0 @ r.free.T  # (B, F) (A^(i+1) x0)_0
        return free + air + (r.a_mo * tout + mass_drive) @ r.m_mass.T


@dataclass
class EnvelopeResponse:
    """ModNN's envelope over a horizon: T = free x0 + m_air (a_out Tout + dT) + m_mass (a_mo Tout + q_mass)."""

    m_air: torch.Tensor  # (F, F) lower triangular, (A^(i-j))_00
    m_mass: torch.Tensor | None  # (F, F) lower triangular, (A^(i-j))_01; None without the mass node
    free: torch.Tensor  # (F, n) row i = (A^(i+1))_0,: (the initial state's response)
    a_out: torch.Tensor  # () outdoor coupling of the air per step
    a_mo: torch.Tensor  # () outdoor coupling of the mass per step


class Seq2SeqLSTM(nn.Module):
    """Unconstrained encoder-decoder LSTM with the same inputs (paper's baseline): nothing constrains dT/du."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        n_dist = N_EXT + 1  # ext features + occupancy (time of day appears once)
        self.enc = nn.LSTM(n_dist + 2, cfg.lstm_hidden_size, num_layers=cfg.lstm_layers, batch_first=True)
        self.dec = nn.LSTM(n_dist + 1, cfg.lstm_hidden_size, num_layers=cfg.lstm_layers, batch_first=True)
        self.head = nn.Linear(cfg.lstm_hidden_size, 1)
        # Start as persistence (T_k = T0): the cumulative sum over 96 steps otherwise starts with huge errors.
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, hist_ext, hist_int, hist_temp, hist_u, fut_ext, fut_int, fut_u):
        hx = torch.cat([hist_ext, hist_int[..., :1], hist_temp[..., None], hist_u[..., None]], dim=-1)
        _, state = self.enc(hx)  # history incl. measured T and u
        fx = torch.cat([fut_ext, fut_int[..., :1], fut_u[..., None]], dim=-1)  # (B, F, 6)
        out, _ = self.dec(fx, state)  # (B, F, hidden)
        d_temp = self.head(out)[..., 0]  # (B, F)
        return hist_temp[:, -1:] + torch.cumsum(d_temp, dim=1)


MODEL_KINDS: dict[str, type[nn.Module]] = {"modnn": ModNN, "lstm": Seq2SeqLSTM}


def build_model(kind: str, cfg: ModelConfig) -> nn.Module:
    """Build a model of ``kind`` (one of MODEL_KINDS)."""
    try:
        cls = MODEL_KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown model kind {kind!r}; valid kinds: {', '.join(sorted(MODEL_KINDS))}") from None
    return cls(cfg)
