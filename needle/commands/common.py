"""Flags shared by every subcommand (DESIGN.md §6), defined once so they read the same everywhere."""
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


def add_seed(parser: argparse.ArgumentParser, default: int = 0) -> None:
    parser.add_argument("--seed", type=int, default=default, metavar="N", help=f"random seed (default {default})")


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

