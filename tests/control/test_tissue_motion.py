"""The estimator follows the tip through tissue motion the image shows: the coupling (how much of the
tissue displacement the embedded tip follows) is fitted from the observations, observations are judged
with the tissue at rest, and the estimate moves with the tissue."""
from __future__ import annotations

import numpy as np
import pytest

from needle.control.config import ControlConfig
from needle.control.estimator import Outcome, TipEstimator
from needle.drivers.sim.simulated_tracker import SimulatedTracker, SimulatedTrackerConfig
from needle.control.tissue_motion import TissueMotion

PERIOD, AMPLITUDE = 4.0, 2e-3


def breathing(t):
    return np.array([0.0, 0.0, AMPLITUDE * np.sin(2 * np.pi * t / PERIOD)])


def test_the_coupling_is_fitted_from_the_residuals_and_stays_at_its_prior_without_motion():
    rng = np.random.default_rng(0)
    for amplitude, expected in ((AMPLITUDE, 0.7), (0.0, TissueMotion().cfg.coupling_prior)):
        motion = TissueMotion()
        for k in range(240):                        # 8 s at 30 images/s
            t = k / 30.0
            d = breathing(t) * (amplitude / AMPLITUDE)
            motion.add(t, d)
            depth = 0.02 + 1e-3 * t
            offset = np.array([0.4e-3, 0.0, -0.3e-3]) + 0.05 * (depth - 0.02)   # calibration error, bending
            motion.add_residual(t, depth, offset + 0.7 * d + rng.normal(0, 0.1e-3, 3))
        assert motion.coupling == pytest.approx(expected, abs=0.05)


def test_displacement_is_interpolated_and_extrapolated_with_the_tissue_velocity():
    motion = TissueMotion()
    for k in range(30):
        motion.add(k / 30.0, np.array([0.0, 0.5, 1e-3 * k / 30.0]))     # 1 mm/s in depth
    assert motion.at(0.5)[2] == pytest.approx(0.5e-3, abs=1e-9)
    assert motion.at(0.5)[1] == 0.0                                      # elevation is not seen
    assert motion.velocity(29 / 30.0)[2] == pytest.approx(1e-3, rel=1e-6)
    assert motion.at(29 / 30.0 + 0.05)[2] == pytest.approx((29 / 30.0 + 0.05) * 1e-3, rel=1e-6)
    assert motion.at(10.0)[2] == pytest.approx((29 / 30.0 + motion.cfg.extrapolation) * 1e-3, rel=1e-6)


def _insert_through_breathing(plant_cls, told: bool, seconds: float = 16.0, coupling: float = 0.7):
    """Insert at 1 mm/s while the tissue moves 2 mm in depth (4 s period) and carries the tip by
    `coupling` of it; the probe follows the true tip; the estimator is `told` the displacement (as
    the tracked target gives it) or not. Returns (rejected observations, estimate errors while tracking)."""
    config = ControlConfig()
    plant = plant_cls(config, bending=0.0, entry_error=(0.5e-3, 0.0, -0.3e-3), elevation_drift=0.0, axial_lag=0.0)
    est = TipEstimator(config)
    tracker = SimulatedTracker(SimulatedTrackerConfig(latency=0.0), plant.imaging, seed=1)
    speed, dt = 1e-3, 0.004
    plant.axes["needle"].reset(0.02)
    rejected, errors = 0, []
    for k in range(int(seconds / dt)):
        t = plant.t
        plant.axes["needle"].command(0.02 + speed * t, speed)
        tip = plant.true_tip() + coupling * breathing(t)
        plant.axes["probe_x"].command(float(tip[0]))
        plant.axes["probe_y"].command(float(tip[1]))
        plant.step(dt)
        for sample in plant.encoder_samples():
            est.add_encoder(sample)
        if k % 8 == 0:
            t = plant.t
            tip = plant.true_tip() + coupling * breathing(t)
            if told:
                est.add_tissue_motion(t, breathing(t))
            obs = tracker.observe(t, tip, plant.probe_pose(), index=k).observation
            result = est.add_observation(obs, now=t)
            rejected += result.outcome in (Outcome.GATED, Outcome.IMPLAUSIBLE)
            estimate = est.estimate(t)
            if t > 4.0:
                errors.append(np.linalg.norm(estimate.tip_position - tip))
    return rejected, np.array(errors), est


def test_told_the_tissue_motion_the_estimator_keeps_the_tip_and_follows_it(plant_cls):
    blind_rejected, blind_errors, _ = _insert_through_breathing(plant_cls, told=False)
    rejected, errors, est = _insert_through_breathing(plant_cls, told=True)
    assert est.tissue.coupling == pytest.approx(0.7, abs=0.1)
    assert rejected <= 2 < blind_rejected
    assert np.sqrt(np.mean(errors ** 2)) < 0.2e-3 < np.sqrt(np.mean(blind_errors ** 2))
