"""The target is a point of the tissue: tracked in the images, it moves with the tissue motion."""
import numpy as np

from needle.control.model import ImagingModel
from needle.drivers.sim.world import World, WorldConfig
from needle.drivers.us_source.simulated import SimulatedScanner
from needle.scenarios.target_tracking import TissueTarget


def test_tracked_target_follows_the_tissue_motion_in_the_plane():
    world = World(WorldConfig(case="in_plane_moving", tissue_motion_amplitude=(0.0, 0.0, 2e-3),
                              tissue_motion_period=4.0), seed=2)
    scanner = SimulatedScanner(world)
    imaging = ImagingModel(world.geometry, np.zeros(3), 3e-3)
    target = world.entry + 0.05 * world.direction
    tracked = TissueTarget(imaging, target)
    tracked.init(scanner.read(), world.probe_pose())
    errors, motion = [], []
    for _ in range(100):                   # 3.3 s: most of a breathing period
        world.step(1.0 / 30.0)
        now = tracked.update(scanner.read(), world.probe_pose())
        truth = world.tissue_point(target)
        errors.append(np.linalg.norm(now - truth))
        motion.append(np.linalg.norm(truth - target))
    assert max(motion) > 1.5e-3             # the tissue really moved
    assert max(errors) < 0.15e-3 and np.mean(errors) < 0.08e-3
