"""needle replay RUN: re-run the estimator and controller on a logged run and check its decisions."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from needle.commands.common import add_json, add_out, emit_json, prepare_out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=Path, metavar="RUN", help="a run folder written by `needle run`")
    add_out(parser, help_text="optional folder for replay.json")
    add_json(parser)


def main(args: argparse.Namespace) -> int:
    from needle.scenarios.analysis.replay import replay

    result = replay(args.run_dir)
    summary = result.summary()
    if args.out is not None:
        out = prepare_out(args.out)
        (out / "replay.json").write_text(json.dumps(summary, indent=2) + "\n")
    if args.json:
        emit_json(summary)
    else:
        verdict = "reproduced" if result.reproduced else "NOT reproduced"
        note = "" if summary["log_complete"] else " (log ends early: replayed up to its last flush)"
        print(f"{args.run_dir}: decisions {verdict}: {result.plans} plan steps, {result.cycles} drive cycles, "
              f"{summary['mode_mismatches']} mode and {summary['command_mismatches']} command mismatches, "
              f"max command difference {result.max_command_difference:.3g}{note}")
    return 0 if result.reproduced else 1
