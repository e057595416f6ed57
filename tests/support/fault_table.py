"""Print the fault matrix with the detection time and the needle's stopping distance measured in
simulation, one short closed-loop run per row (the runs test_fault_matrix.py checks).

    python tests/support/fault_table.py [--json]

Detection time = time of the first event reporting the fault (a Fault with the row's code, or the
mode change to TRACKING_LOST for tracking faults) minus the injection time; the loop sees an
injection at its next drive cycle (11.1 ms) or frame (33.3 ms), so that is the resolution.
Stopping distance = how far the needle stage travelled forward from detection until at rest
(true stage position from the simulator, per drive cycle).

For the rows with a confidently wrong tracker (`trust`), a second table: the needle's furthest
advance past where it was at the last observation that told the truth (ground truth: confident,
within 2 mm of the true tip, tip in the beam), the time from that observation to the named stop
(or, where the needle is only held, to the hold), and what rejected the wrong observations.

    python tests/support/fault_table.py [--json] [--only KIND,KIND]"""
import json
import sys
import tempfile
from pathlib import Path

from matrix import ROWS, run_row


def main(argv) -> int:
    results = []
    only = argv[argv.index("--only") + 1].split(",") if "--only" in argv else None
    with tempfile.TemporaryDirectory() as tmp:
        for k, row in enumerate(ROWS):
            if only is not None and row.kind not in only:
                continue
            outcome = run_row(row, Path(tmp) / f"run{k}")
            blind = outcome.blind
            checks = sorted({e.data.get("check") for e in outcome.events if e.code == "OBSERVATION_IMPLAUSIBLE"})
            results.append({"fault": row.name, "kind": row.kind, "transport": row.transport,
                            "detected_by": outcome.detected_by,
                            "detection_ms": None if outcome.detection_time is None else 1e3 * outcome.detection_time,
                            "stopping_mm": None if outcome.stopping_distance is None else 1e3 * outcome.stopping_distance,
                            "final_mode": outcome.metrics.get("final_mode"),
                            "limit_violations": outcome.metrics.get("limit_violations"),
                            "detection": row.detection, "reaction": row.reaction,
                            "blind_advance_mm": None if blind is None else 1e3 * blind.advance,
                            "last_truthful_s": None if blind is None else blind.last_trusted,
                            "stop": None if blind is None or blind.stop is None else blind.stop.code,
                            "to_stop_s": None if blind is None else blind.time_to_stop,
                            "to_hold_s": None if blind is None or blind.held_at is None else blind.held_at - blind.last_trusted,
                            "rejected_by": checks})
    if "--json" in argv:
        json.dump(results, sys.stdout, indent=2)
        print()
        return 0
    print("| fault | injection (transport) | detected by | detection (ms) | needle stopping distance (mm) | end mode | limit violations |")
    print("|---|---|---|---:|---:|---|---:|")
    for r in results:
        print(f"| {r['fault']} | `{r['kind']}` ({r['transport']}) | {r['detected_by']} | {r['detection_ms']:.1f} | "
              f"{r['stopping_mm']:.4f} | {r['final_mode']} | {r['limit_violations']} |")
    trust = [r for r in results if r["blind_advance_mm"] is not None]
    if trust:
        print()
        print("| fault | needle advance after the last truthful observation (mm) | to the hold (s) | to the named stop (s) | rejected as |")
        print("|---|---:|---:|---:|---|")
        for r in trust:
            hold = "-" if r["to_hold_s"] is None else f"{r['to_hold_s']:.2f}"
            stop = "-" if r["to_stop_s"] is None else f"{r['to_stop_s']:.2f} ({r['stop']})"
            print(f"| {r['fault']} | {r['blind_advance_mm']:.3f} | {hold} | {stop} | {', '.join(r['rejected_by']) or '-'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
