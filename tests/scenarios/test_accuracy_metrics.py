"""Metrics that mean what they say: the beam's visibility edge from the renderer's own visibility,
losses timed from the visibility change, "n/a" re-acquisition for open loop, targeting over the final
hold against the target where the tissue has it, overshoot, the suite's per-scenario tables."""
import numpy as np
import pytest

from needle.drivers.sim.world import World, WorldConfig, visibility_edge, visibility_weight
from needle.scenarios.analysis.metrics import (elevation_after_reacquisition, hold_targeting, overshoot, targeting,
                                              tracking_losses)
from needle.scenarios.run.suite import table


def test_visibility_edge_is_where_the_renderers_tip_stops_counting_as_visible():
    world = World(WorldConfig(beam_half_width=1.5e-3, absent_below=0.25))
    edge = world.visibility_edge
    assert edge == pytest.approx(1.5e-3 * np.sqrt(0.75), rel=1e-6)          # about 1.3 mm
    assert visibility_weight(edge * 0.999, 1.5e-3) >= 0.25 > visibility_weight(edge * 1.001, 1.5e-3)
    assert visibility_edge(2e-3, 0.0) == 2e-3


def _timeline(frames=100, dt=0.1):
    return np.arange(frames) * dt


def test_a_loss_is_timed_from_the_occluders_end_not_from_the_sweep_finding_the_tip():
    t = _timeline()
    absent = (t >= 2.0) & (t < 5.0)          # occluded 2-4 s, then out of the beam until the sweep finds it at 5 s
    status = np.where((t >= 2.2) & (t < 5.3), "lost", "tracking")
    [loss] = tracking_losses(t, absent, status, occlusions=((2.0, 4.0),))
    assert loss["cause"] == "occluded"
    assert loss["visible_again_t"] == pytest.approx(4.0) and loss["in_beam_again_t"] == pytest.approx(5.0)
    assert loss["detection_delay_s"] == pytest.approx(0.2)
    assert loss["time_to_reacquire_s"] == pytest.approx(1.3)                 # from the occluder's end
    assert loss["time_to_reacquire_after_in_beam_s"] == pytest.approx(0.3)


def test_reacquisition_is_when_the_estimator_has_the_tip_and_resumption_when_the_search_ends():
    """The estimator has the tip again 0.2 s after the occluder, but the search goes on to 4.8 s (the
    loop waits for blind-advance budget): re-acquisition 0.2 s, resumption 0.8 s."""
    t = _timeline()
    absent = (t >= 2.0) & (t < 4.0)
    status = np.where((t >= 2.2) & (t < 4.8), "searching", "tracking")
    located = (t < 2.2) | (t >= 4.2)
    [loss] = tracking_losses(t, absent, status, occlusions=((2.0, 4.0),), located=located)
    assert loss["time_to_reacquire_s"] == pytest.approx(0.2)
    assert loss["time_to_resume_s"] == pytest.approx(0.8)
    assert loss["detection_delay_s"] == pytest.approx(0.2)
    [plain] = tracking_losses(t, absent, status, occlusions=((2.0, 4.0),))     # without `located`: the status
    assert plain["time_to_reacquire_s"] == pytest.approx(0.8)
    [blind] = tracking_losses(t, absent, status, occlusions=((2.0, 4.0),), tracks=False, located=located)
    assert blind["time_to_resume_s"] == "n/a"


def test_a_drift_loss_has_its_own_cause_and_open_loop_reacquires_nothing():
    t = _timeline()
    absent = (t >= 6.0) & (t < 6.5)
    status = np.where((t >= 6.1) & (t < 6.8), "lost", "tracking")
    [loss] = tracking_losses(t, absent, status, occlusions=((2.0, 4.0),))
    assert loss["cause"] == "out_of_beam" and loss["time_to_reacquire_s"] == pytest.approx(0.3)
    [blind] = tracking_losses(t, absent, np.full(len(t), "tracking"), occlusions=(), tracks=False)
    assert blind["time_to_reacquire_s"] == "n/a" and blind["time_to_reacquire_after_in_beam_s"] == "n/a"


