"""needle run [SCENARIO]: one closed-loop run (default: the embedded default scenario)."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from needle.commands.common import add_checkpoint, add_json, add_out, add_seed, emit_json, prepare_out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", type=Path, default=None, metavar="SCENARIO",
                        help="scenario TOML file (default: the embedded default scenario)")
    parser.add_argument("--suite", default=None, metavar="NAME",
                        help="run a scenario suite (a folder or TOML list under scenarios/suites) and "
                             "write a comparison table")
    add_out(parser, help_text="run folder (default: runs/<scenario>-<time>)")
    add_checkpoint(parser)
    add_seed(parser, default=None)
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="cut the run after S seconds")
    parser.add_argument("--no-video", action="store_true", help="skip the overlay video")
    parser.add_argument("--igtl-port", type=int, default=None, metavar="N",
                        help="stream the tip, tracking status and controller mode over OpenIGTLink on 127.0.0.1:N "
                             "during the run (3D Slicer: OpenIGTLinkIF client to that port)")
    add_json(parser)


def _progress_line(quiet: bool):
    if quiet:
        return None
    last = [0.0]

    def show(state: dict) -> None:
        now = time.monotonic()
        if now - last[0] < 0.25:
            return
        last[0] = now
        sys.stderr.write(f"\r t {state['t']:6.1f} s  {state['mode']:<14s} depth {state['depth_mm']:6.1f} mm  "
                         f"to target {state['remaining_mm']:6.1f} mm  estimate error {state['error_mm']:5.2f} mm ")
        sys.stderr.flush()
    return show


def apply_overrides(scenario, args):
    updates = {}
    if args.seed is not None:
        updates["seed"] = args.seed
    if args.duration is not None:
        updates["clock"] = scenario.clock.model_copy(update={"duration": args.duration})
    if getattr(args, "igtl_port", None) is not None:
        from needle.config import validate
        from needle.drivers.igtl.server import IgtlServerConfig

        base = (scenario.igtl or IgtlServerConfig()).model_dump()
        updates["igtl"] = validate(IgtlServerConfig, {**base, "port": args.igtl_port}, source="--igtl-port")
    if args.no_video:
        updates["output"] = scenario.output.model_copy(update={"video": False})
    return scenario.model_copy(update=updates) if updates else scenario


def main(args: argparse.Namespace) -> int:
    from needle.scenarios.schema import load_scenario

    if args.suite:
        from needle.scenarios.suite import run_suite
        return run_suite(args.suite, args.out, args.checkpoint, json_output=args.json)
    scenario = apply_overrides(load_scenario(args.scenario), args)
    out = prepare_out(args.out, default=Path("runs") / f"{scenario.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    from needle.scenarios.runner import run_scenario

    result = run_scenario(scenario, out, args.checkpoint, progress=_progress_line(args.json))
    if not args.json:
        sys.stderr.write("\n")
    m = result.metrics
    if args.json:
        emit_json(m)
    else:
        tgt = m.get("targeting", {})
        print(f"{scenario.name}: {result.end_reason} after {m.get('duration_s', 0):.1f} s; along-path error "
              f"{tgt.get('along_path_mm', float('nan')):+.2f} mm, total {tgt.get('total_mm', float('nan')):.2f} mm, "
              f"tip in beam {100 * (m.get('tip_in_beam_fraction') or 0):.1f} %, "
              f"limit violations {m.get('limit_violations')}; run folder {out}")
    return 0
