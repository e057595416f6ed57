"""The fault matrix as data: one row per fault, the short scenario it runs in, and how each run is
measured (detection time, needle stopping distance). Used by test_fault_matrix.py and by
fault_table.py (which prints the table for docs/fault_matrix.md)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from needle.config import loads_toml
from needle.scenarios.record.runlog import LOG_NAME, read_run_log
from needle.scenarios.run.runner import ClosedLoopRun
from needle.scenarios.schema import Scenario

T_FAULT = 4.4999       # s: the insertion runs from about 3.5 s; just before a frame, so detection times are not rounded up to it
STOP_MODES = ("QUICK_STOP",)
HOLD_MODES = ("TRACKING_LOST", "SEARCH", "FAULT", "QUICK_STOP")
REST_SPEED = 1e-5      # m/s

# what every row's scenario shares after its bench and insertion: tracker, clock, drives, the injection
RUN = """[tracker]
kind = "{tracker}"
[clock]
duration = {duration}
[drives]
transport = "{transport}"
channel = "rel-{name}"
[output]
video = false
{extra}
[[injections]]
kind = "{kind}"
t = {t}
duration = {length}
axis = "{axis}"
"""

BASE = """
name = "{name}"
seed = 3
[world]
medium = "phantom"
case = "in_plane_moving"
insertion_angle_deg = 30.0
curvature = 0.5
[insertion]
speed = 0.002
target_depth = 0.04
start_delay = 0.3
hold = 0.5
""" + RUN

# Out-of-plane at 60 degrees, the bevel bending the tip away from the probe stage's reach: the
# nominal path to the target stays within probe_y's 30 mm (the load check passes), the bent tip
# does not. The probe follows to its limit, the tip leaves the beam, and a tracker that then
# reports where the shaft crosses the imaging plane (`tracker_shaft_crossing`) is the false lock.
FALSE_LOCK = """
name = "{name}"
seed = 3
[world]
medium = "phantom"
case = "out_of_plane"
insertion_angle_deg = 60.0
curvature = 1.5
bevel_roll_deg = 180.0
[insertion]
speed = 0.005
target_depth = 0.08
start_delay = 0.3
hold = 0.5
""" + RUN
TEMPLATES = {"in_plane": BASE, "false_lock": FALSE_LOCK}


@dataclass(frozen=True)
class Row:
    name: str                 # the fault, as the matrix names it
    kind: str                 # injection kind
    codes: tuple              # event codes any one of which is the detection (the logged cause)
    transport: str = "direct"
    axis: str = "needle"
    length: float = 0.0       # injection duration, s
    tracker: str = "simulated"
    final_modes: tuple = STOP_MODES
    duration: float = 6.5     # run length, s
    extra: str = ""
    detection: str = ""       # how it is detected (for the table)
    reaction: str = ""        # the designed reaction (for the table)
    log_fails: bool = False   # the log itself is the victim: the cause is in metrics.json
    template: str = "in_plane"  # which scenario it runs in (TEMPLATES)
    trust: bool = False       # a tracker that is confidently wrong: the needle's advance after the last
                              # truthful observation must stay within the blind-advance budget
    trust_slack: float = 1e-4  # m beyond the budget allowed for that (braking; see the fixed-point row)
    withdrawal: float = 0.0   # m the designed reaction withdraws the needle after it stopped (a stuck-tip check)


ROWS = (
    Row("CAN frame loss burst (TPDOs of one drive, 0.3 s)", "can_frame_loss", ("PDO_TIMEOUT",), "canopen", length=0.3,
        detection="master: no fresh TPDO for max_missed_cycles (3) SYNCs -> PDO_TIMEOUT",
        reaction="quick stop of every axis, motion refused until reset"),
    Row("CAN frame delay burst (TPDOs one SYNC late, 0.3 s)", "can_frame_delay", ("PDO_TIMEOUT",), "canopen", length=0.3,
        detection="master: SYNC counter echo older than this SYNC for 3 SYNCs -> PDO_TIMEOUT",
        reaction="quick stop of every axis"),
    Row("heartbeat loss of one drive", "heartbeat_loss", ("HEARTBEAT_LOST",), "canopen", axis="probe_x",
        detection="master heartbeat watchdog: no beat for heartbeat_timeout (150 ms)",
        reaction="quick stop of every axis"),
    Row("EMCY over-current", "emcy_overcurrent", ("EMCY",), "canopen", axis="probe_x",
        detection="drive EMCY 0x2310 (and FAULT in the statusword)", reaction="quick stop of every axis"),
    Row("EMCY following error (needle mechanism jams)", "following_error", ("EMCY", "MOTION_NOT_ALLOWED"), "canopen",
        detection="control safety: the needle setpoint runs more than the blind-advance budget (+ one plan step) past "
                  "the last confirmed tip, before the drive's following error > 0x6065 window -> EMCY 0x8611",
        reaction="quick stop of every axis"),
    Row("bus-off / interface error", "can_bus_off", ("BUS_ERROR",), "canopen",
        detection="python-can raises CanError on send -> BUS_ERROR",
        reaction="every axis latched; drives get no new setpoints and hold (CSP), watchdogs stop them"),
    Row("frozen encoder (needle)", "frozen_encoder", ("ENCODER_FROZEN", "MOTION_NOT_ALLOWED"), "canopen",
        detection="control safety: the needle setpoint runs more than the blind-advance budget (+ one plan step) past "
                  "the last confirmed tip, before the master sees position actual unchanged 5 SYNCs with the "
                  "setpoint beyond the following-error window",
        reaction="quick stop of every axis"),
    Row("encoder jump (needle, +5 mm)", "encoder_jump", ("ENCODER_JUMP",), "canopen",
        detection="control safety: position step larger than v_max dt + a_max dt^2 / 2 + 0.2 mm",
        reaction="fault -> quick stop (safety layer brakes every axis)"),
    Row("US frames stopped", "frames_stopped", ("FRAME_STALE",), length=5.0,
        detection="safety: no frame for frame_timeout (0.2 s) while imaging is needed", reaction="fault -> quick stop"),
    Row("US frames frozen (same frame repeated)", "frames_frozen", ("FRAME_STALE",), length=5.0,
        detection="safety: acquisition time does not advance for frame_timeout (0.2 s)", reaction="fault -> quick stop"),
    Row("US frames corrupted: noise", "frames_corrupt", ("MODE_CHANGE",), length=5.0, tracker="ncc",
        final_modes=HOLD_MODES,
        detection="tracker confidence / estimator gate -> LOST -> TRACKING_LOST",
        reaction="needle brakes and holds, probe searches; SEARCH timeout -> fault"),
    Row("US frames corrupted: black", "frames_black", ("FRAME_STALE",), length=5.0,
        detection="frame check rejects constant images; safety FRAME_STALE after 0.2 s", reaction="fault -> quick stop"),
    Row("US frames corrupted: wrong size", "frames_wrong_size", ("FRAME_STALE",), length=5.0,
        detection="frame check rejects a size the geometry does not describe; FRAME_STALE after 0.2 s",
        reaction="fault -> quick stop"),
    Row("tracker output NaN", "tracker_nan", ("MODE_CHANGE",), length=5.0, final_modes=HOLD_MODES,
        detection="estimator: non-finite observation = miss -> LOST -> TRACKING_LOST",
        reaction="needle brakes and holds, probe searches"),
    Row("tracker output inf", "tracker_inf", ("MODE_CHANGE",), length=5.0, final_modes=HOLD_MODES,
        detection="estimator: non-finite observation = miss -> LOST -> TRACKING_LOST",
        reaction="needle brakes and holds, probe searches"),
    Row("tracker output off-image", "tracker_off_image", ("OBSERVATION_IMPLAUSIBLE", "MODE_CHANGE"), length=5.0,
        final_modes=HOLD_MODES, trust=True,
        detection="plausibility: outside where the kinematics allow the tip (OFF_PATH) -> LOST -> TRACKING_LOST",
        reaction="needle brakes and holds"),
    Row("tracker confidently wrong: a jump (+80, +40 px)", "tracker_wrong", ("OBSERVATION_IMPLAUSIBLE", "MODE_CHANGE"),
        length=5.0, final_modes=HOLD_MODES, trust=True,
        detection="plausibility: outside where the kinematics allow the tip (OFF_PATH) -> LOST -> TRACKING_LOST",
        reaction="needle brakes and holds"),
    Row("tracker confidently wrong: on the shaft 10 mm behind the tip", "tracker_on_shaft",
        ("OBSERVATION_IMPLAUSIBLE", "MODE_CHANGE"), length=5.0, final_modes=HOLD_MODES, trust=True,
        detection="plausibility: behind the shortest cut the tip can have (ON_SHAFT) -> LOST -> TRACKING_LOST",
        reaction="needle brakes and holds, probe searches"),
    Row("tracker confidently wrong: stuck on a fixed point", "tracker_fixed_point",
        ("OBSERVATION_IMPLAUSIBLE", "BLIND_ADVANCE", "MODE_CHANGE"), length=11.0, duration=15.0, trust=True,
        withdrawal=3.5e-3,        # up to the most friction may hold (blind_advance_max) and the check's 0.5 mm
        # the along-path offset is smoothed (weight 0.2 per observation), so the depth a fixed point
        # accounts for lags it by about four frames: 0.27 mm at 2 mm/s on top of the budget
        trust_slack=3e-4,
        detection="progress: the observations stop moving with the needle (NO_PROGRESS), blind-advance budget "
                  "(1 mm) -> TRACKING_LOST",
        reaction="needle brakes and holds, the probe stops over the held point (in elevation where the estimate "
                 "had the tip, if it was lost well inside the slice); the needle withdraws up to blind_advance_max "
                 "(3 mm) plus 0.5 mm under the held probe (STUCK_CHECK): the point does not come back with it -> "
                 "TIP_UNCONFIRMED, fault -> quick stop"),
    Row("shaft-crossing false lock (out-of-plane, probe at its limit)", "tracker_shaft_crossing",
        ("TIP_UNREACHABLE", "TIP_UNCONFIRMED"), length=14.0,
        duration=16.0, template="false_lock", trust=True, extra="[control.supervisor]\nsearch_timeout = 1.5\n",
        detection="reachability: the predicted tip needs probe_y beyond its limit (TIP_UNREACHABLE); crossing "
                  "echoes rejected (OUT_OF_PLANE / NO_PROGRESS); budget spent -> TIP_UNCONFIRMED",
        reaction="named stop: fault -> quick stop; the needle does not advance again"),
    Row("tip invisible longer than allowed", "tip_invisible", ("SEARCH_TIMEOUT", "MODE_CHANGE"), length=10.0,
        duration=8.0, extra="[control.supervisor]\nsearch_timeout = 1.5\n",
        detection="lost_timeout (0.3 s) -> TRACKING_LOST; search_timeout -> FAULT",
        reaction="needle brakes, probe searches, then fault -> quick stop"),
    Row("MPC solver failure", "mpc_failure", ("MPC_FAILURE",), length=1.0,
        detection="solver raises / reports failure / violates constraints -> MPC_FAILED, MPC_FAILURE fault",
        reaction="braking reference, fault -> quick stop"),
    Row("control step overrun (0.1 s stall)", "step_overrun", ("STEP_OVERRUN",), length=0.1,
        detection="runner: step longer than its period (sim: modelled stall; real time: > 2 frame periods)",
        reaction="drives hold the last setpoint during the stall; fault -> quick stop"),
    Row("clock going backwards (frame timestamps -0.5 s)", "clock_backwards", ("CLOCK_BACKWARDS",), length=1.0,
        detection="safety: an input timestamp earlier than the previous one of its stream",
        reaction="fault -> quick stop"),
    Row("clock going backwards (needle encoder timestamps -0.5 s)", "encoder_clock_backwards", ("CLOCK_BACKWARDS",),
        length=1.0, detection="safety: an encoder timestamp earlier than the previous one of its axis",
        reaction="fault -> quick stop (the sample is not fused)"),
    Row("log storage full (ENOSPC)", "log_storage_full", ("LOG_STORAGE",), log_fails=True,
        detection="the OS refuses the log write at the next flush -> LogStorageError",
        reaction="fault -> quick stop; run continues in memory; log ends at its last flush"),
    Row("log storage unwritable (EROFS)", "log_unwritable", ("LOG_STORAGE",), log_fails=True,
        detection="the OS refuses the log write at the next flush -> LogStorageError",
        reaction="fault -> quick stop; log ends at its last flush"),
    Row("operator stop request", "operator_stop", ("OPERATOR_STOP",),
        detection="operator request (immediate)", reaction="quick stop of every axis"),
)


def scenario_for(row: Row, t: float = T_FAULT) -> Scenario:
    name = row.kind.replace("_", "-")
    text = TEMPLATES[row.template].format(name=name, tracker=row.tracker, duration=row.duration,
                                          transport=row.transport, extra=row.extra, kind=row.kind, t=t,
                                          length=row.length, axis=row.axis)
    return loads_toml(text, Scenario, source=f"fault matrix row {row.kind}")


@dataclass
class Outcome:
    row: Row
    out: Path
    metrics: dict
    events: list
    t: np.ndarray               # drive-cycle times, s
    needle: np.ndarray          # true needle stage position per cycle, m
    needle_velocity: np.ndarray
    detected_at: float | None
    detected_by: str | None
    stopping_distance: float | None   # m, needle travel from detection until at rest (its furthest point)
    advance_after_rest: float | None  # m
    series_t: list = field(default_factory=list)
    final_motion: tuple = ()          # m each axis moved over the last 0.1 s of the run (at rest: ~0)
    blind: "BlindAdvance | None" = None   # the needle's advance after the last truthful observation

    @property
    def detection_time(self) -> float | None:
        return None if self.detected_at is None else self.detected_at - T_FAULT


def detection(events, row: Row, t_fault: float = T_FAULT):
    """The first event after the injection that reports the fault: a Fault with one of the row's
    codes, or (tracking faults) the mode change to TRACKING_LOST / FAULT."""
    for event in events:
        if event.t < t_fault - 1e-9:
            continue
        kind = type(event).__name__
        if event.code in row.codes and (kind == "Fault" or event.code != "MODE_CHANGE"):
            return event
        if "MODE_CHANGE" in row.codes and event.code == "MODE_CHANGE" and \
                event.data.get("to") in ("TRACKING_LOST", "FAULT"):
            return event
        if kind == "Fault" and event.code != "MODE_CHANGE":
            return event        # any fault after the injection is its detection (e.g. a faster check)
    return None


def run_row(row: Row, out: Path, t_fault: float = T_FAULT) -> Outcome:
    run = ClosedLoopRun(scenario_for(row, t_fault), out)
    result = run.run()
    cycles = run.recorder.cycles
    t = np.asarray(cycles["t"])
    pos = np.asarray(cycles["pos"])[:, 0]
    vel = np.asarray(cycles["vel"])[:, 0]
    event = detection(result.events, row, t_fault)
    stopping = advance = None
    if event is not None:
        after = t >= event.t - 1e-12
        p0 = float(np.interp(event.t, t, pos))
        peak = int(np.flatnonzero(after)[np.argmax(pos[after])])
        stopping = max(0.0, float(pos[peak] - p0))          # forward travel after detection
        # once the braking needle is at rest (by its positions: a jammed axis' velocity is the sim's), how
        # far it moved forward again (0 when it stays stopped)
        speed = np.abs(np.gradient(pos, t)) if len(t) > 1 else np.zeros_like(pos)
        slow = np.flatnonzero(after & (speed <= REST_SPEED))
        rest = int(slow[0]) if slow.size else None
        advance = None if rest is None else max(0.0, float(np.max(pos[rest:]) - pos[rest]))
    return Outcome(row, out, result.metrics, result.events, t, pos, vel,
                   None if event is None else float(event.t), None if event is None else event.code,
                   stopping, advance, list(run.recorder.series["t"]),
                   tuple(float(v) for v in np.ptp(np.asarray(cycles["pos"])[-10:], axis=0)),
                   blind_advance(run, result.events) if row.trust else None)


def log_records(out: Path):
    return list(read_run_log(out / LOG_NAME))


# ---------------------------------------------------------------- trust: blind advance after the last good sighting
TRUST_RADIUS = 1e-3     # m: a confident observation within this of the true tip (in the image), with the tip
                        # in the beam, tells the truth (the simulated tracker's noise is 1.5 px = 0.45 mm)
# injections whose every observation is wrong while they act (a fixed point stays near the tip at first)
UNTRUTHFUL = ("tracker_wrong", "tracker_off_image", "tracker_on_shaft", "tracker_fixed_point")
NAMED_STOPS = ("TIP_UNCONFIRMED", "TIP_UNREACHABLE", "TARGET_UNREACHABLE")


@dataclass(frozen=True)
class BlindAdvance:
    advance: float            # m: the most the true needle stage went forward past its position at the latest truthful sighting
    last_trusted: float       # s: that sighting (the one before the worst blind stretch)
    first_wrong: float | None  # s: the first confident observation that was not the tip (None: there was none)
    stop: object | None       # the first named-stop Fault (or any Fault)
    held_at: float | None     # s: when the needle was held (TRACKING_LOST) after that sighting

    @property
    def time_to_stop(self) -> float | None:
        """s from the last truthful observation before the worst blind stretch to the named stop."""
        return None if self.stop is None else self.stop.t - self.last_trusted


def blind_advance(run: ClosedLoopRun, events) -> BlindAdvance:
    """From the run's ground truth (which the controller never sees): a confident observation within
    TRUST_RADIUS of the true tip, with the tip in the beam, tells the truth. For every drive cycle, how
    far the true needle stage is past where it was at the latest truthful sighting; the largest of
    these is the run's blind advance."""
    s = run.recorder.series
    geometry = run.world.geometry
    spacing = np.array([geometry.spacing_x, geometry.spacing_z])
    t = np.asarray(s["t"])
    box = np.asarray(s["box"], dtype=float)
    centre = box[:, :2] + box[:, 2:] / 2.0
    error = np.linalg.norm((centre - np.asarray(s["tip_px"])) * spacing, axis=1)
    confident = np.asarray(s["confidence"], dtype=float) >= 0.3
    true = (error <= TRUST_RADIUS) & ~np.asarray(s["absent"], dtype=bool)
    for injection in run.scenario.injections:
        if injection.kind in UNTRUTHFUL:
            true &= ~((t >= injection.t) & (t < injection.t + injection.duration))
    inserting = np.isin(np.asarray(s["mode"]), ("INSERT", "TRACKING_LOST", "SEARCH"))
    good_t = t[confident & true]
    wrong = np.flatnonzero(confident & ~true & inserting)
    cycles = run.recorder.cycles
    ct, pos = np.asarray(cycles["t"]), np.asarray(cycles["pos"])[:, 0]
    latest = np.searchsorted(good_t, ct, side="right") - 1
    valid = latest >= 0
    reference = np.interp(good_t[latest[valid]], ct, pos)
    blind = pos[valid] - reference
    worst = int(np.argmax(blind))
    stop = next((e for e in events if type(e).__name__ == "Fault" and e.code in NAMED_STOPS), None) or \
        next((e for e in events if type(e).__name__ == "Fault"), None)
    first_wrong = float(t[wrong[0]]) if wrong.size else None
    last = float(good_t[latest[valid][worst]])
    held = next((e.t for e in events if e.code == "MODE_CHANGE" and e.data.get("to") == "TRACKING_LOST"
                 and e.t >= last), None)
    return BlindAdvance(float(max(blind[worst], 0.0)), last, first_wrong, stop, held)
