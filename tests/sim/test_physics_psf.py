"""Physics renderer: the point-spread function against the analytic widths, and where points image."""
import numpy as np
import pytest

from needle.drivers.sim.media import preset
from needle.drivers.sim.physics.arrays import ScannerParams
from needle.drivers.sim.physics.calibration import analytic_widths
from needle.drivers.sim.physics.renderer import PhysicsRenderer
from needle.drivers.sim.scan import ProbeGeometry
from needle.drivers.sim.structures import PointReflector, Structures
from needle.drivers.sim.world import ImageConfig, World, WorldConfig

LINEAR = ImageConfig(width_px=190, height_px=250, width_m=0.019, depth_m=0.025, probe=ProbeGeometry(kind="linear"))
CONVEX = ImageConfig(width_px=300, height_px=200, width_m=0.075, depth_m=0.05,
                     probe=ProbeGeometry(kind="convex", radius_m=0.03, sector_deg=60.0))


def anechoic_world(image, reflectors=(), **overrides):
    config = dict(medium="phantom", case="in_plane_static", insertion_angle_deg=30.0, curvature=0.0, lag_time=0.0,
                  slip_step=0.0, initial_depth=0.0, entry=(-0.2, 0.0, 0.2), image=image,
                  structures=Structures(reflectors=tuple(reflectors)))
    config.update(overrides)
    return World(WorldConfig(**config), seed=3)


def quiet_renderer(world, **scanner):
    """No tissue scatterers, no noise, no attenuation: only what the scene adds."""
    medium = preset("phantom").model_copy(update={"noise_db": -60.0, "attenuation_db_cm": 0.0})
    return PhysicsRenderer.for_world(world, medium=medium, scanner=ScannerParams(**scanner), scatterers_per_cell=0.0)


@pytest.fixture(scope="module")
def linear_renderer():
    return quiet_renderer(anechoic_world(LINEAR))


@pytest.fixture(scope="module")
def convex_renderer():
    return quiet_renderer(anechoic_world(CONVEX))


@pytest.mark.parametrize("which, tolerance", [("linear_renderer", 0.08), ("convex_renderer", 0.15)])
def test_point_spread_widths_match_the_analytic_values(which, tolerance, request):
    renderer = request.getfixturevalue(which)
    response = renderer.response
    axial, lateral = analytic_widths(renderer.array, response.ranges)
    # ranges where the aperture follows the F-number (not clamped to its two-pitch minimum)
    usable = renderer.array.half_aperture(response.ranges) > 4 * renderer.array.pitch
    assert usable.sum() >= 5
    assert np.allclose(response.axial_fwhm[usable], axial, rtol=0.08)
    assert np.allclose(response.lateral_fwhm[usable], lateral[usable], rtol=tolerance)


def test_lateral_width_follows_the_f_number():
    wide = quiet_renderer(anechoic_world(LINEAR), receive_f_number=1.5).response
    narrow = quiet_renderer(anechoic_world(LINEAR), receive_f_number=3.0).response
    ratio = np.median(narrow.lateral_fwhm[4:] / wide.lateral_fwhm[4:])
    assert ratio == pytest.approx(2.0, rel=0.1)


def test_axial_width_follows_the_bandwidth():
    broad = quiet_renderer(anechoic_world(LINEAR), fractional_bandwidth=0.8).response
    narrow = quiet_renderer(anechoic_world(LINEAR), fractional_bandwidth=0.4).response
    assert np.median(narrow.axial_fwhm / broad.axial_fwhm) == pytest.approx(2.0, rel=0.08)


def peak_position(image, around, half=12):
    """Continuous pixel coordinates of the brightest spot near `around` (power-weighted centroid of
    the pixels within 3 dB of the peak)."""
    u0, v0 = int(around[0]), int(around[1])
    window = image[v0 - half:v0 + half + 1, u0 - half:u0 + half + 1].astype(float)
    power = np.power(10.0, window / 255.0 * 5.5)          # undo the log compression (any DR: monotonic)
    top = power >= power.max() / 2.0
    rows, cols = np.nonzero(top)
    weight = power[rows, cols]
    return (u0 - half + np.average(cols, weights=weight) + 0.5, v0 - half + np.average(rows, weights=weight) + 0.5)


@pytest.mark.parametrize("image", [LINEAR, CONVEX], ids=["linear", "convex"])
def test_point_reflectors_image_where_they_are(image):
    positions = [(-0.004, 0.0, 0.008), (0.003, 0.0, 0.015), (0.0015, 0.0, 0.021)]
    world = anechoic_world(image, [PointReflector(position=p, level_db=30.0) for p in positions])
    renderer = quiet_renderer(world)
    frame = renderer.render(world.snapshot())
    for p in positions:
        expected = world.scan.probe_to_pixel(np.asarray(p) - world.probe_pose().position)
        found = peak_position(frame, expected)
        assert abs(found[0] - expected[0]) < 1.0 and abs(found[1] - expected[1]) < 1.0, (p, found, expected)
