"""Supervisor: every arrow of the transition table, taken from the conditions that fire it."""
from __future__ import annotations

import numpy as np
import pytest

from needle.events import Fault

from needle.control.config import ControlConfig, SupervisorConfig
from needle.control.supervisor import (MOTION_MODES, STUCK_SETTLE, STUCK_SIGHTINGS, TABLE, TRANSITIONS, Mode,
                                       StageState, StuckCheck, Supervisor, Trigger)
from needle.types import AXES, StateEstimate, TrackingStatus

CFG = ControlConfig()


def stages(needle=0.0, probe=None, velocity=None, homed=True):
    position = {"needle": needle, "probe_x": 0.0, "probe_y": 0.0, "probe_z": 0.0}
    position.update(probe or {})
    vel = {a: 0.0 for a in AXES}
    vel.update(velocity or {})
    return StageState(position, vel, homed)


def estimate(t, tip, sigma=2e-4, status=TrackingStatus.TRACKING, confirmed_depth=1.0, held=None, seen=None):
    """`confirmed_depth`: the depth the last confirmed tip accounts for (default: far beyond any test depth);
    `held`, `seen`: where the image shows a tip held behind the needle, and the tip last."""
    return StateEstimate(t, np.asarray(tip, float), np.zeros(3), np.eye(3) * sigma ** 2, status,
                         confirmed_depth=confirmed_depth, held_tip=None if held is None else np.asarray(held, float),
                         seen_tip=None if seen is None else np.asarray(seen, float))


def kinematic_tip(s):
    return np.asarray(CFG.needle.entry_point) + s * np.asarray(CFG.needle.direction)


def in_mode(mode, t=0.0, config=CFG):
    sup = Supervisor(config)
    sup.mode, sup._entered = mode, t
    return sup


def take(mode, trigger, config=CFG):
    """Put a supervisor in `mode`, create the conditions of `trigger`, step; return it."""
    t = 1.0
    sup = in_mode(mode, t, config)
    cfg = config.supervisor
    rest = stages(needle=0.02)
    tip = estimate(t, kinematic_tip(0.02))
    if mode is Mode.STUCK_CHECK:      # entered through STUCK_TIP, which starts the check
        sup._check = StuckCheck(1.5 * cfg.blind_advance, 0.015, 0.015 - cfg.blind_advance_max - cfg.stuck_check_distance)

    if trigger in (Trigger.START, Trigger.RETRACT, Trigger.RESET):
        sup.request(trigger)
        sup.step(t, rest, tip)
    elif trigger is Trigger.HOMED:
        sup.step(t, stages(homed=True), None)
    elif trigger is Trigger.APPROACH_DONE:
        pose = sup.approach_pose()
        sup.step(t, stages(needle=0.0, probe=pose), estimate(t, kinematic_tip(0.0)))
    elif trigger is Trigger.TARGET_REACHED:
        sup.step(t, rest, estimate(t, cfg.target))
    elif trigger is Trigger.TRACKING_LOST:
        lost = estimate(t, kinematic_tip(0.02), status=TrackingStatus.LOST)
        moving = stages(needle=0.02, velocity={"needle": 0.003})
        sup.step(t, moving, lost)
        assert sup.mode is mode, "a short loss must not stop the insertion"
        sup.step(t + cfg.lost_timeout + 0.01, moving, lost)
    elif trigger is Trigger.NEEDLE_STOPPED:
        sup.step(t, rest, tip)
    elif trigger is Trigger.REACQUIRED:
        sup.step(t, rest, tip)
    elif trigger is Trigger.SEARCH_TIMEOUT:
        sup.step(t + cfg.search_timeout + 0.01, rest, estimate(t, kinematic_tip(0.02), status=TrackingStatus.LOST))
    elif trigger is Trigger.STUCK_TIP:
        held = kinematic_tip(0.02 - 1.5 * cfg.blind_advance)
        behind = estimate(t, held, status=TrackingStatus.LOST, confirmed_depth=0.02 - 1.5 * cfg.blind_advance,
                          held=held, seen=held)
        sup.step(t, rest, behind)
        sup.step(t + STUCK_SETTLE + 0.01, rest, behind)
    elif trigger is Trigger.STUCK_VERIFIED:
        start, at = kinematic_tip(0.015), stages(needle=0.015)
        _sightings(sup, t, at, start, 0.0, config=config)
        _sightings(sup, t + 0.2, at, start, 0.0, cfg.stuck_check_distance, config=config, n=2 * STUCK_SIGHTINGS)
    elif trigger is Trigger.RETARGET:
        short = np.asarray(cfg.target) - np.asarray(config.needle.direction) * 2.0 * cfg.retarget_tolerance
        sup.step(t, rest, estimate(t, short))
    elif trigger is Trigger.RETRACTED:
        sup.step(t, stages(needle=0.0), tip)
    elif trigger is Trigger.FAULT:
        sup.report_fault(Fault(t, "test", "TEST_FAULT", "injected"))
        sup.step(t, rest, tip)
        return sup
    elif trigger is Trigger.QUICK_STOP_ISSUED:
        sup.step(t, rest, tip)
    else:  # pragma: no cover - a new trigger without a test
        raise AssertionError(f"no test conditions for {trigger}")
    return sup


