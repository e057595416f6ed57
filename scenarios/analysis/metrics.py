"""Run metrics (metrics.json), from the simulator's ground truth, which the controller never sees.

Lengths are reported in millimetres (this is a user-facing file), times in seconds, fractions 0..1.
"""
from __future__ import annotations

import numpy as np

from needle.types import AXES
from needle.events import Fault

MM = 1e3
# In-beam and centring are judged once the insertion runs (before, the probe is still moving over the tip).
INSERTION_MODES = ("INSERT", "TARGET_REACHED", "TRACKING_LOST", "SEARCH", "RETRACT")
# Frames spent looking for the tip on purpose (the probe sweeps; the needle stands still).
SEARCH_MODES = ("TRACKING_LOST", "SEARCH")


def _stats(values) -> dict:
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if values.size == 0:
        return {"median": None, "p99": None, "max": None, "count": 0}
    return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99)),
            "max": float(values.max()), "count": int(values.size)}


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges where flags is True."""
    runs, start = [], None
    for i, flag in enumerate(flags):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            runs.append((start, i))
            start = None
    if start is not None:
        runs.append((start, len(flags)))
    return runs


def targeting(tip: np.ndarray, target: np.ndarray, heading: np.ndarray, axis: np.ndarray) -> dict:
    """The tip against the target. Along the path: along the tip's true heading (the tangent of the
    cut path there, where the tip moves as the needle advances), so 0 is the closest approach a
    bent needle can make to a target beside its path; lateral is what insertion cannot correct.
    Along the axis: along the stage's insertion axis, which a bent needle's tip no longer follows
    (at 3 /m and 50 mm the two differ by 8.6 deg, which moves zero by ~0.55 mm for a 3.7 mm miss)."""
    offset = tip - target
    along = float(offset @ heading)                  # + : beyond the target (overshoot)
    total = float(np.linalg.norm(offset))
    return {"along_path_mm": MM * along, "along_path_abs_mm": MM * abs(along), "total_mm": MM * total,
            "lateral_mm": MM * float(np.sqrt(max(total ** 2 - along ** 2, 0.0))),
            "along_axis_mm": MM * float(offset @ axis)}


NOT_APPLICABLE = "n/a"     # re-acquisition of an estimator that never tracks (open loop)


def tracking_losses(t, absent, status, occlusions=(), tracks: bool = True, modes=None, located=None) -> list[dict]:
    """One entry per stretch where the tip is invisible (ground truth), with its cause: `occluded` (an
    occluder shadows the tip when the stretch starts) or `out_of_beam` (the tip left the beam's
    visibility edge or the image: drift), or `search_sweep` (it started while the probe swept on
    purpose, `modes` given). How long until the loop noticed (its estimate's `status` no longer
    'tracking'), how long until the estimator had the tip again (`located`: tracked, tightly;
    `status` 'tracking' where not given) and how long until the loop went on (`time_to_resume_s`:
    `status` 'tracking' again, the search over), timed from the visibility change: the end of the
    occluder for an occlusion (whether or not the tip is still in the beam then), the tip's return into
    the beam otherwise (`time_to_reacquire_after_in_beam_s` times every loss from the latter).
    `tracks` False (open loop): these times are "n/a"."""
    tracking = np.asarray(status) == "tracking"
    located = tracking if located is None else np.asarray(located, dtype=bool)
    events = []
    for start, end in _runs(absent):
        t_start = float(t[start])
        occluder = next(((a, b) for a, b in occlusions if a <= t_start + 1e-9 and t_start < b + 1e-9), None)
        in_beam_again = float(t[end]) if end < len(t) else None
        visible_again = in_beam_again if occluder is None else float(occluder[1])
        detected = next((t[i] for i in range(start, len(t)) if not tracking[i]), None)

        def first_after(moment, flags):
            if moment is None:
                return None
            first = next((t[i] for i in range(len(t)) if t[i] >= moment - 1e-9 and flags[i]), None)
            return None if first is None else float(first - moment)

        cause = ("occluded" if occluder is not None
                 else "search_sweep" if modes is not None and modes[start] in SEARCH_MODES else "out_of_beam")
        events.append({"t_start": t_start, "cause": cause,
                       "duration_s": float((in_beam_again if in_beam_again is not None else t[-1]) - t_start),
                       "visible_again_t": visible_again, "in_beam_again_t": in_beam_again,
                       "detection_delay_s": None if detected is None or not tracks else float(detected - t_start),
                       "time_to_reacquire_s": first_after(visible_again, located) if tracks else NOT_APPLICABLE,
                       "time_to_reacquire_after_in_beam_s": first_after(in_beam_again, located) if tracks
                       else NOT_APPLICABLE,
                       "time_to_resume_s": first_after(visible_again, tracking) if tracks else NOT_APPLICABLE})
    return events


ELEVATION_SETTLE_S = 1.0   # after a re-acquisition, when the elevation estimate is judged


def elevation_after_reacquisition(t, truth, estimate, losses, settle: float = ELEVATION_SETTLE_S) -> list:
    """Per loss, the estimate's elevation error (estimate - truth, W y, mm) `settle` seconds after it
    tracked again (the re-acquisition timed from the visibility change): None where it never tracked
    again or the run ended before, "n/a" for an estimator that never tracks."""
    t = np.asarray(t, float)
    errors = []
    for loss in losses:
        delay = loss["time_to_reacquire_s"]
        if delay == NOT_APPLICABLE:
            errors.append(NOT_APPLICABLE)
            continue
        if delay is None or loss["visible_again_t"] is None:
            errors.append(None)
            continue
        moment = loss["visible_again_t"] + delay + settle
        i = int(np.searchsorted(t, moment - 1e-9))
        if i >= len(t) or not np.isfinite(estimate[i][1]):
            errors.append(None)
            continue
        errors.append(MM * float(estimate[i][1] - truth[i][1]))
    return errors


def hold_targeting(t, truth, modes, target_at, heading, axis) -> dict:
    """Targeting error over the final hold (from the last entry into TARGET_REACHED to the end),
    against the target where the tissue has it at each frame: mean and max."""
    reached = [i for i, m in enumerate(modes) if m == "TARGET_REACHED" and (i == 0 or modes[i - 1] != "TARGET_REACHED")]
    if not reached:
        return {"frames": 0}
    index = np.arange(reached[-1], len(t))
    index = index[np.array([modes[i] == "TARGET_REACHED" for i in index])]
    rows = [targeting(truth[i], target_at(t[i]), heading[i], axis) for i in index]
    along = np.array([r["along_path_mm"] for r in rows])
    along_axis = np.array([r["along_axis_mm"] for r in rows])
    total = np.array([r["total_mm"] for r in rows])
    return {"frames": int(len(index)), "t_start": float(t[index[0]]), "duration_s": float(t[index[-1]] - t[index[0]]),
            "along_path_mean_mm": float(along.mean()), "along_path_abs_mean_mm": float(np.abs(along).mean()),
            "along_path_abs_max_mm": float(np.abs(along).max()), "total_mean_mm": float(total.mean()),
            "total_max_mm": float(total.max()), "along_axis_mean_mm": float(along_axis.mean())}


def overshoot(t, truth, modes, target_at, heading, axis) -> float | None:
    """Largest distance the true tip went past the (moving) target along the path once the insertion
    ran, mm (0: never past it)."""
    frames = [i for i, m in enumerate(modes) if m in INSERTION_MODES and m != "RETRACT"]
    if not frames:
        return None
    along = [targeting(truth[i], target_at(t[i]), heading[i], axis)["along_path_mm"] for i in frames]
    return max(0.0, float(max(along)))


def calibration_report(calibration, control, world) -> dict | None:
    """The needle calibration the controller was given against the bench's hidden truth."""
    if calibration is None:
        return None
    direction = np.asarray(control.needle.direction)
    angle = float(np.degrees(np.arccos(np.clip(direction @ world.direction / np.linalg.norm(world.direction), -1, 1))))
    depth = world.config.initial_depth
    predicted = np.asarray(control.needle.entry_point) + depth * direction
    # a bent needle's tip heads along its path's tangent, not along the stage axis: what a calibration
    # insertion at this depth can measure (and what the controller's kinematics need there)
    tangent = world.path_tangent(depth)
    to_tangent = float(np.degrees(np.arccos(np.clip(direction @ tangent / np.linalg.norm(tangent), -1, 1))))
    return calibration.as_dict() | {
        "direction_error_deg": angle,
        "direction_error_to_path_tangent_deg": to_tangent,
        "entry_error_mm": MM * float(np.linalg.norm(np.asarray(control.needle.entry_point) - world.entry)),
        "start_tip_prediction_error_mm": MM * float(np.linalg.norm(predicted - world.path_point(depth))),
        "true_lag_time_s": float(world.config.lag_time)}


