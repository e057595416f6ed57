"""MPC: every constraint on random scenarios (hypothesis), convergence without overshoot, fallback."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from needle.control.config import ControlConfig, MPCConfig
from needle.control.mpc import AXES, MPCProblem, NeedleProbeMPC

CFG = ControlConfig()
MPC = NeedleProbeMPC(CFG)
N = CFG.mpc.horizon
D = np.asarray(CFG.needle.direction)
ENTRY = np.asarray(CFG.needle.entry_point)
LIM = [CFG.limits.axis(a) for a in AXES]
PMIN = np.array([lim.position_min for lim in LIM])
PMAX = np.array([lim.position_max for lim in LIM])
PMAX[0] = min(PMAX[0], CFG.limits.insertion_depth_limit)
VMAX = np.array([lim.max_velocity for lim in LIM])
AMAX = np.array([lim.max_acceleration for lim in LIM])
SUP = CFG.supervisor
MODE_BOUNDS = {"insert": (0.0, SUP.insertion_speed), "retract": (-SUP.retract_speed, 0.0),
               "approach": (-SUP.approach_speed, SUP.approach_speed), "hold": (0.0, 0.0)}
TOL = 1e-6


def assert_plan_within_limits(result):
    p, v, a = result.positions, result.velocities, result.accelerations
    assert np.all(p >= PMIN - TOL) and np.all(p <= PMAX + TOL)
    assert np.all(np.abs(v) <= VMAX * (1 + 1e-9) + TOL)
    assert np.all(np.abs(a) <= AMAX * (1 + 1e-9) + TOL)
    for i, axis in enumerate(AXES):
        ref = result.reference[axis]
        assert (ref.position, ref.velocity, ref.acceleration) == pytest.approx((p[0, i], v[0, i], a[0, i]))


fraction = st.floats(0.0, 1.0)


@st.composite
def scenarios(draw):
    position = np.array([lo + draw(fraction) * (hi - lo) for lo, hi in zip(PMIN, PMAX)])
    velocity = np.array([draw(st.floats(-1.0, 1.0)) * vm for vm in VMAX])
    acceleration = np.array([draw(st.floats(-1.0, 1.0)) * am for am in AMAX])
    mode = draw(st.sampled_from(sorted(MODE_BOUNDS)))
    target = draw(fraction) * PMAX[0]
    sign = -1.0 if mode == "retract" else 1.0
    tip = ENTRY + position[0] * D + np.array([draw(st.floats(-3e-3, 3e-3)) for _ in range(3)])
    offsets = np.array([[draw(st.floats(-4e-3, 4e-3)), draw(st.floats(-4e-3, 4e-3))]] * N)
    problem = MPCProblem(position, velocity, acceleration, tip, target, sign, MODE_BOUNDS[mode], offsets,
                         draw(st.floats(-5e-3, 5e-3)))
    return problem


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios())
def test_every_constraint_holds_on_random_scenarios(problem):
    MPC.reset_warm_start()
    result = MPC.solve(0.0, problem)
    # solved or not, what comes out (plan or braking fallback) respects every hard limit
    assert_plan_within_limits(result)
    if result.success:
        assert result.max_violation <= CFG.mpc.constraint_tolerance


@settings(max_examples=40, deadline=None)
@given(st.floats(0.0, 0.08), st.floats(0.0, 1.0), st.sampled_from(sorted(MODE_BOUNDS)),
       st.floats(-3e-3, 3e-3))
def test_feasible_start_solves_without_overshoot_or_speeding(s0, target_fraction, mode, lateral):
    """From rest inside the limits the QP is always feasible: it must solve, never pass the target,
    and keep the needle inside the mode's speed bounds."""
    target = s0 + target_fraction * (PMAX[0] - s0) if mode != "retract" else target_fraction * s0
    sign = -1.0 if mode == "retract" else 1.0
    tip = ENTRY + s0 * D
    position = np.array([s0, tip[0], tip[1] + lateral, 0.0])
    problem = MPCProblem(position, np.zeros(4), np.zeros(4), tip, target, sign, MODE_BOUNDS[mode],
                         np.zeros((N, 2)), 0.0)
    MPC.reset_warm_start()
    result = MPC.solve(0.0, problem)
    assert result.success, result.status
    s, v = result.positions[:, 0], result.velocities[:, 0]
    lo, hi = MODE_BOUNDS[mode]
    assert np.all(v >= lo - TOL) and np.all(v <= hi + TOL)
    if sign > 0:
        assert np.all(s <= max(target, s0) + TOL)
    else:
        assert np.all(s >= min(target, s0) - TOL)


