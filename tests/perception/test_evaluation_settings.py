"""How `needle eval` runs the learned trackers, and that it says so: coasting off unless --coast (in
metrics.json, the tables and the ablation path), calibration figures per tracker, sparse exports refused
for a motion model."""
import json

import numpy as np
import pytest

from needle.cli import main
from needle.perception.datasets.got10k import SequenceWriter


def write_dataset(root, frames=12, frame_step=1):
    rng = np.random.default_rng(0)
    for name in ("a", "b"):
        with SequenceWriter(root / name, meta={"fps": 30, "mm_per_px": [0.3, 0.3], "medium": "phantom",
                                               "case": "in_plane_static"},
                            frame_step=frame_step, image_format="png") as writer:
            for k in range(frames):
                image = rng.integers(0, 256, (90, 120), dtype=np.uint8) if k % frame_step == 0 else None
                writer.add((50 + k, 40, 12, 12), False, image)
    (root / "list.txt").write_text("a\nb\n")


def run_eval(tmp_path, capsys, *extra, name="out"):
    out = tmp_path / name
    assert main(["eval", "--data", str(tmp_path / "data"), "--out", str(out), "--json", *extra]) == 0
    capsys.readouterr()
    return out, json.loads((out / "metrics.json").read_text())


def statuses(out, tracker):
    lines = []
    for path in sorted((out / "results" / "GOT-10k" / tracker).rglob("*_status.value")):
        lines += path.read_text().splitlines()[1:]
    return set(lines)


@pytest.mark.filterwarnings("ignore:.*no confidence calibration")
def test_coasting_is_off_by_default_and_recorded(tmp_path, capsys, tiny_checkpoint):
    write_dataset(tmp_path / "data")
    out, metrics = run_eval(tmp_path, capsys, "--tracker", f"tiny={tiny_checkpoint}", "--tracker", "ncc")
    tiny = metrics["trackers"]["tiny"]
    assert metrics["info"]["coast"] is False and tiny["settings"]["coast"] is False
    assert metrics["trackers"]["ncc"]["settings"]["coast"] is None          # NCC has no coasting at all
    assert "coasting" not in statuses(out, "tiny") and "coasting" not in tiny["statuses"]
    assert "tiny: coasting off (--coast turns it on)" in (out / "tables.txt").read_text()

    out, metrics = run_eval(tmp_path, capsys, "--tracker", f"tiny={tiny_checkpoint}", "--coast", name="coast")
    tiny = metrics["trackers"]["tiny"]
    assert metrics["info"]["coast"] is True and tiny["settings"]["coast"] is True
    assert "coasting" in statuses(out, "tiny") and tiny["statuses"]["coasting"]["frames"] > 0
    assert "tiny: coasting ON (--coast)" in (out / "tables.txt").read_text()


@pytest.mark.filterwarnings("ignore:.*no confidence calibration")
def test_redetection_is_on_by_default_and_no_redetect_turns_it_off(tmp_path, capsys, tiny_checkpoint):
    write_dataset(tmp_path / "data", frames=20)
    out, metrics = run_eval(tmp_path, capsys, "--tracker", f"tiny={tiny_checkpoint}")
    assert metrics["info"]["redetect"] is True and metrics["trackers"]["tiny"]["settings"]["redetect"] is True
    assert "tiny: coasting off (--coast turns it on), re-detection on" in (out / "tables.txt").read_text()

    out, metrics = run_eval(tmp_path, capsys, "--tracker", f"tiny={tiny_checkpoint}", "--no-redetect", name="off")
    assert metrics["info"]["redetect"] is False and metrics["trackers"]["tiny"]["settings"]["redetect"] is False
    assert "redetected" not in statuses(out, "tiny")
    assert "re-detection off" in (out / "tables.txt").read_text()