def test_hold_targeting_follows_the_moving_target_and_overshoot_is_measured():
    t = _timeline(50)
    modes = ["INSERT"] * 20 + ["TARGET_REACHED"] * 30
    direction = np.array([1.0, 0.0, 0.0])
    target0 = np.array([0.05, 0.0, 0.03])

    def target_at(time):           # the tissue carries the target 1 mm along the path and back
        return target0 + np.array([1e-3 * np.sin(2 * np.pi * time / 4.0), 0.0, 0.0])

    # the tip slipped 0.6 mm past the target at t = 1.5 s, then sits on the target's rest point
    tips = np.array([target0 + [(-1e-3 + 5e-5 * i) if i < 15 else (6e-4 if i < 20 else 0.0), 0, 0] for i in range(50)])
    heading = np.tile(direction, (len(t), 1))       # a straight needle: its heading is its axis
    hold = hold_targeting(t, tips, modes, target_at, heading, direction)
    along = [1e3 * (tips[i] - target_at(t[i])) @ direction for i in range(20, 50)]
    assert hold["frames"] == 30
    assert hold["along_path_mean_mm"] == pytest.approx(np.mean(along))
    assert hold["along_path_abs_max_mm"] == pytest.approx(np.max(np.abs(along)))
    assert hold["along_path_abs_max_mm"] > 0.5          # the target moved away from the tip
    assert hold["along_axis_mean_mm"] == pytest.approx(hold["along_path_mean_mm"])
    assert overshoot(t, tips, modes, target_at, heading, direction) == pytest.approx(
        max(1e3 * (tips[i] - target_at(t[i])) @ direction for i in range(50)))


def test_a_bent_needle_is_on_target_along_its_path_where_it_passes_closest_to_the_target():
    """Along the path is along the tip's heading: 0 where the tip is nearest a target beside its
    path (the best insertion can do); along the stage's axis that point is ~0.5 mm short."""
    world = World(WorldConfig(curvature=3.0, bevel_roll_deg=60.0))
    axis = world.direction / np.linalg.norm(world.direction)
    target = world.entry + 0.05 * axis                    # on the straight axis, 50 mm in
    arcs = np.linspace(0.03, 0.07, 40001)
    distance = np.linalg.norm(world.path_point(arcs) - target, axis=1)
    closest = float(arcs[np.argmin(distance)])
    at_closest = targeting(world.path_point(closest), target, world.path_tangent(closest), axis)
    assert abs(at_closest["along_path_mm"]) < 0.01
    assert at_closest["lateral_mm"] == pytest.approx(at_closest["total_mm"], abs=1e-3)
    assert at_closest["along_axis_mm"] < -0.4             # the axis puts zero beyond the closest approach
    further = closest + 1e-3
    beyond = targeting(world.path_point(further), target, world.path_tangent(further), axis)
    assert beyond["along_path_mm"] == pytest.approx(1.0, abs=0.03) and beyond["total_mm"] > at_closest["total_mm"]


def test_suite_table_has_one_table_per_scenario_and_a_summary():
    def row(scenario, estimator, hold):
        return {"scenario": scenario, "estimator": estimator, "end_reason": "target reached", "along_path_mm": hold,
                "hold_along_mm": hold, "hold_along_max_mm": abs(hold) + 0.1, "overshoot_mm": 0.0, "in_beam_pct": 99.0,
                "in_beam_outside_search_pct": 100.0, "search_pct": 2.0, "estimate_rms_mm": 0.2,
                "reacquire_s": "n/a" if estimator == "open_loop" else 0.3,
                "resume_s": "n/a" if estimator == "open_loop" else 0.3 + abs(hold),
                "elevation_1s_mm": "n/a" if estimator == "open_loop" else abs(hold) / 2, "drift_losses": 0,
                "limit_violations": 0,
                "wall_s": 1.0}
    rows = [row("a", "fused", 0.1), row("a", "open_loop", -0.5), row("b", "fused", -0.3), row("b", "open_loop", 0.7)]
    rows[-1] |= {"reacquire_s": None, "resume_s": None}      # no occlusion to time: its losses were drift
    text = table(rows)
    assert "### a" in text and "### b" in text and "### over the suite" in text
    summary = [line for line in text.splitlines() if line.startswith("| fused | 2 |")]
    assert summary and "0.20" in summary[0]                          # median abs hold along of 0.1 and 0.3
    blind = [line for line in text.splitlines() if line.startswith("| open_loop | 2 |")]
    assert blind and "n/a" in blind[0]                                # re-acquisition: none to time
    header = next(line for line in text.splitlines() if line.startswith("| estimator | runs |"))
    column = header.split(" | ").index("elevation_1s_mm (max)")
    assert summary[0].split(" | ")[column] == "0.15"                  # the worst elevation 1 s after, fused
    assert summary[0].split(" | ")[header.split(" | ").index("resume_s (max)")] == "0.60"   # the slowest resumption
    assert blind[0].split(" | ")[header.split(" | ").index("reacquire_s (max)")] == "n/a"
    assert "| open_loop |" in text and "n/a" in text


