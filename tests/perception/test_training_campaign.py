"""Training campaigns: which runs are finished, resumed or started, and the evaluation of the finished."""
import json

import pytest

from needle.errors import UserError
from needle.perception.training import campaign as campaigns

TINY = """preset = "lite"
epochs = {epochs}
batch_size = 8
sample_every = 1
samples_per_epoch = 16
val_samples = 8
threads = 1
calibrate = {calibrate}
calibration_frames = 4
"""


def _campaign(tmp_path, data, epochs=2, calibrate="false", runs=("a", "b"), load=True):
    (tmp_path / "tiny.toml").write_text(TINY.format(epochs=epochs, calibrate=calibrate))
    body = f'data = "{data}"\nout = "{tmp_path / "runs"}"\nresults = "{tmp_path / "results"}"\nparallel = 2\n'
    for seed, name in enumerate(runs):
        body += f'\n[[run]]\nname = "{name}"\nrecipe = "tiny.toml"\nseed = {seed}\n'
    body += f'\n[[test]]\nname = "quick"\ndata = "{data}"\n'
    path = tmp_path / "campaign.toml"
    path.write_text(body)
    return path, campaigns.load_campaign(path) if load else None


def test_state_follows_the_run_folder(tmp_path):
    path, campaign = _campaign(tmp_path, "data/none", epochs=3, calibrate="true")
    run = campaign.run[0]
    folder = tmp_path / "runs" / "a"
    state = campaigns.run_state(path, campaign, run)
    assert (state.finished, state.resumable, state.epochs) == (False, False, 3)
    assert "--resume" not in campaigns.train_command(path, campaign, state)

    folder.mkdir(parents=True)
    (folder / "history.json").write_text(json.dumps([{"epoch": 1}, {"epoch": 2}]))
    (folder / "last.pt").write_bytes(b"state")
    state = campaigns.run_state(path, campaign, run)
    assert (state.epochs_done, state.finished, state.resumable) == (2, False, True)
    command = campaigns.train_command(path, campaign, state)
    assert command[command.index("--resume") + 1] == str(folder / "last.pt")
    assert command[command.index("--config") + 1] == str(tmp_path / "tiny.toml")   # relative to the campaign file

    # every epoch done but not yet calibrated: still to finish (resume calibrates)
    (folder / "history.json").write_text(json.dumps([{"epoch": e} for e in (1, 2, 3)]))
    assert not campaigns.run_state(path, campaign, run).finished
    (folder / "calibration.json").write_text("{}")
    assert campaigns.run_state(path, campaign, run).finished

    # files but nothing to resume from: refused instead of overwritten
    other = tmp_path / "runs" / "b"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="no last.pt"):
        campaigns.train_command(path, campaign, campaigns.run_state(path, campaign, campaign.run[1]))


def test_duplicate_run_names_and_bad_names_are_refused(tmp_path):
    path, _ = _campaign(tmp_path, "data/none", runs=("a", "a"), load=False)
    with pytest.raises(UserError, match="unique"):
        campaigns.load_campaign(path)
    path, _ = _campaign(tmp_path, "data/none", runs=("../escape",), load=False)
    with pytest.raises(UserError):
        campaigns.load_campaign(path)


def test_a_campaign_trains_what_is_missing_once_and_evaluates_the_finished(quick_dataset, tmp_path, capsys):
    path, campaign = _campaign(tmp_path, quick_dataset, epochs=1, runs=("a",))
    assert campaigns.train_all(path, campaign, poll_s=0.2) == 0
    state = campaigns.run_state(path, campaign, campaign.run[0])
    assert state.finished and (state.folder / "model.pt").is_file()
    capsys.readouterr()
    assert campaigns.train_all(path, campaign, poll_s=0.2) == 0      # nothing left: nothing started
    assert "train a" not in capsys.readouterr().out
    (command,) = campaigns.eval_commands(path, campaign)
    assert command[0] == "eval"
    assert f"a={state.folder / 'model.pt'}" in command and "ncc" in command
    assert command[command.index("--out") + 1] == str(tmp_path / "results" / "quick")


def test_an_ablation_campaign_evaluates_a_folder_of_variant_links(tmp_path):
    path, _ = _campaign(tmp_path, "data/none", epochs=1, runs=("baseline", "v3"), load=False)
    path.write_text(path.read_text().replace("parallel = 2\n", "parallel = 2\nablation = true\n"))
    campaign = campaigns.load_campaign(path)
    for name in ("baseline", "v3"):
        folder = tmp_path / "runs" / name
        folder.mkdir(parents=True)
        (folder / "history.json").write_text(json.dumps([{"epoch": 1}]))
        (folder / "model.pt").write_bytes(name.encode())
    (command,) = campaigns.eval_commands(path, campaign)
    links = tmp_path / "results" / "checkpoints"
    assert command[command.index("--ablation") + 1] == str(links) and "--tracker" not in command
    assert sorted(p.name for p in links.glob("*.pt")) == ["baseline.pt", "v3.pt"]
    assert (links / "v3.pt").read_bytes() == b"v3"


def test_a_campaign_passes_its_tracker_settings_to_every_evaluation(tmp_path):
    path, _ = _campaign(tmp_path, "data/none", epochs=1, runs=("a",), load=False)
    (tmp_path / "settings.toml").write_text("redetect_reach_boxes = 2.0\n")
    path.write_text(path.read_text().replace("parallel = 2\n", 'parallel = 2\ntracker_config = "settings.toml"\n'))
    campaign = campaigns.load_campaign(path)
    folder = tmp_path / "runs" / "a"
    folder.mkdir(parents=True)
    (folder / "history.json").write_text(json.dumps([{"epoch": 1}]))
    (command,) = campaigns.eval_commands(path, campaign)
    assert command[command.index("--tracker-config") + 1] == str(tmp_path / "settings.toml")


CAMPAIGNS = sorted((campaigns.Path(campaigns.__file__).parent / "campaigns").glob("*.toml"))


@pytest.mark.parametrize("path", CAMPAIGNS, ids=[p.name for p in CAMPAIGNS])
def test_the_shipped_campaigns_load_and_name_existing_recipes(path):
    campaign = campaigns.load_campaign(path)
    for run in campaign.run:
        state = campaigns.run_state(path, campaign, run)     # parses the recipe
        assert state.epochs >= 1
    if campaign.tracker_config:
        assert campaigns._resolve(path.parent, campaign.tracker_config).is_file()
