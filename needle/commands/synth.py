"""needle synth: see issue 2."""
from __future__ import annotations

import argparse

from needle.commands.common import add_out, add_seed, not_available


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="quick", help="dataset preset: quick or paper")
    add_out(parser, required=True)
    add_seed(parser)
    parser.add_argument("--preview", action="store_true", help="also write preview.png, a contact sheet")


def main(args: argparse.Namespace) -> int:
    return not_available("synth", 2)