@pytest.mark.parametrize("source,trigger,target", TRANSITIONS,
                         ids=[f"{a.value}-{t.value}-{b.value}" for a, t, b in TRANSITIONS])
def test_each_arrow(source, trigger, target):
    sup = take(source, trigger)
    # FAULT is followed at once (next step) by QUICK_STOP; the arrow itself is the first mode change
    changes = [e for e in sup.events if e.code == "MODE_CHANGE"]
    assert changes, f"{source.value} --{trigger.value}--> did not fire"
    assert changes[0].data == {"from": source.value, "to": target.value, "trigger": trigger.value}


def test_table_has_one_target_per_arrow_and_every_mode_can_fault():
    assert len(TABLE) == len(TRANSITIONS)
    for mode in Mode:
        if mode not in (Mode.FAULT, Mode.QUICK_STOP):
            assert TABLE[(mode, Trigger.FAULT)] is Mode.FAULT


def test_fault_goes_on_to_quick_stop():
    sup = take(Mode.INSERT, Trigger.FAULT)
    assert sup.mode is Mode.FAULT
    sup.step(1.1, stages(), None)
    assert sup.mode is Mode.QUICK_STOP


@pytest.mark.parametrize("mode", list(Mode))
def test_triggers_outside_the_table_change_nothing(mode):
    for trigger in Trigger:
        if (mode, trigger) not in TABLE:
            sup = in_mode(mode)
            assert sup.fire(2.0, trigger) is False
            assert sup.mode is mode and not sup.events


def test_reset_refused_while_moving():
    sup = in_mode(Mode.QUICK_STOP)
    sup.request(Trigger.RESET)
    sup.step(1.0, stages(velocity={"probe_x": 0.01}), None)
    assert sup.mode is Mode.QUICK_STOP


def test_operator_cannot_send_automatic_triggers():
    with pytest.raises(ValueError, match="operator"):
        Supervisor(CFG).request(Trigger.TARGET_REACHED)


def test_uncertain_estimate_stops_the_needle_at_once():
    sup = in_mode(Mode.INSERT)
    wide = estimate(1.0, kinematic_tip(0.02), sigma=CFG.supervisor.max_tip_sigma * 1.5)
    intent = sup.step(1.0, stages(needle=0.02, velocity={"needle": 0.003}), wide)
    assert sup.mode is Mode.TRACKING_LOST
    assert intent.needle_speed_bounds == (0.0, 0.0) and not intent.needle_may_advance
    assert "needle" not in intent.moving_axes


