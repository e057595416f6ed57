"""MambaXCTrack (paper Fig. 2): backbone -> cascaded Mamba heads (x serial; z, m to every head) -> centre head.

Batched API for training: `model(template, search, motion)` with
  template (B, in_channels, template_size, template_size) float in [0, 1],
  search   (B, in_channels, search_size, search_size)     float in [0, 1],
  motion   (B, T, 2) float px (the MotionQueue descriptor; ignored / may be None when motion == "none")
returns the head maps (see prediction_head.py for the target and decoding convention).
Streaming API (tracker): `prepare_template(template)` once per sequence, then `track_maps(state, search, motion)`.
"""
from __future__ import annotations

import torch
from torch import nn

from needle.perception.model.backbone import Backbone
from needle.perception.model.config import ModelConfig
from needle.perception.model.mamba_head import MambaHead
from needle.perception.model.motion import MotionEmbedding
from needle.perception.model.prediction_head import CentreHead, decode


class MambaXCTrack(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.backbone = Backbone(config)
        self.motion_embed = MotionEmbedding(config) if config.motion_tokens else None
        self.heads = nn.ModuleList(MambaHead(config) for _ in range(config.heads))
        self.predict = CentreHead(config.dim, config.head_channels)

    def prepare_template(self, template: torch.Tensor) -> list[torch.Tensor]:
        """Template crop -> each head's prepared z (fixed while tracking one sequence)."""
        z = self.backbone(template)
        return [head.prepare_template(z) for head in self.heads]

    def embed_motion(self, motion: torch.Tensor | None) -> torch.Tensor | None:
        if self.motion_embed is None:
            return None
        if motion is None:
            raise ValueError("this model uses the motion descriptor: pass motion (B, T, 2)")
        expected = self.config.motion_length
        if motion.dim() != 3 or motion.shape[1:] != (expected, 2):
            raise ValueError(f"motion must be (B, {expected}, 2) (T = motion_length), got {tuple(motion.shape)}")
        return self.motion_embed(motion)

    def track_maps(self, template_state: list[torch.Tensor], search: torch.Tensor,
                   motion: torch.Tensor | None) -> dict[str, torch.Tensor]:
        x = self.backbone(search)
        m = self.embed_motion(motion)
        for head, z in zip(self.heads, template_state):
            x = head(x, z, head.prepare_motion(m))
        return self.predict(x)

    def forward(self, template: torch.Tensor, search: torch.Tensor,
                motion: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        return self.track_maps(self.prepare_template(template), search, motion)

    def decode(self, maps: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        return decode(maps, self.config.search_size)


def build_model(config: ModelConfig) -> MambaXCTrack:
    return MambaXCTrack(config)
