"""needle replay: see issue 5."""
from __future__ import annotations

import argparse
from pathlib import Path

from needle.commands.common import add_checkpoint, add_config, add_data, add_json, add_out, add_seed, not_available


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('run_dir', type=Path, metavar='RUN'); add_out(parser); add_json(parser)


def main(args: argparse.Namespace) -> int:
    return not_available(args.command, 5)
