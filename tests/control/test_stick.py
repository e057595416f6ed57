"""The stick-slip deficit smoother (control/stick.py) over one echo window: it finds the sticks and
slips a precise box shows, leaves the lag model's travel for a noisy one, and lets a withdrawn
needle take the tip back."""
from __future__ import annotations

import numpy as np

from needle.control.stick import deficit_posterior

FRAME = 1.0 / 30.0
ALLOWANCE = 0.5e-3


def _stick_slip(seconds=1.0, speed=1e-3, seed=0):
    """A tip friction holds until the deficit reaches a threshold drawn up to the allowance."""
    rng = np.random.default_rng(seed)
    n = int(seconds / FRAME)
    kinematic = 0.03 + speed * FRAME * np.arange(n)
    deficit = np.zeros(n)
    threshold = rng.uniform(0.3, 1.0) * ALLOWANCE
    held = kinematic[0] - rng.uniform(0.0, threshold)
    for i, k in enumerate(kinematic):
        if k - held >= threshold:
            held, threshold = k, rng.uniform(0.3, 1.0) * ALLOWANCE
        deficit[i] = k - held
    return kinematic, deficit


def _relative_error(estimate, truth):
    """What an echo fit uses: each sample's deficit against the newest one's."""
    return (estimate - estimate[-1]) - (truth - truth[-1])


def test_a_precise_box_shows_the_sticks_and_slips():
    """0.05 mm of box noise along the axis against slips of 0.15-0.5 mm: the smoothed deficit is
    closer than the box itself, and much closer than the lag model's (no deficit at all)."""
    sigma = 0.05e-3
    errors, raw, encoder = [], [], []
    for seed in range(8):
        kinematic, deficit = _stick_slip(seed=seed)
        offset = 0.2e-3                                   # calibration and bending: constant over the window
        seen = kinematic - deficit + offset + np.random.default_rng(100 + seed).normal(0.0, sigma, len(deficit))
        mean, variance = deficit_posterior(kinematic, seen, sigma, ALLOWANCE)
        errors.append(_relative_error(mean, deficit))
        raw.append(_relative_error(kinematic - seen, deficit))
        encoder.append(_relative_error(np.zeros_like(deficit), deficit))
        assert np.all(variance >= 0.0)
    rms = lambda e: float(np.sqrt(np.mean(np.concatenate(e) ** 2)))
    assert rms(errors) < 0.6 * rms(raw)
    assert rms(errors) < 0.35 * rms(encoder)


def test_a_noisy_box_leaves_the_lag_models_travel():
    """1 mm of box noise along the axis (a noisy tracker on a needle crossing the plane): the deficit
    barely moves from sample to sample, so the travel follows the lag model's instead of the noise."""
    kinematic, deficit = _stick_slip(seed=3)
    seen = kinematic + np.random.default_rng(7).normal(0.0, 1e-3, len(kinematic))
    mean, _ = deficit_posterior(kinematic, seen, 1e-3, ALLOWANCE)
    assert np.ptp(mean) < 0.4 * ALLOWANCE
    assert np.std(np.diff(mean)) < 0.05 * np.std(np.diff(kinematic - seen))


def test_a_withdrawn_needle_takes_the_tip_back():
    """A tip held while the needle advances 0.3 mm, then pulled back with the withdrawing needle: the
    deficit the stick built goes with the withdrawal, and none is left once the needle is behind."""
    forward = 0.03 + 1e-3 * FRAME * np.arange(10)
    back = forward[-1] - 1e-3 * FRAME * np.arange(1, 16)
    kinematic = np.concatenate([forward, back])
    true_tip = np.minimum(kinematic, 0.03)
    seen = true_tip + np.random.default_rng(1).normal(0.0, 0.03e-3, len(kinematic))
    mean, _ = deficit_posterior(kinematic, seen, 0.03e-3, ALLOWANCE)
    truth = kinematic - true_tip
    # only the deficits' differences matter (control/elevation.py moves the samples to the newest):
    # the stick's 0.3 mm, and as much given back by the withdrawal
    assert abs((mean[9] - mean[0]) - (truth[9] - truth[0])) < 0.05e-3
    assert abs((mean[9] - mean[16]) - (truth[9] - truth[16])) < 0.05e-3
    assert mean[-1] < mean[16]


def test_no_allowance_no_deficit():
    kinematic = 0.03 + 1e-3 * FRAME * np.arange(10)
    mean, variance = deficit_posterior(kinematic, kinematic - 0.1e-3, 0.05e-3, 0.0)
    assert np.all(mean == 0.0) and np.all(variance == 0.0)
