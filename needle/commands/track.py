"""needle track: see issue 8."""
from __future__ import annotations

import argparse
from pathlib import Path

from needle.commands.common import add_checkpoint, add_config, add_data, add_json, add_out, add_seed, not_available


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_data(parser); add_out(parser); add_checkpoint(parser); add_json(parser)


def main(args: argparse.Namespace) -> int:
    return not_available(args.command, 8)
