"""The DiT rectified-flow action expert Psi^act (paper section 4.2, eq. flow).

A velocity field v(x_t, t | z_act) over normalised action chunks x in R^{H_a x 4}: each
block is adaLN-Zero modulated (DiT) by c = emb(t) + W mean(z_act), self-attends over the
H_a action tokens, cross-attends to the whole connector span z_act and runs an MLP.
Training regresses x1 - x0 at x_t = (1 - t) x0 + t x1 (losses.flow_matching_loss);
inference integrates dx/dt = v from x0 ~ N(0, I) at t = 0 to t = 1 with explicit Euler.

With ``direct_pool`` > 0 the global condition c also gets an MLP of the decision's direct
features (``direct_features``: the newest frame pooled to a coarse grey grid and the state
rows), a path around the backbone; its last layer starts at zero, so a checkpoint carried
over to it answers as before.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from cosfly_policy.models.cosfly_vla.configuration import ActionExpertConfig

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def euler_sample(velocity: VelocityFn, x0: torch.Tensor, steps: int) -> torch.Tensor:
    """Integrate dx/dt = velocity(x, t) from t=0 (x0) to t=1 with ``steps`` Euler steps."""
    x, dt = x0, 1.0 / steps
    for i in range(steps):
        t = torch.full((x.shape[0],), i * dt, dtype=x.dtype, device=x.device)
        x = x + dt * velocity(x, t)
    return x


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """(B,) flow times in [0, 1] -> (B, dim) sinusoidal features (t scaled by 1000 as DiT)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device) / half)
    args = 1000.0 * t[:, None].float() * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], -1)


def direct_features(
    frames: torch.Tensor, state: torch.Tensor, pool: int, scene: torch.Tensor | None = None
) -> torch.Tensor:
    """frames (B, K, 3, h, w) in [0, 1], state (B, K, S) [, scene (B, C)] ->
    (B, (h // pool) (w // pool) + K S [+ C]): the newest frame in grey, mean-pooled over
    pool x pool blocks and centred, the state rows flattened, then the scene readings."""
    grey = frames[:, -1].mean(1, keepdim=True)  # (B, 1, h, w)
    pooled = F.avg_pool2d(grey, pool).flatten(1)  # floor: the remainder rows are dropped
    parts = [2.0 * pooled - 1.0, state.flatten(1)]
    return torch.cat(parts if scene is None else [*parts, scene.to(pooled.dtype)], 1)