def test_needle_keeps_inserting_through_a_short_loss():
    sup = in_mode(Mode.INSERT)
    lost = estimate(1.0, kinematic_tip(0.02), status=TrackingStatus.LOST)
    intent = sup.step(1.0, stages(needle=0.02, velocity={"needle": 0.003}), lost)
    assert sup.mode is Mode.INSERT and intent.needle_may_advance
    assert intent.needle_speed_bounds == (0.0, CFG.supervisor.insertion_speed)


def test_insert_aims_at_the_along_path_distance():
    sup = in_mode(Mode.INSERT)
    s = 0.02
    intent = sup.step(1.0, stages(needle=s), estimate(1.0, kinematic_tip(s)))
    target = np.asarray(CFG.supervisor.target)
    expected = s + np.asarray(CFG.needle.direction) @ (target - kinematic_tip(s))
    assert intent.needle_target_depth == pytest.approx(expected)


def test_search_sweeps_the_probe_and_holds_the_needle():
    sup = in_mode(Mode.SEARCH)
    lost = estimate(1.0, kinematic_tip(0.02), sigma=3e-3, status=TrackingStatus.LOST)
    offsets = [sup.step(1.0 + k * 0.1, stages(needle=0.02), lost).probe_offsets for k in range(30)]
    assert sup.mode is Mode.SEARCH
    elevations = np.concatenate([o[:, 1] for o in offsets])
    assert elevations.max() > CFG.probe.slice_thickness / 2 and elevations.min() < -CFG.probe.slice_thickness / 2
    intent = sup.intent(4.0, stages(needle=0.02), lost)
    assert intent.needle_speed_bounds == (0.0, 0.0) and "needle" not in intent.moving_axes


def test_hold_time_retracts_automatically():
    config = ControlConfig(supervisor=SupervisorConfig(hold_time=2.0))
    sup = in_mode(Mode.TARGET_REACHED, 1.0, config)
    sup.step(2.5, stages(needle=0.05), None)
    assert sup.mode is Mode.TARGET_REACHED
    sup.step(3.01, stages(needle=0.05), None)
    assert sup.mode is Mode.RETRACT


def test_approach_waits_for_the_tip_to_be_seen():
    sup = in_mode(Mode.APPROACH)
    pose = sup.approach_pose()
    sup.step(1.0, stages(probe=pose), estimate(1.0, kinematic_tip(0.0), status=TrackingStatus.LOST))
    assert sup.mode is Mode.APPROACH


def test_motion_modes_are_the_documented_ones():
    assert MOTION_MODES == {Mode.APPROACH, Mode.INSERT, Mode.RETRACT, Mode.SEARCH, Mode.STUCK_CHECK}


def _sweep_amplitude(sup, start, end):
    """The largest elevation offset of the search's plan between `start` and `end` s into it."""
    return float(np.abs(sup.search_offsets(np.arange(start, end, 0.01))[:, 1]).max())


def _searching_after_tracking(sigma: float, offset: float = 0.0) -> Supervisor:
    """A supervisor that tracked the tip `offset` off the imaging plane with elevation 1-sigma `sigma`,
    then lost it and is searching."""
    sup = in_mode(Mode.TRACKING_LOST)
    tip = kinematic_tip(0.02) + np.array([0.0, offset, 0.0])
    tracked = StateEstimate(1.0, tip, np.zeros(3), np.diag([1e-8, sigma ** 2, 1e-8]),
                            TrackingStatus.TRACKING, confirmed_depth=1.0)
    sup.step(1.0, stages(needle=0.02), tracked)
    lost = estimate(1.1, tip, sigma=3e-3, status=TrackingStatus.LOST)
    sup.step(1.1, stages(needle=0.02), lost)
    assert sup.mode is Mode.SEARCH
    return sup


