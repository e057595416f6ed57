"""needle bench TARGET: performance figures. Each target lives next to the code it measures and
exposes add_arguments(parser) and run(args) -> dict of figures (printed, or JSON with --json)."""
from __future__ import annotations

import argparse
import importlib

from needle.commands.common import add_json, add_seed, emit_json

# target -> (module, help)
TARGETS = {
    "render": ("needle.drivers.sim.benchmark", "simulated ultrasound rendering speed (frames/s)"),
    "tracker": ("needle.perception.benchmark", "tracker frames/s, parameters, time split, scan speed-up"),
    "control": ("needle.scenarios.run.control_benchmark", "estimator, MPC and ruckig update times"),
    "can": ("needle.drivers.can.benchmark", "CAN traffic per control cycle and fault-to-stop times"),
    "igtl": ("needle.drivers.igtl.benchmark", "OpenIGTLink image client: CPU while PLUS is down, time to resume"),
    "timer": ("needle.scenarios.run.timer_benchmark", "wake-up lateness of a bare periodic loop at 30/60/90 Hz (real-time floor)"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    targets = parser.add_subparsers(dest="target", metavar="TARGET")
    targets.required = True
    for name, (module_name, help_text) in TARGETS.items():
        target_parser = targets.add_parser(name, help=help_text, description=help_text)
        add_json(target_parser)
        add_seed(target_parser)
        target_parser.add_argument("--quick", action="store_true", help="few repetitions (smoke test)")
        target_parser.set_defaults(bench_module=module_name)
        module = _load(module_name)
        if module is not None and hasattr(module, "add_arguments"):
            module.add_arguments(target_parser)


def _load(module_name: str):
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            return None
        raise


def main(args: argparse.Namespace) -> int:
    from needle.errors import UserError

    module = _load(args.bench_module)
    if module is None:
        raise UserError(f"benchmark '{args.target}' is not available in this build yet")
    figures = module.run(args)
    if args.json:
        emit_json(figures)
    else:
        print(format_figures(figures))
    return 0


def format_figures(figures: dict, indent: int = 0) -> str:
    lines = []
    pad = "  " * indent
    for key, value in figures.items():
        if isinstance(value, dict):
            lines.append(f"{pad}{key}:")
            lines.append(format_figures(value, indent + 1))
        elif isinstance(value, float):
            lines.append(f"{pad}{key}: {value:.4g}")
        else:
            lines.append(f"{pad}{key}: {value}")
    return "\n".join(lines)
