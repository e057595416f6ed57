"""Physics renderer: what the scene holds shows up as physics says it should (specular needle,
shadows, cysts, occlusion), and the hard-test plans render through the exporter's factory."""
import dataclasses

import numpy as np
import pytest

from needle.drivers.sim.media import preset
from needle.drivers.sim.physics.renderer import PhysicsRenderer
from needle.drivers.sim.scan import ProbeGeometry
from needle.drivers.sim.structures import Cyst, Shadower, Structures
from needle.drivers.sim.world import ImageConfig, World, WorldConfig

LINEAR = ImageConfig(width_px=190, height_px=250, width_m=0.019, depth_m=0.025, probe=ProbeGeometry(kind="linear"))
PHANTOM = preset("phantom").model_copy(update={"heterogeneity_db": 0.0, "inclusion_count": 0, "noise_db": -60.0,
                                               "attenuation_db_cm": 0.0})


def world_with(structures=Structures(), angle=0.0, entry=(-0.012, 0.0, 0.012), depth=0.014, **overrides):
    config = dict(medium="phantom", case="in_plane_static", insertion_angle_deg=angle, curvature=0.0, lag_time=0.0,
                  slip_step=0.0, initial_depth=depth, entry=entry, image=LINEAR, structures=structures)
    config.update(overrides)
    return World(WorldConfig(**config), seed=4)


def level_db(renderer, power, x0, x1, z0, z1):
    """Mean power (dB) in a P box on the beam grid."""
    feet, ranges = renderer.grid.feet, renderer.grid.ranges
    cols = (feet >= x0) & (feet <= x1)
    rows = (ranges >= z0) & (ranges <= z1)
    return 10.0 * np.log10(power[np.ix_(rows, cols)].mean())


def test_shaft_echo_is_specular_bright_facing_the_probe_faint_when_steep():
    levels = []
    for angle in (0.0, 35.0):
        world = world_with(angle=angle, entry=(-0.012, 0.0, 0.006), depth=0.012)
        renderer = PhysicsRenderer.for_world(world, medium=PHANTOM, scatterers_per_cell=0.0)
        scene = world.snapshot()
        shaft = np.asarray(scene.shaft) - scene.probe.position
        middle = shaft[len(shaft) // 3: 2 * len(shaft) // 3]   # away from the tip and the entry
        power = renderer.power(scene)
        foot, rng = renderer.array.foot_and_range(middle[:, 0], middle[:, 2])
        cols = np.searchsorted(renderer.grid.feet, foot)
        rows = np.searchsorted(renderer.grid.ranges, rng)
        levels.append(10 * np.log10(np.mean([power[r - 2:r + 3, c - 1:c + 2].max() for r, c in zip(rows, cols)])))
    flat, steep = levels
    assert flat > PHANTOM.shaft_db - 6.0          # the calibrated level at normal incidence
    assert flat - steep > 10.0                    # the mirror echo misses the aperture (diffuse part: -10 dB)


def test_shadower_darkens_below_it_and_a_cyst_is_dark_inside():
    structures = Structures(shadowers=(Shadower(centre=(-0.004, 0.0, 0.008), half_width=0.002, attenuation_db=30.0),),
                            cysts=(Cyst(centre=(0.005, 0.0, 0.016), radius=0.003, echo_db=-25.0, enhancement_db=0.0),))
    world = world_with(structures, entry=(-0.2, 0.0, 0.2), depth=0.0)
    renderer = PhysicsRenderer.for_world(world, medium=PHANTOM, scatterers_per_cell=6.0)
    power = renderer.power(world.snapshot())
    below = level_db(renderer, power, -0.005, -0.003, 0.012, 0.022)
    beside = level_db(renderer, power, -0.009, -0.007, 0.012, 0.022)
    assert beside - below > 12.0                  # (sidelobes of the speckle beside it fill it in part)
    inside = level_db(renderer, power, 0.004, 0.006, 0.015, 0.017)
    outside = level_db(renderer, power, 0.004, 0.006, 0.005, 0.010)
    assert outside - inside > 12.0


def test_an_occlusion_hides_the_tip():
    world = world_with(angle=20.0, entry=(-0.012, 0.0, 0.006), depth=0.014, occlusions=((0.5, 2.0),))
    renderer = PhysicsRenderer.for_world(world, medium=PHANTOM, scatterers_per_cell=0.0)
    scene = world.snapshot()
    tip = np.asarray(scene.tip) - scene.probe.position
    box = (tip[0] - 0.0005, tip[0] + 0.0005, tip[2] - 0.0005, tip[2] + 0.0005)
    visible = level_db(renderer, renderer.power(scene), *box)
    hidden = level_db(renderer, renderer.power(dataclasses.replace(scene, occluded=True)), *box)
    assert visible - hidden > 30.0


@pytest.mark.parametrize("kind", ["linear", "convex"])
def test_hard_test_plans_render_with_the_exporters_factory(kind):
    from needle.drivers.sim.dataset_export import hard_test_preset, make_renderer
    from needle.drivers.sim.sequences import frames, plan

    sequence = plan(next(setup for setup in hard_test_preset(0).setups if setup.probe == kind))
    assert sequence.world.image.probe.kind == kind
    for world, _ in frames(sequence, 1):
        renderer = make_renderer("physics", sequence, world)
        image = renderer.render(world.snapshot())
        g = world.geometry
        assert image.shape == (g.height_px, g.width_px) and image.dtype == np.uint8
        assert 10 < image[world.scan.fan_mask()].mean() < 200
