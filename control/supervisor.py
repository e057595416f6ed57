"""Modes of the insertion and the arrows between them, as data (TRANSITIONS), and the supervisor
that fires them and says what each mode asks of the controller (an Intent).

IDLE -> HOMING -> APPROACH -> INSERT -> TARGET_REACHED (hold) -> RETRACT -> IDLE
INSERT -> TRACKING_LOST (needle brakes) -> SEARCH (probe sweeps around the predicted tip)
       -> reacquired -> INSERT
any active mode -> FAULT -> QUICK_STOP -> (operator reset) -> IDLE

The needle never advances while the tip estimate's largest 1-sigma exceeds `max_tip_sigma` or
while tracking has been lost longer than `lost_timeout`; the probe may keep moving to search.
Every mode change is an Event.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Callable, Iterable, Optional

import numpy as np

from needle.events import Event, Fault, Severity

from needle.control.config import ControlConfig
from needle.control.model import NeedleModel
from needle.control.types import StateEstimate, TrackingStatus

SOURCE = "control.supervisor"


class Mode(str, Enum):
    IDLE = "IDLE"
    HOMING = "HOMING"
    APPROACH = "APPROACH"
    INSERT = "INSERT"
    TARGET_REACHED = "TARGET_REACHED"
    RETRACT = "RETRACT"
    TRACKING_LOST = "TRACKING_LOST"
    SEARCH = "SEARCH"
    FAULT = "FAULT"
    QUICK_STOP = "QUICK_STOP"


class Trigger(str, Enum):
    START = "start"                      # operator
    HOMED = "homed"                      # every axis reports homed
    APPROACH_DONE = "approach_done"      # probe in contact over the tip (seen and located), needle at its start depth, at rest
    TARGET_REACHED = "target_reached"    # along-path distance within tolerance, needle at rest
    TRACKING_LOST = "tracking_lost"      # lost longer than lost_timeout, or estimate too uncertain
    NEEDLE_STOPPED = "needle_stopped"    # the needle has braked to rest
    REACQUIRED = "reacquired"            # tracking again with a tight estimate
    SEARCH_TIMEOUT = "search_timeout"
    RETRACT = "retract"                  # operator, or hold_time elapsed at the target
    RETRACTED = "retracted"
    FAULT = "fault"                      # a Fault from the safety layer or a driver
    QUICK_STOP_ISSUED = "quick_stop_issued"
    RESET = "reset"                      # operator, once every axis is at rest


# Modes in which stages may be commanded to move (the safety layer enforces the same list).
MOTION_MODES = frozenset({Mode.APPROACH, Mode.INSERT, Mode.RETRACT, Mode.SEARCH})
# Which axes may move in each motion mode (the needle never moves in SEARCH).
MOVING_AXES = {
    Mode.APPROACH: frozenset({"needle", "probe_x", "probe_y", "probe_z"}),
    Mode.INSERT: frozenset({"needle", "probe_x", "probe_y", "probe_z"}),
    Mode.RETRACT: frozenset({"needle", "probe_x", "probe_y", "probe_z"}),
    Mode.SEARCH: frozenset({"probe_x", "probe_y", "probe_z"}),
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
    (Mode.TARGET_REACHED, Trigger.RETRACT, Mode.RETRACT),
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


def tip_sigma_max(estimate: StateEstimate) -> float:
    """Largest 1-sigma of the tip position over all directions (sqrt of the largest eigenvalue)."""
    return float(np.sqrt(max(np.linalg.eigvalsh(estimate.covariance).max(), 0.0)))


class Supervisor:
    def __init__(self, config: ControlConfig, on_event: Optional[Callable[[Event], None]] = None):
        self.config = config
        self.cfg = config.supervisor
        self.needle = NeedleModel.from_config(config.needle)
        self.target = np.asarray(self.cfg.target, float)
        self.mode = Mode.IDLE
        self.on_event = on_event
        self.events: list[Event] = []
        self._entered = 0.0
        self._lost_since: Optional[float] = None
        self._pending: list[Trigger] = []
        self._faults: list[Fault] = []
        self.lag = 0.0                        # axial compression still to be recovered, m
        self._lag_t: Optional[float] = None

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
        if new is Mode.INSERT:
            self._lost_since = None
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
        if mode is Mode.HOMING and stages.homed:
            fired.append(Trigger.HOMED)
        elif mode is Mode.APPROACH and self._approach_done(stages, estimate):
            fired.append(Trigger.APPROACH_DONE)
        elif mode is Mode.INSERT and estimate is not None:
            if self._needle_must_stop(t, estimate):
                fired.append(Trigger.TRACKING_LOST)
            elif (self.remaining(estimate) <= cfg.target_tolerance
                  and abs(stages.velocity["needle"]) <= cfg.settle_speed):
                fired.append(Trigger.TARGET_REACHED)
        elif mode is Mode.TRACKING_LOST and abs(stages.velocity["needle"]) <= cfg.stopped_speed:
            fired.append(Trigger.NEEDLE_STOPPED)
        elif mode is Mode.SEARCH:
            if (estimate is not None and estimate.status is TrackingStatus.TRACKING
                    and tip_sigma_max(estimate) <= cfg.max_tip_sigma):
                fired.append(Trigger.REACQUIRED)
            elif t - self._entered > cfg.search_timeout:
                fired.append(Trigger.SEARCH_TIMEOUT)
        elif (mode is Mode.TARGET_REACHED and cfg.hold_time is not None
              and t - self._entered >= cfg.hold_time):
            fired.append(Trigger.RETRACT)
        elif (mode is Mode.RETRACT and s <= cfg.retracted_depth
              and abs(stages.velocity["needle"]) <= cfg.settle_speed):
            fired.append(Trigger.RETRACTED)
        return fired

    # --------------------------------------------------------------- checks
    def remaining(self, estimate: StateEstimate) -> float:
        """Along-path distance from where the tip will settle to the target (negative: past it):
        with a first-order axial lag the tip still has the lag built up so far to catch up."""
        return self.needle.along_path_distance(estimate.tip_position, self.target) - self.lag

    def _track_lag(self, t: float, stages: StageState) -> None:
        """The compression lag L = s - (tip's cut length) obeys L' = s_dot - L / tau: integrate it
        exactly from the needle encoder's velocity (held over the step)."""
        tau = self.config.needle.axial_lag_time
        if tau <= 0 or self._lag_t is None:
            self._lag_t = t
            return
        dt = max(0.0, t - self._lag_t)
        decay = np.exp(-dt / tau)
        self.lag = self.lag * decay + tau * stages.velocity["needle"] * (1.0 - decay)
        self._lag_t = t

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
        if (estimate is None or estimate.status is not TrackingStatus.TRACKING
                or tip_sigma_max(estimate) > cfg.max_tip_sigma):
            return False
        home = np.asarray(self.config.probe.home)
        tip = estimate.tip_position
        goal = {"probe_x": tip[0] - home[0], "probe_y": tip[1] - home[1], "probe_z": cfg.probe_contact_z - home[2]}
        return all(abs(stages.position[a] - goal[a]) <= cfg.approach_tolerance for a in goal)

    def _needle_must_stop(self, t: float, estimate: StateEstimate) -> bool:
        if estimate.status is TrackingStatus.TRACKING:
            self._lost_since = None
        elif self._lost_since is None:
            self._lost_since = t
        lost_too_long = self._lost_since is not None and t - self._lost_since > self.cfg.lost_timeout
        return lost_too_long or tip_sigma_max(estimate) > self.cfg.max_tip_sigma

    # --------------------------------------------------------------- intent
    def intent(self, t: float, stages: StageState, estimate: Optional[StateEstimate]) -> Intent:
        cfg, mode = self.cfg, self.mode
        s = stages.position["needle"]
        horizon, dt = self.config.mpc.horizon, self.config.mpc.dt
        offsets = np.zeros((horizon, 2))
        target_depth, bounds, advance = s, (0.0, 0.0), False
        if mode is Mode.APPROACH and cfg.approach_depth is not None:
            target_depth, bounds = cfg.approach_depth, (-cfg.approach_speed, cfg.approach_speed)
        elif mode is Mode.INSERT and estimate is not None:
            advance = not self._needle_must_stop(t, estimate)
            target_depth = s + self.remaining(estimate)
            bounds = (0.0, cfg.insertion_speed if advance else 0.0)
        elif mode is Mode.RETRACT:
            target_depth, bounds = 0.0, (-cfg.retract_speed, 0.0)
        elif mode is Mode.SEARCH:
            offsets = self.search_offsets(t - self._entered + dt * np.arange(1, horizon + 1))
        return Intent(mode, MOVING_AXES.get(mode, frozenset()), float(target_depth), bounds, offsets,
                      self.target, advance)

    def search_offsets(self, tau: np.ndarray) -> np.ndarray:
        """Sweep around the predicted tip: elevation back and forth with an amplitude that grows
        from the slice half-width to the configured maximum, lateral at half that rate."""
        amp_x, amp_y, _ = self.cfg.search_amplitude
        period = self.cfg.search_period
        half_slice = self.config.probe.slice_thickness / 2.0
        growth = np.clip(tau / (2.0 * period), 0.0, 1.0)
        ay = half_slice + (amp_y - half_slice) * growth if amp_y > half_slice else amp_y * np.ones_like(tau)
        ax = amp_x * growth
        phase = 2.0 * np.pi * tau / period
        return np.stack([ax * np.sin(0.5 * phase), ay * np.sin(phase)], axis=1)
