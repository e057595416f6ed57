"""Elevation from the tip's echo: the parabola fit, the drift rate, and the echo measured on frames the
simulator renders (the world's beam is what the fit must find, without being told it)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from needle.control.elevation import (DriftFix, EchoSample, ElevationConfig, drift_rate, fit_elevation,
                                      follow_curvature, prior_curvature)
from needle.perception.echo import tip_echo

CFG = ElevationConfig()
HALF_SLICE = 1.5e-3


def profile(rng, peak=200.0, curvature=80e6, floor=5.0, noise=3.0):
    """An echo that falls parabolically from its peak and sinks into the speckle's level."""
    return lambda p, y: max(peak - curvature * (p - y) ** 2, floor) + rng.normal(0.0, noise)


def samples(probe_ys, tip_y, echo, depths=None):
    depths = np.zeros(len(probe_ys)) if depths is None else depths
    return [EchoSample(k / 30.0, float(p), float(s), echo(p, tip_y(s) if callable(tip_y) else tip_y))
            for k, (p, s) in enumerate(zip(probe_ys, depths))]


@pytest.mark.parametrize("tip_y", [-0.6e-3, 0.0, 0.35e-3, 0.8e-3])
def test_a_small_dither_locates_the_tip_on_either_side(tip_y):
    rng = np.random.default_rng(1)
    dither = 0.1e-3 * np.sin(2 * np.pi * np.arange(30) / 30)
    fix = fit_elevation(samples(dither, tip_y, profile(rng)), prior_curvature(200.0, HALF_SLICE), 0.0, CFG)
    assert fix is not None
    assert abs(fix.y - tip_y) <= max(0.05e-3, 0.25 * abs(tip_y))
    assert abs(fix.y - tip_y) <= 3.0 * math.sqrt(fix.variance) + 0.02e-3


def test_a_sweep_across_the_tip_finds_the_vertex_and_the_curvature():
    rng = np.random.default_rng(2)
    sweep = np.linspace(-2e-3, 2e-3, 25)          # wider than the echo: the flanks sink into the speckle
    fix = fit_elevation(samples(sweep, 0.4e-3, profile(rng, curvature=60e6)), prior_curvature(150.0, HALF_SLICE),
                        0.0, CFG)
    assert fix is not None and abs(fix.y - 0.4e-3) < 0.05e-3
    assert fix.curvature == pytest.approx(60e6, rel=0.2)
    # a fit that spans the profile moves the prior towards what it found
    prior = prior_curvature(150.0, HALF_SLICE)
    assert abs(follow_curvature(prior, fix, CFG) - 60e6) < abs(prior - 60e6)


def test_no_fix_from_echoes_in_the_speckle_or_from_too_few():
    rng = np.random.default_rng(3)
    far = fit_elevation(samples(np.linspace(-0.2e-3, 0.2e-3, 30), 3e-3, profile(rng)),
                        prior_curvature(200.0, HALF_SLICE), 0.0, CFG)
    assert far is None
    few = fit_elevation(samples(np.linspace(-0.2e-3, 0.2e-3, 4), 0.0, profile(rng)),
                        prior_curvature(200.0, HALF_SLICE), 0.0, CFG)
    assert few is None


def test_drift_rate_from_fixes_and_its_use_in_one_fit():
    fixes = [DriftFix(s, 0.2e-3 + 0.12 * (s - 0.03), (0.05e-3) ** 2) for s in np.linspace(0.03, 0.036, 20)]
    assert drift_rate(fixes, CFG) == pytest.approx(0.12, rel=1e-6)
    assert drift_rate(fixes[:2], CFG) == 0.0                          # too few
    assert drift_rate([DriftFix(0.03, 0.0, 1e-8)] * 5, CFG) == 0.0    # no insertion spanned
    # a tip drifting 0.12 mm per mm during one window: with the rate the fix is the tip at the newest depth
    rng = np.random.default_rng(4)
    depths = np.linspace(0.030, 0.031, 30)
    dither = 0.1e-3 * np.sin(2 * np.pi * np.arange(30) / 30) + 0.12 * (depths - 0.030)
    window = samples(dither, lambda s: 0.3e-3 + 0.12 * (s - 0.030), profile(rng), depths)
    fix = fit_elevation(window, prior_curvature(200.0, HALF_SLICE), 0.12, CFG)
    assert fix is not None and abs(fix.y - (0.3e-3 + 0.12e-3)) < 0.05e-3


