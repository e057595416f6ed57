"""Where the tip heads (control/heading.py): fitted from the tracked tip against the needle's depth,
the calibrated axis wherever a fit would not stand, and the distance to go measured along it."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from needle.control.heading import HeadingConfig, HeadingFit
from needle.control.kinematics import NeedleModel

AXIS = np.array([np.cos(np.radians(30)), 0.0, np.sin(np.radians(30))])
NORMAL = np.array([-np.sin(np.radians(30)), 0.0, np.cos(np.radians(30))])


def _angle(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def _arc(k, s):
    """A needle bending at curvature k: tip and tangent at arc length s from the entry."""
    tip = AXIS * np.sin(k * s) / k + NORMAL * (1 - np.cos(k * s)) / k
    return tip, AXIS * np.cos(k * s) + NORMAL * np.sin(k * s)


def test_a_straight_needle_heads_along_its_axis_through_the_tracker_noise():
    rng = np.random.default_rng(0)
    fit = HeadingFit()
    for s in np.arange(0.02, 0.04, 1e-4):
        fit.add(s, 0.01 + s * AXIS + rng.normal(0.0, 0.15e-3, 3))
    assert _angle(fit.heading(AXIS), AXIS) < 1.0


def test_a_bending_needle_heads_along_its_path_not_its_axis():
    k, fit = 3.0, HeadingFit()
    for s in np.arange(0.02, 0.05, 1e-4):
        fit.add(s, _arc(k, s)[0])
    _, tangent = _arc(k, 0.05)
    assert _angle(AXIS, tangent) > 8.0                     # 3 /m over 50 mm
    # the chord of the last 8 mm: the tangent 4 mm back, within 0.7 deg
    assert _angle(fit.heading(AXIS), tangent) < 0.8


def test_the_elevation_slope_is_the_axis_and_drift_not_the_fitted_elevation():
    # out of plane the tip's elevation comes from the echo fit and where the probe was: a slope in it
    # that the needle does not have must not turn the heading; the measured drift does
    axis = np.array([np.cos(np.radians(45)), np.sin(np.radians(45)), 0.0]) * np.cos(np.radians(20)) \
        + np.array([0.0, 0.0, np.sin(np.radians(20))])
    fit = HeadingFit()
    for s in np.arange(0.02, 0.03, 1e-4):
        fit.add(s, s * axis + np.array([0.0, 0.3 * (s - 0.02), 0.0]))   # an elevation lagging the tip
    assert _angle(fit.heading(axis), axis) < 0.1
    drift = 0.05
    drifting = axis + np.array([0.0, drift, 0.0])
    assert _angle(fit.heading(axis, drift), drifting) < 0.1


def test_no_fit_stands_on_too_little_travel_or_a_tip_that_does_not_move_with_the_needle():
    short = HeadingFit()
    for s in np.arange(0.02, 0.023, 1e-4):
        short.add(s, s * (AXIS + 0.2 * NORMAL))
    assert np.array_equal(short.heading(AXIS), AXIS)        # 3 mm < min_travel
    stuck = HeadingFit()
    for s in np.arange(0.02, 0.03, 1e-4):
        stuck.add(s, 0.02 * AXIS + 0.3 * (s - 0.02) * NORMAL)   # a false lock drifting a little
    assert np.array_equal(stuck.heading(AXIS), AXIS)
    turned = HeadingFit()
    for s in np.arange(0.02, 0.03, 1e-4):
        turned.add(s, s * NORMAL)                          # 90 deg from the axis: not this needle
    assert np.array_equal(turned.heading(AXIS), AXIS)
    off = HeadingFit(HeadingConfig(travel=0.0))
    for s in np.arange(0.02, 0.03, 1e-4):
        off.add(s, s * (AXIS + 0.1 * NORMAL))
    assert np.array_equal(off.heading(AXIS), AXIS)


def test_a_withdrawal_forgets_what_was_seen_deeper():
    fit = HeadingFit()
    for s in np.arange(0.02, 0.03, 1e-4):
        fit.add(s, s * (AXIS + 0.2 * NORMAL))
    for s in np.arange(0.03, 0.018, -1e-4):
        fit.add(s, s * AXIS)
    for s in np.arange(0.018, 0.024, 1e-4):
        fit.add(s, s * AXIS)
    assert _angle(fit.heading(AXIS), AXIS) < 0.1


def test_the_distance_to_go_is_measured_along_the_heading():
    needle = NeedleModel(np.zeros(3), AXIS)
    tip, heading = _arc(3.0, 0.05)
    target = 0.05 * AXIS                                   # on the axis: 3.7 mm beside the bent path
    along_axis = needle.along_path_distance(tip, target)
    along_heading = needle.along_path_distance(tip, target, heading)
    assert along_heading == np.float64(heading @ (target - tip))
    assert along_axis - along_heading > 0.4e-3             # the axis would drive the tip past its closest approach
    assert needle.lateral_miss(tip, target, heading) < needle.lateral_miss(tip, target) + 1e-9


def _simulate():
    spec = importlib.util.spec_from_file_location("estimator_tests", Path(__file__).with_name("test_control_estimator.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.simulate


def test_the_estimator_reports_where_a_bending_tip_heads(plant_cls):
    est, records, _ = _simulate()(plant_cls, seconds=5.0, seed=2, speed=0.003)
    _, _, final, _ = records[-1]
    plant = plant_cls(est.config)
    s = 0.015                                               # the depth after 5 s at 3 mm/s
    tangent = plant.needle.direction + 2 * plant.bending * s * plant.normal + np.array([0.0, plant.elevation_drift, 0.0])
    axis = plant.needle.direction
    assert final.heading is not None
    assert _angle(final.heading, tangent) < 0.5 * _angle(axis, tangent)
