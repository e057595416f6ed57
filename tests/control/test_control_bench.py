"""needle bench control runs and reports every figure (no timing thresholds: those are benchmarks)."""
from __future__ import annotations

import argparse

from needle.control import bench


def test_bench_reports_every_figure():
    figures = bench.run(argparse.Namespace(quick=True, seconds=0.5, horizon=None, solver=None, seed=0))
    for key in ("mpc", "estimator", "ruckig_update", "safety_check_per_cycle", "control_work_per_frame"):
        assert key in figures
    assert figures["mpc"]["solve"]["n"] > 0 and figures["mpc"]["failures"] == 0
    assert figures["estimator"]["observation_update"]["n"] > 0
    assert figures["control_work_per_frame"]["frame_period_ms"] > 33
    assert "INSERT" in figures["run"]["modes"] and figures["run"]["faults"] == 0
