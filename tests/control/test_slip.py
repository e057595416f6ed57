"""Forward stick-slip detection (control/slip.py) and the estimator following a slip at once."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from needle.control.config import ControlConfig
from needle.control.scatter import InnovationScatter
from needle.control.slip import detect_slip
from needle.drivers.sim.simulated_tracker import SimulatedTrackerConfig
from needle.types import TrackingStatus

THRESHOLD = float(chi2.ppf(0.999, df=1))
SIGMA = 0.3e-3


def run(innovations, variance=SIGMA ** 2, window=3):
    kept, rises = (), []
    for nu in innovations:
        detection = detect_slip(kept, float(nu), variance, THRESHOLD, window)
        kept = detection.innovations
        rises.append(detection.rise)
    return rises


def test_noise_alone_rarely_looks_like_a_slip():
    rng = np.random.default_rng(0)
    rises = run(rng.normal(0.0, SIGMA, 3000))
    # 0.05 % per frame and rise tested, three rises; a false detection only widens by a small innovation
    assert sum(r is not None for r in rises) <= 6


def test_a_forward_step_is_found_on_the_frame_it_shows_and_sized():
    rng = np.random.default_rng(1)
    nu = rng.normal(0.0, 0.1e-3, 200)
    nu[100] += 1.5e-3
    rises = run(nu, variance=(0.1e-3) ** 2)
    assert rises[100] is not None and abs(rises[100] - 1.5e-3) < 0.5e-3
    assert all(r is None for r in rises[90:100])


def test_a_slip_after_the_estimate_ran_ahead_of_a_sticking_tip_is_found():
    # while the tip sticks the innovation drifts negative; the slip is its rise, whatever its level
    nu = np.concatenate([np.linspace(0.0, -1.0e-3, 45), [+0.5e-3], np.full(10, 0.1e-3)])
    rises = run(nu, variance=(0.1e-3) ** 2)
    assert all(r is None for r in rises[:45])
    assert rises[45] is not None and abs(rises[45] - 1.5e-3) < 0.1e-3


def test_a_rise_that_leaves_the_estimate_ahead_is_not_a_slip():
    # the innovation rises from -1 mm to -0.1 mm: the tip caught up a little, it did not jump past
    nu = np.concatenate([np.linspace(0.0, -1.0e-3, 45), [-0.1e-3]])
    assert run(nu, variance=(0.1e-3) ** 2)[45] is None


def test_a_backward_step_is_not_a_slip():
    nu = np.zeros(50)
    nu[20:] = -1.5e-3
    assert all(r is None for r in run(nu))


def test_the_scatter_measures_the_noise_not_a_drifting_bias():
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 0.1e-3, (600, 2))
    drift = np.outer(np.arange(600), [-0.03e-3, 0.0])        # the estimate running ahead by 0.03 mm a frame
    scatter = InnovationScatter()
    for nu in noise + drift:
        scatter = scatter.add(nu)
    c = scatter.matrix()
    assert 0.6 < np.sqrt(c[0, 0]) / 0.1e-3 < 1.4 and 0.6 < np.sqrt(c[1, 1]) / 0.1e-3 < 1.4
    # restarting (after a slip) keeps what was measured and drops only the last innovation
    assert scatter.restart().last is None and scatter.restart().along(np.array([1.0, 0.0])) == c[0, 0]


def _simulate():
    spec = importlib.util.spec_from_file_location("estimator_tests", Path(__file__).with_name("test_control_estimator.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.simulate


@pytest.fixture
def slipping_plant(plant_cls):
    class SlippingPlant(plant_cls):
        """Friction holds the tip until the needle is 1.5 mm ahead of it, then it jumps forward."""

        def offset(self):
            return super().offset() - (self.axes["needle"].position % 1.5e-3) * self.needle.direction
    return SlippingPlant


def _along_axis_rms(records, direction):
    errors = np.array([(e.tip_position - truth) @ direction for _, truth, e, _ in records[10:]])
    return float(np.sqrt(np.mean(errors ** 2)))


def _slip_config(window):
    # the slip allowance and blind-advance budget the calibration insertion's measured slips give
    config = ControlConfig()
    return config.model_copy(update={
        "plausibility": config.plausibility.model_copy(update={"slip_allowance": 2.0e-3}),
        "supervisor": config.supervisor.model_copy(update={"blind_advance": 2.0e-3}),
        "estimator": config.estimator.model_copy(update={"slip_window": window})})


TRACKER = SimulatedTrackerConfig(pixel_sigma=0.3)   # about the shipped tracker's scatter in the simulator


def test_the_estimate_follows_a_slip_at_once(slipping_plant):
    simulate = _simulate()
    est, with_test, events = simulate(slipping_plant, seconds=5.0, seed=4, speed=0.001, tracker=TRACKER,
                                      config=_slip_config(3))
    _, without, quiet = simulate(slipping_plant, seconds=5.0, seed=4, speed=0.001, tracker=TRACKER,
                                 config=_slip_config(0))
    d = est.needle.direction
    slips = [e for e in events if e.code == "TIP_SLIP"]
    # three slips, at 1.5, 3.0 and 4.5 mm; the first may fall in the scatter's warm-up (control/scatter.py)
    assert len(slips) >= 2 and not [e for e in quiet if e.code == "TIP_SLIP"]
    assert all(0.2e-3 < e.data["step_m"] <= 2.0e-3 for e in slips)
    assert with_test[-1][2].status is TrackingStatus.TRACKING
    assert _along_axis_rms(with_test, d) < 0.9 * _along_axis_rms(without, d)


def test_no_slip_no_detection(plant_cls):
    _, _, events = _simulate()(plant_cls, seconds=5.0, seed=5, speed=0.001, tracker=TRACKER, config=_slip_config(3))
    assert not [e for e in events if e.code == "TIP_SLIP"]