def limit_report(cycles: dict, limits, cycle: float, tolerance: float = 1e-6, rate_tolerance: float = 1e-3,
                 stop_time: float | None = None) -> tuple[int, dict]:
    """Violations counted from the stage positions the world reached and the commanded setpoints.
    Jerk is taken on the trajectory's own time base (one drive cycle per setpoint, whatever the wall
    clock did) and checked up to `stop_time`: a quick stop decelerates at once, by design."""
    if not cycles.get("t"):
        return 0, {}
    t = np.asarray(cycles["t"])
    pos, vel = np.asarray(cycles["pos"]), np.asarray(cycles["vel"])
    cmd_vel, cmd_acc = np.asarray(cycles["cmd_vel"], dtype=float), np.asarray(cycles["cmd_acc"], dtype=float)
    before_stop = t[1:] < stop_time if stop_time is not None else np.ones(max(len(t) - 1, 0), dtype=bool)
    violations = 0
    per_axis = {}
    for k, axis in enumerate(AXES):
        limit = getattr(limits, axis)
        jerk = np.abs(np.diff(cmd_acc[:, k]) / cycle)[before_stop] if len(t) > 1 else np.array([])
        jerk = jerk[np.isfinite(jerk)]
        out_of_range = int(np.sum((pos[:, k] < limit.position_min - tolerance) | (pos[:, k] > limit.position_max + tolerance)))
        too_fast = int(np.sum(np.abs(vel[:, k]) > limit.max_velocity * (1 + rate_tolerance)))
        cmd_too_fast = int(np.nansum(np.abs(cmd_vel[:, k]) > limit.max_velocity * (1 + rate_tolerance)))
        cmd_too_hard = int(np.nansum(np.abs(cmd_acc[:, k]) > limit.max_acceleration * (1 + rate_tolerance)))
        too_jerky = int(np.sum(jerk > limit.max_jerk * (1 + rate_tolerance)))
        count = out_of_range + too_fast + cmd_too_fast + cmd_too_hard + too_jerky
        violations += count
        per_axis[axis] = {
            "violations": count,
            "position_mm": [MM * float(pos[:, k].min()), MM * float(pos[:, k].max())],
            "position_limits_mm": [MM * limit.position_min, MM * limit.position_max],
            "max_velocity_mm_s": MM * float(np.abs(vel[:, k]).max()),
            "max_command_velocity_mm_s": MM * float(np.nanmax(np.abs(cmd_vel[:, k]))) if np.isfinite(cmd_vel[:, k]).any() else 0.0,
            "velocity_limit_mm_s": MM * limit.max_velocity,
            "max_command_acceleration_mm_s2": MM * float(np.nanmax(np.abs(cmd_acc[:, k]))) if np.isfinite(cmd_acc[:, k]).any() else 0.0,
            "acceleration_limit_mm_s2": MM * limit.max_acceleration,
            "max_command_jerk_mm_s3": MM * float(jerk.max()) if jerk.size else 0.0,
            "jerk_limit_mm_s3": MM * limit.max_jerk,
        }
    depth_limit = limits.insertion_depth_limit
    too_deep = int(np.sum(pos[:, 0] > depth_limit + tolerance))
    violations += too_deep
    per_axis["needle"]["beyond_insertion_depth_limit"] = too_deep
    return violations, per_axis