def closed_loop(steps, target_depth, s0=0.005, elevation_error=1.5e-3, offset=np.array([0.6e-3, 0.3e-3, -0.4e-3])):
    """The plan's first step is what the axes do (ideal tracking); the tip bends off the path by a
    fixed offset the estimator would have learned."""
    mpc = NeedleProbeMPC(CFG)
    tip0 = ENTRY + s0 * D + offset
    pos = np.array([s0, tip0[0] - 0.002, tip0[1] + elevation_error, 0.003])
    vel = np.zeros(4)
    acc = np.zeros(4)
    history = []
    for k in range(steps):
        tip = ENTRY + pos[0] * D + offset
        result = mpc.solve(k * CFG.mpc.dt, MPCProblem(pos, vel, acc, tip, target_depth, 1.0, MODE_BOUNDS["insert"],
                                                     np.zeros((N, 2)), 0.0))
        assert result.success
        pos, vel, acc = result.positions[0], result.velocities[0], result.accelerations[0]
        history.append((pos.copy(), vel.copy(), ENTRY + pos[0] * D + offset))
    return history


def test_inserts_to_the_target_and_follows_with_the_probe():
    target_depth = 0.02
    history = closed_loop(int(7.0 / CFG.mpc.dt), target_depth)
    s = np.array([h[0][0] for h in history])
    v = np.array([h[1][0] for h in history])
    assert s.max() <= target_depth + TOL          # no overshoot
    assert abs(s[-1] - target_depth) < 1e-5 and abs(v[-1]) < 1e-5
    assert v.max() == pytest.approx(SUP.insertion_speed, rel=1e-3)  # inserts at the scenario's speed
    pos, _, tip = history[-1]
    assert abs(pos[2] - tip[1]) < 1e-4            # tip back in the imaging plane (elevation)
    assert abs(pos[1] - tip[0]) < 1e-4            # and at the image centre laterally
    assert abs(pos[3] - SUP.probe_contact_z) < 1e-4


def test_infeasible_start_falls_back_to_braking_with_an_event():
    events = []
    mpc = NeedleProbeMPC(CFG, on_event=events.append)
    # probe_x at its limit moving outwards at full speed: no plan can keep it inside
    position = np.array([0.01, PMAX[1], 0.0, 0.0])
    velocity = np.array([0.0, VMAX[1], 0.0, 0.0])
    tip = ENTRY + 0.01 * D
    result = mpc.solve(0.0, MPCProblem(position, velocity, np.zeros(4), tip, 0.02, 1.0, (0.0, 0.003),
                                       np.zeros((N, 2)), 0.0))
    assert not result.success
    assert events and events[-1].code == "MPC_FAILED"
    v = result.velocities[:, 1]
    assert np.all(np.diff(np.abs(v)) <= 1e-12) and abs(v[-1]) < 1e-12  # braking to rest
    assert np.all(np.abs(np.diff(np.concatenate([[VMAX[1]], v]))) <= AMAX[1] * CFG.mpc.dt + 1e-12)


def test_a_holding_probe_stands_still_laterally_and_goes_to_the_hold_elevation():
    """The stuck-tip check's probe: it follows no tip (which moves back with the withdrawing needle)
    and, given a hold elevation, goes there and stays; without one it stays in elevation too."""
    tip = ENTRY + 0.02 * D
    start = np.array([0.02, tip[0] - MPC.home[0], tip[1] - MPC.home[1], CFG.supervisor.probe_contact_z - MPC.home[2]])
    plan = lambda **hold: MPC.solve(0.0, MPCProblem(start, np.zeros(4), np.zeros(4), tip + np.array([2e-3, 1e-3, 0.0]),
                                                    0.015, -1.0, MODE_BOUNDS["retract"], np.zeros((N, 2)),
                                                    CFG.supervisor.probe_contact_z, probe_holds=True, **hold))
    held, moved = plan(), plan(probe_hold_elevation=tip[1] + 0.4e-3)
    assert held.success and moved.success
    for result in (held, moved):
        assert np.abs(result.positions[:, 1] - start[1]).max() < 1e-5        # lateral: stays
    assert np.abs(held.positions[:, 2] - start[2]).max() < 1e-5              # elevation: stays
    assert abs(moved.positions[-1, 2] - start[2] - 0.4e-3) < 0.05e-3          # ... or goes to the hold


def test_a_solver_that_stops_early_is_not_trusted():
    # OSQP with a handful of iterations returns something; our own constraint check must catch it
    mpc = NeedleProbeMPC(ControlConfig(mpc=MPCConfig(solver="osqp", max_iterations=10)))
    tip = ENTRY + 0.01 * D
    result = mpc.solve(0.0, MPCProblem(np.array([0.01, tip[0], 0, 0]), np.array([0.003, 0, 0, 0]), np.zeros(4), tip,
                                       0.0101, 1.0, (0.0, 0.003), np.zeros((N, 2)), 0.0))
    assert not result.success
    assert_plan_within_limits(result)


def test_unknown_solver_is_a_config_error_naming_the_key():
    from needle.config import validate
    from needle.errors import ConfigError
    with pytest.raises(ConfigError, match="mpc.solver"):
        validate(ControlConfig, {"mpc": {"solver": "gurobi"}}, source="scenario.toml")
