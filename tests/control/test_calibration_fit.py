"""The needle calibration fitted from a calibration insertion: the in-plane heading and intercept of
the insertion axis and the lag time come from the tracked tip against the encoder depth; the
elevation component the image cannot see stays the registration's."""
import math

import numpy as np
import pytest

from needle.control.calibration import (CalibrationInsertion, Registration, fit_insertion, from_registration,
                                        lag_filtered)


def _insertion(direction, entry, tau, noise=0.0, seed=0, stroke=3e-3, speed=2e-3, dwell=2.0, s0=0.02):
    """Encoder depth at 270 Hz, the tip a first-order lag of it, observed at 30 frames/s with noise."""
    dt = 1.0 / 270.0
    t = np.arange(0.0, 0.3 + stroke / speed + dwell, dt)
    depth = s0 + np.clip((t - 0.3) * speed, 0.0, stroke)
    cut = lag_filtered(t, depth, tau)
    frames = t[::9]
    tip = np.asarray(entry) + np.outer(np.interp(frames, t, cut), direction)
    tip += np.random.default_rng(seed).normal(scale=noise, size=tip.shape)
    return CalibrationInsertion.from_lists(t, depth, frames, tip)


def _tilted(direction, degrees, axis):
    a = math.radians(degrees)
    d = math.cos(a) * np.asarray(direction) + math.sin(a) * np.asarray(axis)
    return d / np.linalg.norm(d)


