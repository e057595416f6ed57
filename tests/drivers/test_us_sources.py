"""Replay (GOT-10k folder, video), simulated scanner and ground-truth sources."""
from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest

from needle.drivers.sim.ground_truth import ReplayGroundTruth, SimulatedGroundTruth
from needle.config import loads_toml
from needle.drivers.us_source import ImageSource, ReplaySource, SimulatedScanner, SourceConfig, open_source
from needle.errors import ConfigError, DataError


def write_sequence(folder, n=5, fps=None, mm_per_px=None):
    folder.mkdir()
    boxes = []
    for k in range(n):
        image = np.zeros((40, 60), dtype=np.uint8)
        image[10 + k:20 + k, 20:30] = 200
        cv2.imwrite(str(folder / f"{k + 1:08d}.png"), image)
        boxes.append(f"20,{10 + k},10,10")
    (folder / "groundtruth.txt").write_text("\n".join(boxes) + "\n")
    meta = {}
    if fps:
        meta["fps"] = fps
    if mm_per_px:
        meta["mm_per_px"] = mm_per_px
    if meta:
        (folder / "meta.json").write_text(json.dumps(meta))
    return folder


def test_replay_got10k_folder_as_fast_as_possible(tmp_path):
    folder = write_sequence(tmp_path / "seq", n=5, fps=20, mm_per_px=[0.25, 0.3])
    source = ReplaySource(folder, rate="fast", start_time=10.0)
    assert isinstance(source, ImageSource)
    frames = list(source)
    assert len(frames) == 5
    assert [f.index for f in frames] == list(range(5))
    assert [f.t_acquired for f in frames] == pytest.approx([10.0 + k / 20 for k in range(5)])
    assert frames[2].image.shape == (40, 60) and frames[2].image[13, 25] == 200
    assert frames[0].pixel_spacing == pytest.approx((0.25e-3, 0.3e-3))
    truth = ReplayGroundTruth(source.sequence)
    assert truth.at(3, frames[3].t_acquired).tip_px == pytest.approx((25.0, 18.0))
    assert source.read() is None


def test_replay_at_recorded_rate_paces_in_wall_time(tmp_path):
    folder = write_sequence(tmp_path / "seq", n=4, fps=50)
    start = time.monotonic()
    frames = list(ReplaySource(folder, rate="recorded"))
    assert len(frames) == 4
    assert time.monotonic() - start >= 3 / 50 - 1e-3   # the last frame is 60 ms into the recording


def test_replay_video(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    for k in range(6):
        image = np.full((48, 64, 3), 40 * (k % 5), dtype=np.uint8)
        writer.write(image)
    writer.release()
    frames = list(ReplaySource(path))
    assert len(frames) == 6
    assert frames[0].image.ndim == 2 and frames[0].image.shape == (48, 64)
    assert frames[5].t_acquired == pytest.approx(5 / 25.0)


def test_replay_rejects_what_it_cannot_read(tmp_path):
    with pytest.raises(DataError, match="no such"):
        ReplaySource(tmp_path / "missing")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(DataError, match="video"):
        ReplaySource(tmp_path / "notes.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="groundtruth"):
        ReplaySource(tmp_path / "empty")


def test_simulated_scanner_images_the_world_at_the_probe_pose():
    from needle.drivers.sim.world import ImageConfig, World, WorldConfig

    world = World(WorldConfig(image=ImageConfig(width_px=128, height_px=96, fps=20.0)), seed=1)
    scanner = SimulatedScanner(world)
    truth = SimulatedGroundTruth(world)
    world.axes["probe_x"].command(0.002)
    world.step(0.1)
    assert scanner.due()
    frame = scanner.read()
    assert frame.image.shape == (96, 128) and frame.image.dtype == np.uint8
    assert frame.t_acquired == pytest.approx(world.t)
    assert frame.probe_pose == world.probe_pose()
    assert not scanner.due()
    world.step(0.05)
    assert scanner.due()
    sample = truth.sample()
    assert sample.t == pytest.approx(world.t)
    assert sample.tip_world == pytest.approx(tuple(world.needle_tip()))


def test_source_from_configuration(tmp_path):
    folder = write_sequence(tmp_path / "seq", n=3, fps=10)
    config = loads_toml(f'kind = "replay"\npath = "{folder}"\n', SourceConfig, source="scenario.toml")
    frames = list(open_source(config))
    assert len(frames) == 3 and frames[1].t_acquired == pytest.approx(0.1)
    with pytest.raises(ConfigError, match="scenario.toml.*needs 'path'"):
        loads_toml('kind = "replay"\n', SourceConfig, source="scenario.toml")
    with pytest.raises(ConfigError, match="unknown key 'url'"):
        loads_toml('kind = "igtl"\nurl = "x"\n', SourceConfig, source="scenario.toml")
    with pytest.raises(ConfigError, match="needs the simulated world"):
        open_source(SourceConfig(kind="sim"))