@pytest.mark.filterwarnings("ignore:.*no confidence calibration")
def test_ablation_records_the_coasting_setting(tmp_path, capsys, tiny_checkpoint):
    write_dataset(tmp_path / "data", frames=5)
    folder = tmp_path / "ablation"
    folder.mkdir()
    (folder / "baseline.pt").write_bytes(tiny_checkpoint.read_bytes())
    out, metrics = run_eval(tmp_path, capsys, "--ablation", str(folder))
    assert metrics["trackers"]["baseline"]["settings"]["coast"] is False
    tables = (out / "tables.txt").read_text()
    assert tables.startswith("Settings: baseline: coasting off") and "Table III" in tables
    out, metrics = run_eval(tmp_path, capsys, "--ablation", str(folder), "--coast", name="coast")
    assert metrics["trackers"]["baseline"]["settings"]["coast"] is True


@pytest.mark.filterwarnings("ignore:.*no confidence calibration")
def test_calibration_figures_per_tracker(tmp_path, capsys, tiny_checkpoint):
    write_dataset(tmp_path / "data", frames=6)
    out, metrics = run_eval(tmp_path, capsys, "--tracker", f"tiny={tiny_checkpoint}", "--tracker", "ncc")
    tiny, ncc = metrics["trackers"]["tiny"]["confidence"], metrics["trackers"]["ncc"]["confidence"]
    assert "within 1 mm" in tiny["definition"] and tiny["frames"] == 2 * 5
    assert tiny["ece_raw"] == pytest.approx(tiny["ece"]) and tiny["confidence_is_raw"] is True   # uncalibrated
    assert ncc["ece_raw"] is None and 0 <= ncc["ece"] <= 1
    # ECE from the reliability table: frame-weighted |accuracy - confidence|
    rows = [r for r in ncc["reliability"] if r["count"]]
    assert ncc["ece"] == pytest.approx(sum(r["count"] * abs(r["accuracy"] - r["mean_confidence"]) for r in rows)
                                       / sum(r["count"] for r in rows))
    assert (out / "reliability.png").stat().st_size > 0


@pytest.mark.filterwarnings("ignore:.*no confidence calibration")
def test_sparse_export_is_refused_for_a_motion_model(tmp_path, capsys, tiny_checkpoint):
    write_dataset(tmp_path / "data", frames=9, frame_step=3)
    code = main(["eval", "--data", str(tmp_path / "data"), "--tracker", f"tiny={tiny_checkpoint}",
                 "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code != 0 and "motion prompt needs every frame" in err and len(err.strip().splitlines()) <= 3
    assert not (tmp_path / "out").exists()             # refused before anything is written
    assert main(["eval", "--data", str(tmp_path / "data"), "--tracker", "ncc", "--out", str(tmp_path / "ncc"),
                 "--json"]) == 0                       # NCC has no motion prompt: fine


@pytest.mark.filterwarnings("ignore:.*no confidence calibration")
def test_a_tracker_config_file_sets_the_learned_trackers_and_is_recorded(tmp_path, capsys, tiny_checkpoint):
    write_dataset(tmp_path / "data", frames=8)
    settings = tmp_path / "reach.toml"
    settings.write_text("redetect_reach_boxes = 2.0\nredetect_reach_boxes_per_s = 1.5\n")
    out, metrics = run_eval(tmp_path, capsys, "--tracker", f"tiny={tiny_checkpoint}", "--tracker-config", str(settings))
    assert metrics["info"]["tracker_config"]["redetect_reach_boxes"] == 2.0
    assert metrics["trackers"]["tiny"]["settings"]["redetect_reach_boxes_per_s"] == 1.5
    assert "within 2 box sides of the last trusted tip + 1.5 per second" in (out / "tables.txt").read_text()

    settings.write_text("redetect_reach_boxes = -1\n")
    assert main(["eval", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "bad"), "--tracker-config",
                 str(settings)]) == 2
    err = capsys.readouterr().err.strip()
    assert "redetect_reach_boxes" in err and len(err.splitlines()) == 1 and not (tmp_path / "bad").exists()
