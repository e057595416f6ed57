"""ruckig setpoints: limits respected, targets clamped, no waypoints, braking."""
from __future__ import annotations

import numpy as np
from hypothesis import example, given, settings, strategies as st

from needle.control.config import ControlConfig
from needle.control.trajectory import AXES, TrajectoryGenerator

CFG = ControlConfig()


def limits(axis):
    return CFG.limits.axis(axis)


def run(gen, cycles, t0=0.0):
    out = []
    for k in range(cycles):
        out.append(gen.update(t0 + (k + 1) * gen.cycle))
    return out


def fallback_times(events):
    """Cycles the generator itself reported as a full-deceleration brake (jerk-unlimited by design)."""
    return {round(e.t, 9) for e in events if e.code == "TRAJECTORY_FALLBACK"}


def assert_within_limits(history, previous=None, braked=frozenset()):
    """Every setpoint inside the limits; jerk too, except into and out of a reported hard brake."""
    dt = CFG.trajectory.cycle
    hard = np.array([round(c[AXES[0]].t, 9) in braked for c in history])
    exempt = hard[1:] | hard[:-1] if len(history) > 1 else np.zeros(0, bool)
    for a in AXES:
        lim = limits(a)
        hi = min(lim.position_max, CFG.limits.insertion_depth_limit) if a == "needle" else lim.position_max
        p = np.array([c[a].position for c in history])
        v = np.array([c[a].velocity for c in history])
        acc = np.array([c[a].acceleration for c in history])
        assert p.min() >= lim.position_min - 1e-9 and p.max() <= hi + 1e-9, a
        assert np.abs(v).max() <= lim.max_velocity * (1 + 1e-9), a
        assert np.abs(acc).max() <= lim.max_acceleration * (1 + 1e-9), a
        jerk = np.diff(acc) / dt
        assert np.abs(jerk[~exempt]).max(initial=0) <= lim.max_jerk * (1 + 1e-6), a


def test_reaches_a_static_target_and_stays():
    gen = TrajectoryGenerator(CFG)
    gen.set_target({"needle": (0.01, 0.0), "probe_x": (0.005, 0.0), "probe_y": (-0.002, 0.0), "probe_z": (0.001, 0.0)})
    history = run(gen, 1000)
    assert_within_limits(history)
    final = history[-1]
    assert abs(final["needle"].position - 0.01) < 1e-9 and abs(final["probe_y"].position + 0.002) < 1e-9
    assert all(abs(final[a].velocity) < 1e-12 for a in AXES)


def test_targets_outside_the_limits_are_clamped():
    gen = TrajectoryGenerator(CFG)
    gen.set_target({"needle": (1.0, 0.05), "probe_x": (-1.0, -1.0), "probe_y": (0.0, 0.0), "probe_z": (0.0, 0.0)})
    history = run(gen, 6000)
    assert_within_limits(history)
    assert abs(history[-1]["needle"].position - CFG.limits.insertion_depth_limit) < 1e-9
    assert abs(history[-1]["probe_x"].position - limits("probe_x").position_min) < 1e-9


def test_never_uses_intermediate_waypoints():
    gen = TrajectoryGenerator(CFG)
    gen.set_target({a: (0.001, 0.0) for a in AXES})
    run(gen, 50)
    assert list(gen.input.intermediate_positions) == []


def test_stop_brakes_to_rest_without_reversing():
    gen = TrajectoryGenerator(CFG)
    gen.set_target({a: (limits(a).position_max * 0.5, limits(a).max_velocity) for a in AXES})
    moving = run(gen, 100)
    v0 = {a: moving[-1][a].velocity for a in AXES}
    gen.stop()
    stopping = run(gen, 400)
    assert_within_limits(moving + stopping)
    for a in AXES:
        v = np.array([c[a].velocity for c in stopping])
        assert abs(v[-1]) < 1e-12
        assert np.all(v * np.sign(v0[a]) >= -1e-12)  # never reverses


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-0.2, 0.2), st.floats(-0.05, 0.05)] * 4), min_size=1, max_size=6))
# found by hypothesis: a target at the needle's lower limit moving outwards forced a hard (jerk-unlimited) brake
@example(references=[(0.0, -0.03125, 0.125, 0.0, 0.0, 0.0, 0.0, 0.0), (0.0, 0.03125, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)])
def test_random_references_keep_every_limit(references):
    """MPC references arrive every 33 ms, anywhere; the setpoints never leave the limits."""
    events = []
    gen = TrajectoryGenerator(CFG, on_event=events.append)
    history = []
    for ref in references:
        gen.set_target({a: (ref[2 * i], ref[2 * i + 1]) for i, a in enumerate(AXES)})
        history += run(gen, 8, t0=len(history) * gen.cycle)
    assert_within_limits(history, braked=fallback_times(events))


def test_a_long_move_cruises_at_the_planned_velocity_below_the_limit():
    """The setpoints leave `trajectory.velocity_allowance` of the limit to the drive (a CSP drive that
    gets a SYNC early catches up faster than the setpoints move); the MPC plans with the same figure."""
    from needle.control.mpc import NeedleProbeMPC

    gen = TrajectoryGenerator(CFG)
    gen.reset({a: 0.0 for a in AXES})
    gen.set_target({"needle": (0.0, 0.0), "probe_x": (-0.06, 0.0), "probe_y": (0.0, 0.0), "probe_z": (0.0, 0.0)})
    peak = max(abs(c["probe_x"].velocity) for c in run(gen, 2000))
    planned = CFG.planned_max_velocity("probe_x")
    assert planned == limits("probe_x").max_velocity * (1 - CFG.trajectory.velocity_allowance) < limits("probe_x").max_velocity
    assert 0.95 * planned <= peak <= planned * (1 + 1e-9), (peak, planned)
    none = ControlConfig.model_validate({"trajectory": {"velocity_allowance": 0.0}})
    assert none.planned_max_velocity("probe_x") == limits("probe_x").max_velocity
    assert NeedleProbeMPC(CFG).vmax[AXES.index("probe_x")] == planned
