"""Estimator acceptance: consistent uncertainty, gating, latency compensation, loss handling."""
from __future__ import annotations

import numpy as np
import pytest

from needle.events import Event
from needle.geometry import ImageGeometry, box_around
from needle.types import TipObservation, TrackingStatus

from needle.control.config import ControlConfig
from needle.control.estimator import Outcome, TipEstimator
from needle.drivers.sim.simulated_tracker import SimulatedTracker, SimulatedTrackerConfig

DT = 0.004
FRAME_EVERY = 8  # 32 ms frames


def simulate(Plant, seconds=2.0, seed=0, tracker=SimulatedTrackerConfig(), speed=0.004, follow_probe=True,
             invisible=None, hook=None, config=None, elevation_bias=0.0, stop_at=None):
    """Insert at `speed` (until `stop_at`, s, then hold), image every frame, deliver observations at
    their arrival time. Returns (estimator, records) with one record (t, truth, estimate) per frame."""
    config = config or ControlConfig()
    plant = Plant(config)
    events: list[Event] = []
    est = TipEstimator(config, on_event=events.append)
    sim = SimulatedTracker(tracker, plant.imaging, seed=seed)
    in_flight: list[TipObservation] = []
    records = []
    for k in range(int(seconds / DT)):
        t = plant.t
        if stop_at is None or t < stop_at:
            plant.axes["needle"].command(speed * t, speed)
        else:
            plant.axes["needle"].command(speed * stop_at, 0.0)
        if follow_probe:
            tip = plant.true_tip()
            plant.axes["probe_x"].command(tip[0])
            plant.axes["probe_y"].command(tip[1] + elevation_bias)
        plant.step(DT)
        for sample in plant.encoder_samples():
            est.add_encoder(sample)
        if k % FRAME_EVERY == 0:
            out = sim.observe(plant.t, plant.true_tip(), plant.probe_pose(), index=k)
            obs = out.observation
            if invisible is not None and invisible[0] <= plant.t < invisible[1]:
                obs = TipObservation(obs.t_acquired, obs.box, 0.02, obs.latency, obs.frame_index)
            if hook is not None:
                obs = hook(plant, obs)
            if obs is not None:
                in_flight.append(obs)
        for obs in [o for o in in_flight if o.t_arrival <= plant.t + 1e-12]:
            in_flight.remove(obs)
            est.add_observation(obs, now=plant.t)
        if k % FRAME_EVERY == 0:
            records.append((plant.t, plant.true_tip(), est.estimate(plant.t), plant.offset()))
    return est, records, events


def normalised_errors(records, skip=5):
    return np.array([np.abs(e.tip_position - truth) / np.maximum(e.sigma, 1e-12)
                     for _, truth, e, _ in records[skip:]])


def test_error_stays_within_reported_three_sigma(plant_cls):
    tracker = SimulatedTrackerConfig(pixel_sigma=2.0, latency=0.03, latency_jitter=0.02, dropout_probability=0.1)
    _, records, _ = simulate(plant_cls, seconds=3.0, seed=1, tracker=tracker)
    z = normalised_errors(records)
    assert z.max() < 3.0, f"largest normalised error {z.max():.2f} sigma"
    # and the band is informative, not just wide: sub-millimetre in the imaging plane
    last = records[-1][2]
    assert last.sigma[0] < 1e-3 and last.sigma[2] < 1e-3
    assert last.status is TrackingStatus.TRACKING


def test_elevation_is_known_only_to_within_the_slice(plant_cls):
    # the probe images the tip 0.8 mm off its centre plane: still inside the 2 mm slice, so the
    # tracker sees it, but no image can tell. The elevation band must cover that.
    _, records, _ = simulate(plant_cls, seconds=2.0, seed=8, elevation_bias=0.8e-3)
    z = normalised_errors(records)
    assert z[:, 1].max() < 3.0
    assert abs(records[-1][2].tip_position[1] - records[-1][1][1]) > 0.5e-3  # the offset is really unseen


def test_learns_the_kinematic_offset(plant_cls):
    _, records, _ = simulate(plant_cls, seconds=3.0, seed=2)
    _, _, estimate, true_offset = records[-1]
    # bending is visible in the image plane (x, z); the error is a fraction of the true offset
    err = np.abs(estimate.kinematic_offset - true_offset)
    assert err[0] < 3 * estimate.sigma[0] + 1e-4 and err[2] < 3 * estimate.sigma[2] + 1e-4
    assert np.linalg.norm(true_offset[[0, 2]]) > 1e-3  # the test would fail with a zero-offset estimator


def test_outlier_is_gated_and_changes_nothing(plant_cls):
    est, records, _ = simulate(plant_cls, seconds=1.5, seed=3)
    t, truth, before, _ = records[-1]
    pose_px = est.imaging.world_to_pixel(truth, est.imaging.probe_pose(
        *(est.encoders.at(a, t)[0] for a in ("probe_x", "probe_y", "probe_z"))))
    outlier = TipObservation(t, box_around(pose_px[0] + 40.0, pose_px[1] - 30.0, 24, 24), 0.95)
    result = est.add_observation(outlier, now=t)
    assert result.outcome in (Outcome.GATED, Outcome.IMPLAUSIBLE)   # rejected before any update
    assert result.outcome is Outcome.IMPLAUSIBLE or result.mahalanobis2 > est.gate
    after = est.estimate(t)
    np.testing.assert_array_equal(after.tip_position, before.tip_position)
    np.testing.assert_array_equal(after.covariance, before.covariance)


