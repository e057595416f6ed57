"""Simulated bench physics: kinematics, bending, lag/slip, the three paper cases, ground truth."""
import math

import numpy as np
import pytest

from needle.config import loads_toml
from needle.drivers.sim.script import InsertionProgram, ScriptedInsertion
from needle.drivers.sim.world import World, WorldConfig, beam_profile, needle_direction
from needle.types import AXES
from needle.errors import ConfigError

FPS = 30.0


def run(world, program, seconds):
    script = ScriptedInsertion(world, program)
    history = []
    for _ in range(int(round(seconds * FPS))):
        script.command(world, lookahead=0.5 / FPS)
        world.step(1.0 / FPS)
        history.append((world.t, world.encoder_depth, world.tip_arc_length, world.needle_tip().copy(),
                        world.probe_pose(), world.ground_truth()))
    return history


def expected_tip(config, entry, s):
    """Independent constant-curvature model: arc length s from the entry, bending plane rolled by
    bevel_roll_deg about the insertion direction from the needle's vertical plane."""
    d = needle_direction(config.case, config.insertion_angle_deg)
    down = np.array([0.0, 0.0, 1.0])
    vertical = down - d * d[2]
    vertical /= np.linalg.norm(vertical)
    sideways = np.cross(d, vertical)
    roll = math.radians(config.bevel_roll_deg)
    n = math.cos(roll) * vertical + math.sin(roll) * sideways
    k = config.curvature
    return entry + d * math.sin(k * s) / k + n * (1 - math.cos(k * s)) / k


def test_world_has_the_stage_axes_and_kinematic_tip():
    world = World(WorldConfig(curvature=0.0, lag_time=0.0, slip_step=0.0), seed=1)
    assert set(world.axes) == set(AXES)
    world.axes["needle"].reset(0.05)
    np.testing.assert_allclose(world.kinematic_tip(), world.entry + 0.05 * world.direction)


def test_without_bending_or_lag_the_tip_is_where_the_encoder_says():
    world = World(WorldConfig(curvature=0.0, lag_time=0.0, slip_step=0.0), seed=1)
    run(world, InsertionProgram(speed=2e-3), 2.0)
    np.testing.assert_allclose(world.needle_tip(), world.kinematic_tip(), atol=1e-9)


@pytest.mark.parametrize("case", ["in_plane_static", "out_of_plane"])
def test_ground_truth_box_follows_encoder_plus_bending_within_a_pixel(case):
    config = WorldConfig(case=case, insertion_angle_deg=30.0, curvature=1.5, bevel_roll_deg=35.0,
                         lag_time=0.0, slip_step=0.0, initial_depth=0.03)
    world = World(config, seed=3)
    for t, s, _, _, probe, truth in run(world, InsertionProgram(speed=2e-3), 3.0):
        tip = expected_tip(config, world.entry, s)
        rel = tip - probe.position
        u = rel[0] / world.geometry.spacing_x + world.geometry.width_px / 2
        v = rel[2] / world.geometry.spacing_z
        cx, cy = truth.box[0] + truth.box[2] / 2, truth.box[1] + truth.box[3] / 2
        assert abs(cx - u) < 1.0 and abs(cy - v) < 1.0, (t, cx, u, cy, v)
        assert truth.elevation_offset == pytest.approx(rel[1], abs=1e-9)


def test_bending_makes_the_tip_drift_sideways_and_out_of_plane_with_depth():
    config = WorldConfig(case="in_plane_static", insertion_angle_deg=30.0, curvature=0.8, bevel_roll_deg=20.0,
                         lag_time=0.0, slip_step=0.0, initial_depth=0.0)
    world = World(config, seed=0)
    drift = []
    for depth in (0.02, 0.06, 0.10):
        world.axes["needle"].reset(depth)
        world.step(0.01)
        tip, kinematic = world.needle_tip(), world.kinematic_tip()
        drift.append((np.linalg.norm(tip - kinematic), abs(tip[1])))
    lateral, elevation = zip(*drift)
    assert lateral[0] < lateral[1] < lateral[2]
    assert elevation[0] < elevation[1] < elevation[2]
    assert elevation[2] > 0.5e-3          # leaves a ~1.5 mm beam noticeably
    assert lateral[2] > 2e-3              # 0.8/m over 100 mm: ~4 mm


def test_tissue_compression_makes_the_tip_lag_and_slip():
    config = WorldConfig(curvature=0.0, lag_time=0.5, slip_step=0.5e-3)
    world = World(config, seed=7)
    history = run(world, InsertionProgram(speed=1e-3), 6.0)
    lag = np.array([s - arc for _, s, arc, *_ in history])
    assert (lag >= -1e-12).all()
    # steady-state lag ~ v * tau plus half a slip step
    assert 0.3e-3 < lag[-60:].mean() < 1.2e-3
    arcs = np.array([arc for _, _, arc, *_ in history])
    steps = np.diff(arcs)
    jumps = steps[steps > 1e-7]
    assert (steps > 1e-7).mean() < 0.2                  # the tip sticks most of the time ...
    assert jumps.mean() > 0.2e-3                        # ... and slips in jumps of about slip_step


