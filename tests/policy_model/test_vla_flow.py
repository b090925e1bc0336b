"""Rectified flow: the loss's interpolation convention and the Euler sampler."""

from __future__ import annotations

import torch
from cosfly_policy.models.cosfly_vla.action_expert import euler_sample
from cosfly_policy.models.cosfly_vla.losses import flow_matching_loss
from torch import nn
from vla_helpers import torch as _torch  # noqa: F401  (sets one thread)


def test_oracle_velocity_of_a_point_mass_has_zero_loss_and_euler_lands_on_it():
    c = torch.tensor([[1.5, -0.5]])
    x1 = c.expand(64, -1)

    def oracle(x_t, t):  # the exact field of x_t = (1-t) x0 + t c with target c - x0
        return (c - x_t) / (1 - t[:, None])

    gen = torch.Generator().manual_seed(0)
    assert float(flow_matching_loss(oracle, x1, gen).max()) < 1e-8
    x0 = torch.randn(64, 2, generator=gen)
    assert torch.allclose(euler_sample(oracle, x0, 8), x1, atol=1e-5)
    # a velocity that ignores x_t is penalised
    assert float(flow_matching_loss(lambda x, t: torch.zeros_like(x), x1, gen).mean()) > 1.0


def _train_velocity_net(sample_x1, steps: int = 1500, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(2, 64), nn.SiLU(), nn.Linear(64, 64), nn.SiLU(), nn.Linear(64, 1))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(seed)

    def velocity(x, t):
        return net(torch.cat([x, t[:, None]], 1))

    for _ in range(steps):
        loss = flow_matching_loss(velocity, sample_x1(256, gen), gen).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return velocity


def test_flow_and_8_euler_steps_recover_a_shifted_gaussian():
    velocity = _train_velocity_net(lambda n, g: 3.0 + 0.5 * torch.randn(n, 1, generator=g))
    with torch.no_grad():
        x = euler_sample(
            velocity, torch.randn(4000, 1, generator=torch.Generator().manual_seed(1)), 8
        )
    assert abs(float(x.mean()) - 3.0) < 0.1
    assert abs(float(x.std()) - 0.5) < 0.1


def test_flow_recovers_both_modes_of_a_mixture():
    def mixture(n, g):
        sign = torch.where(torch.rand(n, 1, generator=g) < 0.5, -1.0, 1.0)
        return sign * 2.0 + 0.3 * torch.randn(n, 1, generator=g)

    velocity = _train_velocity_net(mixture, steps=2000)
    with torch.no_grad():
        x = euler_sample(
            velocity, torch.randn(4000, 1, generator=torch.Generator().manual_seed(1)), 8
        )
    right = x[x > 0]
    assert 0.4 < right.numel() / x.numel() < 0.6
    # 8 Euler steps pull the modes slightly together (about 0.25 here, 0.13 with 32 steps);
    # the samples still concentrate around the two modes, not in between.
    assert float(((x.abs() - 2.0).abs() < 0.75).float().mean()) > 0.85
    assert abs(float(right.mean()) - 2.0) < 0.4
    assert abs(float(x[x < 0].mean()) + 2.0) < 0.4
