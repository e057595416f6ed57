"""needle train: the paper's recipe (`--config paper`) or the CPU-sized lite recipe (default).
Several GPUs: `torchrun --nproc_per_node N -m needle.cli train ...` (DistributedDataParallel)."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from needle.commands.common import add_data, add_out, add_seed, prepare_out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_data(parser, required=True)
    add_out(parser, required=True, help_text="run folder: model.pt, last.pt, history.json, curves.png")
    parser.add_argument("--config", default=None, metavar="PRESET|FILE",
                        help="training recipe: 'lite' (default), 'paper', or a TOML file")
    parser.add_argument("--variant", default=None, help="model ablation variant: baseline, v1 .. v7")
    parser.add_argument("--epochs", type=int, default=None, help="override the recipe's epoch count")
    parser.add_argument("--batch-size", type=int, default=None, help="override the recipe's batch size")
    parser.add_argument("--samples-per-epoch", type=int, default=None, help="override the per-epoch sample cap")
    parser.add_argument("--workers", type=int, default=None, help="DataLoader worker processes")
    parser.add_argument("--resume", type=Path, default=None, metavar="FILE",
                        help="continue from a run's last.pt (the --out folder may then be that run's folder)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_seed(parser)


def main(args: argparse.Namespace) -> int:
    from needle.perception.training.config import train_config
    from needle.perception.training.trainer import train

    config = train_config(args.config, variant=args.variant, epochs=args.epochs, batch_size=args.batch_size,
                          samples_per_epoch=args.samples_per_epoch, workers=args.workers)
    rank = int(os.environ.get("RANK", "0"))
    resuming_in_place = args.resume is not None and Path(args.resume).parent.resolve() == Path(args.out).resolve()
    if rank == 0 and not resuming_in_place:
        prepare_out(args.out)
    figures = train(config, args.data, Path(args.out), seed=args.seed, resume=args.resume,
                    show_progress=not args.quiet)
    if rank == 0:
        print(f"trained {config.model_preset}/{config.variant}: {figures}; model: {Path(args.out) / 'model.pt'}")
    return 0
