"""`needle bench render --renderer physics` runs and reports both renderers from the same run (no timing thresholds)."""
import argparse

import pytest


@pytest.mark.slow
def test_physics_render_bench_reports_both_renderers_and_the_psf():
    from needle.drivers.sim import benchmark as bench

    figures = bench.run(argparse.Namespace(renderer="physics", quick=True, frames=1, seed=0))
    runs = [key for key in figures if key != "numba_threads"]
    assert runs == ["physics-linear", "physics-convex", "hard-test-linear", "hard-test-convex"]
    for key in runs:
        row = figures[key]
        assert row["physics_fps"] > 0 and row["fast_fps"] > 0
        assert row["physics_over_fast"] == pytest.approx(row["physics_fps"] / row["fast_fps"])
        assert row["psf_axial_mm"] == pytest.approx(row["analytic_axial_mm"], rel=0.1)
        assert row["psf_lateral_mm"] == pytest.approx(row["analytic_lateral_mm"], rel=0.15)
