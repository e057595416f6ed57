"""Robustness augmentations of the training samples: absent crops miss the tip and train no box,
photometric jitter changes the crop's grey levels only, and the experiment recipes validate."""
from pathlib import Path

import numpy as np
import pytest
import torch

from needle.perception.datasets.got10k import load_dataset
from needle.perception.model.config import preset
from needle.perception.model.loss import tracking_loss
from needle.perception.model.prediction_head import head_targets
from needle.perception.training.config import train_config
from needle.perception.training.samples import AugmentConfig, TrackingSamples, photometric

EXPERIMENTS = Path(__file__).resolve().parents[2] / "perception" / "training" / "experiments"


def _samples(dataset, **augment):
    sequences = load_dataset(dataset)
    return TrackingSamples(sequences, preset("lite"), augment=AugmentConfig(**augment), sample_every=1, seed=3)


def test_absent_crops_miss_the_tip_and_present_ones_hold_it(quick_dataset):
    samples = _samples(quick_dataset, absent_probability=1.0)
    size = samples.model.search_size
    for index in range(0, len(samples), max(1, len(samples) // 25)):
        item = samples[index]
        assert not bool(item["present"])
        x, y, w, h = item["box"].tolist()
        centre = np.array([x + w / 2, y + h / 2])
        assert not (np.all(centre >= 0) and np.all(centre <= size)), (index, centre)   # outside the crop
    held = _samples(quick_dataset, absent_probability=0.0)
    for index in range(0, len(held), max(1, len(held) // 25)):
        item = held[index]
        x, y, w, h = item["box"].tolist()
        assert bool(item["present"]) and 0 <= x + w / 2 <= size and 0 <= y + h / 2 <= size


def test_absent_samples_train_no_box_and_a_zero_score():
    boxes = torch.tensor([[50.0, 50.0, 10.0, 10.0], [50.0, 50.0, 10.0, 10.0]])
    present = torch.tensor([True, False])
    visible = torch.tensor([True, True])
    targets = head_targets(boxes, 128, 16, visible=visible & present)
    assert targets["score"][0].max() == 1.0 and targets["score"][1].max() == 0.0
    maps = {"score": torch.zeros(2, 1, 16, 16), "size": torch.rand(2, 2, 16, 16), "offset": torch.rand(2, 2, 16, 16)}
    masked = tracking_loss(maps, targets, 128, visible=visible, box_on_invisible=True, box_mask=present)
    # changing the absent sample's box head changes nothing; changing the present one's does
    maps_absent = {**maps, "size": maps["size"].clone()}
    maps_absent["size"][1] += 0.3
    assert torch.allclose(tracking_loss(maps_absent, targets, 128, visible=visible, box_on_invisible=True,
                                        box_mask=present)["total"], masked["total"])
    maps_present = {**maps, "size": maps["size"].clone()}
    maps_present["size"][0] += 0.3
    assert not torch.allclose(tracking_loss(maps_present, targets, 128, visible=visible, box_on_invisible=True,
                                            box_mask=present)["total"], masked["total"])


def test_photometric_jitter_is_identity_when_off_and_keeps_the_layout_when_on():
    rng = np.random.default_rng(0)
    crop = rng.integers(0, 256, (64, 64), dtype=np.uint8)
    assert photometric(crop, AugmentConfig(), np.random.default_rng(1)) is crop
    jittered = photometric(crop, AugmentConfig(gain_log_range=0.3, gamma_log_range=0.4, noise_probability=1.0),
                           np.random.default_rng(1))
    assert jittered.dtype == np.uint8 and jittered.shape == crop.shape
    assert not np.array_equal(jittered, crop)
    # a monotone display change: bright stays brighter than dark on average
    assert jittered[crop > 200].mean() > jittered[crop < 50].mean()


@pytest.mark.parametrize("name", sorted(p.name for p in EXPERIMENTS.glob("*.toml")))
def test_experiment_recipes_validate(name):
    config = train_config(str(EXPERIMENTS / name))
    assert config.preset == "lite" and config.threads == 1


def test_the_per_submap_experiment_trains_the_old_layout_and_the_others_the_global_scan():
    from needle.perception.training.trainer import model_config_of

    assert model_config_of(train_config(str(EXPERIMENTS / "randomised-per-submap.toml"))).xcorr_scan == "per_submap"
    assert model_config_of(train_config(str(EXPERIMENTS / "randomised-robust.toml"))).xcorr_scan == "global"
