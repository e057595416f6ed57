"""Streaming tracker, checkpoints and `needle track`."""
import json
import math
import zipfile

import numpy as np
import pytest
import torch

from needle.cli import main as cli_main
from needle.types import Frame, TipObservation
from needle.errors import DataError, UserError
from needle.geometry import ImageGeometry
from needle.perception.checkpoint import load_model, read_checkpoint, save_checkpoint
from needle.perception.model import MotionQueue, build_model, descriptor_from_boxes, preset
from needle.perception.tracker import Tracker, TrackerConfig, crop

TINY = dict(search_size=64, template_size=32, dim=8, heads=1, state=4, motion_length=6, motion_token_stride=2,
            head_channels=8, lite_widths=(4, 8, 8))


def tiny_model(seed=0, **extra):
    torch.manual_seed(seed)
    return build_model(preset("lite", **{**TINY, **extra})).eval()


def speckle(seed=0, height=120, width=160):
    return np.random.default_rng(seed).integers(0, 256, (height, width), dtype=np.uint8)


def frame(image, t, index=-1):
    return Frame(image=image, t_acquired=t, geometry=ImageGeometry(width_px=image.shape[1], height_px=image.shape[0]),
                 index=index)


def test_crop_uses_continuous_pixel_coordinates():
    image = np.zeros((50, 60), np.uint8)
    image[20, 30] = 255                                    # pixel centre at continuous (30.5, 20.5)
    patch = crop(image, (30.5, 20.5), 9.0, 9)              # scale 1: the bright pixel is the centre pixel
    assert np.unravel_index(patch.argmax(), patch.shape) == (4, 4) and patch[4, 4] == 255
    big = crop(image, (30.5, 20.5), 10.0, 40)              # x4 upsampling keeps it centred
    weights = big.astype(float)
    grid = np.arange(40) + 0.5                             # continuous coordinates of the crop pixels
    assert (weights.sum(1) * grid).sum() / weights.sum() == pytest.approx(20.0, abs=1e-3)   # row centroid
    assert (weights.sum(0) * grid).sum() / weights.sum() == pytest.approx(20.0, abs=1e-3)   # column centroid
    outside = crop(image, (-100.0, -100.0), 10.0, 8)
    assert outside.max() == 0                              # beyond the field of view is black


def test_motion_queue_displacements_zero_padded_fifo():
    queue = MotionQueue(4)
    queue.reset((10, 20, 5, 5))
    assert np.array_equal(queue.descriptor(), np.zeros((4, 2)))
    for k in range(1, 7):
        queue.push((10 + k, 20 - 2 * k, 5, 5))
    desc = queue.descriptor()
    assert desc.shape == (4, 2) and np.allclose(desc, [[1, -2]] * 4)
    queue.reset((0, 0, 1, 1))
    queue.push((3, 4, 1, 1))
    assert np.allclose(queue.descriptor(), [[0, 0], [0, 0], [0, 0], [3, 4]])     # newest last
    absolute = MotionQueue(3, "absolute")
    absolute.reset((7, 8, 1, 1))
    absolute.push((9, 10, 1, 1))
    assert np.allclose(absolute.descriptor(), [[7, 8], [7, 8], [9, 10]])
    assert MotionQueue(3, "none").descriptor().shape == (0, 2)
    boxes = np.array([[0, 0, 1, 1], [1, 0, 1, 1], [3, 1, 1, 1]], float)
    assert np.allclose(descriptor_from_boxes(boxes, 3), [[0, 0], [1, 0], [2, 1]])


def test_tracker_streams_observations_and_feeds_its_own_motion():
    tracker = Tracker(tiny_model(), TrackerConfig(low_confidence=0.0))     # every frame trusted
    with pytest.raises(UserError, match="init"):
        tracker.track(frame(speckle(), 0.0))
    tracker.init(frame(speckle(0), 0.0), (70, 50, 12, 10))
    observations = [tracker.track(frame(speckle(k), k / 30, index=k)) for k in range(1, 5)]
    for k, obs in enumerate(observations, start=1):
        assert isinstance(obs, TipObservation)
        assert obs.t_acquired == pytest.approx(k / 30) and obs.frame_index == k
        assert 0.0 <= obs.confidence <= 1.0 and obs.latency > 0
        assert all(math.isfinite(v) for v in obs.box) and obs.box[2] > 0 and obs.box[3] > 0
    corners = [(70, 50)] + [o.box[:2] for o in observations]
    expected = np.zeros((6, 2), np.float32)
    expected[-4:] = np.diff(np.array(corners, np.float32), axis=0)
    np.testing.assert_allclose(tracker.queue.descriptor(), expected, rtol=1e-5, atol=1e-4)
    with pytest.raises(UserError, match="w, h > 0"):
        tracker.init(speckle(), (1, 1, 0, 5))


