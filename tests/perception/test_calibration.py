"""Confidence calibration: the fits, ECE and reliability data, storage in the checkpoint, the tracker's
use of it and `needle calibrate`."""
import json
import warnings

import numpy as np
import pytest
import torch

from needle.cli import main as cli_main
from needle.errors import DataError
from needle.perception.calibration import (IDENTITY, Calibration, correct_frames, expected_calibration_error,
                                           fit_isotonic, fit_platt, reliability_table)
from needle.perception.checkpoint import load_model, read_checkpoint, save_checkpoint, write_calibration
from needle.perception.tracker import Tracker, TrackerConfig


def overconfident(n, seed):
    """Raw scores whose true probability of being right is raw ** 3 (an overconfident model)."""
    rng = np.random.default_rng(seed)
    raw = rng.uniform(0, 1, n)
    return raw, rng.uniform(0, 1, n) < raw ** 3


def test_ece_and_reliability_table_by_hand():
    confidence = [0.8] * 10 + [0.15] * 10
    correct = [True] * 5 + [False] * 5 + [False] * 9 + [True]
    table = reliability_table(confidence, correct, bins=10)
    assert [row["count"] for row in table] == [0, 10, 0, 0, 0, 0, 0, 0, 10, 0]
    assert table[8]["accuracy"] == pytest.approx(0.5) and table[1]["accuracy"] == pytest.approx(0.1)
    # |0.5 - 0.8| and |0.1 - 0.15|, half the frames each
    assert expected_calibration_error(confidence, correct) == pytest.approx(0.5 * 0.3 + 0.5 * 0.05)
    assert expected_calibration_error([1.0, 1.0], [True, True]) == 0.0    # 1.0 falls in the last bin


@pytest.mark.parametrize("fit", [fit_isotonic, fit_platt])
def test_fits_are_monotone_and_calibrate_held_out_data(fit):
    raw, correct = overconfident(4000, seed=1)
    calibration = fit(raw, correct)
    grid = np.linspace(0, 1, 101)
    assert np.all(np.diff(calibration.apply(grid)) >= -1e-12)         # thresholds keep their order
    held_raw, held_correct = overconfident(4000, seed=2)               # measured on other draws
    before = expected_calibration_error(held_raw, held_correct)
    after = expected_calibration_error(calibration.apply(held_raw), held_correct)
    assert before > 0.15 and after < 0.04
    assert calibration.apply(0.5) == pytest.approx(0.125, abs=0.06)   # the true 0.5 ** 3


def test_isotonic_keeps_its_knots_few_and_json_round_trips():
    raw, correct = overconfident(20000, seed=3)
    calibration = fit_isotonic(raw, correct, fitted_on={"data": "synthetic"}, max_knots=32)
    assert 2 <= len(calibration.knots_raw) <= 32
    again = Calibration.from_json(json.loads(json.dumps(calibration.to_json())))
    assert again == calibration
    with pytest.raises(Exception, match="increasing"):
        Calibration(method="isotonic", knots_raw=(0.5, 0.2), knots_probability=(0.1, 0.2))


def test_correct_means_tip_within_a_millimetre():
    truth = [[100, 100, 20, 20]] * 3
    pred = [[100, 100, 20, 20], [103, 100, 20, 20], [104, 100, 20, 20]]      # centre off by 0, 3, 4 px
    assert correct_frames(pred, truth, (0.3, 0.3)).tolist() == [True, True, False]   # 0.9 mm ok, 1.2 mm not
    assert correct_frames(pred, truth, None).tolist() == [True, True, True]          # 4 px without spacing
    assert not correct_frames([[np.nan, 0, 1, 1]], [[0, 0, 1, 1]], (0.3, 0.3))[0]


def test_calibration_travels_in_the_checkpoint_and_weights_stay(tmp_path, tiny_checkpoint):
    path = save_checkpoint(tmp_path / "m.pt", load_model(tiny_checkpoint)[0], meta={"epochs": 2})
    with pytest.warns(UserWarning, match="no confidence calibration"):
        old = Tracker.from_checkpoint(path)
    assert old.calibration == IDENTITY
    calibration = Calibration(method="isotonic", knots_raw=(0.1, 0.4), knots_probability=(0.0, 0.9))
    out = write_calibration(path, tmp_path / "calibrated.pt", calibration)
    config_a, state_a, meta_a = read_checkpoint(path)
    config_b, state_b, meta_b = read_checkpoint(out)
    assert config_a == config_b and state_a.keys() == state_b.keys()
    assert all(torch.equal(state_a[k], state_b[k]) for k in state_a)
    assert meta_b["epochs"] == 2 and "calibration" not in meta_a
    with warnings.catch_warnings():
        warnings.simplefilter("error")                     # a calibrated checkpoint loads silently
        tracker = Tracker.from_checkpoint(out)
    assert tracker.calibration == calibration
    payload = torch.load(out, weights_only=True)           # still plain data
    broken = json.loads(payload["meta"])
    broken["calibration"] = {"method": "isotonic", "knots_raw": [0.5, 0.1], "knots_probability": [0, 1]}
    payload["meta"] = json.dumps(broken)
    torch.save(payload, tmp_path / "broken.pt")
    with pytest.raises(DataError, match="bad calibration"):
        Tracker.from_checkpoint(tmp_path / "broken.pt")


