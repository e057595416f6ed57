"""Modes of the insertion and the arrows between them, as data (TRANSITIONS), and the supervisor
that fires them and says what each mode asks of the controller (an Intent).

IDLE -> HOMING -> APPROACH -> INSERT -> TARGET_REACHED (hold) -> RETRACT -> IDLE
TARGET_REACHED -> retarget (the tip fell short of the target during the hold, or, with the `back`
       overshoot rule, went past it) -> INSERT
INSERT -> TRACKING_LOST (needle brakes) -> SEARCH (probe sweeps around the predicted tip)
       -> reacquired -> INSERT
SEARCH -> stuck tip (the image shows a tip held behind the needle past the budget) -> STUCK_CHECK
       (the needle withdraws past the deficit, the probe held) -> the tip moved back with it -> SEARCH
any active mode -> FAULT -> QUICK_STOP -> (operator reset) -> IDLE

The needle never advances while the tip estimate's largest 1-sigma exceeds `max_tip_sigma`, while
tracking has been lost longer than `lost_timeout`, or further than `blind_advance` past the depth the
last confirmed tip observation accounts for (the blind-advance budget); the probe may keep moving to
search. Insertion resumes only on a confirmed tip with budget left. Named stops (Faults, then quick
stop): TIP_UNCONFIRMED (the search, or the budget, ran out for `search_timeout`), TIP_UNREACHABLE (the
probe cannot follow the predicted tip: a probe axis at its limit), TARGET_UNREACHABLE (the needle is
at its depth limit short of the target). Every mode change is an Event.

Stuck tip: friction can hold the tip while the stage goes on until the tissue gives, by more than the
budget (the calibration insertion saw only a few slips), and a needle that stops on it waits for a
slip that never comes. A false lock (the tracker on a fixed feature) looks the same from the image:
a tip that stays put while the needle advances. So the supervisor asks the tissue: with the image
showing a tip held behind the needle for STUCK_SETTLE while searching, by no more than
`blind_advance_max` (the most friction is taken to hold, whatever the tissue), it withdraws the needle
(only back: the safety layer holds it to that) by up to `blind_advance_max` plus
`stuck_check_distance`, the probe brought to rest and held (in elevation where the estimate has the
tip, for a tip lost well inside the slice). A tip held by friction comes back with
the needle once the compression is gone; a fixed feature does not move, nor does a box fixed in the
image while the probe stands still (the return is measured only then). A tip that came back by half
the check distance (along the axis, as the image shows it) is the needle's: the budget rises to
STICK_SLIP_MARGIN times the deficit friction held (how far the needle withdrew before it came back;
at most `blind_advance_max`; the estimator and the safety layer take the same budget from the
control loop) and the search goes on, ending as any other on a confirmed tip with budget left. One
that did not is a named stop, TIP_UNCONFIRMED.

Elevation: while inserting, the probe leads the tip by the elevation drift the estimator has seen
(per metre of insertion) and dithers a little in elevation, so the tip's echo samples both flanks of
the beam profile (control/elevation.py), except within the approach distance of the target; a search
starts its sweep on the side the drift points to, and as wide as the tip's elevation was uncertain while
it was last tracked (SEARCH_START_SIGMAS of it, at most the slice half-width), widening with time: the
needle stands still in SEARCH, so a tip tracked within 0.1 mm of the plane until it vanished is still
there (an occluder, a shadow) and a sweep that starts a whole half-slice out only takes the beam off it.
Such a tip, lost well inside the slice, is searched for close to the plane for half the search timeout
(the sweep widening only at `held_elevation_speed`), then as widely as any other.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Callable, Iterable, Optional

import numpy as np

from needle.events import Event, Fault, Severity
from needle.geometry import ImageGeometry

from needle.control.config import STICK_SLIP_MARGIN, ControlConfig
from needle.control.elevation import dither, echo_locates_tip
from needle.control.kinematics import AxialLag, ImagingModel, NeedleModel, braking_distance
from needle.control.plausibility import MIN_IN_IMAGE
from needle.control.reachability import Workspace
from needle.types import PROBE_AXES, StateEstimate, TrackingStatus

SOURCE = "control.supervisor"
# A search's first elevation sweep spans this many of the tip's elevation sigma while it was last
# tracked (3: where the tip is with 99.7 % probability if the loss was not the elevation's).
SEARCH_START_SIGMAS = 3.0
# The needle advances again after a search only with at least this fraction of the blind-advance budget
# left to spend (so it does not stop again at once: braking and one frame at insertion speed are a
# few hundredths of it). Not half: a tip that friction holds while the occluder hid it is found with
# most of a slip's deficit spent, and only advancing makes the tissue give (with half, the seed-1
# stick-slip run searched 10 s on a tip it saw and stopped, TIP_UNCONFIRMED).
RESUME_BUDGET_FRACTION = 0.25
# s of a search with the image showing a held tip before the stuck-tip check starts (a tip seen again
# after an occlusion settles first), and the least s at the check's depth before it is judged (the
# tissue's lag brings the tip back after the stage: at least LAG_SETTLE time constants of it)
STUCK_SETTLE = 0.5
LAG_SETTLE = 3.0
# the held tip's return is judged on the median of this many sightings: the tracker's scatter (0.1-0.2 mm)
# over the hundred frames of a check would otherwise reach half the check distance for a fixed point
STUCK_SIGHTINGS = 5
# m along the axis between two successive sightings that is no tip moving but the tracker on something
# else (an occluded tip's stand-in, then the tip again): the return is measured afresh from there
STUCK_JUMP = 0.5e-3


class Mode(str, Enum):
    IDLE = "IDLE"
    HOMING = "HOMING"
    APPROACH = "APPROACH"
    INSERT = "INSERT"
    TARGET_REACHED = "TARGET_REACHED"
    RETRACT = "RETRACT"
    TRACKING_LOST = "TRACKING_LOST"
    SEARCH = "SEARCH"
    STUCK_CHECK = "STUCK_CHECK"
    FAULT = "FAULT"
    QUICK_STOP = "QUICK_STOP"


class Trigger(str, Enum):
    START = "start"                      # operator
    HOMED = "homed"                      # every axis reports homed
    APPROACH_DONE = "approach_done"      # probe in contact over the tip (seen and located), needle at its start depth, at rest
    TARGET_REACHED = "target_reached"    # along-path distance within tolerance, needle at rest
    RETARGET = "retarget"                # during the hold the tip is off the target by more than retarget_tolerance
    TRACKING_LOST = "tracking_lost"      # lost longer than lost_timeout, or estimate too uncertain
    NEEDLE_STOPPED = "needle_stopped"    # the needle has braked to rest
    REACQUIRED = "reacquired"            # tracking again with a tight estimate
    SEARCH_TIMEOUT = "search_timeout"
    STUCK_TIP = "stuck_tip"              # searching, the image shows a tip held behind the needle past the budget
    STUCK_VERIFIED = "stuck_verified"    # the held tip moved back with the needle's withdrawal
    RETRACT = "retract"                  # operator, or hold_time elapsed at the target
    RETRACTED = "retracted"
    FAULT = "fault"                      # a Fault from the safety layer or a driver
    QUICK_STOP_ISSUED = "quick_stop_issued"
    RESET = "reset"                      # operator, once every axis is at rest


# Modes in which stages may be commanded to move (the safety layer enforces the same list).
MOTION_MODES = frozenset({Mode.APPROACH, Mode.INSERT, Mode.RETRACT, Mode.SEARCH, Mode.STUCK_CHECK})
# Which axes may move in each motion mode (the needle never moves in SEARCH; in STUCK_CHECK the needle
# only back, and the probe to come to rest, where it holds).
MOVING_AXES = {
    Mode.APPROACH: frozenset({"needle", "probe_x", "probe_y", "probe_z"}),
    Mode.INSERT: frozenset({"needle", "probe_x", "probe_y", "probe_z"}),
    Mode.RETRACT: frozenset({"needle", "probe_x", "probe_y", "probe_z"}),
    Mode.SEARCH: frozenset({"probe_x", "probe_y", "probe_z"}),
    Mode.STUCK_CHECK: frozenset({"needle", "probe_x", "probe_y", "probe_z"}),
}

_FAULTABLE = [m for m in Mode if m not in (Mode.FAULT, Mode.QUICK_STOP)]

TRANSITIONS: tuple[tuple[Mode, Trigger, Mode], ...] = (
    (Mode.IDLE, Trigger.START, Mode.HOMING),
    (Mode.HOMING, Trigger.HOMED, Mode.APPROACH),
    (Mode.APPROACH, Trigger.APPROACH_DONE, Mode.INSERT),
    (Mode.INSERT, Trigger.TARGET_REACHED, Mode.TARGET_REACHED),
    (Mode.INSERT, Trigger.TRACKING_LOST, Mode.TRACKING_LOST),
    (Mode.INSERT, Trigger.RETRACT, Mode.RETRACT),
    (Mode.TRACKING_LOST, Trigger.NEEDLE_STOPPED, Mode.SEARCH),
    (Mode.SEARCH, Trigger.REACQUIRED, Mode.INSERT),
    (Mode.SEARCH, Trigger.SEARCH_TIMEOUT, Mode.FAULT),
    (Mode.SEARCH, Trigger.RETRACT, Mode.RETRACT),
    (Mode.SEARCH, Trigger.STUCK_TIP, Mode.STUCK_CHECK),
    (Mode.STUCK_CHECK, Trigger.STUCK_VERIFIED, Mode.SEARCH),
    (Mode.STUCK_CHECK, Trigger.RETRACT, Mode.RETRACT),
    (Mode.TARGET_REACHED, Trigger.RETRACT, Mode.RETRACT),
    (Mode.TARGET_REACHED, Trigger.RETARGET, Mode.INSERT),
    (Mode.RETRACT, Trigger.RETRACTED, Mode.IDLE),
    *((m, Trigger.FAULT, Mode.FAULT) for m in _FAULTABLE),
    (Mode.FAULT, Trigger.QUICK_STOP_ISSUED, Mode.QUICK_STOP),
    (Mode.QUICK_STOP, Trigger.RESET, Mode.IDLE),
)
TABLE: dict[tuple[Mode, Trigger], Mode] = {(a, trig): b for a, trig, b in TRANSITIONS}
OPERATOR_TRIGGERS = frozenset({Trigger.START, Trigger.RETRACT, Trigger.RESET})


@dataclass(frozen=True)
class StageState:
    """Measured positions (m) and velocities (m/s) of the four axes, and whether all are homed."""

    position: dict
    velocity: dict
    homed: bool = True

    def at_rest(self, speed: float, axes: Iterable[str] = ("needle", "probe_x", "probe_y", "probe_z")) -> bool:
        return all(abs(self.velocity[a]) <= speed for a in axes)


@dataclass(frozen=True)
class Intent:
    """What the current mode asks of the MPC: where the needle goes and how fast it may, and how the
    probe follows the tip (offsets from the predicted tip per horizon step: lateral, elevation)."""

    mode: Mode
    moving_axes: frozenset
    needle_target_depth: float
    needle_speed_bounds: tuple[float, float]
    probe_offsets: np.ndarray
    target: np.ndarray
    needle_may_advance: bool
    probe_holds: bool = False   # the probe comes to rest and holds (STUCK_CHECK) ...
    probe_hold_elevation: Optional[float] = None   # ... at this elevation (W, m; None: where it is)


@dataclass(frozen=True)
class StuckCheck:
    """A stuck-tip check: the deficit the tip was estimated to be held by (m: blind travel and the lag
    at the stop), the needle's depth when it began and the depth it withdraws to at most (m)."""

    deficit: float
    from_depth: float
    depth: float
    elevation: Optional[float] = None    # where the probe holds in elevation (W, m; None: where it is)


