"""The hold at the target: a tip that falls short (a slip, tissue motion) is inserted again; past the
target the `forward` rule holds where it is, the `back` rule withdraws until it is on the target."""
from __future__ import annotations

import numpy as np

from needle.control.config import ControlConfig
from needle.control.supervisor import Mode, StageState, Supervisor
from needle.types import AXES, StateEstimate, TrackingStatus



def config(rule):
    base = ControlConfig()
    return base.model_copy(update={"supervisor": base.supervisor.model_copy(update={"overshoot_rule": rule})})


def at_rest():
    return StageState({a: (0.04 if a == "needle" else 0.0) for a in AXES}, {a: 0.0 for a in AXES})


def tip_at(cfg, along):
    """An estimate `along` metres past the target along the path (negative: short of it)."""
    tip = np.asarray(cfg.supervisor.target) + np.asarray(cfg.needle.direction) * along
    return StateEstimate(1.0, tip, np.zeros(3), np.eye(3) * 1e-8, TrackingStatus.TRACKING, confirmed_depth=1.0)


def holding(cfg):
    sup = Supervisor(cfg)
    sup.mode, sup._entered = Mode.TARGET_REACHED, 0.0
    return sup


def test_a_tip_short_of_the_target_during_the_hold_is_inserted_again():
    for rule in ("forward", "back"):
        cfg = config(rule)
        sup = holding(cfg)
        sup.step(1.0, at_rest(), tip_at(cfg, -0.5 * cfg.supervisor.retarget_tolerance))
        assert sup.mode is Mode.TARGET_REACHED, "within the retarget tolerance the hold goes on"
        sup.step(1.1, at_rest(), tip_at(cfg, -2.0 * cfg.supervisor.retarget_tolerance))
        assert sup.mode is Mode.INSERT


def test_past_the_target_forward_holds_and_back_corrects():
    forward, back = config("forward"), config("back")
    past = 2.0 * forward.supervisor.retarget_tolerance
    sup = holding(forward)
    sup.step(1.0, at_rest(), tip_at(forward, past))
    assert sup.mode is Mode.TARGET_REACHED
    sup = holding(back)
    sup.step(1.0, at_rest(), tip_at(back, past))
    assert sup.mode is Mode.INSERT
    # and in INSERT the back rule does not call a tip past the target reached; forward does
    for cfg, reached in ((back, False), (forward, True)):
        sup = Supervisor(cfg)
        sup.mode = Mode.INSERT
        sup.step(1.0, at_rest(), tip_at(cfg, past))
        assert (sup.mode is Mode.TARGET_REACHED) is reached
    sup = Supervisor(back)
    sup.mode = Mode.INSERT
    sup.step(1.0, at_rest(), tip_at(back, -0.5 * back.supervisor.target_tolerance))
    assert sup.mode is Mode.TARGET_REACHED


def test_no_retarget_on_a_lost_or_vague_tip():
    cfg = config("back")
    short = tip_at(cfg, -3.0 * cfg.supervisor.retarget_tolerance)
    sup = holding(cfg)
    from dataclasses import replace
    sup.step(1.0, at_rest(), replace(short, status=TrackingStatus.LOST))
    sup.step(1.1, at_rest(), replace(short, covariance=np.eye(3) * (2.0 * cfg.supervisor.max_tip_sigma) ** 2))
    assert sup.mode is Mode.TARGET_REACHED


def test_breathing_that_the_tip_follows_only_in_part_does_not_ratchet_the_hold_forward():
    """The tissue carries the target 1 mm along the path and back, the embedded tip 60 % of that:
    compared with the tissue at rest the tip stays on the target, so the hold neither retargets
    (which, forward only, would leave the tip past the target at the other phase) nor moves."""
    from dataclasses import replace

    from needle.control.controller import ControlLoop

    cfg = config("forward")
    loop = ControlLoop(cfg)
    sup = loop.supervisor
    sup.mode, sup._entered = Mode.TARGET_REACHED, 0.0
    d = np.asarray(cfg.needle.direction)
    rest = tip_at(cfg, 0.0)
    for k in range(40):
        t = 1.0 + 0.1 * k
        breath = -1e-3 * np.sin(2 * np.pi * t / 4.0) * d      # away from the needle and back
        loop.set_target(np.asarray(cfg.supervisor.target) + breath, t)
        moving = replace(rest, t=t, tip_position=rest.tip_position + 0.6 * breath, tip_at_rest=rest.tip_position)
        assert abs(sup.remaining(moving) + sup.lag) < 1e-9
        sup.step(t, at_rest(), moving)
        assert sup.mode is Mode.TARGET_REACHED
    loop.set_target(np.asarray(cfg.supervisor.target) + 1e-3 * d)            # an operator's move: not the tissue
    sup.step(5.1, at_rest(), replace(rest, t=5.1))
    assert sup.mode is Mode.INSERT
