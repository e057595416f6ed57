"""Model configuration: one frozen, validated value per architecture, the paper's presets and the
ablation switches (paper Table III, v1-v7) as config values.

Where the paper is silent the choice is documented next to the field. The derived feature sizes are
checked here so that a bad combination is a ConfigError, not a shape error deep inside forward().
"""
from __future__ import annotations

import math
from typing import Literal, Optional

from pydantic import Field, model_validator

from needle.config import StrictModel
from needle.errors import ConfigError

ScanOrder = Literal["cis", "cis_zmx", "concat"]
XCorrScan = Literal["global", "per_submap"]
Correlation = Literal["ssm", "conv"]
Motion = Literal["displacement", "absolute", "none"]
Backbone = Literal["resnet50", "lite"]
ScanBackend = Literal["auto", "reference", "cpu", "cuda"]


class ModelConfig(StrictModel):
    """Everything that changes the weights' shapes or the computation. Saved inside checkpoints."""

    name: str = "custom"
    # Backbone. The paper uses ResNet-50; we truncate it after layer3 (stride 16) for the paper preset,
    # since layer4 (stride 32) would leave a 12 x 12 search map for a tip a few pixels wide.
    backbone: Backbone = "resnet50"
    backbone_stride: Literal[8, 16] = 16
    lite_widths: tuple[int, int, int] = (16, 32, 64)       # lite backbone: stem, stride-4, stride-8 widths
    in_channels: int = Field(1, ge=1)                      # B-mode is grayscale; no pretrained weights used
    # Width: C (paper: 128); the Mamba head projects to expand * C (paper: "linear projection to 2C").
    dim: int = Field(128, ge=4)
    expand: int = Field(2, ge=1)
    heads: int = Field(4, ge=1)
    state: int = Field(16, ge=1)                           # SSM state size N (Mamba default 16)
    dt_rank: Optional[int] = Field(None, ge=1)             # default ceil(C / 16), as in Mamba
    # Inputs (pixels of the resampled crops).
    search_size: int = Field(384, ge=16)
    template_size: int = Field(192, ge=8)
    # Motion descriptor (paper Sec. III-D): FIFO of T top-left displacements in px.
    motion: Motion = "displacement"                        # v4: "none", v5: "absolute"
    motion_length: int = Field(60, ge=1)                   # T (v6: 120, v7: 30)
    # Consecutive displacements embedded into one token (1 = one token per frame, the paper). The T
    # motion tokens are repeated in every submap's sequence, so the lite preset groups them to cut the
    # scan length; the descriptor itself (T raw steps, no time resampling) is unchanged.
    motion_token_stride: int = Field(1, ge=1)
    # Scale that brings motion values to O(1) before the embedding: px per unit.
    motion_scale_px: float = Field(4.0, gt=0)
    absolute_scale_px: float = Field(256.0, gt=0)         # v5 raw coordinates are hundreds of px
    # Ablations: v1 scan_order="cis_zmx", v2 scan_order="concat", v3 correlation="conv".
    scan_order: ScanOrder = "cis"
    # SSMX-Corr sequence layout. "global" (the paper's Sec. III-C): one sequence per direction,
    # u = Cat_i CIS(z, x_i, m), so the scan's state carries from submap to submap (its "global search");
    # with scan_order="concat" the one sequence is [m, z, x] over the whole search map. "per_submap": every
    # submap scanned on its own (the state starts from zero in each), an ablation and the layout of
    # checkpoints saved before this field existed (they load as "per_submap"). Same token count for
    # cis / cis_zmx, so the same scan cost.
    xcorr_scan: XCorrScan = "global"
    correlation: Correlation = "ssm"
    scan_backend: ScanBackend = "auto"
    head_channels: int = Field(128, ge=4)                 # prediction head hidden width

    @model_validator(mode="after")
    def _check_sizes(self):
        stride = self.backbone_stride
        for name in ("search_size", "template_size"):
            if getattr(self, name) % stride:
                raise ValueError(f"{name}={getattr(self, name)} must be a multiple of backbone_stride={stride}")
        hz, hx = self.template_size // stride, self.search_size // stride
        if hz % 2 or hz < 2:
            raise ValueError(f"template feature size {hz} must be even (unfold stride is H_z / 2)")
        if hx < hz or (hx - hz) % (hz // 2):
            raise ValueError(f"search feature size {hx} must be >= {hz} and ({hx} - {hz}) a multiple of {hz // 2}")
        if self.backbone == "resnet50" and stride not in (8, 16):
            raise ValueError("resnet50 backbone supports stride 8 (after layer2) or 16 (after layer3)")
        return self

    # Derived sizes -----------------------------------------------------------------------------
    @property
    def inner(self) -> int:
        return self.expand * self.dim

    @property
    def rank(self) -> int:
        return self.dt_rank if self.dt_rank is not None else math.ceil(self.dim / 16)

    @property
    def template_feat(self) -> int:
        return self.template_size // self.backbone_stride

    @property
    def search_feat(self) -> int:
        return self.search_size // self.backbone_stride

    @property
    def submaps_per_side(self) -> int:
        return (self.search_feat - self.template_feat) // (self.template_feat // 2) + 1

    @property
    def motion_tokens(self) -> int:
        # a T that is not a multiple of the stride gets its oldest token padded (e.g. lite v7: T = 30, stride 4)
        return 0 if self.motion == "none" else -(-self.motion_length // self.motion_token_stride)

    @property
    def directions(self) -> int:
        return 1 if self.scan_order == "concat" else 4

    @property
    def sequence_length(self) -> int:
        """Tokens of one CIS(z, x_i, m) (one submap's sequence in the per_submap layout)."""
        return self.motion_tokens + 2 * self.template_feat ** 2

    @property
    def scan_sequences(self) -> tuple[int, int]:
        """(sequences per head and frame, tokens per sequence) that SSMX-Corr hands to the selective scan."""
        submaps = self.submaps_per_side ** 2
        if self.xcorr_scan == "per_submap":
            return submaps * self.directions, self.sequence_length
        if self.scan_order == "concat":      # [m, z, x]: the whole search map once
            return 1, self.motion_tokens + self.template_feat ** 2 + self.search_feat ** 2
        return self.directions, submaps * self.sequence_length


PAPER = dict(name="paper", backbone="resnet50", backbone_stride=16, dim=128, expand=2, heads=4, state=16,
             search_size=384, template_size=192, motion_length=60, motion_token_stride=1, head_channels=128)
# lite: sized to keep up with the scanner's frame rate on a 2-core CPU and to train on a CPU alone
# (`needle bench tracker` measures its frames/s).
LITE = dict(name="lite", backbone="lite", backbone_stride=8, lite_widths=(16, 32, 64), dim=32, expand=2,
            heads=2, state=8, search_size=128, template_size=64, motion_length=60, motion_token_stride=4,
            head_channels=32)
PRESETS = {"paper": PAPER, "lite": LITE}

# Paper Table III ablations, applied on top of a preset.
VARIANTS = {
    "baseline": {},
    "v1": {"scan_order": "cis_zmx"},          # CIS with order [z, m, x_i]
    "v2": {"scan_order": "concat"},           # no CIS, one direction: [m, z, x] (per_submap: [m, z, x_i] each)
    "v3": {"correlation": "conv"},            # ConvX-Corr (SiamRPN++ depthwise) instead of SSMX-Corr
    "v4": {"motion": "none"},                 # no motion descriptor
    "v5": {"motion": "absolute"},             # raw absolute top-left positions instead of displacements
    "v6": {"motion_length": 120},
    "v7": {"motion_length": 30},
}


def preset(name: str = "lite", variant: str = "baseline", **overrides) -> ModelConfig:
    """Build a preset ("paper" or "lite"), optionally an ablation variant ("v1".."v7"), plus overrides."""
    if name not in PRESETS:
        raise ConfigError(f"model preset {name!r}: unknown, allowed: {', '.join(PRESETS)}")
    if variant not in VARIANTS:
        raise ConfigError(f"model variant {variant!r}: unknown, allowed: {', '.join(VARIANTS)}")
    values = {**PRESETS[name], **VARIANTS[variant], **overrides}
    if variant != "baseline":
        values["name"] = f"{name}-{variant}"
    from needle.config import validate
    return validate(ModelConfig, values, source=f"model preset {name}/{variant}")
