"""Plausibility of every observation against the kinematics, confirmed (re-)acquisition, the progress
check behind the blind-advance budget, and the reachability of targets and tips.

The estimator is fed a straight needle advancing at a constant speed (its kinematic tip is the true
tip, offset by a small registration error) and an in-plane probe, so each test controls exactly what
the tracker reports."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from needle.errors import ConfigError
from needle.geometry import ImageGeometry, box_around
from needle.types import AXES, TipObservation, TrackingStatus

from needle.control.config import ControlConfig, NeedleKinematics, SupervisorConfig
from needle.control.estimator import Outcome, TipEstimator
from needle.control.plausibility import TipRegion, out_of_plane
from needle.control.reachability import Workspace, check_reachable

CFG = ControlConfig()
FRAME = 1.0 / 30.0
SPEED = 0.002
START = 0.02


@dataclass
class Sample:
    t: float
    axis: str
    position: float
    velocity: float


class Bench:
    """Encoders of a needle inserting at SPEED from START (probe at rest at the origin), and the
    true tip's pixel for any time."""

    def __init__(self, config: ControlConfig = CFG, error=(3e-4, 0.0, -2e-4)):
        self.config = config
        self.est = TipEstimator(config, ImageGeometry())
        self.events = []
        self.est.on_event = self.events.append
        self.error = np.asarray(error)
        self.t = 0.0
        self.moving_from = 0.0

    def depth(self, t: float) -> float:
        return START + SPEED * max(0.0, t - self.moving_from)

    def tip(self, t: float) -> np.ndarray:
        return self.est.needle.kinematic_tip(self.depth(t)) + self.error

    def pixel(self, point) -> tuple[float, float]:
        pose = self.est.imaging.probe_pose(0.0, 0.0, 0.0)
        return self.est.imaging.world_to_pixel(np.asarray(point), pose)

    def advance(self, seconds: float, tracker=None) -> list:
        """Run for `seconds`: encoder samples at 240 Hz, one observation per frame from `tracker(t)`
        (a pixel, or None for a miss; default: the true tip). Returns the outcomes."""
        outcomes = []
        end = self.t + seconds
        while self.t < end - 1e-9:
            for k in range(8):
                tk = self.t + k * FRAME / 8
                moving = tk >= self.moving_from
                for axis in ("probe_x", "probe_y", "probe_z"):
                    self.est.add_encoder(Sample(tk, axis, 0.0, 0.0))
                self.est.add_encoder(Sample(tk, "needle", self.depth(tk), SPEED if moving else 0.0))
            pixel = (tracker or (lambda t: self.pixel(self.tip(t))))(self.t)
            box = box_around(*(pixel if pixel is not None else self.pixel(self.tip(self.t))), 20, 20)
            obs = TipObservation(self.t, box, 0.9 if pixel is not None else 0.05)
            outcomes.append(self.est.add_observation(obs, now=self.t))
            self.t += FRAME
        return outcomes


def test_the_true_tip_is_plausible_and_a_shaft_point_or_a_jump_is_not():
    region = TipRegion(CFG)
    needle = region.needle
    s = 0.05
    tip = needle.kinematic_tip(s)
    assert region.check(tip, 1.5e-3, s, 0.0, 1e-3) is None
    shaft = needle.kinematic_tip(s - 0.015)
    rejection = region.check(shaft, 1.5e-3, s, 0.0, 1e-3)
    assert rejection is not None and rejection.code == "ON_SHAFT" and "behind" in rejection.reason
    jump = tip + np.array([0.024, 0.0, 0.012])
    rejection = region.check(jump, 1.5e-3, s, 0.0, 1e-3)
    assert rejection is not None and rejection.code == "OFF_PATH"
    # the lag model lets the tip trail the stage: a tip 1 mm behind at 1 mm of lag is plausible
    assert region.check(needle.kinematic_tip(s - 1e-3), 1.5e-3, s, 1e-3, 1e-3) is None


def test_a_tip_predicted_out_of_the_plane_is_not_taken_from_an_echo_in_it():
    assert out_of_plane(0.0, 5e-4, 0.0, 1.5e-3) is None
    rejection = out_of_plane(4e-3, 5e-4, 0.0, 1.5e-3)
    assert rejection is not None and rejection.code == "OUT_OF_PLANE" and "shaft crosses" in rejection.reason