def test_tracker_thresholds_apply_to_the_calibrated_confidence(tiny_checkpoint):
    model, _ = load_model(tiny_checkpoint)
    raw = {"value": 0.3}
    model.decode = lambda maps: (torch.tensor([[28.0, 28.0, 8.0, 8.0]]), torch.tensor([raw["value"]]))
    image = np.random.default_rng(0).integers(0, 256, (120, 160), dtype=np.uint8)
    calibration = Calibration(method="isotonic", knots_raw=(0.1, 0.25, 0.35), knots_probability=(0.0, 0.2, 0.9))
    tracker = Tracker(model, TrackerConfig(low_confidence=0.5, redetect=False), calibration)
    tracker.init(image, (60, 50, 12, 12))
    observation = tracker.track(image)
    assert observation.raw_confidence == pytest.approx(0.3)
    assert observation.confidence == pytest.approx(0.55) and observation.status == "tracking"
    raw["value"] = 0.2                                  # calibrated 0.133: low, although raw 0.2 > 0.133
    observation = tracker.track(image)
    assert observation.confidence == pytest.approx(0.2 * 0.1 / 0.15)
    assert observation.status == "low"


def _tiny_dataset(root):
    from needle.perception.datasets.got10k import SequenceWriter, write_lists

    rng = np.random.default_rng(0)
    for name in ("a", "b"):
        with SequenceWriter(root / name, meta={"fps": 30, "mm_per_px": [0.3, 0.3]}, image_format="png") as writer:
            for k in range(8):
                image = rng.integers(0, 60, (96, 128), dtype=np.uint8)
                image[40:52, 30 + 2 * k:42 + 2 * k] = 230            # a bright blob that moves
                writer.add((30 + 2 * k, 40, 12, 12), False, image)
    write_lists(root, {"val": ["a"], "test": ["b"]})


def test_calibrate_command_fits_and_measures(tmp_path, capsys, tiny_checkpoint):
    _tiny_dataset(tmp_path / "data")
    checkpoint = tiny_checkpoint
    out = tmp_path / "calibrated.pt"
    assert cli_main(["calibrate", "--checkpoint", str(checkpoint), "--data", str(tmp_path / "data"), "--out", str(out),
                     "--probe-every", "1", "--json"]) == 0
    fitted = json.loads(capsys.readouterr().out)
    assert fitted["fitted_here"] and fitted["data"].endswith("(val split)")
    assert fitted["frames"]["streaming"] == 7 and fitted["frames"]["probe"] == 7
    _, _, meta = read_checkpoint(out)
    assert meta["calibration"]["method"] == "isotonic" and meta["calibration"]["fitted_on"]["frames"] == 14
    assert cli_main(["calibrate", "--checkpoint", str(out), "--data", str(tmp_path / "data"),
                     "--report", str(tmp_path / "report")]) == 0
    text = capsys.readouterr().out
    assert "measured on" in text and "(test split)" in text and "ECE raw" in text
    report = json.loads((tmp_path / "report" / "calibration.json").read_text())
    assert report["calibration"] == "isotonic" and not report["fitted_here"]
    assert (tmp_path / "report" / "reliability.png").stat().st_size > 0


def test_training_ends_by_calibrating_its_model_on_the_validation_split(tmp_path, tiny_checkpoint):
    from needle.perception.datasets.got10k import load_dataset
    from needle.perception.training.config import train_config
    from needle.perception.training.trainer import calibrate_run

    _tiny_dataset(tmp_path / "data")
    run = tmp_path / "run"
    checkpoint = save_checkpoint(run / "model.pt", load_model(tiny_checkpoint)[0], meta={"epoch": 3})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                      # a random model may be wrong on every frame
        figures = calibrate_run(checkpoint, load_dataset(tmp_path / "data", "val"), train_config("lite"),
                                tmp_path / "data", seed=0, show_progress=False)
    assert set(figures) == {"val_ece_raw", "val_ece_calibrated"}
    _, _, meta = read_checkpoint(checkpoint)
    assert meta["epoch"] == 3 and meta["calibration"]["method"] == "isotonic"
    assert meta["calibration"]["fitted_on"]["data"].endswith("(val split)")
    assert json.loads((run / "calibration.json").read_text())["frames"]["all"] == 7 + 3   # streaming + probes


def test_calibrate_command_refuses_a_bad_out_before_any_work(tmp_path, capsys, tiny_checkpoint):
    _tiny_dataset(tmp_path / "data")
    taken = tmp_path / "taken.pt"
    taken.write_bytes(b"recorded")
    for out, message in ((tmp_path, "is a folder"), (taken, "file exists")):
        assert cli_main(["calibrate", "--checkpoint", str(tiny_checkpoint), "--data", str(tmp_path / "data"),
                         "--out", str(out)]) != 0
        error = capsys.readouterr().err
        assert message in error and len(error.strip().splitlines()) == 1
    assert taken.read_bytes() == b"recorded"
