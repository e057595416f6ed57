"""Flags shared by every subcommand (docs/ARCHITECTURE.md, "Commands"), defined once so they read the
same everywhere."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from needle.errors import UserError


def add_out(parser: argparse.ArgumentParser, required: bool = False, help_text: str = "where results go") -> None:
    parser.add_argument("--out", type=Path, required=required, metavar="DIR",
                        help=f"{help_text} (created if missing; an existing non-empty folder is refused)")


def add_data(parser: argparse.ArgumentParser, required: bool = False) -> None:
    parser.add_argument("--data", type=Path, required=required, metavar="DIR",
                        help="a dataset root (sequence folders + list.txt) or one sequence folder")


def add_checkpoint(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, default=None, metavar="FILE",
                        help="tracker checkpoint (default: the shipped model)")


def add_config(parser: argparse.ArgumentParser, help_text: str = "a TOML configuration file") -> None:
    parser.add_argument("--config", type=Path, default=None, metavar="FILE", help=help_text)


SEED_MAX = 2**32 - 1     # numpy's seed range


def bounded_int(low: int, high: int | None = None):
    """An argparse type: an integer in [low, high]; anything else is argparse's one-line usage error."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"{value} is outside {low} to {high if high is not None else 'any'}")
        return value
    parse.__name__ = "integer"          # argparse names the type in its message
    return parse


def add_seed(parser: argparse.ArgumentParser, default: int = 0) -> None:
    parser.add_argument("--seed", type=bounded_int(0, SEED_MAX), default=default, metavar="N",
                        help=f"random seed, 0 to {SEED_MAX} (default {default})")


def check_device(name: str) -> str:
    """A torch device name this machine has: auto, cpu, cuda or cuda:N (refused when torch has no CUDA
    or no such GPU), so that a typo or a CPU-only torch is one line, not torch's traceback."""
    import re

    if name in ("auto", "cpu"):
        return name
    if not re.fullmatch(r"cuda(:\d+)?", name):
        raise UserError(f"--device {name}: unknown device (use auto, cpu, cuda or cuda:N)")
    import torch

    if not torch.cuda.is_available():
        raise UserError(f"--device {name}: this torch ({torch.__version__}) sees no CUDA GPU; "
                        "use --device cpu (or auto)")
    index = int(name.partition(":")[2] or 0)
    if index >= torch.cuda.device_count():
        raise UserError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) here")
    return name


def add_json(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="machine-readable output on stdout")


def prepare_out(path: Path | None, default: Path | None = None) -> Path:
    """Create the output folder; refuse to reuse a non-empty one so nothing is overwritten silently."""
    path = path if path is not None else default
    if path is None:
        raise UserError("no output folder: pass --out DIR")
    if path.exists() and not path.is_dir():
        raise UserError(f"--out {path}: exists and is not a folder")
    if path.is_dir() and any(path.iterdir()):
        raise UserError(f"--out {path}: folder exists and is not empty; choose a new folder "
                        "(results are never overwritten)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {path}: cannot create folder ({exc.strerror})") from None
    return path


def emit_json(payload) -> None:
    json.dump(payload, sys.stdout, indent=2, default=_json_default)
    sys.stdout.write("\n")


def _json_default(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")

