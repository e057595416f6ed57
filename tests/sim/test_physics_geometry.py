"""Physics renderer: the display geometry (black outside a convex fan), the needle tip where the
ground truth puts it, and the Frame it hands out."""
import numpy as np
import pytest

from needle.drivers.sim.media import preset
from needle.drivers.sim.physics.renderer import PhysicsRenderer
from needle.drivers.sim.scan import ProbeGeometry
from needle.drivers.sim.world import ImageConfig, World, WorldConfig

LINEAR = ImageConfig(width_px=190, height_px=250, width_m=0.019, depth_m=0.025, probe=ProbeGeometry(kind="linear"))
CONVEX = ImageConfig(width_px=300, height_px=200, width_m=0.075, depth_m=0.05,
                     probe=ProbeGeometry(kind="convex", radius_m=0.03, sector_deg=60.0))
QUIET = preset("phantom").model_copy(update={"noise_db": -60.0, "attenuation_db_cm": 0.0, "shadow_strength": 0.0})


def needle_world(image, angle=30.0, entry=(-0.012, 0.0, 0.004), depth=0.008):
    config = WorldConfig(medium="phantom", case="in_plane_static", insertion_angle_deg=angle, curvature=0.0,
                         lag_time=0.0, slip_step=0.0, initial_depth=depth, entry=entry, image=image)
    return World(config, seed=2)


def test_convex_image_is_black_outside_the_fan_and_filled_inside():
    world = needle_world(CONVEX)
    renderer = PhysicsRenderer.for_world(world, medium=preset("phantom"))
    image = renderer.render(world.snapshot())
    fan = world.scan.fan_mask()
    assert 0.3 < fan.mean() < 0.95
    assert image[~fan].max() == 0
    assert (image[fan] > 0).mean() > 0.97


def tip_in_image(image, around, half=10):
    """Continuous pixel coordinates of the needle tip: the power-weighted centroid of the brightest
    spot (within 3 dB of the peak) near the expected place."""
    u0, v0 = int(around[0]), int(around[1])
    window = image[max(0, v0 - half):v0 + half + 1, max(0, u0 - half):u0 + half + 1].astype(float)
    power = np.power(10.0, window / 255.0 * 5.5)
    rows, cols = np.nonzero(power >= power.max() / 2.0)
    weight = power[rows, cols]
    return (max(0, u0 - half) + np.average(cols, weights=weight) + 0.5,
            max(0, v0 - half) + np.average(rows, weights=weight) + 0.5)


@pytest.mark.parametrize("image, angle", [(LINEAR, 30.0), (LINEAR, 50.0), (CONVEX, 30.0)],
                         ids=["linear-30", "linear-50", "convex-30"])
def test_ground_truth_box_follows_the_imaged_tip_within_a_pixel(image, angle):
    world = needle_world(image, angle=angle)
    renderer = PhysicsRenderer.for_world(world, medium=QUIET, scatterers_per_cell=0.0)
    errors = []
    for _ in range(3):
        world.axes["needle"].reset(world.encoder_depth + 0.003)
        world.step(1.0)
        truth = world.ground_truth()
        assert truth.in_view and not truth.absent
        x, y, w, h = truth.box
        centre = (x + w / 2.0, y + h / 2.0)
        found = tip_in_image(renderer.render(world.snapshot()), centre)
        errors.append(np.subtract(found, centre))
    assert np.abs(errors).max() < 1.0, errors


def test_frame_carries_the_world_geometry_and_pose():
    world = needle_world(LINEAR)
    renderer = PhysicsRenderer.for_world(world, medium=QUIET)
    frame = renderer.frame(world.snapshot(), index=4, source_id="held-out")
    assert frame.image.shape == (LINEAR.height_px, LINEAR.width_px) and frame.image.dtype == np.uint8
    assert frame.geometry == world.geometry and frame.probe_pose == world.probe_pose()
    assert frame.index == 4 and frame.source_id == "held-out" and frame.t_acquired == world.t
