"""Physics renderer: the speckle grain follows the point-spread function; elevation motion
decorrelates it; the same seed gives the same frames."""
import dataclasses

import numpy as np
import pytest

from needle.drivers.sim.media import preset
from needle.drivers.sim.physics.arrays import ScannerParams
from needle.drivers.sim.physics.calibration import fwhm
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
    return PhysicsRenderer.for_world(world, seed=seed, medium=PHANTOM, scanner=ScannerParams(**scanner),
                                     scatterers_per_cell=8.0)


def grain(power: np.ndarray, rows: slice) -> tuple[float, float]:
    """(axial, lateral) full width at half maximum of the intensity autocovariance, in grid samples."""
    block = power[rows] - power[rows].mean()
    spectrum = np.abs(np.fft.fft2(block)) ** 2
    auto = np.fft.fftshift(np.real(np.fft.ifft2(spectrum)))
    centre = np.unravel_index(np.argmax(auto), auto.shape)
    return fwhm(auto[:, centre[1]], 1.0), fwhm(auto[centre[0], :], 1.0)


@pytest.fixture(scope="module")
def speckle():
    world = tissue_only_world()
    r = renderer(world)
    return world, r, r.power(world.snapshot())


def test_speckle_grain_matches_the_point_spread_function(speckle):
    world, r, power = speckle
    rows = slice(len(r.grid.ranges) // 4, len(r.grid.ranges) - 5)
    axial, lateral = grain(power, rows)
    range_step = r.grid.ranges[1] - r.grid.ranges[0]
    foot_step = r.grid.feet[1] - r.grid.feet[0]
    # fully developed speckle: intensity autocovariance = |autocorrelation of the PSF|^2, whose width is
    # the PSF's -6 dB width for a Gaussian pulse (axial) and 0.93 of it for the Hann aperture (lateral)
    assert axial * range_step == pytest.approx(np.median(r.response.axial_fwhm), rel=0.2)
    assert lateral * foot_step == pytest.approx(0.93 * np.median(r.response.lateral_fwhm[3:]), rel=0.2)


def test_speckle_grain_follows_the_drawn_aperture_and_bandwidth(speckle):
    world, base, power = speckle
    rows = slice(len(base.grid.ranges) // 4, len(base.grid.ranges) - 5)
    axial0, lateral0 = grain(power, rows)
    coarse = renderer(world, receive_f_number=3.0, fractional_bandwidth=0.35)
    axial1, lateral1 = grain(coarse.power(world.snapshot()), rows)
    # convert to metres with each grid's own sampling
    def metres(r, a, l):
        return a * (r.grid.ranges[1] - r.grid.ranges[0]), l * (r.grid.feet[1] - r.grid.feet[0])
    (a0, l0), (a1, l1) = metres(base, axial0, lateral0), metres(coarse, axial1, lateral1)
    assert a1 / a0 == pytest.approx(0.65 / 0.35, rel=0.25)
    assert l1 / l0 == pytest.approx(2.0, rel=0.25)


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
