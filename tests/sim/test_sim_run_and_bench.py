"""Simulator demo (python -m needle.drivers.sim.demo) and `needle bench render` (figures, no timing thresholds)."""
import argparse
import json

import cv2
import pytest

from needle.drivers.sim import demo


def test_simulator_demo_writes_a_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    assert demo.main(["--out", str(out), "--duration", "3.5"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.count("\n") == 0 and "simulator demo" in line
    truth = json.loads((out / "ground_truth.json").read_text())
    frames = truth["frames"]
    assert len(frames) == 106 and truth["summary"]["setup"]["case"] == "in_plane_moving"
    # the default demo has one 2 s tip-invisible stretch starting at 3 s
    assert [f["absent"] for f in frames if 3.0 <= f["t"] < 3.5] and all(
        f["absent"] for f in frames if 3.0 <= f["t"] < 3.5)
    assert not any(f["absent"] for f in frames if f["t"] < 2.9)
    # probe x follows the needle's horizontal speed (1 mm/s * cos 30 deg), after its follow lag
    a, b = frames[-31], frames[-1]
    assert (b["probe_x_m"] - a["probe_x_m"]) / (b["t"] - a["t"]) == pytest.approx(1e-3 * 0.866, rel=0.1)
    video = truth["summary"]["files"]["video"]
    capture = cv2.VideoCapture(str(out / video))
    count = 0
    while capture.read()[0]:
        count += 1
    assert count == len(frames)
    assert (out / "ground_truth.csv").read_text().count("\n") == len(frames) + 1


def test_simulator_demo_refuses_a_used_folder(tmp_path, capsys):
    (tmp_path / "old.txt").write_text("x")
    assert demo.main(["--out", str(tmp_path)]) != 0
    assert "not empty" in capsys.readouterr().err


def test_render_bench_reports_frames_per_second():
    from needle.drivers.sim import benchmark as bench

    figures = bench.run(argparse.Namespace(quick=True, frames=4, seed=0))
    for key in ("phantom/in_plane_moving", "tissue/out_of_plane"):
        assert figures[key]["render_fps"] > 0 and figures[key]["image"] == "492x856"
    assert figures["baseline_naive_speckle_per_frame"]["render_fps"] > 0
    for kind in ("linear", "convex"):   # randomised imaging, against the fixed imaging of the same run
        figure = figures[f"randomised-{kind}/tissue/out_of_plane"]
        assert figure["image"] == "492x856" and figure["vs_fixed_imaging"] > 0
