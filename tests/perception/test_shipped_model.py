"""The shipped model: present, loadable without code execution, documented, and it tracks."""
import json

from needle.perception.checkpoint import read_checkpoint
from needle.perception.datasets.got10k import load_dataset
from needle.perception.evaluation.runner import run_sequence
from needle.perception.evaluation.metrics import score
from needle.perception.shipped import CHECKPOINT_DIR, default_checkpoint
from needle.perception.tracker import Tracker


def test_shipped_checkpoint_is_small_documented_and_loads():
    path = default_checkpoint()
    assert path.is_file(), "perception/checkpoints/lite.pt must ship with the package"
    assert path.stat().st_size < 20 * 2 ** 20
    config, _, meta = read_checkpoint(path)
    assert config.name == "lite" and meta["train_config"]["preset"] == "lite"
    card = (CHECKPOINT_DIR / "MODEL_CARD.md").read_text()
    assert "needle train" in card and "needle synth" in card


def test_shipped_model_tracks_a_simulated_sequence(quick_dataset):
    sequences = load_dataset(quick_dataset)
    scores = []
    for sequence in sequences:
        run = run_sequence(Tracker.from_checkpoint(default_checkpoint()), sequence)
        # scored where the tip is visible: the tracker does not coast by default, so on shadowed frames
        # its box is the model's guess (the tracker says so with a low confidence)
        keep = [i > 0 and not sequence.absent[i] for i in range(len(sequence))]
        scores.append(score(run.boxes, sequence.boxes, sequence.mm_per_px, mask=keep))
    mean_error_mm = sum(s.tip_error_mm_mean for s in scores) / len(scores)
    assert mean_error_mm < 2.0, json.dumps([s.summary() for s in scores])
    assert min(s.precision for s in scores) > 0.8