def test_late_observation_equals_on_time(plant_cls):
    tracker = SimulatedTrackerConfig(latency=0.02)
    late_index = 8 * 20

    def delay(plant, obs):
        if obs.frame_index == late_index:  # arrives three frames late, after newer ones
            return TipObservation(obs.t_acquired, obs.box, obs.confidence, 0.12, obs.frame_index)
        return obs

    est_on, rec_on, _ = simulate(plant_cls, seconds=1.2, seed=4, tracker=tracker)
    est_late, rec_late, _ = simulate(plant_cls, seconds=1.2, seed=4, tracker=tracker, hook=delay)
    t = rec_on[-1][0]
    a, b = est_on.estimate(t), est_late.estimate(t)
    np.testing.assert_allclose(b.tip_position, a.tip_position, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=0, atol=1e-15)
    # the estimates really differ while the observation is in flight (the test can fail)
    differs = [not np.allclose(x[2].tip_position, y[2].tip_position, atol=1e-9) for x, y in zip(rec_on, rec_late)]
    assert any(differs)


def test_too_old_observation_is_dropped_with_an_event(plant_cls):
    est, records, events = simulate(plant_cls, seconds=0.5, seed=5)
    t = records[-1][0]
    old = TipObservation(t - 1.0, (400.0, 100.0, 24.0, 24.0), 0.9)
    before = est.estimate(t)
    assert est.add_observation(old, now=t).outcome is Outcome.STALE
    assert events[-1].code == "OBSERVATION_STALE"
    np.testing.assert_array_equal(est.estimate(t).tip_position, before.tip_position)


def test_invisible_tip_follows_the_stage_with_the_learned_offset(plant_cls):
    est, records, _ = simulate(plant_cls, seconds=3.0, seed=6, invisible=(2.0, 3.0))
    visible = [r for r in records if r[0] < 2.0][-1]
    hidden = [r for r in records if r[0] >= 2.0]
    last = hidden[-1][2]
    assert last.status is TrackingStatus.LOST
    # the tip kept moving with the stage (about 4 mm in a second), and the estimate followed it
    assert np.linalg.norm(hidden[-1][1] - visible[1]) > 3e-3
    z = normalised_errors(hidden, skip=0)
    assert z.max() < 3.0
    np.testing.assert_allclose(last.kinematic_offset[[0, 2]], visible[2].kinematic_offset[[0, 2]], atol=5e-4)
    # the image cannot say where the tip went out of plane: elevation uncertainty widens
    assert last.sigma[1] >= est.imaging.slice_thickness * 0.99


def test_consecutive_rejections_declare_lost_then_reacquire(plant_cls):
    cfg = ControlConfig()
    n = cfg.estimator.lost_after_rejections
    geometry = ImageGeometry()

    def wrong_offset(plant, obs):
        # from 1 s on the needle has bent 3 mm more than it did: every observation jumps (by more
        # than the chi-square gate allows, by less than the kinematic region does)
        if plant.t >= 1.0:
            x, y, w, h = obs.box
            return TipObservation(obs.t_acquired, (x + 3e-3 / geometry.spacing_x, y, w, h),
                                  obs.confidence, obs.latency, obs.frame_index)
        return obs

    est, records, events = simulate(plant_cls, seconds=2.0, seed=7, hook=wrong_offset)
    gated = [e for e in events if e.code in ("OBSERVATION_GATED", "OBSERVATION_IMPLAUSIBLE")]
    assert len(gated) >= n
    # after being lost the estimator widened its prior and locked onto the new offset
    last = records[-1]
    assert last[2].status is TrackingStatus.TRACKING
    shifted_truth = last[1] + np.array([3e-3, 0, 0])
    assert abs(last[2].tip_position[0] - shifted_truth[0]) < 1e-3


def test_no_estimate_before_encoders():
    from needle.errors import DataError
    est = TipEstimator(ControlConfig())
    with pytest.raises(DataError, match="encoder"):
        est.estimate(0.0)


def test_a_needle_that_stops_with_the_tip_out_of_sight_moves_the_estimate_on_by_the_lag_it_gives_back(plant_cls):
    """The tip follows the stage through a first-order compression lag (tau 0.4 s, 0.8 mm at 2 mm/s).
    The needle stops as the tip goes out of sight; over the next 2 s the tissue gives the lag back and
    the tip moves on 0.8 mm. The estimate, with the calibrated lag in its encoder model, moves with it."""
    tau, speed = 0.4, 0.002

    class LaggingPlant(plant_cls):
        bending, entry_error, elevation_drift, axial_lag = 0.0, (0.0, 0.0, 0.0), 0.0, 0.0
        lag = 0.0

        def step(self, dt):
            super().step(dt)
            decay = np.exp(-dt / tau)
            self.lag = self.lag * decay + tau * self.axes["needle"].velocity * (1.0 - decay)

        def offset(self):
            return super().offset() - self.lag * self.needle.direction

    config = ControlConfig.model_validate({"needle": {"axial_lag_time": tau}})
    est, records, _ = simulate(LaggingPlant, seconds=4.0, seed=2, speed=speed, config=config,
                               invisible=(2.0, 4.0), stop_at=2.0)
    before = [r for r in records if 1.0 < r[0] < 2.0]
    t_end, truth_end, estimate_end, _ = records[-1]
    truth_stop = [r for r in records if r[0] < 2.0][-1][1]
    assert np.linalg.norm(truth_end - truth_stop) > 0.6e-3          # the tip moved on after the stop
    along = est.needle.direction
    assert max(abs(float((e.tip_position - truth) @ along)) for _, truth, e, _ in before) < 0.3e-3
    assert abs(float((estimate_end.tip_position - truth_end) @ along)) < 0.2e-3