def run_metrics(recorder, end_reason: str) -> dict:
    s = recorder.series
    scenario, control, world = recorder.scenario, recorder.control_config, recorder.world
    if not s.get("t"):
        return {"end_reason": end_reason, "frames": 0}
    t = np.asarray(s["t"])
    truth, estimate = np.asarray(s["truth"]), np.asarray(s["estimate"])
    modes = s["mode"]
    status = s["status"]
    absent = np.asarray(s["absent"], dtype=bool)
    active = np.array([m in INSERTION_MODES for m in modes])
    target = np.asarray(control.supervisor.target)
    # the needle's true insertion axis and the true tip's heading (the controller has only its
    # calibration of the axis)
    axis = np.asarray(world.direction, dtype=float)
    axis = axis / np.linalg.norm(axis)
    heading = np.asarray(s["heading"], dtype=float)

    def target_at(time_point):      # the target is a point of the tissue: it moves with it
        return world.tissue_point(target, time_point) - world.tissue_offset(0.0)

    error = np.linalg.norm(estimate - truth, axis=1)
    finite = np.isfinite(error)
    elevation = np.abs(np.asarray(s["elevation"]))
    half_width = scenario.world.beam_half_width
    edge = world.visibility_edge         # where the renderer's tip stops counting as visible
    searching = np.array([m in SEARCH_MODES for m in modes])
    outside_search = active & ~searching
    geometry = world.geometry
    lateral = np.abs(np.asarray(s["tip_px"])[:, 0] - geometry.width_px / 2.0) * geometry.spacing_x

    timeline = []
    for time_point, mode in zip(t, modes):
        if not timeline or timeline[-1]["mode"] != mode:
            timeline.append({"t": float(time_point), "mode": mode})
    faults = [e for e in recorder.events if isinstance(e, Fault)]
    violations, per_axis = limit_report(recorder.cycles, control.limits, scenario.drive_cycle,
                                        control.safety.position_tolerance, control.safety.rate_tolerance,
                                        stop_time=min((f.t for f in faults), default=None))
    frame_compute = [a + b for a, b in zip(recorder.timings["tracker"], recorder.timings["plan"])]
    frame_misses = int(sum(c > scenario.frame_period for c in frame_compute))
    tracks = scenario.compare.estimator != "open_loop"
    losses = tracking_losses(t, absent, status, world.config.occlusions, tracks=tracks, modes=modes,
                             located=s["located"])
    for loss, settled_error in zip(losses, elevation_after_reacquisition(t, truth, estimate, losses)):
        loss["elevation_error_after_reacquire_mm"] = settled_error
    settled = [abs(loss["elevation_error_after_reacquire_mm"]) for loss in losses
               if isinstance(loss["elevation_error_after_reacquire_mm"], float)]
    window = active & finite
    reached = end_reason in REACHED
    return {
        "scenario": scenario.name,
        "end_reason": end_reason,
        "target_reached": reached,
        "outcome": outcome_line(end_reason, faults, modes[-1], scenario.clock.duration,
                                targeting(truth[-1], target_at(t[-1]), heading[-1], axis)["along_path_mm"]),
        "duration_s": float(t[-1]),
        "frames": int(len(t)),
        "final_mode": modes[-1],
        "targeting": targeting(truth[-1], target_at(t[-1]), heading[-1], axis),
        "targeting_hold": hold_targeting(t, truth, modes, target_at, heading, axis),
        "overshoot_mm": overshoot(t, truth, modes, target_at, heading, axis),
        "target_mm": [MM * float(v) for v in target],
        "target_final_mm": [MM * float(v) for v in target_at(t[-1])],
        "tip_in_beam_fraction": float(np.mean(elevation[active] <= edge)) if active.any() else None,
        "tip_in_beam_outside_search_fraction": float(np.mean(elevation[outside_search] <= edge))
        if outside_search.any() else None,
        "search_fraction": float(np.mean(searching[active])) if active.any() else None,
        "beam_half_width_mm": MM * half_width,
        "visibility_edge_mm": MM * edge,
        "losses_by_cause": _counts(loss["cause"] for loss in losses),
        "calibration": calibration_report(getattr(recorder, "calibration", None), control, world),
        "lateral_centring_mm": {"mean": MM * float(lateral[active].mean()) if active.any() else None,
                                "max": MM * float(lateral[active].max()) if active.any() else None},
        "estimate_error_mm": {
            "rms": MM * float(np.sqrt(np.mean(error[window] ** 2))) if window.any() else None,
            "max": MM * float(error[window].max()) if window.any() else None,
            "invisible_rms": MM * float(np.sqrt(np.mean(error[window & absent] ** 2))) if (window & absent).any() else None,
            "invisible_max": MM * float(error[window & absent].max()) if (window & absent).any() else None,
        },
        "tracking_losses": losses,
        # |estimate - truth| in elevation 1 s after each re-acquisition, the worst over the losses
        "elevation_error_after_reacquire_mm": (NOT_APPLICABLE if not tracks
                                               else max(settled) if settled else None),
        "mode_timeline": timeline,
        "limit_violations": violations,
        "axes": per_axis,
        "compute_s": {name: _stats(values) for name, values in recorder.timings.items()},
        "deadline_misses": {"frame": frame_misses, **recorder.deadline_misses},
        "deadline_lateness_s": {name: _stats(values) for name, values in recorder.lateness.items()},
        "deadline_missed_at_s": {name: times[:20] for name, times in recorder.missed_at.items()},
        "clock": scenario.clock.mode,
        "transport": scenario.drives.transport,
        "tracker": scenario.tracker.kind,
        "estimator": scenario.compare.estimator,
        "faults": [{"t": f.t, "source": f.source, "code": f.code, "message": f.message, "reaction": f.reaction}
                   for f in faults],
        "event_counts": _counts(e.code for e in recorder.events),
    }


REACHED = ("target reached", "retracted")


def outcome_line(end_reason: str, faults, final_mode: str, duration: float, along_path_mm: float) -> str:
    """One line: the target reached, or why not."""
    if end_reason in REACHED:
        return end_reason
    if faults:
        first = faults[0]
        return f"target not reached: {first.code} at {first.t:.2f} s: {first.message}"
    if end_reason == "duration":
        return (f"target not reached: the run's duration ({duration:g} s) ran out in {final_mode}, the tip "
                f"{-along_path_mm:.1f} mm short of the target along the path")
    return f"target not reached: {end_reason}"


def _counts(codes) -> dict:
    counts: dict[str, int] = {}
    for code in codes:
        counts[code] = counts.get(code, 0) + 1
    return dict(sorted(counts.items()))
