"""needle bench control runs and reports every figure (no timing thresholds: those are benchmarks)."""
from __future__ import annotations

import argparse

from needle.scenarios.run import control_benchmark as bench


def test_bench_reports_every_figure():
    figures = bench.run(argparse.Namespace(quick=True, seconds=0.5, horizon=None, solver=None, seed=0))
    for key in ("mpc", "estimator", "ruckig_update", "safety_check_per_cycle", "control_work_per_frame"):
        assert key in figures
    assert figures["mpc"]["solve"]["n"] > 0 and figures["mpc"]["failures"] == 0
    assert figures["estimator"]["observation_update"]["n"] > 0
    work = figures["control_work_per_frame"]
    # the headroom and the fraction are the measured p99 against the 30 frames/s period
    assert work["n"] > 0 and abs(work["frame_period_ms"] - 1e3 / 30) < 1e-9
    assert abs(work["p99_headroom_ms"] - (work["frame_period_ms"] - work["p99_ms"])) < 1e-9
    assert abs(work["p99_fraction_of_frame"] - work["p99_ms"] / work["frame_period_ms"]) < 1e-9
    assert "INSERT" in figures["run"]["modes"] and figures["run"]["faults"] == 0
