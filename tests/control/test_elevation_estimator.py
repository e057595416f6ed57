"""The estimator locates the tip in elevation from its echo while the probe follows the estimate
with a small dither, follows an out-of-plane drift, and the supervisor leads the probe by the drift
and starts a search on the side it points to."""
from __future__ import annotations

import numpy as np

from needle.types import AXES, StateEstimate, TipObservation, TrackingStatus

from needle.control.config import ControlConfig
from needle.control.elevation import ElevationConfig, dither
from needle.control.estimator import TipEstimator
from needle.drivers.sim.simulated_tracker import SimulatedTracker, SimulatedTrackerConfig
from needle.control.supervisor import Mode, StageState, Supervisor

DT = 0.004
FRAME_EVERY = 8
ECHO = SimulatedTrackerConfig(echo_peak=200.0)


def follow_estimate(Plant, seconds, tracker, speed=0.002, entry_error=(0.0, 0.0, 0.0), elevation_drift=0.0,
                    config=None):
    """Insert at `speed`; the probe follows the *estimate* (lateral, and elevation plus the dither),
    as the MPC would. Per frame: (t, true tip, estimate, probe elevation)."""
    config = config or ControlConfig()
    plant = Plant(config, bending=0.0, entry_error=entry_error, elevation_drift=elevation_drift, axial_lag=0.0)
    est = TipEstimator(config)
    sim = SimulatedTracker(tracker, plant.imaging, seed=0)
    elevation = ElevationConfig()
    in_flight: list[TipObservation] = []
    records = []
    estimate = None
    start = plant.needle.kinematic_tip(0.02)          # the probe starts over the calibrated tip
    for axis, value in (("needle", 0.02), ("probe_x", start[0]), ("probe_y", start[1])):
        plant.axes[axis].reset(float(value))
    for k in range(int(seconds / DT)):
        t = plant.t
        plant.axes["needle"].command(0.02 + speed * t, speed)
        if estimate is not None:
            plant.axes["probe_x"].command(float(estimate.tip_position[0]))
            plant.axes["probe_y"].command(float(estimate.tip_position[1] + dither(t, elevation)))
        plant.step(DT)
        for sample in plant.encoder_samples():
            est.add_encoder(sample)
        if k % FRAME_EVERY == 0:
            in_flight.append(sim.observe(plant.t, plant.true_tip(), plant.probe_pose(), index=k).observation)
        for obs in [o for o in in_flight if o.t_arrival <= plant.t + 1e-12]:
            in_flight.remove(obs)
            est.add_observation(obs, now=plant.t)
        if k % FRAME_EVERY == 0 and k > 0:
            estimate = est.estimate(plant.t)
            records.append((plant.t, plant.true_tip(), estimate, plant.axes["probe_y"].position))
    return records


def elevation_errors(records, after):
    return np.array([abs(e.tip_position[1] - truth[1]) for t, truth, e, _ in records if t >= after])


def test_echo_finds_a_tip_that_starts_off_the_plane(plant_cls):
    """The tip is 0.7 mm out of the plane the calibration predicts: without echoes the estimate stays
    pinned to the probe's plane (and the probe to it), with them both move onto the tip."""
    records = follow_estimate(plant_cls, 3.0, ECHO, entry_error=(0.0, 0.7e-3, 0.0))
    assert elevation_errors(records, after=2.0).max() < 0.1e-3
    blind = follow_estimate(plant_cls, 3.0, SimulatedTrackerConfig(), entry_error=(0.0, 0.7e-3, 0.0))
    assert elevation_errors(blind, after=2.0).min() > 0.4e-3


def test_follows_an_out_of_plane_drift_and_estimates_its_rate(plant_cls):
    """0.1 mm out of plane per mm of insertion, 8 mm inserted: the tip never leaves the slice."""
    in_plane_at_start = (0.0, -0.1 * 0.02, 0.0)     # the plant's drift counts from s = 0
    records = follow_estimate(plant_cls, 4.0, ECHO, entry_error=in_plane_at_start, elevation_drift=0.1)
    half_slice = ControlConfig().probe.slice_thickness / 2.0
    off_plane = np.array([abs(truth[1] - probe_y) for _, truth, _, probe_y in records])
    assert off_plane.max() < 0.5 * half_slice
    assert elevation_errors(records, after=2.0).max() < 0.15e-3
    assert abs(records[-1][2].elevation_drift - 0.1) < 0.03
    blind = follow_estimate(plant_cls, 4.0, SimulatedTrackerConfig(), entry_error=in_plane_at_start,
                            elevation_drift=0.1)
    # without echoes the probe stays where the tip was: it falls behind by nearly all of the drift
    assert max(abs(truth[1] - probe_y) for _, truth, _, probe_y in blind) > 0.7e-3


