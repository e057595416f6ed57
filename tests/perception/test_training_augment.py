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


def test_zoom_takes_both_crops_wider_and_keeps_the_box_share(quick_dataset):
    """Zoom 2 (fixed): the box keeps its size in the crop, the crops show twice the image region (the
    image content at half the scale), and the template is zoomed with the search crop."""
    steady = dict(shift_fraction=0.0, scale_log_range=0.0, blur_probability=0.0, motion_noise_px=0.0)
    plain, zoomed = _samples(quick_dataset, **steady), _samples(quick_dataset, zoom_range=(2.0, 2.0), **steady)
    a, b = plain[3], zoomed[3]
    (xa, ya, wa, ha), (xb, yb, wb, hb) = a["box"].tolist(), b["box"].tolist()
    assert abs(wb - wa) < 1e-3 and abs(hb - ha) < 1e-3                       # the box's share is kept
    size = plain.model.search_size
    # the tip's offset from the crop's centre (its motion since the last frame) halves with the scale
    assert abs((xb + wb / 2 - size / 2) - (xa + wa / 2 - size / 2) / 2) < 1e-3
    assert float(b["scale"]) == pytest.approx(2.0 * float(a["scale"]))       # twice the image px per crop px
    half = torch.nn.functional.interpolate(a["search"][None], scale_factor=0.5, mode="area")[0]
    middle = b["search"][:, size // 4: size // 4 + size // 2, size // 4: size // 4 + size // 2]
    assert float((half - middle).abs().mean()) < 0.05                        # the same content at half scale
    assert not torch.equal(a["template"], b["template"])
    with pytest.raises(ValueError, match="zoom_range"):
        AugmentConfig(zoom_range=(0.5, 2.0))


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


def test_a_recipe_names_its_base_and_only_what_it_changes(tmp_path):
    from needle.errors import ConfigError

    (tmp_path / "base.toml").write_text('preset = "lite"\nthreads = 1\n[augment]\ngain_log_range = 0.3\nnoise_probability = 0.3\n')
    (tmp_path / "variant.toml").write_text('base = "base.toml"\nepochs = 3\n[augment]\nnoise_probability = 0.0\n')
    config = train_config(str(tmp_path / "variant.toml"))
    assert (config.epochs, config.threads) == (3, 1)
    assert (config.augment.gain_log_range, config.augment.noise_probability) == (0.3, 0.0)   # tables merge
    (tmp_path / "base.toml").write_text('base = "variant.toml"\n')
    with pytest.raises(ConfigError, match="cannot include each other"):
        train_config(str(tmp_path / "variant.toml"))
    (tmp_path / "odd.toml").write_text("base = 3\n")
    with pytest.raises(ConfigError, match="key 'base'"):
        train_config(str(tmp_path / "odd.toml"))
