"""The training loop: AdamW with a separate backbone learning rate and a step drop, validation each
epoch, checkpoints with --resume, progress bar, curves; DistributedDataParallel under torchrun.

Distributed: `torchrun --nproc_per_node N -m needle.cli train ...` sets RANK / WORLD_SIZE /
LOCAL_RANK; each process takes every N-th sample of the epoch's draw, gradients are averaged by DDP
(NCCL on CUDA, gloo on CPU), and rank 0 alone validates and writes files.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from needle.errors import DataError, UserError
from needle.perception.checkpoint import save_checkpoint
from needle.perception.datasets.got10k import load_dataset
from needle.perception.model import build_model
from needle.perception.model.config import ModelConfig, preset
from needle.perception.training.config import TrainConfig
from needle.perception.model.loss import tracking_loss
from needle.perception.model.prediction_head import head_targets
from needle.perception.training.samples import TrackingSamples

STATE_FORMAT = "needle-train-state"


@dataclass
class Distributed:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_distributed() -> Distributed:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Distributed()
    info = Distributed(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return info


class EpochSampler(torch.utils.data.Sampler):
    """A seeded per-epoch draw of (at most `cap`) sample indices, split across ranks."""

    def __init__(self, size: int, cap: int | None, seed: int, info: Distributed, shuffle: bool = True):
        self.size, self.cap, self.seed, self.info, self.shuffle = size, cap, seed, info, shuffle
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _indices(self) -> np.ndarray:
        order = (np.random.default_rng([self.seed, self.epoch]).permutation(self.size) if self.shuffle
                 else np.arange(self.size))
        if self.cap is not None:
            order = order[: self.cap]
        usable = len(order) - len(order) % self.info.world_size   # equal share per rank (DDP needs it)
        return order[:usable][self.info.rank:: self.info.world_size]

    def __iter__(self):
        return iter(self._indices().tolist())

    def __len__(self) -> int:
        return len(self._indices())


@dataclass
class History:
    epochs: list[dict] = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(self.epochs)


def _param_groups(model: torch.nn.Module, config: TrainConfig) -> list[dict]:
    backbone = [p for n, p in model.named_parameters() if n.startswith("backbone.")]
    rest = [p for n, p in model.named_parameters() if not n.startswith("backbone.")]
    return [{"params": backbone, "lr": config.backbone_lr, "base_lr": config.backbone_lr, "name": "backbone"},
            {"params": rest, "lr": config.lr, "base_lr": config.lr, "name": "heads"}]


def _set_lr(optimizer: torch.optim.Optimizer, config: TrainConfig, epoch: int) -> None:
    factor = 1.0 / config.lr_drop_factor if epoch >= config.lr_drop_epoch else 1.0
    for group in optimizer.param_groups:
        group["lr"] = group["base_lr"] * factor


def _batch_to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _forward(model, batch: dict, model_config: ModelConfig):
    motion = batch["motion"] if model_config.motion_tokens else None
    maps = model(batch["template"], batch["search"], motion)
    return maps


def _loss(maps: dict, batch: dict, model_config: ModelConfig) -> torch.Tensor:
    side = maps["score"].shape[-1]
    present = batch.get("present")
    seen = batch["visible"] if present is None else batch["visible"] & present
    targets = head_targets(batch["box"], model_config.search_size, side, visible=seen)
    return tracking_loss(maps, targets, model_config.search_size, visible=batch["visible"],
                         box_on_invisible=True, box_mask=present)["total"]


def validate_epoch(model, loader, model_config: ModelConfig, device) -> dict:
    """Validation loss and re-localisation accuracy on fixed augmented samples (centre error in image px)."""
    from needle.perception.model.prediction_head import decode

    model.eval()
    losses, errors, weights = [], [], []
    with torch.no_grad():
        for batch in loader:
            batch = _batch_to(batch, device)
            maps = _forward(model, batch, model_config)
            loss = _loss(maps, batch, model_config)
            boxes, _ = decode(maps, model_config.search_size)
            centre_error = torch.linalg.norm((boxes[:, :2] + boxes[:, 2:] / 2) - (batch["box"][:, :2] + batch["box"][:, 2:] / 2), dim=1)
            present = batch.get("present")
            keep = slice(None) if present is None else present   # absent crops have no centre to find
            errors.append((centre_error * batch["scale"])[keep].cpu())
            losses.append(float(loss))
            weights.append(len(batch["box"]))
    model.train()
    if not losses:
        return {}
    error = torch.cat(errors)
    return {"val_loss": float(np.average(losses, weights=weights)), "val_centre_error_px": float(error.mean()),
            "val_within_20px": float((error <= 20).float().mean())}


def _save_state(path: Path, model, optimizer, epoch: int, history: History, config: TrainConfig,
                model_config: ModelConfig, best: float) -> None:
    state = {"format": STATE_FORMAT, "epoch": epoch, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
             "history": history.to_json(), "train_config": config.model_dump_json(),
             "model_config": model_config.model_dump_json(), "best": best}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def _load_state(path: Path) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise DataError(f"--resume {path}: cannot be read as a training state ({type(exc).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise DataError(f"--resume {path}: not a training state written by 'needle train' (use its last.pt)")
    return state


def plot_curves(history: History, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [e["epoch"] for e in history.epochs]
    figure, (left, right) = plt.subplots(1, 2, figsize=(9, 3.5), dpi=110)
    left.plot(epochs, [e["train_loss"] for e in history.epochs], label="train")
    if any("val_loss" in e for e in history.epochs):
        left.plot(epochs, [e.get("val_loss", math.nan) for e in history.epochs], label="val")
        right.plot(epochs, [e.get("val_centre_error_px", math.nan) for e in history.epochs], color="C2")
    left.set(xlabel="epoch", ylabel="loss", title="Loss")
    left.legend()
    right.set(xlabel="epoch", ylabel="px", title="Validation centre error")
    for axes in (left, right):
        axes.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)


def model_config_of(config: TrainConfig) -> ModelConfig:
    """The model a recipe trains: its preset and variant, with the recipe's layout override."""
    overrides = {"xcorr_scan": config.xcorr_scan} if config.xcorr_scan else {}
    return preset(config.model_preset, config.variant, **overrides)