def test_fit_recovers_the_in_plane_heading_the_intercept_and_the_lag():
    true_d = np.array([math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    true_e = np.array([-0.06, 0.0, 0.03])
    record = _insertion(true_d, true_e, tau=0.4, noise=2e-5)
    # the registration is 2 deg off within the plane and 1 mm off in the entry
    reg = Registration(tuple(true_e + [1e-3, 0.0, 0.0]), tuple(_tilted(true_d, 2.0, [-0.5, 0.0, 0.866])))
    fitted = fit_insertion(record, reg, lag_prior=0.1)
    angle = math.degrees(math.acos(np.clip(np.dot(fitted.direction, true_d), -1, 1)))
    assert fitted.method == "insertion" and fitted.samples == len(record.tip_t)
    assert angle < 0.4                                   # from 2 deg
    assert fitted.lag_time == pytest.approx(0.4, abs=0.05)
    # the predicted tip at the calibration depth is where the tip is
    s = 0.02
    assert np.linalg.norm(np.asarray(fitted.entry_point) + s * np.asarray(fitted.direction) - (true_e + s * true_d)) < 1e-4


def test_elevation_component_is_the_registrations():
    true_d = np.array([math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    reg_d = _tilted(true_d, 1.5, [0.0, 1.0, 0.0])        # 1.5 deg out of the plane: the image cannot see it
    record = _insertion(true_d, [-0.06, 0.0, 0.03], tau=0.3)
    fitted = fit_insertion(record, Registration((-0.06, 0.0005, 0.03), tuple(reg_d)), lag_prior=0.0)
    assert fitted.direction[1] == pytest.approx(reg_d[1], abs=1e-9)
    assert fitted.entry_point[1] == pytest.approx(0.0005)
    assert np.linalg.norm(fitted.direction) == pytest.approx(1.0)


def test_too_few_tracked_frames_leave_the_registration_and_say_so():
    true_d = np.array([1.0, 0.0, 0.0])
    record = _insertion(true_d, [0.0, 0.0, 0.03], tau=0.4)
    few = CalibrationInsertion(record.encoder_t, record.encoder_depth, record.tip_t[:5], record.tip_world[:5])
    reg = Registration((0.0, 0.0, 0.03), (0.999, 0.0, 0.0447))
    fitted = fit_insertion(few, reg, lag_prior=0.25)
    assert fitted.method == "registration" and fitted.lag_time == 0.25
    assert "5 tracked frames" in fitted.notes[0]
    assert fitted.direction == from_registration(reg, 0.25).direction


def _stick_slip(record, direction, entry, slip, noise=0.0, seed=0):
    """The record's tip held by friction until the tissue gives, then jumping `slip` at once to the
    lagged path."""
    cut = (record.tip_world - entry) @ direction
    stepped, stuck = [], cut[0]
    for value in cut:
        stuck = value if value - stuck >= slip else stuck
        stepped.append(stuck)
    tip = np.asarray(entry) + np.outer(stepped, direction)
    tip += np.random.default_rng(seed).normal(scale=noise, size=tip.shape)
    return CalibrationInsertion(record.encoder_t, record.encoder_depth, record.tip_t, tip)


def test_stick_slip_steps_leave_the_lag_unidentified_but_keep_the_heading():
    true_d = np.array([math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    entry = np.array([-0.06, 0.0, 0.03])
    record = _insertion(true_d, entry, tau=0.4, stroke=5e-3, dwell=1.0)
    steps = _stick_slip(record, true_d, entry, 2e-3)
    fitted = fit_insertion(steps, Registration(tuple(entry), tuple(_tilted(true_d, 1.0, [-0.5, 0.0, 0.866]))),
                           lag_prior=0.3)
    assert fitted.method == "insertion" and fitted.lag_time == 0.3
    assert "no first-order lag" in fitted.notes[0]
    assert math.degrees(math.acos(np.clip(np.dot(fitted.direction, true_d), -1, 1))) < 1.0


@pytest.mark.parametrize("slip", [1.0e-3, 1.5e-3, 2.0e-3])
def test_the_stick_slip_deficit_is_measured_from_the_sawtooth(slip):
    true_d = np.array([math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    entry = np.array([-0.06, 0.0, 0.03])
    record = _insertion(true_d, entry, tau=0.4, stroke=5e-3, dwell=2.0)
    steps = _stick_slip(record, true_d, entry, slip, noise=5e-5, seed=2)
    fitted = fit_insertion(steps, Registration(tuple(entry), tuple(true_d)), lag_prior=0.3)
    assert fitted.stick_slip == pytest.approx(slip, rel=0.25)
    assert fitted.as_dict()["stick_slip_mm"] == pytest.approx(1e3 * fitted.stick_slip)


def test_a_smooth_insertion_measures_no_stick_slip_beyond_the_trackers_scatter():
    true_d = np.array([math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    record = _insertion(true_d, [-0.06, 0.0, 0.03], tau=0.4, noise=1e-4, stroke=5e-3)
    fitted = fit_insertion(record, Registration((-0.06, 0.0, 0.03), tuple(true_d)), lag_prior=0.3)
    assert fitted.method == "insertion"
    assert fitted.stick_slip < 1e-4          # 0.1 mm of tracker scatter is not read as a slip
    assert from_registration(Registration((-0.06, 0.0, 0.03), tuple(true_d)), 0.3).stick_slip is None


def test_points_that_are_not_the_tip_are_not_believed():
    true_d = np.array([math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    record = _insertion(true_d, [-0.06, 0.0, 0.03], tau=0.4)
    # a tracker that wanders off while the needle moves and finds the resting tip again at the end
    wandering = record.tip_world.copy()
    moving = slice(0, len(wandering) // 2)
    wandering[moving] += np.random.default_rng(1).normal(scale=3e-3, size=wandering[moving].shape)
    reg = Registration((-0.06, 0.0, 0.03), tuple(true_d))
    fitted = fit_insertion(CalibrationInsertion(record.encoder_t, record.encoder_depth, record.tip_t, wandering), reg,
                           lag_prior=0.3)
    # refused: by the line's residual or, once the trimming dropped the wild points, by its heading
    assert fitted.method == "registration" and fitted.lag_time == 0.3 and fitted.direction == pytest.approx(true_d)
    assert "registration and the lag prior are used" in fitted.notes[0]


def test_no_stick_slip_is_read_where_the_image_cannot_see_the_motion_along_the_axis():
    """A needle across the imaging plane (out-of-plane insertion): its in-plane motion is a small part of
    its travel, so an along-axis residual would be the tracker's scatter magnified, not a slip."""
    across = np.array([0.2, 0.97, 0.1]) / np.linalg.norm([0.2, 0.97, 0.1])
    entry = np.array([-0.01, -0.03, 0.02])
    record = _insertion(across, entry, tau=0.4, noise=5e-5, stroke=5e-3)
    fitted = fit_insertion(record, Registration(tuple(entry), tuple(across)), lag_prior=0.3)
    assert fitted.method == "insertion" and fitted.stick_slip is None
