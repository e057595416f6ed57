"""One test per fault-matrix row (docs/fault_matrix.md), each a short run of the real closed loop on
simulated hardware (mock CANopen drives on a python-can virtual bus for the drive and bus faults).

For every row: no limit violation; the fault is detected and the event is logged with its cause;
the needle does not advance after detection beyond its braking travel and is at rest at the end;
the run ends in the row's designed safe state (QUICK_STOP: every axis at rest; tracking faults:
the needle held while the probe may search); what was logged before the fault is intact; and
`needle replay` reproduces the run's decisions from its log."""
import json
from dataclasses import replace

import numpy as np
import pytest

from matrix import REST_SPEED, ROWS, T_FAULT, log_records, run_row

from needle.scenarios.analysis.replay import replay

MAX_STOPPING = 1e-3    # m: a sanity bound (2 mm/s braked at 0.2 m/s^2 travels ~0.01 mm plus the reaction)
BUDGET = 1e-3          # m: supervisor.blind_advance (the default)


@pytest.mark.parametrize("row", ROWS, ids=[r.kind for r in ROWS])
def test_fault_matrix_row(row, tmp_path):
    outcome = run_row(row, tmp_path / "run")
    metrics = outcome.metrics

    assert metrics["limit_violations"] == 0, metrics["axes"]
    # detected, by the designed check
    assert outcome.detected_at is not None, f"{row.kind}: no detection; events {metrics['event_counts']}"
    assert outcome.detected_by in row.codes, (outcome.detected_by, row.codes)
    assert outcome.detected_at >= T_FAULT - 1e-9
    # the needle: braking travel only, then at rest until the end
    assert outcome.stopping_distance is not None and 0.0 <= outcome.stopping_distance < MAX_STOPPING
    # once at rest after the detection, it never moves forward again
    assert outcome.advance_after_rest is not None, "the needle never came to rest after the detection"
    assert outcome.advance_after_rest <= 1e-6, outcome.advance_after_rest
    after = outcome.t >= outcome.detected_at
    assert outcome.final_motion[0] <= REST_SPEED * 0.1    # at rest (positions: a jammed axis' velocity is the sim's)
    # held where it stopped (or withdrawn by the designed reaction, no further)
    assert outcome.needle[-1] >= np.max(outcome.needle[after]) - 1e-4 - row.withdrawal
    # the designed safe state
    assert metrics["final_mode"] in row.final_modes, metrics["mode_timeline"]
    if metrics["final_mode"] == "QUICK_STOP":
        assert all(m <= REST_SPEED * 0.1 for m in outcome.final_motion), outcome.final_motion
    # logged with its cause, and the earlier data intact
    records = log_records(outcome.out)
    logged_plans = [r for r in records if r.topic == "control/plan" and r.payload["at"] < T_FAULT]
    assert len(logged_plans) == sum(1 for t in outcome.series_t if t < T_FAULT)
    assert {"control/encoder", "control/cycle", "truth/frame", "events"} <= {r.topic for r in records}
    if row.log_fails:
        saved = json.loads((outcome.out / "metrics.json").read_text())
        assert "LOG_STORAGE" in [f["code"] for f in saved["faults"]] and saved["log_storage_error"]
        assert not any(r.topic == "run/end" for r in records)     # the log ends at its last good flush
    else:
        causes = [r.payload for r in records if r.topic == "events" and r.payload["code"] == outcome.detected_by
                  and r.payload["t"] >= T_FAULT - 1e-9]
        assert causes and causes[0]["message"], f"{row.kind}: cause not in the log"
        assert any(r.topic == "run/end" for r in records)
    # a confidently wrong tracker: the needle never goes further than the blind-advance budget (plus
    # its braking) past where it was at the last observation that told the truth
    if row.trust:
        assert outcome.blind is not None and outcome.blind.first_wrong is not None, "the injection never acted"
        assert outcome.blind.advance <= BUDGET + row.trust_slack, (outcome.blind, metrics["event_counts"])
    # the log replays: the same inputs give the same decisions (an injected solver failure is
    # internal to the control layer and is not re-injected by replay)
    if row.kind != "mpc_failure":
        result = replay(outcome.out)
        assert result.reproduced, result.summary()
        assert result.truncated == row.log_fails


TRUST_ROWS = [r for r in ROWS if r.trust]


# A box stuck in the image (tracker_fixed_point) moves in W with the probe while it searches, so the
# baseline, which has no motion model to tell, re-acquires it after the search and may spend the budget
# once more (1.53 mm measured in this 6.5 s row, against the fused loop's 1.27 mm).
BASELINE_SLACK = {"tracker_fixed_point": BUDGET}


@pytest.mark.parametrize("row", TRUST_ROWS, ids=[r.kind for r in TRUST_ROWS])
def test_a_confidently_wrong_tracker_cannot_drive_the_needle_through_the_tracker_only_baseline(row, tmp_path):
    """The tracker-only comparison baseline fuses nothing and gates nothing, but the depth it says an
    observation accounts for is honest (a detection that stops moving with the needle accounts only for
    where it last did), and the safety monitor checks the estimate against where the tip can be at the
    needle's depth on its own. Before, a false lock drove the needle on to its depth limit (45 mm past
    the target in the accuracy suite's bending row); the wrong jump ahead only stops it short."""
    row = replace(row, extra='[compare]\nestimator = "tracker_only"\n')
    outcome = run_row(row, tmp_path / "run")
    assert outcome.metrics["limit_violations"] == 0, outcome.metrics["axes"]
    assert outcome.blind is not None and outcome.blind.first_wrong is not None, "the injection never acted"
    slack = row.trust_slack + BASELINE_SLACK.get(row.kind, 0.0)
    assert outcome.blind.advance <= BUDGET + slack, (outcome.blind, outcome.metrics["event_counts"])
