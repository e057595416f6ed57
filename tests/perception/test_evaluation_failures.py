"""The failure-case sheet: reads needle eval's prediction files, picks the worst frames spread over
sequences and time, and draws them."""
import cv2
import numpy as np
import pytest

from needle.cli import main
from needle.errors import UserError
from needle.perception.datasets.got10k import load_dataset
from needle.perception.evaluation import failures


@pytest.fixture(scope="module")
def ncc_eval(quick_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("ncc_eval")
    assert main(["eval", "--data", str(quick_dataset), "--tracker", "ncc", "--out", str(out)]) == 0
    return out


def test_worst_frames_are_picked_one_per_sequence_first_then_spread(quick_dataset, ncc_eval):
    sequences = failures.evaluated(ncc_eval, "ncc", load_dataset(quick_dataset))
    picked = failures.pick_failures(ncc_eval, "ncc", sequences, count=len(sequences) + 3, spacing=5)
    assert len({f.sequence.name for f in picked}) == len(sequences)   # every sequence shows up
    for failure in picked:
        boxes, _, _ = failures.load_run(ncc_eval, "ncc", failure.sequence)
        errors = failures.tip_errors_mm(failure.sequence, boxes)
        assert failure.frame > 0 and failure.error_mm == pytest.approx(errors[failure.frame])
    for name in {f.sequence.name for f in picked}:
        frames = sorted(f.frame for f in picked if f.sequence.name == name)
        assert all(b - a >= 5 for a, b in zip(frames, frames[1:]))
    # the largest error of all is the first panel
    worst = max(float(failures.tip_errors_mm(s, failures.load_run(ncc_eval, "ncc", s)[0])[1:].max()) for s in sequences)
    assert picked[0].error_mm == pytest.approx(worst)


def test_the_sheet_is_written_and_a_missing_tracker_is_a_clear_error(quick_dataset, ncc_eval, tmp_path, capsys):
    out = tmp_path / "failures.png"
    assert failures.main(["--data", str(quick_dataset), "--results", str(ncc_eval), "--tracker", "ncc",
                          "--out", str(out), "--count", "4"]) == 0
    sheet = cv2.imread(str(out))
    assert sheet is not None and sheet.shape[1] == 4 * 320 and np.ptp(sheet) > 0
    with pytest.raises(UserError, match="no predictions of tracker 'nobody'"):
        failures.evaluated(ncc_eval, "nobody", load_dataset(quick_dataset))