def direct_size(
    frame_size: tuple[int, int], frames: int, state_size: int, pool: int, scene_size: int = 0
) -> int:
    """The width of ``direct_features``; 0 without the path (pool 0)."""
    if pool <= 0:
        return 0
    h, w = frame_size
    return (h // pool) * (w // pool) + frames * state_size + scene_size


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class _Heads(nn.Module):
    def __init__(self, heads: int) -> None:
        super().__init__()
        self.heads = heads

    def split(self, x: torch.Tensor) -> torch.Tensor:  # (B, L, d) -> (B, h, L, d/h)
        b, n, d = x.shape
        return x.view(b, n, self.heads, d // self.heads).transpose(1, 2)

    @staticmethod
    def merge(x: torch.Tensor) -> torch.Tensor:  # (B, h, L, d/h) -> (B, L, d)
        b, h, n, hd = x.shape
        return x.transpose(1, 2).reshape(b, n, h * hd)


class DiTBlock(_Heads):
    def __init__(self, d: int, heads: int, mlp_ratio: float) -> None:
        super().__init__(heads)
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(d, 3 * d)
        self.attn_out = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.cross_q = nn.Linear(d, d)
        self.cross_kv = nn.Linear(d, 2 * d)
        self.cross_out = nn.Linear(d, d)
        self.norm3 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        hidden = int(d * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(d, hidden), nn.GELU("tanh"), nn.Linear(hidden, d))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 9 * d))
        nn.init.zeros_(self.ada[1].weight)  # adaLN-Zero: every block starts as identity
        nn.init.zeros_(self.ada[1].bias)

    def memory_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, M, d) projected span -> cross-attention keys and values (B, h, M, d/h)."""
        k, v = self.cross_kv(memory).chunk(2, -1)
        return self.split(k), self.split(v)

    def forward(self, x, cond, kv):
        """x (B, H_a, d), cond (B, d), kv from ``memory_kv`` -> (B, H_a, d)."""
        s1, c1, g1, s2, c2, g2, s3, c3, g3 = self.ada(cond).chunk(9, -1)
        q, k, v = self.qkv(_modulate(self.norm1(x), s1, c1)).chunk(3, -1)
        a = F.scaled_dot_product_attention(self.split(q), self.split(k), self.split(v))
        x = x + g1[:, None] * self.attn_out(self.merge(a))
        q = self.split(self.cross_q(_modulate(self.norm2(x), s2, c2)))
        a = F.scaled_dot_product_attention(q, *kv)
        x = x + g2[:, None] * self.cross_out(self.merge(a))
        return x + g3[:, None] * self.mlp(_modulate(self.norm3(x), s3, c3))


class ActionExpert(nn.Module):
    def __init__(self, cond_size: int, cfg: ActionExpertConfig, direct_size: int = 0) -> None:
        super().__init__()
        d = cfg.hidden_size
        self.cfg = cfg
        self.in_proj = nn.Linear(cfg.action_dim, d)
        self.pos = nn.Parameter(torch.zeros(cfg.horizon, d))
        nn.init.normal_(self.pos, std=0.02)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.pool_proj = nn.Linear(cond_size, d)
        self.memory_proj = nn.Linear(cond_size, d)
        self.blocks = nn.ModuleList(
            DiTBlock(d, cfg.num_heads, cfg.mlp_ratio) for _ in range(cfg.depth)
        )
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.out = nn.Linear(d, cfg.action_dim)
        zero_init = [self.final_ada[1], self.out]
        self.direct = None
        if cfg.direct_pool > 0:
            if direct_size <= 0:
                raise ValueError("direct_pool > 0 needs the size of the direct features")
            self.direct = nn.Sequential(nn.Linear(direct_size, d), nn.SiLU(), nn.Linear(d, d))
            zero_init.append(self.direct[2])
        for layer in zero_init:
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def condition(self, z_act: torch.Tensor, direct: torch.Tensor | None = None):
        """(B, M_a, D) span [, (B, F) direct features] -> (pooled (B, d), per-block
        cross-attention kv). Computed once per decision: it does not depend on x_t or t."""
        pooled = self.pool_proj(z_act.mean(1))
        if self.direct is not None:
            if direct is None:
                raise ValueError("this action expert reads direct features (direct_pool > 0)")
            pooled = pooled + self.direct(direct)
        memory = self.memory_proj(z_act)
        return pooled, [block.memory_kv(memory) for block in self.blocks]

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, condition) -> torch.Tensor:
        """x_t (B, H_a, 4), t (B,) -> predicted velocity (B, H_a, 4)."""
        pooled, kvs = condition
        cond = pooled + self.time_mlp(timestep_embedding(t, self.pos.shape[1]))
        x = self.in_proj(x_t) + self.pos
        for block, kv in zip(self.blocks, kvs, strict=True):
            x = block(x, cond, kv)
        shift, scale = self.final_ada(cond).chunk(2, -1)
        return self.out(_modulate(self.final_norm(x), shift, scale))

    def forward(
        self, x_t: torch.Tensor, t: torch.Tensor, z_act: torch.Tensor, direct=None
    ) -> torch.Tensor:
        return self.velocity(x_t, t, self.condition(z_act, direct))

    @torch.no_grad()
    def sample(
        self,
        z_act: torch.Tensor,
        steps: int | None = None,
        x0: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        direct: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, M_a, D) -> (B, H_a, 4) normalised chunk by ``steps`` (default 8) Euler steps."""
        if x0 is None:
            x0 = self._noise(z_act.shape[0], generator, z_act)
        return self._integrate(self.condition(z_act, direct), x0, steps)

    @torch.no_grad()
    def sample_many(
        self,
        z_act: torch.Tensor,
        samples: int,
        steps: int | None = None,
        generator: torch.Generator | None = None,
        direct: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, M_a, D) -> (B, K, H_a, 4): K chunks from noise per batch row, one condition
        pass shared by the K (the draws behind the confidence gate)."""
        b, k = z_act.shape[0], samples
        pooled, kvs = self.condition(z_act, direct)
        pooled = pooled.repeat_interleave(k, 0)
        kvs = [(kk.repeat_interleave(k, 0), vv.repeat_interleave(k, 0)) for kk, vv in kvs]
        x = self._integrate((pooled, kvs), self._noise(b * k, generator, z_act), steps)
        return x.reshape(b, k, *x.shape[1:])

    def _noise(self, n: int, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
        shape = (n, self.cfg.horizon, self.cfg.action_dim)
        return torch.randn(shape, generator=generator, device=like.device, dtype=like.dtype)

    def _integrate(self, condition, x0: torch.Tensor, steps: int | None) -> torch.Tensor:
        return euler_sample(
            lambda x, t: self.velocity(x, t, condition), x0, steps or self.cfg.flow_steps
        )