@pytest.mark.parametrize("sigma, within", [(5e-5, 3 * 5e-5), (2e-3, CFG.probe.slice_thickness / 2)])
def test_search_starts_as_wide_as_the_tips_elevation_was_uncertain(sigma, within):
    """A tip tracked close to the plane until it vanished (an occluder) is searched for close to the plane
    first; one whose elevation was uncertain, a half-slice out at once."""
    sup = _searching_after_tracking(sigma)
    growth = (CFG.supervisor.search_amplitude[1] - within) * 0.5 / (2 * CFG.supervisor.search_period)
    assert within * 0.9 < _sweep_amplitude(sup, 0.0, 0.5) <= within + growth + 1e-9


def test_a_tip_whose_elevation_was_uncertain_is_searched_for_ever_wider_at_once():
    sup = _searching_after_tracking(2e-3)
    assert _sweep_amplitude(sup, 3.0, 4.0) > CFG.probe.slice_thickness / 2


@pytest.mark.parametrize("offset", [0.0, -0.3e-3])
def test_a_tip_lost_well_inside_the_slice_is_kept_in_the_beam_for_half_the_search_timeout(offset):
    """Under the held needle a tip that vanished well inside the slice (an occluder) is still there: the
    sweep widens only at held_elevation_speed for half the search timeout, then to the full amplitude."""
    sup = _searching_after_tracking(5e-5, offset)
    cfg = CFG.supervisor
    half = 0.5 * cfg.search_timeout
    for end in (1.0, 2.5, half):
        assert _sweep_amplitude(sup, 0.0, end) <= 3 * 5e-5 + cfg.held_elevation_speed * end + 1e-9
    assert abs(sup.search_offsets(np.arange(0.0, half, 0.01))[:, 0]).max() < cfg.search_amplitude[0] / 2
    later = _sweep_amplitude(sup, half + 2 * cfg.search_period, half + 3 * cfg.search_period)
    assert later > 0.9 * cfg.search_amplitude[1]


def test_a_tip_lost_at_the_edge_of_the_slice_is_searched_for_widely_at_once():
    """Tracked near the slice edge when it vanished: it may have left the slice, so no slow start."""
    half_slice = CFG.probe.slice_thickness / 2
    sup = _searching_after_tracking(1e-4, offset=half_slice - 2e-4)
    assert _sweep_amplitude(sup, 3.0, 4.0) > half_slice


@pytest.mark.parametrize("spent,resumes", [(0.6, True), (0.7, True), (0.8, False), (1.1, False)])
def test_a_search_ends_on_a_tracked_tip_only_with_a_quarter_of_the_budget_left(spent, resumes):
    # a tip that friction held through an occlusion is found with most of a slip's deficit spent; only
    # advancing frees it, so the needle goes on while a quarter of the budget is left (not stopping
    # again at once), and stays put once less is left
    budget = CFG.supervisor.blind_advance
    sup = in_mode(Mode.SEARCH, 1.0)
    seen = estimate(1.1, kinematic_tip(0.02), confirmed_depth=0.02 - spent * budget)
    sup.step(1.1, stages(needle=0.02), seen)
    assert (sup.mode is Mode.INSERT) is resumes
    assert sup.located(seen)    # re-acquired whatever the budget: the metrics time the two apart


def _sightings(sup, t, at, start, back, to=None, config=CFG, n=STUCK_SIGHTINGS):
    """Step `sup` (in STUCK_CHECK, while it stays there) over `n` frames whose seen tip goes from `back`
    to `to` (m; default: stays) along the axis behind `start`, each sighting a little apart."""
    direction = np.asarray(config.needle.direction)
    to = back if to is None else to
    for k in range(n):
        if sup.mode is not Mode.STUCK_CHECK:
            return
        seen = start - direction * (back + (to - back) * k / max(n - 1, 1)) + np.array([1e-6 * k, 0.0, 0.0])
        sup.step(t + k / 30.0, at, estimate(t + k / 30.0, seen, seen=seen))