def _crossing_config():
    import math
    base = ControlConfig()
    direction = (0.0, math.cos(math.radians(30)), math.sin(math.radians(30)))     # 60 deg out of the plane
    return base.model_copy(update={"needle": base.needle.model_copy(update={"direction": direction})})


def test_a_tip_that_sticks_while_a_crossing_needle_advances_keeps_its_elevation(plant_cls):
    """A needle crossing the plane whose tip the tissue holds until the needle is 0.8 mm ahead, then
    lets go: the tip moves in elevation in steps of 0.7 mm. The echo's samples are moved to the
    newest one by the tip's own travel, the lag model's less the deficit the boxes show over the
    window (control/stick.py), so the elevation fix stays on the held tip instead of running ahead
    of it with the needle (p90 0.76 mm with the encoder's travel, 0.41 mm with each box's offset
    shrunk towards it, 0.24 mm smoothed)."""

    class StickingPlant(plant_cls):
        def offset(self):
            return super().offset() - (self.axes["needle"].position % 0.8e-3) * self.needle.direction

    precise = SimulatedTrackerConfig(echo_peak=200.0, pixel_sigma=0.3)   # about the shipped tracker's scatter
    records = follow_estimate(StickingPlant, 4.0, precise, speed=0.001, config=_crossing_config())
    assert np.percentile(elevation_errors(records, after=2.0), 90) < 0.35e-3


def test_a_tip_that_cuts_smoothly_is_not_lost_to_the_stick_model(plant_cls):
    """The same crossing needle in a tissue that never holds the tip: the smoother reads the steady
    cut as many small slips and costs a little (p90 0.09 mm, against 0.04 mm with each box shrunk
    towards the encoder's travel), well inside the slice."""
    precise = SimulatedTrackerConfig(echo_peak=200.0, pixel_sigma=0.3)
    records = follow_estimate(plant_cls, 4.0, precise, speed=0.001, config=_crossing_config())
    assert np.percentile(elevation_errors(records, after=2.0), 90) < 0.15e-3


def test_a_noisy_tracker_leaves_the_encoder_travel_for_a_tip_that_moves_with_the_needle(plant_cls):
    """1.5 px of box noise is about 1 mm along a needle crossing the plane at 60 deg: taken as it is it
    would smear the echo's samples over the beam (p90 0.9 mm off); smoothed under the stick-slip the
    calibration allows, the deficit hardly moves and the travel stays the encoder's (p90 0.03 mm)."""
    records = follow_estimate(plant_cls, 4.0, ECHO, speed=0.001, config=_crossing_config())
    assert np.percentile(elevation_errors(records, after=2.0), 90) < 0.1e-3


def _estimate(t, drift, status=TrackingStatus.TRACKING):
    config = ControlConfig()
    tip = np.asarray(config.needle.entry_point) + 0.02 * np.asarray(config.needle.direction)
    return StateEstimate(t, tip, np.zeros(3), np.eye(3) * 1e-8, status, confirmed_depth=1.0,
                         elevation_drift=drift)


def _stages(needle_velocity=0.0):
    velocity = {a: 0.0 for a in AXES}
    velocity["needle"] = needle_velocity
    return StageState({"needle": 0.02, "probe_x": 0.0, "probe_y": 0.0, "probe_z": 0.0}, velocity)


def test_search_starts_on_the_side_the_drift_points_to():
    for drift, side in ((-0.1, -1.0), (0.1, 1.0), (0.0, 1.0)):
        sup = Supervisor(ControlConfig())
        sup.mode = Mode.TRACKING_LOST
        intent = sup.step(1.0, _stages(), _estimate(1.0, drift, TrackingStatus.LOST))
        assert sup.mode is Mode.SEARCH
        first = intent.probe_offsets[:, 1]
        assert np.sign(first[0]) == side and np.all(np.sign(first) == side)