def test_tracking_starts_only_after_k_consistent_observations():
    bench = Bench()
    k = CFG.plausibility.confirm_observations
    outcomes = bench.advance(k * FRAME)
    assert [o.outcome for o in outcomes] == [Outcome.CANDIDATE] * (k - 1) + [Outcome.ACCEPTED]
    assert bench.est.estimate(bench.t).status is TrackingStatus.TRACKING
    assert any(e.code == "TIP_CONFIRMED" for e in bench.events)


def test_after_a_loss_a_single_detection_does_not_reacquire():
    bench = Bench()
    bench.advance(1.0)
    bench.advance(0.5, tracker=lambda t: None)                  # the tip is gone
    assert bench.est.estimate(bench.t).status is TrackingStatus.LOST
    # one detection at the tip, then a wrong one, then misses: never confirmed
    script = iter([bench.pixel(bench.tip(bench.t)), None, None])
    outcomes = bench.advance(3 * FRAME, tracker=lambda t: next(script))
    assert outcomes[0].outcome is Outcome.CANDIDATE
    assert bench.est.estimate(bench.t).status is TrackingStatus.LOST
    outcomes = bench.advance(CFG.plausibility.confirm_observations * FRAME)
    assert outcomes[-1].outcome is Outcome.ACCEPTED
    assert bench.est.estimate(bench.t).status is TrackingStatus.TRACKING


@pytest.mark.parametrize("wrong", ["shaft", "jump"])
def test_a_confidently_wrong_tracker_is_rejected_with_its_reason(wrong):
    bench = Bench()
    bench.advance(1.0)
    needle = bench.est.needle
    if wrong == "shaft":
        tracker = lambda t: bench.pixel(needle.kinematic_tip(bench.depth(t) - 0.012))   # noqa: E731
    else:
        tracker = lambda t: tuple(np.asarray(bench.pixel(bench.tip(t))) + (80.0, 40.0))   # noqa: E731
    outcomes = bench.advance(0.5, tracker=tracker)
    assert all(o.outcome is Outcome.IMPLAUSIBLE for o in outcomes)
    codes = {e.data["check"] for e in bench.events if e.code == "OBSERVATION_IMPLAUSIBLE"}
    assert codes == {"ON_SHAFT" if wrong == "shaft" else "OFF_PATH"}
    estimate = bench.est.estimate(bench.t)
    assert estimate.status is TrackingStatus.LOST
    assert np.linalg.norm(estimate.tip_position - bench.tip(bench.t)) < 1e-3    # not dragged away


def test_a_fixed_point_stops_counting_within_the_budget():
    bench = Bench()
    bench.advance(1.0)
    stuck = bench.pixel(bench.tip(bench.t))
    depth_at_lock = bench.depth(bench.t)
    outcomes = bench.advance(1.0, tracker=lambda t: stuck)
    first = next(i for i, o in enumerate(outcomes) if o.outcome is Outcome.IMPLAUSIBLE)
    assert outcomes[first].rejection.code == "NO_PROGRESS"
    budget = CFG.supervisor.blind_advance
    # the depth the last confirmed observation accounts for stays near the lock: the smoothing of the
    # along-path offset (OFFSET_SMOOTHING) lags a falling offset by about four frames, 0.27 mm at 2 mm/s
    confirmed = bench.est.estimate(bench.t).confirmed_depth
    assert depth_at_lock - 1e-4 <= confirmed <= depth_at_lock + 0.4 * budget
    # (what stops the needle); the observations themselves are rejected soon after the budget's travel
    assert (first + 1) * FRAME * SPEED <= 1.5 * budget


def test_a_held_fixed_point_is_not_reconfirmed():
    """After the fixed point has fallen behind by more than the budget, it never confirms a tip again."""
    bench = Bench()
    bench.advance(1.0)
    stuck = bench.pixel(bench.tip(bench.t))
    bench.advance(1.0, tracker=lambda t: stuck)
    depth = bench.depth(bench.t)
    bench.depth = lambda t, d=depth: d        # the supervisor has stopped the needle: held from here
    bench.moving_from = float("inf")          # (encoder velocity 0)
    outcomes = bench.advance(1.0, tracker=lambda t: stuck)
    assert all(o.outcome is not Outcome.ACCEPTED for o in outcomes)
    assert bench.est.estimate(bench.t).status is TrackingStatus.LOST