def tip_sigma_max(estimate: StateEstimate) -> float:
    """Largest 1-sigma of the tip position over all directions (sqrt of the largest eigenvalue)."""
    return float(np.sqrt(max(np.linalg.eigvalsh(estimate.covariance).max(), 0.0)))


class Supervisor:
    def __init__(self, config: ControlConfig, on_event: Optional[Callable[[Event], None]] = None,
                 geometry: ImageGeometry | None = None):
        self.config = config
        self.cfg = config.supervisor
        self.elevation = config.elevation
        self.needle = NeedleModel.from_config(config.needle)
        self._imaging = ImagingModel.from_config(config.probe, geometry)
        # the probe dithers only where the echo locates the tip (a needle near the imaging plane)
        self._dither = echo_locates_tip(self.needle.direction, self.elevation)
        self._drift = 0.0          # the estimate's elevation drift per metre of insertion, m/m
        self._search_side = 1.0    # +1: the sweep goes to +y first
        self._elevation_sigma: Optional[float] = None   # the tip's elevation 1-sigma while last tracked, m
        self._elevation_offset = 0.0   # the tracked tip's distance from the imaging plane while last tracked, m
        self._loss_in_slice = False    # the tip was lost well inside the slice: the elevation is not why
        self._search_start = config.probe.slice_thickness / 2.0   # elevation sweep amplitude at its start, m
        self.target = np.asarray(self.cfg.target, float)
        # the target with the tissue at rest (where it was marked, while the tissue motion the image
        # shows moves `target`); the stop compares it with the tip at rest (`remaining`)
        self.target_at_rest = self.target.copy()
        self.mode = Mode.IDLE
        self.on_event = on_event
        self.events: list[Event] = []
        self._entered = 0.0
        self._lost_since: Optional[float] = None
        self._pending: list[Trigger] = []
        self._faults: list[Fault] = []
        self._lag = AxialLag(config.needle.axial_lag_time)   # axial compression still to be recovered
        self.workspace = Workspace(config, geometry)
        self._blind_since: Optional[float] = None   # since when the blind-advance budget is spent
        # the budget in force: the configured one, raised by a stuck-tip check (STUCK_CHECK, above)
        self.blind_advance = self.cfg.blind_advance
        self._held_since: Optional[float] = None    # since when a searching image shows a held tip
        self._check: Optional[StuckCheck] = None
        self._sightings: tuple = ()   # (seen tip, its position along the axis, m) since the check's last restart
        self._moved_back = 0.0                      # the held tip's return along the axis in the check, m
        self._lag_at_stop = 0.0                     # the compression lag when the needle last stopped, m
        self._at_check_depth: Optional[float] = None  # when the check's withdrawal ended
        d = self.needle.direction
        self._axis_in_image = float(d[0] ** 2 + d[2] ** 2) >= MIN_IN_IMAGE   # the image sees its motion
        self._blind_logged = False
        self._stops_reported: set[str] = set()     # named stops already reported (until a reset)

    # ------------------------------------------------------------- commands
    def request(self, trigger: Trigger) -> None:
        """An operator request (START, RETRACT, RESET), acted on at the next step if the mode allows it."""
        if trigger not in OPERATOR_TRIGGERS:
            raise ValueError(f"{trigger} is not an operator request (allowed: "
                             f"{', '.join(sorted(t.value for t in OPERATOR_TRIGGERS))})")
        self._pending.append(trigger)

    def report_fault(self, fault: Fault) -> None:
        self._faults.append(fault)

    # ----------------------------------------------------------------- step
    def step(self, t: float, stages: StageState, estimate: Optional[StateEstimate]) -> Intent:
        self._track_lag(t, stages)
        if estimate is not None:
            self._drift = float(estimate.elevation_drift)
            if estimate.status is TrackingStatus.TRACKING:
                self._elevation_sigma = float(estimate.sigma[1])
                pose = self._imaging.probe_pose(*(stages.position[a] for a in ("probe_x", "probe_y", "probe_z")))
                self._elevation_offset = abs(self._imaging.plane_offsets(estimate.tip_position, pose)[1])
        for trigger in self._triggers(t, stages, estimate):
            self._fire(t, trigger)
        return self.intent(t, stages, estimate)

    def fire(self, t: float, trigger: Trigger) -> bool:
        """Take the arrow (mode, trigger) if the table has one; returns whether the mode changed."""
        return self._fire(t, trigger)

    def _fire(self, t: float, trigger: Trigger) -> bool:
        new = TABLE.get((self.mode, trigger))
        if new is None:
            return False
        old, self.mode, self._entered = self.mode, new, t
        if new is Mode.IDLE:
            self._stops_reported.clear()
        if new is Mode.TRACKING_LOST:
            self._lag_at_stop = self.lag
        if new is Mode.INSERT:
            self._lost_since = None
        if new is Mode.SEARCH:
            self._search_side = -1.0 if self._drift < 0.0 else 1.0
            half_slice = self.config.probe.slice_thickness / 2.0
            self._search_start = half_slice if self._elevation_sigma is None else \
                min(half_slice, SEARCH_START_SIGMAS * self._elevation_sigma)
            # where the tip was (with 99.7 %) when last tracked lies inside the slice: it vanished for
            # another reason (an occluder, a shadow, the tracker) and, with the needle held, is still there
            self._loss_in_slice = self._elevation_sigma is not None and \
                self._elevation_offset + SEARCH_START_SIGMAS * self._elevation_sigma < half_slice
        self._emit(Event(t, SOURCE, "MODE_CHANGE", f"{old.value} -> {new.value} ({trigger.value})",
                         Severity.WARNING if new in (Mode.TRACKING_LOST, Mode.FAULT, Mode.QUICK_STOP)
                         else Severity.INFO, {"from": old.value, "to": new.value, "trigger": trigger.value}))
        return True

    def _emit(self, event: Event) -> None:
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)

    def _triggers(self, t: float, stages: StageState, estimate: Optional[StateEstimate]) -> list[Trigger]:
        """The triggers that hold now, in priority order: faults first, then operator, then automatic."""
        cfg = self.cfg
        fired: list[Trigger] = []
        if self._faults:
            self._faults.clear()
            fired.append(Trigger.FAULT)
        if self.mode is Mode.FAULT:
            fired.append(Trigger.QUICK_STOP_ISSUED)  # the reaction to a fault is always a quick stop
        pending, self._pending = self._pending, []
        for trigger in pending:
            if trigger is Trigger.RESET and not stages.at_rest(cfg.stopped_speed):
                continue  # reset only once everything stands still
            fired.append(trigger)
        mode, s = self.mode, stages.position["needle"]
        if estimate is not None:
            self._watch_budget(t, stages, estimate)
        if mode is Mode.HOMING and stages.homed:
            fired.append(Trigger.HOMED)
        elif mode is Mode.APPROACH and self._approach_done(stages, estimate):
            fired.append(Trigger.APPROACH_DONE)
        elif mode is Mode.INSERT and estimate is not None:
            if self._unreachable(t, stages, estimate):
                pass          # a named stop: its fault fires at the next step, the needle holds meanwhile
            elif self._needle_must_stop(t, estimate, stages):
                fired.append(Trigger.TRACKING_LOST)
            elif self.on_target(estimate) and abs(stages.velocity["needle"]) <= cfg.settle_speed:
                fired.append(Trigger.TARGET_REACHED)
        elif mode is Mode.TRACKING_LOST and abs(stages.velocity["needle"]) <= cfg.stopped_speed:
            fired.append(Trigger.NEEDLE_STOPPED)
        elif mode is Mode.SEARCH:
            if self.located(estimate) and self._budget_left(self.blind_travel(stages, estimate)):
                fired.append(Trigger.REACQUIRED)
            elif self._stuck_tip(t, stages, estimate):
                fired.append(Trigger.STUCK_TIP)
            elif t - self._entered > cfg.search_timeout:
                self._named_stop(t, "TIP_UNCONFIRMED", f"no confirmed tip after searching {cfg.search_timeout:.1f} s; "
                                 "the needle does not advance again", stages)
                fired.append(Trigger.SEARCH_TIMEOUT)
        elif mode is Mode.STUCK_CHECK:
            fired += self._judge_stuck_tip(t, stages, estimate)
        elif mode is Mode.TARGET_REACHED:
            if cfg.hold_time is not None and t - self._entered >= cfg.hold_time:
                fired.append(Trigger.RETRACT)
            elif self.located(estimate) and self.off_target(estimate):
                fired.append(Trigger.RETARGET)
        elif (mode is Mode.RETRACT and s <= cfg.retracted_depth
              and abs(stages.velocity["needle"]) <= cfg.settle_speed):
            fired.append(Trigger.RETRACTED)
        return fired

    # --------------------------------------------------------------- checks
    def located(self, estimate: Optional[StateEstimate]) -> bool:
        """The estimator tracks the tip and knows where it is to within max_tip_sigma: what a search
        needs to end and an insertion to start (a search also needs blind-advance budget left)."""
        return (estimate is not None and estimate.status is TrackingStatus.TRACKING
                and tip_sigma_max(estimate) <= self.cfg.max_tip_sigma)

    def remaining(self, estimate: StateEstimate) -> float:
        """Along-path distance from where the tip will settle to the target (negative: past it):
        with a first-order axial lag the tip still has the lag built up so far to catch up. Both with
        the tissue at rest: the embedded tip follows only part of the tissue's motion, and a stage
        that chased the rest would ratchet forward with each breath (the hold only ever corrects
        forward), so the needle stops where the tip is on the target over the breathing cycle."""
        tip = estimate.tip_position if estimate.tip_at_rest is None else estimate.tip_at_rest
        return self.needle.along_path_distance(tip, self.target_at_rest, estimate.heading) - self.lag

    def on_target(self, estimate: StateEstimate) -> bool:
        """Within target_tolerance short of the target; with the `back` overshoot rule not past it
        by more either (the `forward` rule holds wherever the tip is once it is there or beyond)."""
        remaining, tol = self.remaining(estimate), self.cfg.target_tolerance
        return remaining <= tol and (self.cfg.overshoot_rule != "back" or remaining >= -tol)

    def off_target(self, estimate: StateEstimate) -> bool:
        """During the hold: short of the target by more than retarget_tolerance (a slip, tissue
        motion), or, with the `back` rule, past it by more (forward only ever corrects forward, so a
        tip past the target stays held there and the hold does not chatter)."""
        remaining, tol = self.remaining(estimate), self.cfg.retarget_tolerance
        return remaining > tol or (self.cfg.overshoot_rule == "back" and remaining < -tol)

    @property
    def lag(self) -> float:
        """Axial compression still to be recovered, m."""
        return self._lag.value

    def _track_lag(self, t: float, stages: StageState) -> None:
        self._lag.update(t, stages.velocity["needle"])

    def approach_pose(self, depth: float = 0.0) -> dict:
        """Probe position (encoder coordinates) over the kinematic tip at `depth`, face at the contact depth."""
        home = np.asarray(self.config.probe.home)
        entry = self.needle.kinematic_tip(depth)
        return {"probe_x": float(entry[0] - home[0]), "probe_y": float(entry[1] - home[1]),
                "probe_z": float(self.cfg.probe_contact_z - home[2])}

    def _approach_done(self, stages: StageState, estimate: Optional[StateEstimate]) -> bool:
        cfg = self.cfg
        if cfg.approach_depth is not None and abs(stages.position["needle"] - cfg.approach_depth) > cfg.approach_tolerance:
            return False
        if not stages.at_rest(cfg.settle_speed):
            return False
        # insertion starts only once the tip is seen and well located at the entry point
        if not self.located(estimate):
            return False
        home = np.asarray(self.config.probe.home)
        tip = estimate.tip_position
        goal = {"probe_x": tip[0] - home[0], "probe_y": tip[1] - home[1], "probe_z": cfg.probe_contact_z - home[2]}
        if self.config.mpc.weights.lateral == 0.0:
            del goal["probe_x"]      # a probe that does not follow laterally (static case) stays where it is
        return all(abs(stages.position[a] - goal[a]) <= cfg.approach_tolerance for a in goal)

    def _needle_must_stop(self, t: float, estimate: StateEstimate, stages: StageState) -> bool:
        if estimate.status is TrackingStatus.TRACKING:
            self._lost_since = None
        elif self._lost_since is None:
            self._lost_since = t
        lost_too_long = self._lost_since is not None and t - self._lost_since > self.cfg.lost_timeout
        return (lost_too_long or tip_sigma_max(estimate) > self.cfg.max_tip_sigma or bool(self._faults)
                or self.blind_travel(stages, estimate) > self.blind_advance)

    def blind_travel(self, stages: StageState, estimate: StateEstimate) -> float:
        """How far past the depth the last confirmed tip observation accounts for the needle will be
        once it has braked from where it is now (inf: no confirmed tip yet), m."""
        if estimate.confirmed_depth is None:
            return float("inf")
        s, v = stages.position["needle"], stages.velocity["needle"]
        braking = max(0.0, braking_distance(v, self.config.limits.needle.max_acceleration))
        return s + max(v, 0.0) * self.config.mpc.dt + braking - estimate.confirmed_depth

    def _budget_left(self, travel: float) -> bool:
        """Whether RESUME_BUDGET_FRACTION of the blind-advance budget is left to spend at this blind travel."""
        return travel <= self.blind_advance * (1.0 - RESUME_BUDGET_FRACTION)

    def _watch_budget(self, t: float, stages: StageState, estimate: StateEstimate) -> None:
        """The budget spent for search_timeout in all (however often the mode changes meanwhile) is a
        named stop; it counts as restored once a confirmed tip leaves RESUME_BUDGET_FRACTION of it to spend again."""
        cfg = self.cfg
        if self.mode not in (Mode.INSERT, Mode.TRACKING_LOST, Mode.SEARCH):
            self._blind_since, self._blind_logged = None, False
            return
        travel = self.blind_travel(stages, estimate)
        if travel > self.blind_advance:
            if self._blind_since is None:
                self._blind_since = t
                depth = estimate.confirmed_depth
                self._emit(Event(t, SOURCE, "BLIND_ADVANCE",
                                 f"the needle would be {travel * 1e3:.2f} mm past the depth the last confirmed tip "
                                 f"accounts for ({'none yet' if depth is None else f'{depth * 1e3:.2f} mm'}; budget "
                                 f"{self.blind_advance * 1e3:.2f} mm): it stops and the probe searches",
                                 Severity.WARNING, {"blind_travel_m": travel}))
            elif t - self._blind_since > cfg.search_timeout and not self._blind_logged:
                self._blind_logged = True
                self._named_stop(t, "TIP_UNCONFIRMED", f"no confirmed tip accounts for the needle's depth for "
                                 f"{cfg.search_timeout:.1f} s; the needle does not advance again", stages)
        elif self._budget_left(travel):
            self._blind_since, self._blind_logged = None, False

    def _stuck_tip(self, t: float, stages: StageState, estimate: Optional[StateEstimate]) -> bool:
        """Searching: has the image shown a tip held behind the needle, past the budget but by no more
        than blind_advance_max, for STUCK_SETTLE? Then the check starts (it sets self._check)."""
        cfg = self.cfg
        held = None if estimate is None else estimate.held_tip
        travel = None if held is None else self.blind_travel(stages, estimate)
        # held at rest, the tip's deficit grew by the compression the tissue gave back
        deficit = None if held is None else travel + self._lag_at_stop
        if (held is None or cfg.stuck_check_distance <= 0.0 or not self._axis_in_image
                or self.blind_advance >= cfg.blind_advance_max or deficit > cfg.blind_advance_max
                or abs(stages.velocity["needle"]) > cfg.stopped_speed or self._budget_left(travel)):
            self._held_since = None
            return False
        if self._held_since is None:
            self._held_since = t
        if t - self._held_since < STUCK_SETTLE:
            return False
        self._held_since = None
        s = stages.position["needle"]
        # a tip lost well inside the slice is where the estimate has it in elevation (the needle stood,
        # or went back along its path): the probe holds there, not where the sweep happened to be, so a
        # tip found again under it is in its plane (without dither the estimate is pinned to that plane)
        elevation = float(estimate.tip_position[1]) if self._loss_in_slice else None
        # the withdrawal covers the most friction may hold (the estimate of the deficit misses the axial
        # loss: on the accuracy suite's stick-slip seed 0 the tip came back 0.17 mm of a withdrawal made
        # to the estimate) and the check distance; it ends as soon as the tip has come back
        self._check = StuckCheck(deficit, s, s - cfg.blind_advance_max - cfg.stuck_check_distance, elevation)
        self._sightings, self._moved_back, self._at_check_depth = (), 0.0, None
        self._emit(Event(t, SOURCE, "STUCK_TIP_CHECK",
                         f"the image shows a tip held {deficit * 1e3:.2f} mm behind the needle (blind travel and the "
                         f"compression given back; budget {self.blind_advance * 1e3:.2f} mm): the needle withdraws, up "
                         f"to {self._check.depth * 1e3:.2f} mm, under the probe held still, to see whether the tip comes "
                         "back with it", Severity.WARNING, {"deficit_m": deficit, "check_depth_m": self._check.depth}))
        return True

    def _judge_stuck_tip(self, t: float, stages: StageState, estimate: Optional[StateEstimate]) -> list[Trigger]:
        """In STUCK_CHECK: the tip the image shows came back along the axis (the median of its last
        STUCK_SIGHTINGS sightings against that of its first, all with the probe at rest and none a
        jump of STUCK_JUMP from the one before; verified: the budget rises), or the needle stood at the
        check's depth for three lag time constants (at least STUCK_SETTLE) without it (a named stop)."""
        cfg, check = self.cfg, self._check
        seen = None if estimate is None else estimate.seen_tip
        s = stages.position["needle"]
        if not stages.at_rest(cfg.stopped_speed, PROBE_AXES):
            self._sightings = ()   # a probe that moves carries a box fixed in the image along: no evidence
        elif seen is not None and not (self._sightings and np.array_equal(self._sightings[-1][0], seen)):
            d_image = self.needle.direction[[0, 2]]
            along = float(np.asarray(seen)[[0, 2]] @ d_image) / float(d_image @ d_image)
            if self._sightings and abs(along - self._sightings[-1][1]) > STUCK_JUMP:
                self._sightings = ()
            self._sightings += ((np.asarray(seen, float).copy(), along),)
            if len(self._sightings) >= 2 * STUCK_SIGHTINGS:
                # from where the tip stood when the probe had stopped (or the tracker came back to it)
                first = np.median([a for _, a in self._sightings[:STUCK_SIGHTINGS]])
                last = np.median([a for _, a in self._sightings[-STUCK_SIGHTINGS:]])
                self._moved_back = max(self._moved_back, float(first - last))
        if self._moved_back >= 0.5 * cfg.stuck_check_distance:
            # the deficit friction held: how far the needle withdrew before the tip came back (or the
            # estimate, if larger)
            held = max(check.deficit, check.from_depth - s - 0.5 * cfg.stuck_check_distance)
            self.blind_advance = max(self.blind_advance, min(STICK_SLIP_MARGIN * held, cfg.blind_advance_max))
            self._emit(Event(t, SOURCE, "STUCK_TIP_VERIFIED",
                             f"the held tip came back {self._moved_back * 1e3:.2f} mm with the needle, withdrawn "
                             f"{(check.from_depth - s) * 1e3:.2f} mm: friction held it by about {held * 1e3:.2f} mm; the "
                             f"blind-advance budget is now {self.blind_advance * 1e3:.2f} mm", Severity.INFO,
                             {"moved_back_m": self._moved_back, "held_m": held, "blind_advance_m": self.blind_advance}))
            return [Trigger.STUCK_VERIFIED]
        if s <= check.depth + cfg.approach_tolerance and abs(stages.velocity["needle"]) <= cfg.stopped_speed:
            self._at_check_depth = t if self._at_check_depth is None else self._at_check_depth
        settle = max(STUCK_SETTLE, LAG_SETTLE * self.config.needle.axial_lag_time)
        if ((self._at_check_depth is not None and t - self._at_check_depth >= settle)
                or t - self._entered > cfg.search_timeout):
            self._named_stop(t, "TIP_UNCONFIRMED", f"the tip the image shows came back only "
                             f"{self._moved_back * 1e3:.2f} mm with a {(check.from_depth - s) * 1e3:.2f} mm withdrawal of "
                             f"the needle (at least {0.5 * cfg.stuck_check_distance * 1e3:.2f} mm for a tip held by "
                             "friction): it is not the needle's tip; the needle does not advance again", stages)
        return []

    def _probe_at_limit(self, stages: StageState) -> str:
        """Which probe axes stand at a software limit (within the approach tolerance), as text."""
        limits, tol = self.config.limits, self.cfg.approach_tolerance
        found = []
        for axis in ("probe_x", "probe_y", "probe_z"):
            lim, p = limits.axis(axis), stages.position[axis]
            for name, bound in (("position_min", lim.position_min), ("position_max", lim.position_max)):
                if abs(p - bound) <= tol:
                    found.append(f"{axis} at its limit {name} {bound * 1e3:.1f} mm")
        return ", ".join(found)

    def _unreachable(self, t: float, stages: StageState, estimate: StateEstimate) -> bool:
        """In INSERT: can the probe still follow the tip a little ahead (up to the budget, or the
        target), and can the needle still reach the target? If not, a named stop."""
        cfg = self.cfg
        remaining = self.remaining(estimate)
        ahead = float(np.clip(remaining, 0.0, self.blind_advance))
        way = self.needle.way(estimate.heading)
        problem = self.workspace.follow_problem(estimate.tip_position + way * ahead)
        if problem is not None:
            self._named_stop(t, "TIP_UNREACHABLE", f"the probe can no longer follow the tip: {problem}", stages)
            return True
        s, limit = stages.position["needle"], self.workspace.depth_limit()
        if s + remaining > limit + cfg.target_tolerance and s >= limit - self.blind_advance:
            self._named_stop(t, "TARGET_UNREACHABLE", f"the needle is at {s * 1e3:.1f} mm, its depth limit "
                             f"{limit * 1e3:.1f} mm (limits.insertion_depth_limit), and the target is "
                             f"{remaining * 1e3:.1f} mm further")
            return True
        return False

    def _named_stop(self, t: float, code: str, message: str, stages: Optional[StageState] = None) -> None:
        if code in self._stops_reported:
            return
        self._stops_reported.add(code)
        at_limit = self._probe_at_limit(stages) if stages is not None else ""
        fault = Fault(t, SOURCE, code, message + (f" ({at_limit})" if at_limit else ""),
                      reaction="quick stop of every axis")
        self._emit(fault)
        self._faults.append(fault)

    # --------------------------------------------------------------- intent
    def intent(self, t: float, stages: StageState, estimate: Optional[StateEstimate]) -> Intent:
        cfg, mode = self.cfg, self.mode
        s = stages.position["needle"]
        horizon, dt = self.config.mpc.horizon, self.config.mpc.dt
        offsets = np.zeros((horizon, 2))
        target_depth, bounds, advance, hold_elevation = s, (0.0, 0.0), False, None
        if mode is Mode.APPROACH and cfg.approach_depth is not None:
            target_depth, bounds = cfg.approach_depth, (-cfg.approach_speed, cfg.approach_speed)
        elif mode is Mode.INSERT and estimate is not None:
            advance = not self._needle_must_stop(t, estimate, stages)
            remaining = self.remaining(estimate)
            target_depth = s + remaining
            bounds = (0.0, cfg.insertion_speed if advance else 0.0)
            tau = dt * np.arange(1, horizon + 1)
            lead = float(estimate.elevation_drift) * max(0.0, stages.velocity["needle"]) * tau
            # no dither within the approach distance: moving the slice changes the speckle the
            # target is tracked in, and the stop is decided there
            dithers = self._dither and remaining > cfg.approach_distance
            offsets[:, 1] = lead + (dither(t + tau, self.elevation) if dithers else 0.0)
        elif mode is Mode.RETRACT:
            target_depth, bounds = 0.0, (-cfg.retract_speed, 0.0)
        elif mode is Mode.STUCK_CHECK and self._check is not None:
            target_depth, bounds = self._check.depth, (-cfg.correction_speed, 0.0)
            hold_elevation = self._check.elevation
        elif mode is Mode.SEARCH:
            offsets = self.search_offsets(t - self._entered + dt * np.arange(1, horizon + 1))
        return Intent(mode, MOVING_AXES.get(mode, frozenset()), float(target_depth), bounds, offsets,
                      self.target, advance, probe_holds=mode is Mode.STUCK_CHECK, probe_hold_elevation=hold_elevation)

    def search_offsets(self, tau: np.ndarray) -> np.ndarray:
        """Sweep around the predicted tip: elevation back and forth (first to the side the drift points
        to) with an amplitude that grows from the tip's elevation uncertainty when it was last tracked
        (at most the slice half-width) to the configured maximum over two periods, lateral in step.
        A tip lost well inside the slice (`_loss_in_slice`) did not leave it, and under the held needle
        it moves only as fast as `held_elevation_speed` allows: the sweep widens at that speed for the
        first half of the search timeout (keeping the beam on the tip for when the occluder goes) and
        only then, in case the elevation was wrong after all, to the maximum."""
        cfg = self.cfg
        amp_x, amp_y, _ = cfg.search_amplitude
        period = cfg.search_period
        start = self._search_start
        delay = 0.5 * cfg.search_timeout if self._loss_in_slice else 0.0
        speed = cfg.held_elevation_speed if self._loss_in_slice else 0.0
        held = np.minimum(start + speed * np.minimum(tau, delay), max(amp_y, start))
        growth = np.clip((tau - delay) / (2.0 * period), 0.0, 1.0)
        ay = held + (amp_y - held) * growth if amp_y > start else amp_y * np.ones_like(tau)
        ax = amp_x * ((ay - start) / (amp_y - start) if amp_y > start else growth)
        phase = 2.0 * np.pi * tau / period
        return np.stack([ax * np.sin(0.5 * phase), self._search_side * ay * np.sin(phase)], axis=1)
