"""Mamba head (paper Sec. III-A, Fig. 2): LayerNorm -> Linear to 2C -> 3x3 conv (stride 1) -> SiLU ->
SSMX-Corr, then (our choice, as in Mamba/VMamba blocks) LayerNorm -> Linear back to C and a residual.

x is passed serially from head to head; z and m are the backbone / embedding outputs given to every
head unchanged. Each head applies its own input path to z and m; since z is fixed during tracking,
`prepare_template` lets the tracker compute it once per sequence. The 3x3 convolution is depthwise
(as Mamba's causal conv and VMamba's 2D conv): the paper gives only its size and stride. m tokens are a
1D sequence, so they skip the 2D conv.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from needle.perception.model.config import ModelConfig
from needle.perception.model.ssmx_corr import ConvXCorr, SSMXCorr


class MambaHead(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.norm = nn.LayerNorm(config.dim)
        self.in_proj = nn.Linear(config.dim, config.inner)
        self.conv = nn.Conv2d(config.inner, config.inner, 3, padding=1, groups=config.inner)
        self.corr = SSMXCorr(config) if config.correlation == "ssm" else ConvXCorr(config)
        self.out_norm = nn.LayerNorm(config.inner)
        self.out_proj = nn.Linear(config.inner, config.dim)

    def _map_path(self, feats: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, 2C, H, W): norm, linear, 3x3 conv, SiLU."""
        tokens = self.in_proj(self.norm(feats.permute(0, 2, 3, 1))).permute(0, 3, 1, 2)
        return F.silu(self.conv(tokens))

    def prepare_template(self, z: torch.Tensor) -> torch.Tensor:
        """Backbone template features (B, C, H_z, W_z) -> (B, 2C, P)."""
        return self._map_path(z).flatten(2)

    def prepare_motion(self, m: torch.Tensor | None) -> torch.Tensor | None:
        """Motion tokens (B, T', C) -> (B, 2C, T')."""
        if m is None:
            return None
        return F.silu(self.in_proj(self.norm(m))).transpose(1, 2)

    def forward(self, x: torch.Tensor, z_prepared: torch.Tensor, m_prepared: torch.Tensor | None) -> torch.Tensor:
        inner = self._map_path(x)
        x_hat = self.corr(inner, z_prepared, m_prepared)
        out = self.out_proj(self.out_norm(x_hat.permute(0, 2, 3, 1))).permute(0, 3, 1, 2)
        return x + out