def train(config: TrainConfig, data: Path, out: Path, seed: int = 0, resume: Path | None = None,
          show_progress: bool = True) -> dict:
    """Train; returns the final epoch's figures. Writes last.pt (resumable state), model.pt (the best
    validated weights, a tracker checkpoint, with its confidence calibration fitted on the validation
    split), history.json, curves.png and calibration.json into `out`."""
    info = setup_distributed()
    if config.threads:
        torch.set_num_threads(config.threads)
    device = torch.device(f"cuda:{info.local_rank}" if torch.cuda.is_available() else "cpu")
    train_sequences = load_dataset(data, "train") if (Path(data) / "train.txt").is_file() else load_dataset(data)
    val_sequences = load_dataset(data, "val") if (Path(data) / "val.txt").is_file() else []
    model_config = model_config_of(config)
    torch.manual_seed(seed)        # identical initial weights on every rank
    model = build_model(model_config).to(device)
    optimizer = torch.optim.AdamW(_param_groups(model, config), weight_decay=config.weight_decay)
    history, start_epoch, best = History(), 0, math.inf
    if resume is not None:
        state = _load_state(Path(resume))
        if json.loads(state["model_config"]) != json.loads(model_config.model_dump_json()):
            raise UserError(f"--resume {resume}: it trains a different model ({json.loads(state['model_config'])['name']})")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        history = History(json.loads(state["history"]))
        start_epoch, best = int(state["epoch"]) + 1, float(state["best"])
    net = torch.nn.parallel.DistributedDataParallel(model) if info.enabled else model

    train_set = TrackingSamples(train_sequences, model_config, augment=config.augment,
                                sample_every=config.sample_every, seed=seed)
    if len(train_set) < config.batch_size * info.world_size:
        raise DataError(f"--data {data}: {len(train_set)} training samples (every {config.sample_every}th frame), "
                        f"fewer than one batch of {config.batch_size} per process")
    sampler = EpochSampler(len(train_set), config.samples_per_epoch, seed, info)
    loader = torch.utils.data.DataLoader(train_set, batch_size=config.batch_size, sampler=sampler,
                                         num_workers=config.workers, drop_last=True,
                                         persistent_workers=config.workers > 0)
    val_loader = None
    if val_sequences and info.is_main:
        # Validation draws the same augmentation but frozen (its epoch never changes): an un-shifted search
        # crop would centre every tip and reward a model that just predicts the crop centre.
        val_set = TrackingSamples(val_sequences, model_config, augment=config.augment,
                                  sample_every=config.sample_every, seed=seed + 1)
        val_sampler = EpochSampler(len(val_set), config.val_samples, seed + 1, Distributed(), shuffle=config.val_samples is not None)
        val_loader = torch.utils.data.DataLoader(val_set, batch_size=config.batch_size, sampler=val_sampler,
                                                 num_workers=0)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"train_config": json.loads(config.model_dump_json()), "data": str(data), "seed": seed,
            "world_size": info.world_size}

    from tqdm import tqdm
    figures: dict = {}
    for epoch in range(start_epoch, config.epochs):
        sampler.set_epoch(epoch)
        train_set.set_epoch(epoch)
        _set_lr(optimizer, config, epoch)
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{config.epochs}", unit="batch", dynamic_ncols=True,
                   disable=not (show_progress and info.is_main))
        total, count, started = 0.0, 0, time.perf_counter()
        for batch in bar:
            batch = _batch_to(batch, device)
            maps = _forward(net, batch, model_config)
            loss = _loss(maps, batch, model_config)
            value = float(loss.detach())
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            total += value * len(batch["box"])
            count += len(batch["box"])
            rate = count * info.world_size / (time.perf_counter() - started)
            bar.set_postfix(loss=f"{value:.3f}", samples_s=f"{rate:.1f}")
        train_loss = total / max(count, 1)
        if info.enabled:   # the epoch's mean loss over all ranks
            reduced = torch.tensor([total, float(count)], device=device)
            dist.all_reduce(reduced)
            train_loss = float(reduced[0] / reduced[1].clamp(min=1))
        figures = {"epoch": epoch + 1, "train_loss": train_loss, "lr": optimizer.param_groups[1]["lr"],
                   "samples": count * info.world_size, "seconds": time.perf_counter() - started,
                   "world_size": info.world_size}
        if info.is_main:
            if val_loader is not None:
                figures |= validate_epoch(model, val_loader, model_config, device)
            history.epochs.append(figures)
            score = figures.get("val_loss", train_loss)
            if score <= best:
                best = score
                save_checkpoint(out / "model.pt", model, meta | {"epoch": epoch + 1, "figures": figures})
            _save_state(out / "last.pt", model, optimizer, epoch, history, config, model_config, best)
            (out / "history.json").write_text(json.dumps(history.epochs, indent=2) + "\n")
            plot_curves(history, out / "curves.png")
            if show_progress:
                tqdm.write(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in figures.items()))
        if info.enabled:
            dist.barrier()
    if info.is_main and config.calibrate and val_sequences and (out / "model.pt").is_file():
        figures |= calibrate_run(out / "model.pt", val_sequences, config, data, seed, show_progress)
    if info.enabled:
        dist.destroy_process_group()
    return figures