def test_inserting_probe_dithers_and_leads_by_the_drift():
    config = ControlConfig()
    elevation = config.elevation
    offsets = []
    for drift in (0.0, 0.2):
        sup = Supervisor(config)
        sup.mode = Mode.INSERT
        offsets.append(sup.step(1.0, _stages(needle_velocity=0.002), _estimate(1.0, drift)).probe_offsets[:, 1])
    still, leading = offsets
    tau = config.mpc.dt * np.arange(1, config.mpc.horizon + 1)
    np.testing.assert_allclose(still, dither(1.0 + tau, elevation))
    np.testing.assert_allclose(leading - still, 0.2 * 0.002 * tau)
    assert np.ptp(still) > 0.0 and np.abs(still).max() <= elevation.dither_amplitude


def test_no_dither_within_the_approach_distance_of_the_target():
    """Moving the slice changes the speckle the target is tracked in, and the stop is decided there."""
    config = ControlConfig()
    estimate = _estimate(1.0, 0.0)
    sup = Supervisor(config)
    along = sup.needle.along_path_distance(estimate.tip_position, sup.target)
    for remaining, dithers in ((3.0 * config.supervisor.approach_distance, True),
                               (0.5 * config.supervisor.approach_distance, False)):
        tip = estimate.tip_position + (along - remaining) * np.asarray(config.needle.direction)
        sup = Supervisor(config)
        sup.mode = Mode.INSERT
        near = StateEstimate(1.0, tip, np.zeros(3), np.eye(3) * 1e-8, TrackingStatus.TRACKING, confirmed_depth=1.0)
        offsets = sup.step(1.0, _stages(needle_velocity=0.001), near).probe_offsets[:, 1]
        assert bool(np.ptp(offsets) > 0.0) is dithers


def test_elevation_settings_come_from_the_scenario_and_bad_ones_are_refused():
    from needle.config import loads_toml
    from needle.errors import ConfigError
    from needle.scenarios.schema import Scenario
    import pytest

    scenario = loads_toml("[control.elevation]\nwindow = 1.5\ndither_amplitude = 0.05e-3\n", Scenario, source="t.toml")
    config = scenario.control
    assert config.elevation.window == 1.5
    assert TipEstimator(config).elevation.window == 1.5 and Supervisor(config).elevation.dither_amplitude == 0.05e-3
    for text, words in (("window = -1.0", "window"), ("relative_floor = 1.5", "relative_floor"),
                        ("dither_amplitude = 0.6e-3", "dither_amplitude"), ("windows = 1.0", "windows")):
        with pytest.raises(ConfigError) as error:
            loads_toml("[control.elevation]\n" + text + "\n", Scenario, source="t.toml")
        message = str(error.value)
        assert "\n" not in message.strip() and words in message and "t.toml" in message


def test_the_echo_elevation_and_dither_for_a_needle_crossing_the_plane_follow_max_axis_elevation():
    """By default the echo locates the tip at any axis angle (it is measured within a few px of the
    tracked tip); a scanner on which the shaft's cut outshines the tip lowers max_axis_elevation, and a
    needle crossing the plane steeper than that gets neither the fit nor the dither."""
    import math
    base = ControlConfig()
    direction = (0.0, math.cos(math.radians(30)), math.sin(math.radians(30)))
    crossing = base.model_copy(update={"needle": base.needle.model_copy(update={"direction": direction})})
    strict = crossing.model_copy(update={"elevation": base.elevation.model_copy(update={"max_axis_elevation": 0.2})})
    for config, used in ((crossing, True), (strict, False)):
        sup = Supervisor(config)
        sup.mode = Mode.INSERT
        offsets = sup.step(1.0, _stages(needle_velocity=0.002), _estimate(1.0, 0.0)).probe_offsets[:, 1]
        assert bool(np.any(offsets != 0.0)) is used
        assert TipEstimator(config)._echo_elevation is used
    assert TipEstimator(base)._echo_elevation

