"""Physics renderer: the speckle grain follows the point-spread function; elevation motion
decorrelates it; the same seed gives the same frames."""
import dataclasses

import numpy as np
import pytest

from needle.drivers.sim.media import preset
from needle.drivers.sim.physics.arrays import ScannerParams
from needle.drivers.sim.physics.calibration import point_field, psf_grain, speckle_grain
from needle.drivers.sim.physics.renderer import PhysicsRenderer
from needle.drivers.sim.scan import ProbeGeometry
from needle.drivers.sim.world import ImageConfig, World, WorldConfig

LINEAR = ImageConfig(width_px=190, height_px=250, width_m=0.019, depth_m=0.025, probe=ProbeGeometry(kind="linear"))
PHANTOM = preset("phantom").model_copy(update={"heterogeneity_db": 0.0, "inclusion_count": 0, "noise_db": -60.0,
                                               "attenuation_db_cm": 0.0})


def tissue_only_world(image=LINEAR, seed=5):
    # the needle is far outside the view
    config = WorldConfig(medium="phantom", case="in_plane_static", entry=(-0.2, 0.0, 0.2), initial_depth=0.0,
                         lag_time=0.0, slip_step=0.0, image=image)
    return World(config, seed=seed)


def renderer(world, seed=0, **scanner):
    scanner = {"receive_f_number": 1.5, **scanner}
    # a beam grid twice as dense as the display needs, so the grain's width is well sampled
    return PhysicsRenderer.for_world(world, seed=seed, medium=PHANTOM, scanner=ScannerParams(**scanner),
                                     scatterers_per_cell=8.0, oversample=2.0)


def grain(power: np.ndarray, rows: slice) -> tuple[float, float]:
    return speckle_grain(power[rows])


@pytest.fixture(scope="module")
def speckle():
    world = tissue_only_world()
    r = renderer(world)
    return world, r, r.power(world.snapshot())


def grain_and_expected(r, world):
    """Speckle grain (axial, lateral, m) of a tissue-only frame and the grain the system's PSF implies."""
    power = r.power(world.snapshot())
    rows = slice(len(r.grid.ranges) // 4, len(r.grid.ranges) - 5)
    range_step, foot_step = r.grid.ranges[1] - r.grid.ranges[0], r.grid.feet[1] - r.grid.feet[0]
    axial, lateral = grain(power, rows)
    middle = float(r.grid.ranges[len(r.grid.ranges) * 5 // 8])
    psf_axial, psf_lateral = psf_grain(point_field(r.synth, r.grid, 0.0, middle))
    return (axial * range_step, lateral * foot_step), (psf_axial * range_step, psf_lateral * foot_step)


def test_speckle_grain_matches_the_point_spread_function(speckle):
    world, r, _ = speckle
    (axial, lateral), (expected_axial, expected_lateral) = grain_and_expected(r, world)
    # fully developed speckle: intensity autocovariance = |autocorrelation of the PSF|^2
    assert axial == pytest.approx(expected_axial, rel=0.1)
    assert lateral == pytest.approx(expected_lateral, rel=0.1)
    # and that is about the PSF's own -6 dB widths (Gaussian pulse axially, Hann aperture laterally)
    assert axial == pytest.approx(np.median(r.response.axial_fwhm), rel=0.15)
    assert lateral == pytest.approx(np.median(r.response.lateral_fwhm), rel=0.15)


def test_speckle_grain_follows_the_drawn_aperture_and_bandwidth(speckle):
    world, base, _ = speckle
    (a0, l0), _ = grain_and_expected(base, world)
    coarse = renderer(world, receive_f_number=3.0, fractional_bandwidth=0.35)   # from F 1.5, B 0.65
    (a1, l1), (expected_a1, expected_l1) = grain_and_expected(coarse, world)
    assert a1 == pytest.approx(expected_a1, rel=0.1) and l1 == pytest.approx(expected_l1, rel=0.1)
    assert a1 / a0 > 1.5 and l1 / l0 > 1.4     # coarser pulse and aperture, coarser speckle


def correlation(a, b):
    a, b = a.ravel() - a.mean(), b.ravel() - b.mean()
    return float(a @ b / np.sqrt((a @ a) * (b @ b)))


def test_moving_out_of_plane_decorrelates_the_speckle_and_in_plane_moves_it(speckle):
    world, r, power = speckle
    scene = world.snapshot()
    half_width = scene.beam_half_width
    near = r.power(dataclasses.replace(scene, probe=dataclasses.replace(scene.probe, y=0.05 * half_width)))
    far = r.power(dataclasses.replace(scene, probe=dataclasses.replace(scene.probe, y=1.0 * half_width)))
    assert correlation(np.log(power), np.log(near)) > 0.85
    assert correlation(np.log(power), np.log(far)) < 0.3
    # moving the probe laterally by whole grid lines translates the same speckle (tissue-fixed scatterers)
    step = r.grid.feet[1] - r.grid.feet[0]
    shifted = r.power(dataclasses.replace(scene, probe=dataclasses.replace(scene.probe, x=4 * step)))
    lines, edge = power.shape[1], 6        # leave out the array's edges, where the aperture is cut
    same = correlation(np.log(power[:, 4 + edge:lines - edge]), np.log(shifted[:, edge:lines - edge - 4]))
    assert same > 0.8
    assert correlation(np.log(power), np.log(shifted)) < 0.3


def test_same_seed_same_frames_other_seed_other_frames():
    world = tissue_only_world(seed=8)
    scene = world.snapshot()
    a = renderer(world, seed=1).render(scene)
    b = renderer(world, seed=1).render(scene)
    c = renderer(world, seed=2).render(scene)
    assert np.array_equal(a, b)
    # another seed: other tissue (compare the speckle, without the depth profile both share)
    def speckle_of(image):
        rows = image[40:].astype(float)
        return rows - rows.mean(axis=1, keepdims=True)
    assert abs(correlation(speckle_of(a), speckle_of(c))) < 0.1
