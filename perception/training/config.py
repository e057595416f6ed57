"""Training recipes as validated configs: `paper` (the paper's Sec. IV-A) and `lite` (this CPU).

A TOML file given with `needle train --config FILE` holds the same keys; `preset = "lite"` (or
"paper") in it starts from that recipe and the file's keys override it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

from pydantic import Field

from needle.config import StrictModel, deep_merge, read_toml, validate
from needle.errors import ConfigError
from needle.perception.training.samples import AugmentConfig


class TrainConfig(StrictModel):
    preset: Literal["paper", "lite", "custom"] = "custom"
    model_preset: Literal["paper", "lite"] = "lite"
    variant: str = Field("baseline", description="ablation variant: baseline, v1 .. v7")
    xcorr_scan: Optional[Literal["global", "per_submap"]] = Field(
        None, description="SSMX-Corr layout override (default: the model preset's, the paper's global scan)")
    epochs: int = Field(350, ge=1)
    batch_size: int = Field(32, ge=1)
    lr: float = Field(3e-4, gt=0)
    backbone_lr: float = Field(3e-5, gt=0)
    lr_drop_epoch: int = Field(200, ge=1, description="both learning rates are divided by lr_drop_factor here")
    lr_drop_factor: float = Field(10.0, ge=1)
    weight_decay: float = Field(1e-4, ge=0)
    grad_clip: float = Field(5.0, gt=0)
    sample_every: int = Field(10, ge=1, description="training samples from every k-th raw frame")
    samples_per_epoch: Optional[int] = Field(None, ge=1, description="cap on samples drawn per epoch")
    val_samples: Optional[int] = Field(None, ge=1, description="cap on validation samples per epoch")
    workers: int = Field(0, ge=0, description="DataLoader worker processes")
    threads: Optional[int] = Field(None, ge=1, description="torch threads per process")
    augment: AugmentConfig = AugmentConfig()
    # After the last epoch, fit the confidence calibration of the best model on the validation split
    # (perception/training/calibrate.py) and store it in model.pt; at most this many frames per sequence.
    calibrate: bool = True
    calibration_frames: Optional[int] = Field(300, ge=2, description="frames per validation sequence for calibration")


PRESETS = {
    # Paper Sec. IV-A: 350 epochs, batch 32, AdamW, lr 3e-4 / backbone 3e-5, /10 after 200 epochs,
    # search 384 / template 192 (the paper model preset), every 10th frame.
    "paper": dict(preset="paper", model_preset="paper", epochs=350, batch_size=32, lr=3e-4, backbone_lr=3e-5,
                  lr_drop_epoch=200, lr_drop_factor=10.0, sample_every=10),
    # lite: the same recipe scaled to about an hour on a 2-core CPU (see README, "Shipped model").
    # The backbone trains from scratch (no pretrained weights exist for B-mode), so it gets the full lr.
    "lite": dict(preset="lite", model_preset="lite", epochs=24, batch_size=16, lr=1e-3, backbone_lr=1e-3,
                 lr_drop_epoch=18, lr_drop_factor=10.0, sample_every=10, samples_per_epoch=2400,
                 val_samples=400),
}


def recipe_file(path: Path, within: tuple[Path, ...] = ()) -> dict:
    """A recipe TOML with its `base` recipe (a path relative to it) laid under it, tables merged key by
    key: a variant names only what it changes."""
    data = read_toml(path)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{path}: key 'base' must be the path of another recipe file, got {base!r}")
    base_path = path.parent / base
    if base_path.resolve() in (*within, path.resolve()):
        raise ConfigError(f"{path}: 'base' leads back to {base_path}: recipes cannot include each other")
    return deep_merge(recipe_file(base_path, (*within, path.resolve())), data)


def train_config(name_or_path: str | None, **overrides) -> TrainConfig:
    """`name_or_path`: a preset name ('paper', 'lite') or a TOML file; overrides win (None is skipped)."""
    values: dict = {}
    source = "train preset"
    if name_or_path is None or name_or_path in PRESETS:
        values = dict(PRESETS[name_or_path or "lite"])
    else:
        data = recipe_file(Path(name_or_path))
        base = data.get("preset", "custom")
        if base not in (*PRESETS, "custom"):
            raise ConfigError(f"{name_or_path}: key 'preset': got {base!r}, allowed: paper, lite, custom")
        values = {**PRESETS.get(base, {}), **data}
        source = str(name_or_path)
    values.update({k: v for k, v in overrides.items() if v is not None})
    return validate(TrainConfig, values, source=source)