def calibrate_run(checkpoint: Path, val_sequences, config: TrainConfig, data: Path, seed: int,
                  show_progress: bool) -> dict:
    """Fit the best model's confidence calibration on the validation sequences and store it in its
    checkpoint; calibration.json beside it holds the figures (on the data it was fitted on)."""
    from needle.perception.checkpoint import load_model, write_calibration
    from needle.perception.training.calibrate import calibration_figures, collect_samples, fit_calibration

    model, _ = load_model(checkpoint)
    samples = collect_samples(model, val_sequences, seed=seed, max_frames=config.calibration_frames)
    calibration = fit_calibration(samples, "isotonic", f"{data} (val split)")
    result = calibration_figures(samples, calibration)
    calibration = calibration.model_copy(update={"fitted_on": {**calibration.fitted_on, "ece_raw": result["ece_raw"],
                                                                "ece_calibrated": result["ece_calibrated"]}})
    write_calibration(checkpoint, checkpoint, calibration)
    (checkpoint.parent / "calibration.json").write_text(json.dumps(result, indent=2) + "\n")
    if show_progress:
        print(f"calibrated on {result['frames']['all']} validation frames: ECE raw {result['ece_raw']['all']:.4f}, "
              f"calibrated {result['ece_calibrated']['all']:.4f} (on the data it was fitted on)")
    return {"val_ece_raw": result["ece_raw"]["all"], "val_ece_calibrated": result["ece_calibrated"]["all"]}