def _held_tip_search(spent: float = 1.5, config=CFG):
    """A supervisor searching with the needle at rest at 20 mm while the image shows the tip held where
    a needle `spent` budgets shallower would have it (confirmed only that deep)."""
    cfg = config.supervisor
    sup = in_mode(Mode.SEARCH, 1.0, config)
    held = kinematic_tip(0.02 - spent * cfg.blind_advance)
    behind = estimate(1.0, held, status=TrackingStatus.LOST, confirmed_depth=0.02 - spent * cfg.blind_advance,
                      held=held, seen=held)
    return sup, held, behind


def test_a_tip_held_behind_the_needle_is_checked_by_withdrawing_the_needle_under_a_held_probe():
    cfg = CFG.supervisor
    sup, held, behind = _held_tip_search()
    sup.step(1.0, stages(needle=0.02), behind)
    assert sup.mode is Mode.SEARCH            # a tip seen again after an occlusion settles first
    intent = sup.step(1.0 + STUCK_SETTLE + 0.01, stages(needle=0.02), behind)
    assert sup.mode is Mode.STUCK_CHECK
    assert [e.code for e in sup.events if e.code == "STUCK_TIP_CHECK"]
    assert intent.probe_holds                 # the probe stands still: a box fixed in the image stays put
    assert intent.needle_speed_bounds == (-cfg.correction_speed, 0.0)
    # back by up to the most friction may hold and the check distance (it ends once the tip comes back)
    assert intent.needle_target_depth == pytest.approx(0.02 - cfg.blind_advance_max - cfg.stuck_check_distance)


@pytest.mark.parametrize("offset, sigma, at_the_tip", [(-0.3e-3, 5e-5, True),
                                                       (CFG.probe.slice_thickness / 2 - 2e-4, 1e-4, False)])
def test_the_check_holds_the_probe_where_the_estimate_has_a_tip_lost_inside_the_slice(offset, sigma, at_the_tip):
    """A tip lost well inside the slice is where the estimate has it in elevation (the needle stood):
    the probe holds there, not where the sweep was (a tip found again under a probe held still is
    pinned to its plane, 0.3-0.5 mm off on development seed 13 of the stick-slip set-up). One lost
    near the slice edge may have left it: the probe holds where it is."""
    cfg = CFG.supervisor
    sup = _searching_after_tracking(sigma, offset)
    held = kinematic_tip(0.02 - 1.5 * cfg.blind_advance)
    tip = kinematic_tip(0.02) + np.array([0.0, offset, 0.0])
    behind = estimate(1.2, tip, sigma=3e-3, status=TrackingStatus.LOST,
                      confirmed_depth=0.02 - 1.5 * cfg.blind_advance, held=held, seen=held)
    sup.step(1.2, stages(needle=0.02), behind)
    intent = sup.step(1.2 + STUCK_SETTLE + 0.01, stages(needle=0.02), behind)
    assert sup.mode is Mode.STUCK_CHECK and intent.probe_holds
    if at_the_tip:
        assert intent.probe_hold_elevation == pytest.approx(tip[1])
    else:
        assert intent.probe_hold_elevation is None