def test_in_plane_static_only_the_needle_moves():
    world = World(WorldConfig(case="in_plane_static", insertion_angle_deg=30.0), seed=0)
    history = run(world, InsertionProgram(speed=2e-3), 3.0)
    probe0, probe1 = history[0][4], history[-1][4]
    assert probe1.position == pytest.approx(probe0.position, abs=1e-12)
    assert history[-1][1] - history[0][1] == pytest.approx(2e-3 * (3.0 - 1 / FPS), rel=0.05)
    u0, u1 = history[0][5].tip_px[0], history[-1][5].tip_px[0]
    assert u1 - u0 > 10  # the tip crosses the image


def test_in_plane_moving_probe_follows_the_needles_horizontal_speed():
    angle = 30.0
    world = World(WorldConfig(case="in_plane_moving", insertion_angle_deg=angle, lag_time=0.0, slip_step=0.0,
                              curvature=0.0), seed=0)
    history = run(world, InsertionProgram(speed=2e-3), 3.0)
    (t0, *_, p0, g0), (t1, *_, p1, g1) = history[15], history[-1]
    vx = (p1.x - p0.x) / (t1 - t0)
    assert vx == pytest.approx(2e-3 * math.cos(math.radians(angle)), rel=0.03)
    assert p1.y == p0.y and p1.z == p0.z
    assert abs(g1.tip_px[0] - g0.tip_px[0]) < 2.0       # the tip stays laterally put in the image
    assert g1.tip_px[1] - g0.tip_px[1] > 5.0            # while it goes deeper
    assert np.all(world.direction[1] == 0)


def test_out_of_plane_needle_crosses_the_plane_and_probe_follows_in_elevation():
    angle = 30.0
    world = World(WorldConfig(case="out_of_plane", insertion_angle_deg=angle, lag_time=0.0, slip_step=0.0,
                              curvature=0.0), seed=0)
    assert world.direction[0] == 0 and world.direction[1] > 0
    history = run(world, InsertionProgram(speed=2e-3), 3.0)
    (t0, *_, p0, g0), (t1, *_, p1, g1) = history[15], history[-1]
    vy = (p1.y - p0.y) / (t1 - t0)
    assert vy == pytest.approx(2e-3 * math.cos(math.radians(angle)), rel=0.03)
    assert p1.x == p0.x
    assert all(abs(h[5].elevation_offset) < 0.3e-3 for h in history)   # plane stays at the tip
    # with a static probe the tip would have left the thin beam
    static = World(WorldConfig(case="out_of_plane", insertion_angle_deg=angle), seed=0)
    last = run(static, InsertionProgram(speed=2e-3, follow="none"), 3.0)[-1][5]
    assert abs(last.elevation_offset) > static.config.beam_half_width and last.absent


def test_occlusion_and_elevation_set_visibility_and_absence():
    config = WorldConfig(occlusions=((0.5, 1.0),), beam_half_width=1.5e-3, curvature=0.0)
    world = World(config, seed=0)
    history = run(world, InsertionProgram(speed=1e-3), 1.5)
    for t, *_, truth in history:
        if 0.5 <= t < 1.0:
            assert truth.visibility == 0.0 and truth.absent
        else:
            assert truth.visibility > 0.9 and not truth.absent
    world.axes["probe_y"].reset(2e-3)
    truth = world.ground_truth()
    assert truth.visibility == 0.0 and truth.absent
    assert beam_profile(1.5e-3, 1.5e-3) == pytest.approx(1e-4)   # -40 dB at the half-width


def test_same_seed_same_trajectory_different_seed_differs():
    def trajectory(seed):
        world = World(WorldConfig(slip_step=0.5e-3), seed=seed)
        return np.array([h[3] for h in run(world, InsertionProgram(speed=2e-3), 2.0)])

    np.testing.assert_array_equal(trajectory(5), trajectory(5))
    assert not np.array_equal(trajectory(5), trajectory(6))


def test_world_config_is_toml_validated():
    config = loads_toml('medium = "phantom"\ncase = "out_of_plane"\ninsertion_angle_deg = 45\n'
                        'occlusions = [[1.0, 3.0]]\n[image]\nwidth_px = 428\n', WorldConfig)
    assert config.case == "out_of_plane" and config.occlusions == ((1.0, 3.0),) and config.image.width_px == 428
    with pytest.raises(ConfigError, match="insertion_angle_deg"):
        loads_toml("insertion_angle_deg = 75\n", WorldConfig)
    with pytest.raises(ConfigError, match="unknown key 'needle_colour'"):
        loads_toml('needle_colour = "red"\n', WorldConfig)
    with pytest.raises(ConfigError, match="case"):
        loads_toml('case = "sideways"\n', WorldConfig)


def test_slow_tissue_motion_drags_the_embedded_tip():
    config = WorldConfig(tissue_motion_amplitude=(1e-3, 0.0, 0.5e-3), tissue_motion_period=4.0, curvature=0.0,
                         lag_time=0.0, slip_step=0.0, initial_depth=0.05)
    world = World(config, seed=0)
    still = world.needle_tip().copy()
    world.step(1.0)                                    # a quarter period: full displacement
    np.testing.assert_allclose(world.tissue_offset(), [1e-3, 0.0, 0.5e-3], atol=1e-9)
    moved = world.needle_tip() - still
    assert 0.5e-3 < moved[0] < 1e-3 and 0.25e-3 < moved[2] < 0.5e-3   # dragged, less than the tissue
    assert world.snapshot().tissue_offset == pytest.approx((1e-3, 0.0, 0.5e-3))
