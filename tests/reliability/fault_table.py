"""Print the fault matrix with the detection time and the needle's stopping distance measured in
simulation, one short closed-loop run per row (the runs test_fault_matrix.py checks).

    python tests/reliability/fault_table.py [--json]

Detection time = time of the first event reporting the fault (a Fault with the row's code, or the
mode change to TRACKING_LOST for tracking faults) minus the injection time; the loop sees an
injection at its next drive cycle (11.1 ms) or frame (33.3 ms), so that is the resolution.
Stopping distance = how far the needle stage travelled forward from detection until at rest
(true stage position from the simulator, per drive cycle)."""
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from matrix import ROWS, run_row  # noqa: E402


def main(argv) -> int:
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, row in enumerate(ROWS):
            outcome = run_row(row, Path(tmp) / f"run{k}")
            results.append({"fault": row.name, "kind": row.kind, "transport": row.transport,
                            "detected_by": outcome.detected_by,
                            "detection_ms": None if outcome.detection_time is None else 1e3 * outcome.detection_time,
                            "stopping_mm": None if outcome.stopping_distance is None else 1e3 * outcome.stopping_distance,
                            "final_mode": outcome.metrics.get("final_mode"),
                            "limit_violations": outcome.metrics.get("limit_violations"),
                            "detection": row.detection, "reaction": row.reaction})
    if "--json" in argv:
        json.dump(results, sys.stdout, indent=2)
        print()
        return 0
    print("| fault | injection (transport) | detected by | detection (ms) | needle stopping distance (mm) | end mode | limit violations |")
    print("|---|---|---|---:|---:|---|---:|")
    for r in results:
        print(f"| {r['fault']} | `{r['kind']}` ({r['transport']}) | {r['detected_by']} | {r['detection_ms']:.1f} | "
              f"{r['stopping_mm']:.4f} | {r['final_mode']} | {r['limit_violations']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