def test_reachability_of_targets_and_tips():
    ws = Workspace(CFG)
    assert ws.target_problem(0.0) is None                              # the default target
    deep = CFG.model_copy(update={"supervisor": CFG.supervisor.model_copy(update={"target": (0.06, 0.0, 0.06)})})
    key, why = Workspace(deep).target_problem(0.0)
    assert key == "limits.insertion_depth_limit" and "100.0 mm" in why
    with pytest.raises(ConfigError, match="insertion_depth_limit"):
        check_reachable(deep, None, 0.0, "test")
    # out of plane: a path that leaves probe_y's travel
    oop = ControlConfig(needle=NeedleKinematics(entry_point=(0.0, -0.017, 0.03), direction=(0.0, 0.866, 0.5)),
                        supervisor=SupervisorConfig(target=(0.0, -0.017 + 0.866 * 0.08, 0.03 + 0.5 * 0.08)))
    key, why = Workspace(oop).target_problem(0.02)
    assert key == "probe workspace" and "limits.probe_y.position_max 30.0 mm" in why
    assert Workspace(oop).follow_problem(np.array([0.0, 0.0305, 0.05])) is None   # within the margin
    assert "probe_y" in Workspace(oop).follow_problem(np.array([0.0, 0.0325, 0.05]))


# ------------------------------------------------------------------ the supervisor's budget and named stops
from needle.control.safety import SafetyMonitor
from needle.control.supervisor import Mode, StageState, Supervisor
from needle.types import StageCommand, StateEstimate



def stages(needle, velocity=0.0, probe_y=0.0):
    return StageState({"needle": needle, "probe_x": 0.0, "probe_y": probe_y, "probe_z": 0.0},
                      {"needle": velocity, "probe_x": 0.0, "probe_y": 0.0, "probe_z": 0.0})


def estimate_at(depth, confirmed, status=TrackingStatus.TRACKING, tip=None):
    tip = np.asarray(CFG.needle.entry_point) + depth * np.asarray(CFG.needle.direction) if tip is None else tip
    return StateEstimate(0.0, np.asarray(tip, float), np.zeros(3), np.eye(3) * 1e-8, status, confirmed_depth=confirmed)


def inserting(config=CFG):
    sup = Supervisor(config)
    sup.mode, sup._entered = Mode.INSERT, 0.0
    return sup


def test_the_needle_stops_at_the_blind_advance_budget_and_resumes_only_with_budget_left():
    budget = CFG.supervisor.blind_advance
    sup = inserting()
    intent = sup.step(1.0, stages(0.030, 0.002), estimate_at(0.030, 0.030 - 0.5 * budget))
    assert sup.mode is Mode.INSERT and intent.needle_may_advance
    sup.step(1.1, stages(0.031, 0.002), estimate_at(0.031, 0.030))
    assert sup.mode is Mode.TRACKING_LOST
    assert any(e.code == "BLIND_ADVANCE" for e in sup.events)
    sup.step(1.2, stages(0.031), estimate_at(0.031, 0.030))
    assert sup.mode is Mode.SEARCH
    sup.step(1.3, stages(0.031), estimate_at(0.031, 0.030))          # confirmed, but no budget left
    assert sup.mode is Mode.SEARCH
    sup.step(1.4, stages(0.031), estimate_at(0.031, 0.031 - 0.3 * budget))
    assert sup.mode is Mode.INSERT


def test_budget_spent_for_the_search_time_is_the_named_stop_tip_unconfirmed():
    sup = inserting()
    t = 1.0
    sup.step(t, stages(0.031), estimate_at(0.031, 0.029))             # 2 mm past: stop
    while sup.mode not in (Mode.FAULT, Mode.QUICK_STOP) and t < 1.0 + 2 * CFG.supervisor.search_timeout:
        t += 0.1
        sup.step(t, stages(0.031), estimate_at(0.031, 0.029))
    faults = [e for e in sup.events if e.code == "TIP_UNCONFIRMED"]
    assert faults and "does not advance again" in faults[0].message
    assert sup.mode in (Mode.FAULT, Mode.QUICK_STOP)