def test_a_loss_that_starts_during_a_search_sweep_is_not_drift():
    t = _timeline()
    absent = (t >= 6.0) & (t < 6.5)
    modes = ["SEARCH" if 5.0 <= x < 7.0 else "INSERT" for x in t]
    [loss] = tracking_losses(t, absent, np.full(len(t), "tracking"), modes=modes)
    assert loss["cause"] == "search_sweep"


def test_elevation_error_is_judged_one_second_after_the_reacquisition():
    t = _timeline()
    absent = (t >= 2.0) & (t < 5.0)          # occluded 2-4 s; tracked again at 4.3 s
    status = np.where((t >= 2.2) & (t < 4.3), "lost", "tracking")
    truth = np.zeros((len(t), 3))
    truth[:, 1] = 0.5e-3
    estimate = truth.copy()
    estimate[:, 1] += np.where(t < 5.3 - 1e-9, 0.8e-3, 0.1e-3)  # the estimate settles 1 s after re-acquisition
    losses = tracking_losses(t, absent, status, occlusions=((2.0, 4.0),))
    assert elevation_after_reacquisition(t, truth, estimate, losses) == [pytest.approx(0.1)]
    assert elevation_after_reacquisition(t, truth, estimate, losses, settle=0.5) == [pytest.approx(0.8)]
    never = tracking_losses(t, absent, np.where(t >= 2.2, "lost", "tracking"), occlusions=((2.0, 4.0),))
    assert elevation_after_reacquisition(t, truth, estimate, never) == [None]
    blind = tracking_losses(t, absent, status, occlusions=((2.0, 4.0),), tracks=False)
    assert elevation_after_reacquisition(t, truth, estimate, blind) == ["n/a"]


def test_a_suite_with_seeds_runs_each_scenario_once_per_seed_and_compares_them_over_seeds(tmp_path):
    from needle.scenarios.run.suite import expand, summarise

    path = tmp_path / "seeded.toml"
    path.write_text('name = "seeded"\nestimators = ["fused", "tracker_only"]\nseeds = [0, 3]\n'
                    '[[runs]]\nname = "steep"\nseed = 7\nworld = { insertion_angle_deg = 60.0 }\n')
    _, scenarios = expand(path)
    assert [n for n, _ in scenarios] == ["steep__seed0__fused", "steep__seed0__tracker_only",
                                         "steep__seed3__fused", "steep__seed3__tracker_only"]
    assert [s.seed for _, s in scenarios] == [0, 0, 3, 3]           # the suite's seeds replace the run's own
    rows = []
    for (name, scenario), hold in zip(scenarios, (0.1, 0.9, -0.3, 0.2)):
        metrics = {"end_reason": "target reached", "targeting_hold": {"along_path_mean_mm": hold},
                   "estimate_error_mm": {"rms": abs(hold)}, "tip_in_beam_fraction": 0.99}
        rows.append(summarise(name, scenario, metrics, 1.0))
    assert {r["scenario"] for r in rows} == {"steep"} and [r["seed"] for r in rows] == [0, 0, 3, 3]
    text = table(rows)
    over_seeds = [line for line in text.splitlines() if line.startswith("| steep | fused | 2 |")]
    assert over_seeds and over_seeds[0].split(" | ")[4] == "0.20"     # median |hold| of 0.1 and -0.3
    assert any(line.startswith("| steep | tracker_only | 2 | 2 | 0.55") for line in text.splitlines())
    single = table(rows[:2])
    assert "over its seeds" not in single