def test_the_newest_samples_travel_noise_widens_the_fix():
    """The fix is the tip's elevation at the newest sample's travel, so that travel's noise moves it
    whole: drift^2 times its variance adds to the fix's."""
    rng = np.random.default_rng(7)
    dither = 0.1e-3 * np.sin(2 * np.pi * np.arange(30) / 30)
    window = samples(dither, 0.2e-3, profile(rng))
    prior = prior_curvature(200.0, HALF_SLICE)
    exact = fit_elevation(window, prior, 0.5, CFG)
    noisy = window[:-1] + [EchoSample(window[-1].t, window[-1].probe_y, window[-1].travel, window[-1].echo,
                                      travel_variance=(0.2e-3) ** 2)]
    widened = fit_elevation(noisy, prior, 0.5, CFG)
    assert widened.y == exact.y
    assert widened.variance == pytest.approx(exact.variance + 0.25 * (0.2e-3) ** 2)


def test_echo_on_rendered_frames_locates_the_tip_in_elevation():
    """The simulator's images at probe elevations around the tip: the echo measured around the tip's
    pixel, fitted, gives the tip's elevation (the fit knows nothing of the beam)."""
    from needle.drivers.sim.media import preset
    from needle.drivers.sim.render import Renderer
    from needle.drivers.sim.world import World, WorldConfig

    world = World(WorldConfig(medium="tissue", case="in_plane_moving", curvature=0.8, bevel_roll_deg=20.0), seed=5)
    renderer = Renderer(world.geometry, preset("tissue"), seed=5)
    tip = world.needle_tip()
    world.axes["probe_x"].reset(float(tip[0]))
    rng = np.random.default_rng(5)
    sweep = tip[1] + 0.5e-3 + np.linspace(-1.8e-3, 1.8e-3, 19)    # the plane passes over the tip, 0.5 mm off centre
    window = []
    for k, y in enumerate(sweep):
        world.axes["probe_y"].reset(float(y))
        world.step(1.0 / 30.0)
        frame = renderer.frame(world.snapshot(), index=k)
        u, v = world.ground_truth().tip_px
        echo = tip_echo(frame.image, u + rng.normal(0.0, 1.5), v + rng.normal(0.0, 1.5))  # the tracker's error
        window.append(EchoSample(frame.t_acquired, float(y), world.encoder_depth, echo))
    peak = max(s.echo for s in window)
    fix = fit_elevation(window, prior_curvature(peak, HALF_SLICE), 0.0, CFG)
    assert fix is not None
    assert abs(fix.y - float(world.needle_tip()[1])) < 0.1e-3


def test_echo_measurement_edges():
    image = np.full((40, 40), 50, np.uint8)
    image[18:22, 18:22] = 200
    assert tip_echo(image, 20.0, 20.0) == pytest.approx(150.0)
    assert math.isnan(tip_echo(image, math.nan, 20.0))
    assert math.isnan(tip_echo(image, -30.0, 20.0))     # nothing of the window inside the image


def test_an_echo_level_drifting_in_time_is_not_read_as_an_elevation_offset():
    """The echo's level falls 10 grey levels per second (the tip going deeper) while the probe dithers
    over one period: fitted as a slope it would put the tip ~0.2 mm off; the level term absorbs it."""
    rng = np.random.default_rng(6)
    times = np.arange(31) / 30.0
    dither = 0.1e-3 * np.sin(2 * np.pi * times)
    window = [EchoSample(t, float(p), 0.0, 200.0 - 10.0 * t - 80e6 * (p - 0.05e-3) ** 2 + rng.normal(0.0, 1.5))
              for t, p in zip(times, dither)]
    fix = fit_elevation(window, 80e6, 0.0, CFG)
    assert fix is not None and abs(fix.y - 0.05e-3) < 0.03e-3