def test_tracker_maps_crop_boxes_back_to_image_pixels():
    """Rig the decoder: a box at the crop centre keeps the tip still; a crop offset of d px moves it by
    d * (search region side / search_size) image px."""
    model = tiny_model()
    tracker = Tracker(model, TrackerConfig(search_factor=4.0, min_search_px=1.0))
    size = model.config.search_size
    shift = {"dx": 0.0}

    def fake_decode(maps):
        cx = size / 2 + shift["dx"]
        return torch.tensor([[cx - 4, size / 2 - 4, 8.0, 8.0]]), torch.tensor([0.7])

    model.decode = fake_decode
    tracker.init(speckle(), (40, 30, 16, 16))              # centre (48, 38), region side 4 * 16 = 64 px
    obs = tracker.track(speckle(1))
    assert obs.tip == pytest.approx((48.0, 38.0)) and obs.confidence == pytest.approx(0.7)
    assert obs.box[2] == pytest.approx(8.0 * 64 / size)
    shift["dx"] = 10.0
    obs = tracker.track(speckle(2))
    assert obs.tip == pytest.approx((48.0 + 10.0 * 64 / size, 38.0))


def test_tracker_accepts_plain_arrays_and_colour_images():
    tracker = Tracker(tiny_model(), TrackerConfig())
    colour = np.stack([speckle()] * 3, axis=2)
    tracker.init(colour, (10, 10, 8, 8))
    assert tracker.track(speckle(3)).t_acquired == 0.0


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path):
    model = tiny_model(seed=5)
    with torch.no_grad():            # make BN statistics non-trivial so they must be saved too
        model.predict.score[1].running_mean.uniform_(-1, 1)
    path = save_checkpoint(tmp_path / "m.pt", model, meta={"epochs": 3})
    loaded, meta = load_model(path)
    assert meta == {"epochs": 3} and loaded.config == model.config
    gen = torch.Generator().manual_seed(0)
    args = (torch.rand(1, 1, 32, 32, generator=gen), torch.rand(1, 1, 64, 64, generator=gen), torch.randn(1, 6, 2))
    with torch.no_grad():
        for key, value in model(*args).items():
            assert torch.equal(loaded(*args)[key], value)
    a, b = Tracker(model), Tracker.from_checkpoint(path)
    for tracker in (a, b):
        tracker.init(speckle(), (50, 40, 10, 10))
    for k in range(1, 4):
        assert a.track(speckle(k)).box == b.track(speckle(k)).box


def test_checkpoint_loads_without_executing_pickled_code(tmp_path):
    """weights_only loading: a file whose pickle asks for arbitrary objects is refused."""
    path = tmp_path / "evil.pt"
    torch.save({"format": "needle-mambaxctrack", "payload": Tracker}, path)   # a class = code reference
    with pytest.raises(DataError, match="weights-only"):
        read_checkpoint(path)


