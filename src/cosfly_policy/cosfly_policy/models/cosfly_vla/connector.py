"""Connector C^(tau): RMSNorm then Linear-GELU-Linear, optionally followed by a small
pre-norm transformer encoder over the span (the paper's 2-layer 8-head connector)."""

from __future__ import annotations

import torch
from torch import nn

from cosfly_policy.models.cosfly_vla.configuration import ConnectorConfig


class Connector(nn.Module):
    def __init__(self, in_size: int, cfg: ConnectorConfig) -> None:
        super().__init__()
        self.norm = nn.RMSNorm(in_size)
        self.proj = nn.Sequential(
            nn.Linear(in_size, cfg.out_size), nn.GELU(), nn.Linear(cfg.out_size, cfg.out_size)
        )
        self.encoder = None
        if cfg.kind == "transformer":
            layer = nn.TransformerEncoderLayer(
                cfg.out_size, cfg.num_heads, 4 * cfg.out_size, dropout=0.0,
                activation="gelu", batch_first=True, norm_first=True,
            )  # fmt: skip
            self.encoder = nn.TransformerEncoder(layer, cfg.num_layers, enable_nested_tensor=False)
        elif cfg.kind != "mlp":
            raise ValueError(f"connector kind must be 'mlp' or 'transformer', got {cfg.kind!r}")

    def forward(self, span: torch.Tensor) -> torch.Tensor:
        """(B, M, d_backbone) -> (B, M, out_size)."""
        z = self.proj(self.norm(span))
        return z if self.encoder is None else self.encoder(z)
