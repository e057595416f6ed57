"""Approach and stop: the needle slows down near the target in proportion to the distance left, and
with the `back` rule a tip past the target is withdrawn at the correction speed."""
import numpy as np
import pytest

from needle.control.config import ControlConfig, SupervisorConfig
from needle.control.controller import ControlLoop
from needle.control.supervisor import Intent, Mode
from needle.types import StateEstimate, TrackingStatus


def _loop(**supervisor) -> ControlLoop:
    config = ControlConfig()
    config = config.model_copy(update={"supervisor": config.supervisor.model_copy(update=supervisor)})
    return ControlLoop(config)


def _estimate(loop, remaining):
    target = np.asarray(loop.config.supervisor.target)
    d = np.asarray(loop.config.needle.direction)
    return StateEstimate(0.0, target - remaining * d, np.zeros(3), np.eye(3) * 1e-10, TrackingStatus.TRACKING)


def _intent(loop, mode=Mode.INSERT):
    speed = loop.config.supervisor.insertion_speed
    return Intent(mode, frozenset({"needle"}), 0.05, (0.0, speed), np.zeros((10, 2)), loop.supervisor.target, True)


def test_far_from_the_target_the_insertion_speed_stands():
    loop = _loop()
    assert loop._approach(_intent(loop), _estimate(loop, 10e-3)).needle_speed_bounds == (0.0, loop.config.supervisor.insertion_speed)


def test_near_the_target_the_speed_falls_with_the_distance_left():
    loop = _loop(approach_distance=2e-3, approach_speed_min=0.5e-3, insertion_speed=2e-3)
    half = loop._approach(_intent(loop), _estimate(loop, 1e-3)).needle_speed_bounds
    assert half == pytest.approx((0.0, 1e-3))
    close = loop._approach(_intent(loop), _estimate(loop, 0.05e-3)).needle_speed_bounds
    assert close == pytest.approx((0.0, 0.5e-3))             # never below the slowest approach speed


def test_past_the_target_forward_holds_and_back_withdraws():
    forward = _loop(overshoot_rule="forward")
    assert forward._approach(_intent(forward), _estimate(forward, -1e-3)).needle_speed_bounds[0] == 0.0
    back = _loop(overshoot_rule="back", correction_speed=0.5e-3)
    assert back._approach(_intent(back), _estimate(back, -1e-3)).needle_speed_bounds == (-0.5e-3, 0.0)
    # within the tolerance nothing is corrected
    assert back._approach(_intent(back), _estimate(back, -0.1e-3)).needle_speed_bounds[0] == 0.0


def test_other_modes_are_left_alone():
    loop = _loop()
    intent = _intent(loop, Mode.RETRACT)
    assert loop._approach(intent, _estimate(loop, 0.5e-3)) is intent


def test_an_approach_slower_than_twice_the_settling_speed_is_refused():
    with pytest.raises(ValueError, match="twice settle_speed"):
        SupervisorConfig(approach_speed_min=0.3e-3, settle_speed=0.2e-3)
