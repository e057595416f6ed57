"""`needle track` for a person: the error against the ground truth, the overlay video, the confidence
column explained, NCC as well as the learned tracker, and sparse exports refused for a motion model."""
import json
import math

import cv2
import numpy as np
import pytest

from needle.cli import build_parser, main
from needle.perception.datasets.got10k import SequenceWriter

def write_sequence(folder, frames=10, frame_step=1, drift_after=None):
    """A translating texture with its box; after `drift_after` frames the box keeps moving but the image
    stops, so a tracker that follows the image has a known, growing error."""
    texture = cv2.GaussianBlur(np.random.default_rng(2).integers(0, 255, (100, 160), dtype=np.uint8), (3, 3), 0)
    with SequenceWriter(folder, meta={"fps": 30, "mm_per_px": [0.25, 0.5]}, frame_step=frame_step,
                        image_format="png") as writer:
        for k in range(frames):
            shift = 2.0 * (k if drift_after is None else min(k, drift_after))
            image = cv2.warpAffine(texture, np.float32([[1, 0, shift], [0, 1, 0]]), (160, 100),
                                   borderMode=cv2.BORDER_REFLECT)
            writer.add((60 + 2.0 * k, 40, 12, 12), False, image if k % frame_step == 0 else None)


def video_frames(path):
    capture = cv2.VideoCapture(str(path))
    count = 0
    while capture.read()[0]:
        count += 1
    return count


def test_track_with_ncc_prints_the_error_and_writes_the_video(tmp_path, capsys):
    write_sequence(tmp_path / "seq", frames=12, drift_after=6)
    out = tmp_path / "out"
    assert main(["track", "--data", str(tmp_path / "seq"), "--tracker", "ncc", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    error = summary["error"]
    # the error recomputed from the written boxes and the ground truth, by hand
    boxes = np.loadtxt(out / "boxes.txt", delimiter=",")
    truth = np.loadtxt(tmp_path / "seq" / "groundtruth.txt", delimiter=",")
    offset = (boxes[1:, :2] + boxes[1:, 2:] / 2) - (truth[1:, :2] + truth[1:, 2:] / 2)
    px = np.hypot(offset[:, 0], offset[:, 1])
    mm = np.hypot(offset[:, 0] * 0.25, offset[:, 1] * 0.5)
    assert px.max() > 5                                   # the drift is real, so the check is not vacuous
    assert error["frames"] == 11
    assert error["tip_error_px_mean"] == pytest.approx(px.mean(), abs=2e-3)
    assert error["tip_error_mm_mean"] == pytest.approx(mm.mean(), abs=2e-3)
    assert f"tip error {mm.mean():.2f} ± " in printed and f"{px.mean():.1f} ± " in printed
    assert f"AUC {100 * error['auc']:.1f} %" in printed
    assert "The confidence column" in printed and "peak normalised cross-correlation" in printed
    assert video_frames(out / "overlay.mp4") == 12
    rows = (out / "track.csv").read_text().splitlines()
    assert rows[0] == "frame,x,y,w,h,confidence,raw_confidence,status,error_px,error_mm" and len(rows) == 13
    assert float(rows[-1].split(",")[-1]) == pytest.approx(mm[-1], abs=2e-3)
    assert summary["tracker"] == "ncc" and summary["settings"]["kind"] == "ncc"


@pytest.mark.filterwarnings("ignore:.*no confidence calibration")
def test_track_with_a_model_reports_status_and_coasting(tmp_path, capsys, tiny_checkpoint):
    checkpoint = tiny_checkpoint
    write_sequence(tmp_path / "seq", frames=8)
    for flag, name in (([], "off"), (["--coast"], "on")):
        out = tmp_path / name
        assert main(["track", "--data", str(tmp_path / "seq"), "--checkpoint", str(checkpoint), "--out", str(out),
                     "--json", *flag]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["settings"]["coast"] is (name == "on")
        statuses = [line.split(",")[7] for line in (out / "track.csv").read_text().splitlines()[1:]]
        assert statuses[0] == "init" and set(statuses[1:]) <= {"tracking", "low", "coasting", "lost", "redetected"}
        assert ("coasting" in statuses) is (name == "on")     # untrained: low confidence everywhere
        assert summary["error"]["frames"] == 7 and math.isfinite(summary["error"]["auc"])
        assert video_frames(out / "overlay.mp4") == 8


def test_track_on_a_video_has_no_error_line(tmp_path, capsys):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (160, 100))
    texture = np.random.default_rng(1).integers(0, 255, (100, 160, 3), dtype=np.uint8)
    for _ in range(5):
        writer.write(texture)
    writer.release()
    out = tmp_path / "out"
    assert main(["track", "--data", str(path), "--tracker", "ncc", "--init-box", "60,40,12,12", "--out", str(out),
                 "--no-video"]) == 0
    printed = capsys.readouterr().out
    assert "against the ground truth" not in printed and json.loads((out / "summary.json").read_text())["error"] is None
    assert not (out / "overlay.mp4").exists()


@pytest.mark.filterwarnings("ignore:.*no confidence calibration")
def test_track_refuses_a_sparse_export_for_a_motion_model(tmp_path, capsys, tiny_checkpoint):
    checkpoint = tiny_checkpoint
    write_sequence(tmp_path / "seq", frames=9, frame_step=3)
    code = main(["track", "--data", str(tmp_path / "seq"), "--checkpoint", str(checkpoint), "--out", str(tmp_path / "o")])
    assert code != 0 and "motion prompt needs every frame" in capsys.readouterr().err
    assert main(["track", "--data", str(tmp_path / "seq"), "--tracker", "ncc", "--out", str(tmp_path / "n"),
                 "--no-video"]) == 0


def test_track_help_names_both_inputs_and_the_confidence():
    parser = build_parser()
    track = parser._subparsers._group_actions[0].choices["track"]
    text = track.format_help()
    assert "one sequence folder, or a video" in text and "The confidence column" in text
    assert "{mambaxctrack,ncc}" in text
