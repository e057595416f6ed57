"""The target is a point of the tissue: tracked in the images, it moves with the tissue motion."""
import numpy as np

from needle.control.kinematics import ImagingModel
from needle.drivers.sim.world import World, WorldConfig
from needle.drivers.us_source.simulated import SimulatedScanner
from needle.scenarios.run.target_tracking import TissueTarget


def _marked(world: World, slice_thickness: float):
    """A scanner on `world` and a target 50 mm down the needle's axis, marked in its first image."""
    scanner = SimulatedScanner(world)
    imaging = ImagingModel(world.geometry, np.zeros(3), slice_thickness)
    target = world.entry + 0.05 * world.direction
    tracked = TissueTarget(imaging, target, world.direction)
    tracked.init(scanner.read(), world.probe_pose())
    return scanner, target, tracked


def test_tracked_target_follows_the_tissue_motion_in_the_plane():
    world = World(WorldConfig(case="in_plane_moving", tissue_motion_amplitude=(0.0, 0.0, 2e-3),
                              tissue_motion_period=4.0), seed=2)
    scanner, target, tracked = _marked(world, 3e-3)
    errors, motion = [], []
    for _ in range(100):                   # 3.3 s: most of a breathing period
        world.step(1.0 / 30.0)
        now = tracked.update(scanner.read(), world.probe_pose())
        truth = world.tissue_point(target)
        errors.append(np.linalg.norm(now - truth))
        motion.append(np.linalg.norm(truth - target))
    assert max(motion) > 1.5e-3             # the tissue really moved
    assert max(errors) < 0.15e-3 and np.mean(errors) < 0.08e-3


def test_tracked_target_stays_put_while_the_needle_arrives_and_its_shadow_falls_below_it():
    """Static tissue: the needle's shadow darkens the speckle straight below the target as the tip
    arrives; the patches beyond the target and the median keep the target where it was marked."""
    import math
    import tomllib

    from needle.config import validate
    from needle.scenarios.schema import DEFAULT_SCENARIO, Scenario
    from needle.scenarios.run.target_tracking import patch_offsets

    scenario = validate(Scenario, tomllib.loads(DEFAULT_SCENARIO.read_text()), source="default")
    world = World(scenario.world, seed=0)
    imaging = ImagingModel.from_config(scenario.control.probe, world.geometry)
    target = world.entry + scenario.insertion.target_depth * world.direction
    offsets = patch_offsets(imaging, world.direction)
    assert any(o[0] > 0 for o in offsets) and all(o[0] >= 0 for o in offsets)   # beyond, on the travel side
    scanner = SimulatedScanner(world)
    tracked = TissueTarget(imaging, target, world.direction)
    depth, t, errors = scenario.insertion.target_depth - 10e-3, 0.0, []
    while depth < scenario.insertion.target_depth or t < 12.0:
        world.axes["needle"].reset(depth)
        world._smooth_depth = world._stuck_depth = depth       # no lag: the tip at the encoder depth
        tip = world.needle_tip()
        world.axes["probe_x"].reset(float(tip[0]))              # the probe follows the tip, with a dither
        world.axes["probe_y"].reset(float(tip[1]) - 0.3e-3 + 0.1e-3 * math.sin(2 * math.pi * t))
        errors.append(np.linalg.norm(tracked.update(scanner.read(), world.probe_pose()) - target))
        t += 1.0 / 30.0
        depth = min(scenario.insertion.target_depth, depth + 1e-3 / 30.0)
    assert max(errors) < 0.1e-3 and np.mean(errors[-30:]) < 0.05e-3     # a patch below alone: 0.13 and 0.07 mm


def test_tracked_target_keeps_up_while_the_probe_follows_the_tip_out_of_the_first_images_slice():
    """The probe follows the tip 0.6 mm in elevation (with a dither) and 10 mm laterally while the
    tissue breathes: the first image's speckle decorrelates (templates kept from it drifted 4 mm off
    here), so patches renew their templates and the target stays on the tissue."""
    import math

    world = World(WorldConfig(tissue_motion_amplitude=(0.0, 0.0, 2e-3), tissue_motion_period=4.0), seed=5)
    scanner, target, tracked = _marked(world, 3e-3)
    frames, errors = 450, []
    for k in range(frames):
        world.axes["probe_y"].reset(-0.6e-3 * k / frames + 0.1e-3 * math.sin(2 * math.pi * k / 30))
        world.axes["probe_x"].reset(-10e-3 * k / frames)
        world.step(1.0 / 30.0)
        errors.append(np.linalg.norm(tracked.update(scanner.read(), world.probe_pose()) - world.tissue_point(target)))
    assert sum(p.refreshes for p in tracked.patches) > 0
    assert max(errors) < 0.3e-3 and np.mean(errors) < 0.2e-3


def test_tracked_target_holds_while_the_plane_is_away_from_where_it_was_marked():
    """Out of plane the probe travels with the tip and a search sweeps it in elevation and laterally:
    the speckle the patches were taken on is gone, so the target holds (static tissue here) instead
    of following matches on other speckle."""
    import math

    world = World(WorldConfig(case="out_of_plane"), seed=3)
    scanner, target, tracked = _marked(world, 2e-3)
    errors, held = [], []
    for k in range(240):                      # 8 s: 4 s travelling 8 mm in elevation, 4 s sweeping +-1 mm
        t = k / 30.0
        y = 2e-3 * min(t, 4.0) + (1e-3 * math.sin(2 * math.pi * (t - 4.0) / 2.0) if t > 4.0 else 0.0)
        world.axes["probe_y"].reset(y)
        world.axes["probe_x"].reset(1e-3 * math.sin(2 * math.pi * t / 2.0))
        world.step(1.0 / 30.0)
        now = tracked.update(scanner.read(), world.probe_pose())
        errors.append(np.linalg.norm(now - target))
        assert tracked.in_reach(world.probe_pose()) == (abs(y) <= 1e-3)
        if abs(y) > 1e-3:
            held.append(now)
    assert len(held) > 200 and np.ptp(held, axis=0).max() == 0.0     # no news out of reach
    assert max(errors) < 0.2e-3             # 0.18 mm while the plane left the marking plane at 2 mm/s
