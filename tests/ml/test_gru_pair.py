"""ModNN's forward runs each module pair of GRUs as one recurrence (models.gru_pair): the same outputs and
gradients as the four GRUs run one by one."""

from __future__ import annotations

import torch
from torch import nn

from service.ml.models import ModelConfig, ModNN


def separate_forward(m: ModNN, hist_ext, hist_int, hist_temp, hist_u, fut_ext, fut_int, fut_u):
    """ModNN.forward with every GRU run on its own (the definition gru_pair must reproduce)."""
    hx = torch.cat([hist_ext, hist_temp[..., None], hist_u[..., None]], dim=-1)
    hi = torch.cat([hist_int, hist_temp[..., None], hist_u[..., None]], dim=-1)
    _, he = m.enc_ext(hx[:, :-1])
    _, hn = m.enc_int(hi[:, :-1])
    he = m.cur_ext(hx[:, -1], he[0])
    hn = m.cur_int(hi[:, -1], hn[0])
    oe, _ = m.dec_ext(fut_ext, he[None])
    on, _ = m.dec_int(fut_int, hn[None])
    q_ext, q_int = nn.functional.softplus(m.head_ext(oe)), nn.functional.softplus(m.head_int(on))
    q = q_ext + q_int + fut_u[..., None] * m.hvac_w()
    d_temp = (q * m.balance_b()).sum(-1)
    temp0 = hist_temp[:, -1]
    mass = m.mass0(he)[:, 0] + temp0
    return m._integrate(temp0, fut_ext[..., 0], d_temp, mass, nn.functional.softplus(m.head_mass(oe)[..., 0]))


def test_the_paired_grus_equal_the_four_gru_passes_and_their_gradients() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(history_steps=12, horizon_steps=20)
    assert cfg.envelope_nodes == 2 and cfg.nonnegative_gains  # the path separate_forward spells out
    m = ModNN(cfg).double()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.3 * torch.randn_like(p))
    b, hs, f = 5, cfg.history_steps, cfg.horizon_steps
    x = {"hist_ext": torch.randn(b, hs, 4, dtype=torch.float64), "hist_int": torch.randn(b, hs, 3, dtype=torch.float64),
         "hist_temp": torch.randn(b, hs, dtype=torch.float64), "hist_u": -torch.rand(b, hs, dtype=torch.float64),
         "fut_ext": torch.randn(b, f, 4, dtype=torch.float64), "fut_int": torch.randn(b, f, 3, dtype=torch.float64),
         "fut_u": -torch.rand(b, f, dtype=torch.float64)}
    y = m(**x)
    ref = separate_forward(m, **x)
    assert torch.allclose(y, ref, rtol=0, atol=1e-12)
    grads = torch.autograd.grad(y.square().sum(), list(m.parameters()), allow_unused=True)
    ref_grads = torch.autograd.grad(ref.square().sum(), list(m.parameters()), allow_unused=True)
    for (name, _), g, r in zip(m.named_parameters(), grads, ref_grads, strict=True):
        assert (g is None) == (r is None), name
        if g is not None:
            assert torch.allclose(g, r, rtol=1e-10, atol=1e-12), name
