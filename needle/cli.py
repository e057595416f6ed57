"""The `needle` console entry point. One module per subcommand under needle/commands/."""
from __future__ import annotations

import argparse
import importlib
import sys

from needle.errors import UserError

# subcommand -> (module under needle.commands, one-line help)
SUBCOMMANDS = {
    "synth": ("synth", "export simulated ultrasound needle-insertion datasets (GOT-10k layout)"),
    "train": ("train", "train the MambaXCTrack tip tracker"),
    "calibrate": ("calibrate", "fit or measure a tracker checkpoint's confidence calibration (ECE, reliability)"),
    "eval": ("evaluate", "evaluate trackers on a dataset (AUC, P, P_norm, tip error in mm)"),
    "track": ("track", "run the tracker on a sequence folder or a video"),
    "run": ("run", "run a closed-loop scenario (default: the embedded default scenario)"),
    "bench": ("bench", "performance figures (render, tracker, control, can)"),
    "replay": ("replay", "re-run estimator and controller on a logged run"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="needle",
        description="Closed-loop ultrasound-guided robotic needle insertion (MambaXCTrack + Kalman + MPC).",
    )
    parser.add_argument("--version", action="version", version=f"needle {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        module = importlib.import_module(f"needle.commands.{module_name}")
        command_parser = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(command_parser)
        command_parser.set_defaults(handler=module.main)
    return parser


def _version() -> str:
    from needle import __version__
    return __version__


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.handler(args)
    except UserError as exc:
        print(f"needle {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"needle {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
