"""Safety layer: every rule trips on its violation, approved commands always respect the limits,
whatever the controller sends (hypothesis), stale inputs fault."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings, strategies as st

from needle.control.config import ControlConfig
from needle.control.safety import AXES, InputTimes, SafetyMonitor
from needle.control.supervisor import Mode
from needle.control.trajectory import TrajectoryGenerator
from needle.types import StageCommand, StateEstimate, TrackingStatus

CFG = ControlConfig()
DT = CFG.trajectory.cycle
LIM = {a: CFG.limits.axis(a) for a in AXES}
START = {"needle": 0.02, "probe_x": 0.0, "probe_y": 0.0, "probe_z": 0.0}


def tight(t=0.0, status=TrackingStatus.TRACKING, sigma=2e-4, confirmed_depth=1.0):
    return StateEstimate(t, np.zeros(3), np.zeros(3), np.eye(3) * sigma ** 2, status, confirmed_depth=confirmed_depth)


def monitor(events=None):
    m = SafetyMonitor(CFG, on_event=(events.append if events is not None else None))
    m.reset(0.0, START)
    return m


def commands(t, **changes):
    out = {a: StageCommand(t, a, START[a]) for a in AXES}
    for axis, (p, v, acc) in changes.items():
        out[axis] = StageCommand(t, axis, p, v, acc)
    return out


def test_nominal_trajectory_passes_untouched():
    m, gen = monitor(), TrajectoryGenerator(CFG)
    gen.reset(START)
    gen.set_target({"needle": (0.03, 0.003), "probe_x": (0.004, 0.0), "probe_y": (0.001, 0.0), "probe_z": (0.0, 0.0)})
    for k in range(1, 400):
        proposed = gen.update(k * DT)
        verdict = m.check_commands(k * DT, Mode.INSERT, proposed, tight(k * DT), DT)
        assert not verdict.faults, verdict.faults[0].message
        assert verdict.commands == tuple(proposed[a] for a in AXES)


VIOLATIONS = {
    "POSITION_LIMIT": dict(probe_x=(LIM["probe_x"].position_max + 1e-3, 0.0, 0.0)),
    "DEPTH_LIMIT": dict(needle=(CFG.limits.insertion_depth_limit + 1e-4, 0.0, 0.0)),
    "VELOCITY_LIMIT": dict(probe_y=(0.0, LIM["probe_y"].max_velocity * 1.5, 0.0)),
    "ACCELERATION_LIMIT": dict(probe_z=(0.0, 0.0, LIM["probe_z"].max_acceleration * 2)),
    "POSITION_JUMP": dict(probe_x=(2e-3, 0.0, 0.0)),
    "NON_FINITE": dict(needle=(math.nan, 0.0, 0.0)),
    "INSERTION_SPEED": dict(needle=(0.02 + CFG.supervisor.insertion_speed_range[1] * DT * 1.01,
                                    CFG.supervisor.insertion_speed_range[1] * 1.01, 0.0)),
}


@pytest.mark.parametrize("code", sorted(VIOLATIONS))
def test_each_limit_trips_and_brakes(code):
    events = []
    m = monitor(events)
    if code == "INSERTION_SPEED":  # reach the speed legitimately first, then exceed it
        v = CFG.supervisor.insertion_speed_range[1] * 1.01
        m.last["needle"] = StageCommand(0.0, "needle", 0.02, v)
    verdict = m.check_commands(DT, Mode.INSERT, commands(DT, **VIOLATIONS[code]), tight(), DT)
    assert verdict.tripped and [f.code for f in verdict.faults] == [code]
    assert events and events[0].reaction == "quick_stop"
    for c in verdict.commands:
        assert math.isfinite(c.position) and LIM[c.axis].position_min <= c.position <= LIM[c.axis].position_max


def test_velocity_step_counts_as_acceleration():
    m = monitor()
    v = LIM["probe_x"].max_acceleration * DT * 3  # within the velocity limit, but a jump
    verdict = m.check_commands(DT, Mode.INSERT, commands(DT, probe_x=(v * DT / 2, v, 0.0)), tight(), DT)
    assert [f.code for f in verdict.faults] == ["ACCELERATION_LIMIT"]


def test_cannot_stop_inside_the_limits_is_refused():
    m = monitor()
    hi, vmax = LIM["probe_y"].position_max, LIM["probe_y"].max_velocity
    m.last["probe_y"] = StageCommand(0.0, "probe_y", hi - 1e-4, vmax)
    verdict = m.check_commands(DT, Mode.INSERT, commands(DT, probe_y=(hi - 1e-4 + vmax * DT, vmax, 0.0)), tight(), DT)
    assert [f.code for f in verdict.faults] == ["BRAKING_DISTANCE"]


@pytest.mark.parametrize("mode,axis", [(Mode.IDLE, "probe_x"), (Mode.HOMING, "needle"), (Mode.TARGET_REACHED, "probe_y"),
                                       (Mode.SEARCH, "needle"), (Mode.QUICK_STOP, "probe_z"), (Mode.FAULT, "needle"),
                                       (Mode.TRACKING_LOST, "needle")])
def test_no_motion_outside_motion_modes(mode, axis):
    m = monitor()
    v = 1e-4
    verdict = m.check_commands(DT, mode, commands(DT, **{axis: (START[axis] + v * DT / 2, v, v / DT)}), tight(), DT)
    assert [f.code for f in verdict.faults] == ["MOTION_NOT_ALLOWED"]


def test_probe_may_search_while_the_needle_holds():
    m = monitor()
    v = 1e-4
    verdict = m.check_commands(DT, Mode.SEARCH, commands(DT, probe_y=(v * DT / 2, v, v / DT)), tight(), DT)
    assert not verdict.faults


@pytest.mark.parametrize("estimate", [tight(sigma=CFG.supervisor.max_tip_sigma * 1.2), None])
def test_needle_may_not_advance_on_an_uncertain_estimate(estimate):
    m = monitor()
    v = 1e-4
    verdict = m.check_commands(DT, Mode.INSERT, commands(DT, needle=(0.02 + v * DT / 2, v, v / DT)), estimate, DT)
    assert [f.code for f in verdict.faults] == ["MOTION_NOT_ALLOWED"]


def test_needle_may_not_advance_once_lost_too_long():
    m = monitor()
    lost = StateEstimate(0, np.zeros(3), np.zeros(3), np.eye(3) * 1e-8, TrackingStatus.LOST, confirmed_depth=1.0)
    v, p, t = 1e-4, 0.02, 0.0
    m.last["needle"] = StageCommand(0.0, "needle", p, v)
    codes = []
    while t < CFG.supervisor.lost_timeout + 0.1 and not codes:
        t += DT
        p += v * DT
        codes = [f.code for f in m.check_commands(t, Mode.INSERT, commands(t, needle=(p, v, 0.0)), lost, DT).faults]
    assert codes == ["MOTION_NOT_ALLOWED"]
    assert t > CFG.supervisor.lost_timeout  # a short loss is allowed


def test_jerk_limited_stop_is_inside_the_braking_envelope_but_coasting_is_not():
    gen = TrajectoryGenerator(CFG)
    gen.reset(START)
    gen.set_target({"needle": (0.09, 0.003), **{a: (0.0, 0.0) for a in AXES[1:]}})
    m = monitor()
    t = 0.0
    for _ in range(300):
        t += DT
        assert not m.check_commands(t, Mode.INSERT, gen.update(t), tight(t), DT).faults
    gen.stop()
    for _ in range(300):  # the supervisor says stop: ruckig's jerk-limited brake is accepted
        t += DT
        verdict = m.check_commands(t, Mode.TRACKING_LOST, gen.update(t), tight(t), DT)
        assert not verdict.faults, verdict.faults[0].message
    # coasting at constant speed in a stop mode trips once the grace period is over
    m2 = monitor()
    v, p, t, codes = 0.003, 0.02, 0.0, []
    m2.last["needle"] = StageCommand(0.0, "needle", p, v)
    while not codes and t < 1.0:
        t += DT
        p += v * DT
        codes = [f.code for f in m2.check_commands(t, Mode.TRACKING_LOST, commands(t, needle=(p, v, 0.0)), tight(t), DT).faults]
    assert codes == ["MOTION_NOT_ALLOWED"] and t < 0.2


def test_stale_inputs_fault():
    m = monitor()
    fresh = {a: 1.0 for a in AXES}
    assert not m.check_inputs(1.0, Mode.INSERT, InputTimes(fresh, frame=1.0, tracker=1.0))
    codes = lambda faults: sorted(f.code for f in faults)  # noqa: E731
    stale_enc = dict(fresh, probe_y=1.0 - CFG.safety.encoder_timeout * 2)
    assert codes(m.check_inputs(1.0, Mode.INSERT, InputTimes(stale_enc, 1.0, 1.0))) == ["ENCODER_STALE"]
    assert codes(m.check_inputs(1.0, Mode.SEARCH, InputTimes(fresh, 0.0, 1.0))) == ["FRAME_STALE"]
    assert codes(m.check_inputs(1.0, Mode.INSERT, InputTimes(fresh, 1.0, None))) == ["TRACKER_STALE"]
    # images do not matter while idle
    assert not SafetyMonitor(CFG).check_inputs(1.0, Mode.IDLE, InputTimes({}, None, None))


def test_tripped_layer_ignores_the_controller_until_reset():
    m = monitor()
    t = DT
    m.last["probe_x"] = StageCommand(0.0, "probe_x", 0.0, 0.01)
    m.check_commands(t, Mode.INSERT, commands(t, probe_x=(1.0, 0.0, 0.0)), tight(), DT)
    assert m.tripped
    for _ in range(100):  # a perfectly fine command is still replaced by braking
        t += DT
        verdict = m.check_commands(t, Mode.INSERT, commands(t), tight(), DT)
    assert abs(verdict.commands[1].velocity) == 0.0
    m.reset(t, {a: c.position for a, c in zip(AXES, verdict.commands)})
    assert not m.tripped


# ---------------------------------------------------------------- adversarial controller
finite = st.floats(-0.3, 0.3)
command_tuple = st.tuples(finite, st.floats(-0.1, 0.1), st.floats(-5.0, 5.0))
step = st.tuples(st.sampled_from(list(Mode)), st.sampled_from(["nominal", "nudge", "wild"]),
                 st.tuples(*[command_tuple] * 4), st.floats(0.0, 3e-3))


def assert_safe(history):
    """Independent check of what reached the drives: limits, rate limits, braking outside motion modes."""
    from needle.control.supervisor import MOVING_AXES
    rtol, tol = CFG.safety.rate_tolerance, CFG.safety.position_tolerance
    for (mode, prev, cur, blocked) in history:
        for a in AXES:
            lim, c, p = LIM[a], cur[a], prev[a]
            hi = min(lim.position_max, CFG.limits.insertion_depth_limit) if a == "needle" else lim.position_max
            assert lim.position_min - tol <= c.position <= hi + tol
            assert abs(c.velocity) <= lim.max_velocity * (1 + rtol)
            assert abs(c.acceleration) <= lim.max_acceleration * (1 + rtol)
            assert abs(c.velocity - p.velocity) <= lim.max_acceleration * (1 + rtol) * DT + tol
            may_move = a in MOVING_AXES.get(mode, ()) and not (a == "needle" and blocked)
            if not may_move:
                # braking may still gain a little speed while a commanded acceleration ramps down (a
                # jerk-limited stop): at most a * dt in one cycle, never a reversal
                push = p.acceleration * np.sign(p.velocity if p.velocity else c.velocity)
                assert abs(c.velocity) <= abs(p.velocity) + max(push, 0.0) * DT + tol and c.velocity * p.velocity >= 0


@settings(max_examples=40, deadline=None)
@given(st.lists(step, min_size=5, max_size=60))
# found by hypothesis: in IDLE, a command still accelerating from rest may gain a * dt while it brakes
@example(steps=[(Mode.IDLE, "nominal", ((0.0, 0.0, 0.0),) * 4, 0.0)] * 3
         + [(Mode.IDLE, "nudge", ((0.0, 0.0, 2.0),) + ((0.0, 0.0, 0.0),) * 3, 0.0),
            (Mode.IDLE, "nudge", ((0.0, 0.0625, 0.0),) + ((0.0, 0.0, 0.0),) * 3, 0.0)])
def test_adversarial_commands_never_reach_the_drives(steps):
    m = monitor()
    history, t = [], 0.0
    for mode, style, raw, sigma in steps:
        t += DT
        prev = dict(m.last)
        if style == "nominal":  # plausible commands: small moves consistent with the last state
            proposed = {a: StageCommand(t, a, prev[a].position + prev[a].velocity * DT, prev[a].velocity) for a in AXES}
        elif style == "nudge":  # velocity steps near the acceleration limit
            proposed = {}
            for i, a in enumerate(AXES):
                v = prev[a].velocity + np.sign(raw[i][1]) * LIM[a].max_acceleration * DT * 0.99
                proposed[a] = StageCommand(t, a, prev[a].position + 0.5 * (v + prev[a].velocity) * DT, v, raw[i][2] * 0.02)
        else:
            proposed = {a: StageCommand(t, a, *raw[i]) for i, a in enumerate(AXES)}
        estimate = tight(t, sigma=max(sigma, 1e-6))
        blocked = mode is Mode.INSERT and sigma > CFG.supervisor.max_tip_sigma
        verdict = m.check_commands(t, mode, proposed, estimate, DT)
        history.append((mode, prev, dict(zip(AXES, verdict.commands)), blocked or m.tripped))
    assert_safe(history)


def test_a_tip_estimate_that_stays_put_while_the_needle_advances_stops_it_whatever_the_estimator_confirms():
    """The estimator claims every depth (confirmed_depth = the needle's), its tip stays where it was at
    20 mm: the monitor's own check (the shortest cut the tip can have at the needle's depth, from the
    calibration and the encoder) blocks the needle once that has run more than the budget past it."""
    needle = CFG.needle
    entry, direction = np.asarray(needle.entry_point), np.asarray(needle.direction)
    stuck = entry + 0.02 * direction
    events = []
    speed = CFG.supervisor.insertion_speed_range[1]
    moving = {a: (speed if a == "needle" else 0.0) for a in AXES}
    m = SafetyMonitor(CFG, on_event=events.append)
    m.reset(0.0, START, moving)
    depth, blocked_at = START["needle"], None
    for k in range(1, 3000):
        depth += speed * DT
        estimate = StateEstimate(k * DT, stuck, np.zeros(3), np.eye(3) * (2e-4) ** 2, TrackingStatus.TRACKING,
                                 confirmed_depth=depth)
        verdict = m.check_commands(k * DT, Mode.INSERT, commands(k * DT, needle=(depth, speed, 0.0)), estimate, DT)
        if verdict.faults:
            blocked_at = depth
            break
    assert blocked_at is not None, "the needle was never stopped"
    fault = events[0]
    assert fault.code == "MOTION_NOT_ALLOWED" and "does not move with the needle" in fault.message, fault.message
    # where: once the shortest cut the tip can have (depth less calibration, axial loss and slip
    # allowances; no lag configured) is the budget plus one plan step past the stuck tip, and the
    # needle has not braked within the grace every stop gets (one MPC step plus the jerk ramp)
    p = CFG.plausibility
    shortest = blocked_at * (1 - p.axial_shortfall) - p.slip_allowance - p.calibration_tolerance
    allowance = CFG.supervisor.blind_advance + speed * CFG.mpc.dt
    grace = CFG.mpc.dt + LIM["needle"].max_acceleration / LIM["needle"].max_jerk
    assert allowance < shortest - 0.02 <= allowance + speed * (grace + 2 * DT)
    # a tip that moves with the needle is never stopped by it
    m = SafetyMonitor(CFG)
    m.reset(0.0, START, moving)
    depth = START["needle"]
    for k in range(1, 3000):
        depth += speed * DT
        estimate = StateEstimate(k * DT, entry + (depth - 1e-3) * direction, np.zeros(3), np.eye(3) * (2e-4) ** 2,
                                 TrackingStatus.TRACKING, confirmed_depth=depth)
        verdict = m.check_commands(k * DT, Mode.INSERT, commands(k * DT, needle=(depth, speed, 0.0)), estimate, DT)
        assert not verdict.faults, verdict.faults[0].message


def test_a_stuck_tip_check_only_withdraws_the_needle_and_a_raised_budget_stops_at_its_cap():
    # (the probe may come to rest and hold: the supervisor judges the check only with it at rest)
    m = monitor()
    v = 1e-4
    back = m.check_commands(DT, Mode.STUCK_CHECK, commands(DT, needle=(0.02 - v * DT / 2, -v, -v / DT)), tight(), DT)
    assert not back.faults
    m = monitor()
    ahead = m.check_commands(DT, Mode.STUCK_CHECK, commands(DT, needle=(0.02 + v * DT / 2, v, v / DT)), tight(), DT)
    assert [f.code for f in ahead.faults] == ["MOTION_NOT_ALLOWED"] and "only withdraws" in ahead.faults[0].message
    # the budget a checked stuck tip raises: never past blind_advance_max, whatever is asked
    sup = CFG.supervisor
    step = sup.insertion_speed_range[1] * CFG.mpc.dt
    m = monitor()
    m.allow_blind_advance(10 * sup.blind_advance_max)
    assert m._blind_allowance == pytest.approx(sup.blind_advance_max + step)
