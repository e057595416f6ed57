"""needle run [SCENARIO]: one closed-loop run (default: the embedded default scenario)."""
from __future__ import annotations

import argparse
import json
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
    add_out(parser, help_text="run folder (default: runs/<scenario>-<time>-<random suffix>)")
    add_checkpoint(parser)
    add_seed(parser, default=None)
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="cut the run after S seconds")
    parser.add_argument("--no-video", action="store_true", help="skip the overlay video")
    parser.add_argument("--igtl-port", type=int, default=None, metavar="N",
                        help="stream the tip, tracking status and controller mode over OpenIGTLink on 127.0.0.1:N "
                             "during the run (3D Slicer: OpenIGTLinkIF client to that port)")
    parser.add_argument("--check", action="store_true",
                        help="validate the scenario (or every run of --suite) without running: settings, injections, "
                             "whether the target can be reached and followed; exit 0 if all is well")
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
        dropped = [i for i in scenario.injections if i.t >= args.duration]
        if dropped:
            # a cut run keeps only the injections that start inside it, and says which it leaves out
            updates["injections"] = tuple(i for i in scenario.injections if i.t < args.duration)
            sys.stderr.write(f"note: --duration {args.duration:g} leaves out injection(s) starting later: "
                             + ", ".join(f"{i.kind} at {i.t:g} s" for i in dropped) + "\n")
    if getattr(args, "igtl_port", None) is not None:
        from needle.config import validate
        from needle.drivers.igtl.server import IgtlServerConfig

        base = (scenario.igtl or IgtlServerConfig()).model_dump()
        updates["igtl"] = validate(IgtlServerConfig, {**base, "port": args.igtl_port}, source="--igtl-port")
    if args.no_video:
        updates["output"] = scenario.output.model_copy(update={"video": False})
    if not updates:
        return scenario
    from needle.scenarios.schema import revalidated   # overrides meet the scenario file's checks
    return revalidated(scenario.model_copy(update=updates), source="command-line options")


def refuse_busy_bus(scenario) -> None:
    """A run whose CAN bus (udp_multicast) is on a port another run holds is refused at once."""
    drives = scenario.drives
    if drives.transport == "canopen":
        from needle.drivers.can.config import BusConfig
        BusConfig(interface=drives.interface, channel=drives.channel, port=drives.port).ensure_free()


def result_line(name: str, m: dict, out: Path) -> str:
    """The run in one line: how it really ended (a stop names its first fault and when it came)."""
    tgt = m.get("targeting", {})
    faults = m.get("faults") or []
    if m.get("target_reached") or not faults:
        end = f"{m.get('end_reason')} after {m.get('duration_s', 0):.1f} s"
    else:
        end = f"stopped by {faults[0]['code']} at {faults[0]['t']:.1f} s (ended at {m.get('duration_s', 0):.1f} s)"
    return (f"{name}: {end}; along-path error {tgt.get('along_path_mm', float('nan')):+.2f} mm, total "
            f"{tgt.get('total_mm', float('nan')):.2f} mm, tip in beam {100 * (m.get('tip_in_beam_fraction') or 0):.1f} %, "
            f"limit violations {m.get('limit_violations')}; run folder {out}")


def stop_line(stop, out: Path) -> str:
    """What a stop signal left behind (the runner has quick-stopped and written what it could)."""
    from needle.scenarios.record.recorder import METRICS

    metrics = out / METRICS
    if not metrics.is_file():
        return f"{stop} before the run started; nothing recorded in {out}"
    try:
        at = json.loads(metrics.read_text()).get("duration_s", 0.0)
    except (OSError, ValueError):
        at = float("nan")
    return f"{stop} at t = {at:.1f} s: quick stop; end record, metrics.json and report in {out}"


def main(args: argparse.Namespace) -> int:
    from needle.scenarios.schema import load_scenario
    from needle.scenarios.run.stop_signals import StopSignal, stop_on_signals

    if args.suite:
        from needle.scenarios.run.suite import check_suite, run_suite
        if args.check:
            return check_suite(args.suite, json_output=args.json)
        try:
            with stop_on_signals():
                return run_suite(args.suite, args.out, args.checkpoint, json_output=args.json)
        except StopSignal as stop:
            sys.stderr.write(f"\nsuite {args.suite}: {stop}: the run in progress quick-stopped and wrote its metrics; "
                             "the later runs were not started\n")
            return 128 + stop.signum
    scenario = apply_overrides(load_scenario(args.scenario), args)
    from needle.scenarios.run.checks import check_scenario
    from needle.scenarios.run.runner import run_scenario

    checked = check_scenario(scenario)          # before any folder is made
    if args.check:
        line = checked.summary()
        emit_json({"scenario": scenario.name, "ok": True, "summary": line}) if args.json else print(line)
        return 0
    from needle.scenarios.record.run_folder import new_run_folder

    refuse_busy_bus(scenario)                   # a second run on the same CAN port, before any folder
    # --out as given; by default a fresh folder named after the scenario, claimed by this run alone
    out = prepare_out(args.out) if args.out is not None else new_run_folder(Path("runs"), scenario.name)

    try:
        with stop_on_signals():
            result = run_scenario(scenario, out, args.checkpoint, progress=_progress_line(args.json))
    except BaseException as error:
        if not args.json:
            sys.stderr.write("\n")           # end the progress line before the error's own line
        if isinstance(error, StopSignal):
            sys.stderr.write(f"{scenario.name}: {stop_line(error, out)}\n")
            return 128 + error.signum
        raise
    if not args.json:
        sys.stderr.write("\n")
    m = result.metrics
    if args.json:
        emit_json(m)
    else:
        print(result_line(scenario.name, m, out))
    if not m.get("target_reached"):
        sys.stderr.write(f"{scenario.name}: {m.get('outcome', 'target not reached')}\n")
        return 1
    return 0
