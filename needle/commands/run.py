"""needle run [SCENARIO]: see issue 5."""
from __future__ import annotations

import argparse
from pathlib import Path

from needle.commands.common import add_checkpoint, add_json, add_out, add_seed, not_available


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", type=Path, default=None, metavar="SCENARIO",
                        help="scenario TOML file (default: the embedded default scenario)")
    add_out(parser)
    add_checkpoint(parser)
    add_seed(parser)
    add_json(parser)


def main(args: argparse.Namespace) -> int:
    return not_available("run", 5)