def test_a_held_tip_that_comes_back_with_the_needle_raises_the_budget_and_the_insertion_goes_on():
    cfg = CFG.supervisor
    sup, held, behind = _held_tip_search()
    sup.step(1.0, stages(needle=0.02), behind)
    sup.step(1.6, stages(needle=0.02), behind)
    assert sup.mode is Mode.STUCK_CHECK
    depth = 0.02 - 1.5 * cfg.blind_advance      # the compression is gone: the tip starts to come back
    withdrawing = {"needle": -cfg.correction_speed}
    c = cfg.stuck_check_distance
    _sightings(sup, 2.0, stages(needle=0.0195, velocity=withdrawing), held, 0.0)          # where it stood
    # while the probe moves, nothing counts (a box fixed in the image would move with it)
    moving = stages(needle=0.019, velocity=dict(withdrawing, probe_x=1e-3))
    _sightings(sup, 2.3, moving, held, 0.0, c, n=3 * STUCK_SIGHTINGS)
    assert sup.mode is Mode.STUCK_CHECK
    # nor does a jump onto something else: the return counts afresh from there
    _sightings(sup, 2.8, stages(needle=0.019, velocity=withdrawing), held, 0.0)
    _sightings(sup, 3.0, stages(needle=0.019, velocity=withdrawing), held, 2 * c)
    assert sup.mode is Mode.STUCK_CHECK
    _sightings(sup, 3.2, stages(needle=depth, velocity=withdrawing), held, 0.0)
    _sightings(sup, 3.4, stages(needle=depth, velocity=withdrawing), held, 0.0, 0.3 * c)
    assert sup.mode is Mode.STUCK_CHECK         # not yet half the check distance
    _sightings(sup, 3.6, stages(needle=depth - 0.4e-3, velocity=withdrawing), held, 0.3 * c, 0.7 * c,
               n=2 * STUCK_SIGHTINGS)
    assert sup.mode is Mode.SEARCH
    # friction held it by what the needle withdrew before it came back half the check distance
    held_by = 0.02 - (depth - 0.4e-3) - 0.5 * cfg.stuck_check_distance
    assert sup.blind_advance == pytest.approx(min(1.5 * held_by, cfg.blind_advance_max))
    verified = [e for e in sup.events if e.code == "STUCK_TIP_VERIFIED"]
    assert verified and verified[0].data["blind_advance_m"] == sup.blind_advance
    # the tip confirmed where the withdrawn needle has it: budget left, the insertion resumes
    came_back = held - np.asarray(CFG.needle.direction) * 0.7 * c
    sup.step(4.0, stages(needle=depth - 0.5e-3), estimate(4.0, came_back, confirmed_depth=depth - 0.5e-3))
    assert sup.mode is Mode.INSERT


def test_a_held_tip_that_stays_put_while_the_needle_withdraws_is_not_the_needles():
    cfg = CFG.supervisor
    sup, held, behind = _held_tip_search()
    sup.step(1.0, stages(needle=0.02), behind)
    sup.step(1.6, stages(needle=0.02), behind)
    bottom = 0.02 - cfg.blind_advance_max - cfg.stuck_check_distance
    still = estimate(5.0, held, seen=held)
    _sightings(sup, 4.5, stages(needle=bottom), held, 0.0, n=2 * STUCK_SIGHTINGS)
    assert sup.mode is Mode.STUCK_CHECK and not sup._faults
    sup.step(5.0 + STUCK_SETTLE + 0.01, stages(needle=bottom), still)
    stops = [e for e in sup.events if e.code == "TIP_UNCONFIRMED"]
    assert stops and "not the needle's tip" in stops[0].message
    sup.step(5.6, stages(needle=bottom), still)
    assert sup.mode is Mode.FAULT
    assert sup.blind_advance == cfg.blind_advance


@pytest.mark.parametrize("change", [{"stuck_check_distance": 0.0}, {"blind_advance": 3e-3}])
def test_no_stuck_tip_check_when_off_or_with_the_budget_at_its_cap(change):
    config = ControlConfig(supervisor=CFG.supervisor.model_copy(update=change))
    sup, held, behind = _held_tip_search(config=config)
    sup.step(1.0, stages(needle=0.02), behind)
    sup.step(1.6, stages(needle=0.02), behind)
    assert sup.mode is Mode.SEARCH
    sup.step(1.0 + config.supervisor.search_timeout + 0.1, stages(needle=0.02), behind)
    assert sup.mode is Mode.FAULT


def test_a_tip_held_further_than_friction_can_hold_it_is_not_checked():
    # a deficit beyond blind_advance_max is a false lock whatever the tissue: no withdrawal, the search
    # times out as before
    cfg = CFG.supervisor
    sup, held, behind = _held_tip_search(spent=1.1 * cfg.blind_advance_max / cfg.blind_advance)
    sup.step(1.0, stages(needle=0.02), behind)
    sup.step(1.6, stages(needle=0.02), behind)
    assert sup.mode is Mode.SEARCH