def test_truncated_wrong_and_foreign_checkpoints_are_refused(tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", tiny_model())
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(DataError, match="truncated"):
        load_model(truncated)
    # weights of one architecture under the config of another
    config, state, _ = read_checkpoint(path)
    other = tiny_model(dim=16)
    torch.save({"format": "needle-mambaxctrack", "version": 1, "config": other.config.model_dump_json(),
                "meta": "{}", "state_dict": state}, tmp_path / "wrong.pt")
    with pytest.raises(DataError, match="do not fit"):
        load_model(tmp_path / "wrong.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(DataError, match="format tag"):
        load_model(tmp_path / "foreign.pt")
    (tmp_path / "text.pt").write_text("not a checkpoint")
    with pytest.raises(DataError):
        load_model(tmp_path / "text.pt")
    with pytest.raises(DataError, match="not found"):
        load_model(tmp_path / "missing.pt")
    assert zipfile.is_zipfile(path)           # the format is torch's zip container


def _write_sequence(folder, frames=5):
    from needle.perception.datasets.got10k import SequenceWriter
    with SequenceWriter(folder, meta={"fps": 30, "mm_per_px": [0.3, 0.3]}, image_format="png") as writer:
        for k in range(frames):
            writer.add((60 + k, 40, 12, 12), False, speckle(k))


def test_track_command_on_a_sequence_writes_boxes(tmp_path, capsys):
    _write_sequence(tmp_path / "seq")
    model = tiny_model()
    checkpoint = save_checkpoint(tmp_path / "m.pt", model)
    out = tmp_path / "out"
    assert cli_main(["track", "--data", str(tmp_path / "seq"), "--checkpoint", str(checkpoint), "--out", str(out),
                     "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 5
    lines = (out / "boxes.txt").read_text().splitlines()
    assert len(lines) == 5 and lines[0] == "60.000,40.000,12.000,12.000"
    assert len((out / "confidence.txt").read_text().splitlines()) == 5


def test_track_command_errors_are_one_line(tmp_path, capsys):
    _write_sequence(tmp_path / "seq", frames=2)
    code = cli_main(["track", "--data", str(tmp_path / "seq"), "--checkpoint", str(tmp_path / "none.pt"),
                     "--out", str(tmp_path / "o")])
    assert code != 0 and "not found" in capsys.readouterr().err
    (tmp_path / "clip.mp4").write_bytes(b"")
    code = cli_main(["track", "--data", str(tmp_path / "clip.mp4"), "--random-weights", "lite",
                     "--out", str(tmp_path / "o2")])
    assert code != 0


def test_bench_tracker_reports_the_figures(monkeypatch):
    import argparse
    from needle.perception import benchmark as bench
    monkeypatch.setattr(bench, "PAPER_SCAN", dict(rows=2, groups=2, channels=8, length=30, state=4))
    args = argparse.Namespace(quick=True, preset="lite", frames=3, train_batch=2, seed=0, threads=2)
    figures = bench.run(args)
    lite = figures["cpu"]["lite"]
    assert lite["parameters"] > 0 and lite["frames_per_s"] > 0 and lite["gflops_per_frame_torch_ops"] > 0
    assert set(lite["time_split_ms"]) >= {"backbone", "heads_without_scan", "scan", "prediction_head"}
    assert figures["cpu"]["scan_paper_sizes"]["speedup"] > 0


def test_crop_box_conversions_are_inverse_and_match_the_crop():
    from needle.perception.tracker import box_from_crop, box_to_crop, search_region_side
    box = (100.0, 50.0, 20.0, 10.0)
    centre, side, size = (105.0, 60.0), 80.0, 128
    inside = box_to_crop(box, centre, side, size)
    assert box_from_crop(inside, centre, side, size) == pytest.approx(box)
    assert inside[2] == pytest.approx(20.0 * 128 / 80)
    image = np.zeros((200, 300), np.uint8)
    image[50:60, 100:120] = 255                               # exactly the box
    patch = crop(image, centre, side, size)
    x, y, w, h = inside
    assert patch[int(y + h / 2), int(x + w / 2)] == 255 and patch[int(y) - 3, int(x) - 3] == 0
    assert search_region_side((0, 0, 20, 20), TrackerConfig()) == 80.0
    assert search_region_side((0, 0, 4, 4), TrackerConfig()) == 64.0   # the floor keeps context around tiny boxes


def test_tracker_satisfies_the_tip_tracker_protocol():
    from needle.types import TipTracker
    tracker = Tracker(tiny_model())
    assert isinstance(tracker.name, str) and tracker.name.startswith("mambaxctrack")
    assert callable(tracker.init) and callable(tracker.track)
    if getattr(TipTracker, "_is_runtime_protocol", False):
        assert isinstance(tracker, TipTracker)


def test_recentre_moves_the_search_but_keeps_the_box_size():
    import numpy as np
    from needle.perception.model import build_model
    from needle.perception.model.config import preset
    from needle.perception.tracker import Tracker

    tracker = Tracker(build_model(preset("lite")))
    image = np.zeros((200, 300), np.uint8)
    tracker.init(image, (100, 80, 20, 20))
    tracker.recentre((150, 120, 10, 10))          # centre (155, 125)
    x, y, w, h = tracker.box
    assert (w, h) == (20, 20) and (x + w / 2, y + h / 2) == (155, 125)




def _rigged_tracker(config, shape=(200, 300), image=None, history_step=2.0):
    """A lite tracker on a flat image whose decoder always answers a corner box at confidence 0.01; its
    trusted history moved `history_step` px right per frame."""
    from needle.perception.model.config import preset as model_preset
    tracker = Tracker(build_model(model_preset("lite")), config)
    image = np.full(shape, 90, np.uint8) if image is None else image
    tracker.init(image, (100, 80, 20, 20))
    for step in range(1, 6):
        tracker.queue.push((100 + history_step * step, 80, 20, 20))
    tracker._box, tracker._corner = (110, 80, 20, 20), (110, 80)      # as if it had tracked those frames
    tracker.model.decode = lambda maps: (torch.tensor([[0.0, 0.0, 16.0, 16.0]]), torch.tensor([0.01]))
    return tracker, image


def test_coasting_is_off_by_default_and_reports_the_model_output():
    tracker, image = _rigged_tracker(TrackerConfig(redetect=False, lost_after_frames=3))
    statuses = []
    for _ in range(5):
        observation = tracker.track(image)
        statuses.append(observation.status)
        assert observation.box != (112.0, 80.0, 20, 20)          # no hidden extrapolation
    assert statuses == ["low", "low", "low", "lost", "lost"]


def test_coasting_is_bounded_in_frames_and_then_lost():
    tracker, image = _rigged_tracker(TrackerConfig(coast=True, redetect=False, lost_after_frames=4))
    observations = [tracker.track(image) for _ in range(7)]
    assert [o.status for o in observations] == ["coasting"] * 4 + ["lost"] * 3
    assert [o.box[0] for o in observations[:4]] == [112.0, 114.0, 116.0, 118.0]   # 2 px a frame
    assert all(o.box == observations[3].box for o in observations[4:])            # held once lost
    assert all(o.confidence < 0.05 for o in observations)
    # coasted boxes never fed the motion prompt: the newest entries are "no motion"
    assert np.allclose(tracker.queue.descriptor()[-7:], 0.0)


def test_coasting_never_leaves_the_fan():
    image = np.zeros((200, 300), np.uint8)
    rng = np.random.default_rng(0)
    image[:, :130] = rng.integers(20, 200, (200, 130), dtype=np.uint8)        # the fan ends at x = 130
    tracker, image = _rigged_tracker(TrackerConfig(coast=True, redetect=False, lost_after_frames=50),
                                     image=image, history_step=4.0)
    observations = [tracker.track(image) for _ in range(12)]
    statuses = [o.status for o in observations]
    assert statuses[0] == "coasting" and statuses[-1] == "lost"
    assert all(o.tip[0] < 130 for o in observations)
    assert statuses.index("lost") <= 2                                            # 120 -> 124 -> 128 -> out


def test_a_confident_frame_ends_the_coast_and_feeds_the_prompt_again():
    tracker, image = _rigged_tracker(TrackerConfig(coast=True, redetect=False))
    tracker.track(image)
    size = tracker.model_config.search_size
    tracker.model.decode = lambda maps: (torch.tensor([[size / 2 - 8, size / 2 - 8, 16.0, 16.0]]), torch.tensor([0.9]))
    observation = tracker.track(image)
    assert observation.status == "tracking" and observation.confidence == pytest.approx(0.9)
    assert tracker.queue.descriptor()[-1].any()                                   # real motion again


def test_sparse_exports_are_refused_for_motion_models(tmp_path):
    from needle.perception.datasets.got10k import SequenceWriter, load_sequence
    from needle.perception.tracker import require_every_frame, uses_motion
    for name, step in (("dense", 1), ("sparse", 10)):
        with SequenceWriter(tmp_path / name, meta={"fps": 30}, frame_step=step, image_format="png") as writer:
            for k in range(30):
                writer.add((10 + k, 10, 8, 8), False, speckle(k))
    require_every_frame([load_sequence(tmp_path / "dense")], "lite")
    with pytest.raises(UserError, match=r"one frame in 10 .*--frame-step 1"):
        require_every_frame([load_sequence(tmp_path / "sparse")], "lite")
    assert uses_motion(preset("lite").model_copy()) and not uses_motion(preset("lite", variant="v4"))
    assert Tracker(tiny_model()).uses_motion