def test_a_tip_the_probe_cannot_follow_is_the_named_stop_tip_unreachable():
    y_max = CFG.limits.probe_y.position_max
    tip = np.array([0.0, y_max + 2e-3, 0.03])
    sup = inserting()
    intent = sup.step(1.0, stages(0.03, 0.002, probe_y=y_max), estimate_at(0.03, 0.03, tip=tip))
    assert not intent.needle_may_advance
    faults = [e for e in sup.events if e.code == "TIP_UNREACHABLE"]
    assert faults and "probe_y at its limit" in faults[0].message
    sup.step(1.1, stages(0.03, 0.0, probe_y=y_max), estimate_at(0.03, 0.03, tip=tip))
    assert sup.mode is Mode.FAULT
    assert len([e for e in sup.events if e.code == "TIP_UNREACHABLE"]) == 1


def test_a_needle_at_its_depth_limit_short_of_the_target_is_the_named_stop_target_unreachable():
    limit = CFG.limits.insertion_depth_limit
    far = CFG.model_copy(update={"supervisor": CFG.supervisor.model_copy(
        update={"target": tuple(np.asarray(CFG.needle.entry_point) + (limit + 0.004) * np.asarray(CFG.needle.direction))})})
    sup = inserting(far)
    sup.step(1.0, stages(limit - 2e-4), estimate_at(limit - 2e-4, limit - 2e-4))
    faults = [e for e in sup.events if e.code == "TARGET_UNREACHABLE"]
    assert faults and "depth limit" in faults[0].message


def test_the_safety_layer_blocks_the_needle_past_the_budget_on_its_own():
    monitor = SafetyMonitor(CFG)
    start = {"needle": 0.03, "probe_x": 0.0, "probe_y": 0.0, "probe_z": 0.0}
    monitor.reset(0.0, start)
    far = 0.03 - CFG.supervisor.blind_advance - 1e-3                  # the last confirmed tip is 2 mm back
    command = {a: StageCommand(0.004, a, start[a] + (6e-7 if a == "needle" else 0.0), 3e-4 if a == "needle" else 0.0)
               for a in AXES}
    verdict = monitor.check_commands(0.004, Mode.INSERT, command, estimate_at(0.03, far), 0.004)
    assert [f.code for f in verdict.faults] == ["MOTION_NOT_ALLOWED"] and "past the last confirmed tip" in verdict.faults[0].message
    monitor.reset(0.0, start)
    verdict = monitor.check_commands(0.004, Mode.INSERT, command, estimate_at(0.03, 0.03), 0.004)
    assert not verdict.faults


def test_a_box_fixed_in_the_image_is_told_from_the_tip_by_the_probes_motion():
    """While the probe sweeps (0.5 mm sine in x) over 31 sightings with 0.45 mm tracker noise, a tip
    that stays with the needle keeps its residual and is never taken for a box stuck in the image;
    a box stuck in the image keeps its position in the probe's frame and is; with the probe still,
    nothing can be told."""
    from needle.control.plausibility import Sighting, fixed_in_image
    rng = np.random.default_rng(4)
    noise = 0.45e-3
    t = np.arange(31) / 30.0
    probe = np.stack([0.5e-3 * np.sin(2 * np.pi * t), np.zeros_like(t)], axis=1)
    tip = np.array([0.01, 0.02])
    flagged_tips = 0
    for trial in range(50):
        scatter = rng.normal(0.0, noise, (31, 2))
        seen = tip + scatter                                        # W: stays put
        tips = tuple(Sighting(t[i], seen[i] - tip, seen[i] - probe[i], probe[i]) for i in range(31))
        flagged_tips += fixed_in_image(tips, noise) is not None
        stuck = probe + np.array([0.005, 0.015]) + rng.normal(0.0, 0.05e-3, (31, 2))   # W: moves with the probe
        boxes = tuple(Sighting(t[i], stuck[i] - tip, stuck[i] - probe[i], probe[i]) for i in range(31))
        rejection = fixed_in_image(boxes, noise)
        assert rejection is not None and rejection.code == "IMAGE_FIXED"
    assert flagged_tips == 0
    still = tuple(Sighting(t[i], np.zeros(2), np.zeros(2), np.zeros(2)) for i in range(31))
    assert fixed_in_image(still, noise) is None
