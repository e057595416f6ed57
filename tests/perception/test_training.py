"""Training: a tiny end-to-end train-then-eval on the quick preset, resume, and the torchrun/gloo path."""
import json
import os
import subprocess
import sys

import pytest

from needle.cli import main
from needle.errors import DataError
from needle.perception.checkpoint import load_model
from needle.perception.training.config import train_config

TINY = """preset = "lite"
epochs = {epochs}
batch_size = 8
sample_every = 1
samples_per_epoch = 48
val_samples = 16
threads = 1
"""


def tiny_config(tmp_path, epochs):
    path = tmp_path / f"tiny_{epochs}.toml"
    path.write_text(TINY.format(epochs=epochs))
    return path


def test_paper_recipe_is_the_papers():
    paper = train_config("paper")
    assert (paper.epochs, paper.batch_size, paper.lr, paper.backbone_lr, paper.lr_drop_epoch) == (350, 32, 3e-4, 3e-5, 200)
    assert paper.lr_drop_factor == 10 and paper.sample_every == 10 and paper.model_preset == "paper"


def test_train_then_eval_loss_goes_down(quick_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--data", str(quick_dataset), "--out", str(out), "--config", str(tiny_config(tmp_path, 4)),
                 "--quiet", "--seed", "1"]) == 0
    history = json.loads((out / "history.json").read_text())
    assert len(history) == 4
    assert history[-1]["train_loss"] < 0.7 * history[0]["train_loss"]
    assert {"val_loss", "val_centre_error_px"} <= set(history[-1])
    assert (out / "curves.png").stat().st_size > 0
    model, meta = load_model(out / "model.pt")
    assert meta["train_config"]["epochs"] == 4 and model.config.name == "lite"
    capsys.readouterr()
    assert main(["eval", "--data", str(quick_dataset), "--tracker", f"tiny={out / 'model.pt'}", "--tracker", "ncc",
                 "--out", str(tmp_path / "eval"), "--json"]) == 0
    scores = json.loads(capsys.readouterr().out)
    assert set(scores) == {"tiny", "ncc"} and scores["tiny"]["frames"] > 0

    # the ablation table: every checkpoint of a folder, named by variant, against the baseline row
    ablation = tmp_path / "ablation"
    ablation.mkdir()
    for name in ("baseline", "v2"):
        (ablation / f"{name}.pt").write_bytes((out / "model.pt").read_bytes())
    assert main(["eval", "--data", str(quick_dataset), "--ablation", str(ablation), "--max-sequences", "1",
                 "--out", str(tmp_path / "eval-ablation")]) == 0
    tables = (tmp_path / "eval-ablation" / "tables.txt").read_text()
    assert "Table III" in tables and "Baseline: MambaXCTrack" in tables and "v2: w/o CIS" in tables
    assert "(+0.0)" in tables          # same weights: no change against the baseline

    # resume continues from the saved epoch instead of starting again
    assert main(["train", "--data", str(quick_dataset), "--out", str(out), "--config", str(tiny_config(tmp_path, 5)),
                 "--resume", str(out / "last.pt"), "--quiet", "--seed", "1"]) == 0
    resumed = json.loads((out / "history.json").read_text())
    assert [e["epoch"] for e in resumed] == [1, 2, 3, 4, 5] and resumed[:4] == history


def test_resume_refuses_a_non_state_file(quick_dataset, tmp_path):
    bogus = tmp_path / "bogus.pt"
    bogus.write_bytes(b"\x00" * 64)
    with pytest.raises(DataError, match="training state"):
        from needle.perception.training.trainer import train
        train(train_config(str(tiny_config(tmp_path, 1))), quick_dataset, tmp_path / "o", resume=bogus,
              show_progress=False)


def test_torchrun_gloo_two_processes(quick_dataset, tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                           "--standalone", "-m", "needle.cli", "train", "--data", str(quick_dataset),
                           "--out", str(out), "--config", str(tiny_config(tmp_path, 1)), "--quiet"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    history = json.loads((out / "history.json").read_text())
    assert history[0]["world_size"] == 2
    assert history[0]["samples"] == 48          # the epoch's draw shared between the two ranks
    load_model(out / "model.pt")
