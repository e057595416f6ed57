"""Integrity and bounds: checkpoints whose bytes changed, NaN weights and oversized configs; run logs
that are empty, damaged or decompression bombs; datasets with truncated frames, boxes without area,
bad meta values, paths outside the dataset and FIFOs named like frames; numbers that would stop a
run from progressing; outputs written whole or not at all; the tip server's bound on clients. Each
case is refused with one line that names the input, or handled as stated."""
import io
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
import warnings
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from needle.cli import main as cli_main
from needle.config import loads_toml
from needle.errors import ConfigError, DataError, UserError
from needle.perception import checkpoint as ckpt
from needle.perception.datasets.got10k import load_dataset, load_sequence
from needle.scenarios.schema import Scenario

from matrix import BASE

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "perception" / "checkpoints"
# the tests/perception tiny model: lite preset, every part present, a few kB
TINY = dict(search_size=64, template_size=32, dim=8, heads=1, state=4, motion_length=6, motion_token_stride=2,
            head_channels=8, lite_widths=(4, 8, 8))


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    last = err.splitlines()[-1]
    assert " error: " in last, err
    return last


def _finishes(action, timeout: float = 30.0, unblock=None):
    """Run `action` in a thread; fail (after `unblock`) if it is still running after `timeout` s."""
    outcome: dict = {}

    def target():
        try:
            outcome["value"] = action()
        except BaseException as exc:   # noqa: BLE001 - handed back to the test
            outcome["error"] = exc
    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout)
    if thread.is_alive():
        if unblock is not None:
            unblock()
        pytest.fail(f"still blocked after {timeout} s")
    return outcome


# ------------------------------------------------------------------ checkpoints
@pytest.fixture(scope="module")
def tiny_model():
    from needle.perception.model import build_model, preset
    torch.manual_seed(0)
    return build_model(preset("lite", **TINY)).eval()


def _largest_member_offset(path: Path) -> tuple[int, int]:
    """(start, size) of the largest stored tensor inside a torch zip file."""
    with zipfile.ZipFile(path) as archive:
        info = max(archive.infolist(), key=lambda i: i.file_size)
    data = path.read_bytes()
    name_length, extra_length = struct.unpack("<HH", data[info.header_offset + 26:info.header_offset + 30])
    return info.header_offset + 30 + name_length + extra_length, info.file_size


def test_a_checkpoint_with_4_kib_corrupted_in_the_middle_is_refused(tmp_path):
    path = tmp_path / "lite.pt"
    path.write_bytes((SHIPPED / "lite.pt").read_bytes())
    start, size = _largest_member_offset(path)
    data = bytearray(path.read_bytes())
    middle = start + size // 2 - 2048
    data[middle:middle + 4096] = np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))
    torch.load(path, weights_only=True)            # torch itself still reads it
    with pytest.raises(DataError, match="do not match the file's digest"):
        ckpt.load_model(path)


def test_nan_weights_are_refused(tmp_path, tiny_model):
    from needle.perception.model import build_model
    model = build_model(tiny_model.config)
    model.load_state_dict(tiny_model.state_dict())
    with torch.no_grad():
        next(iter(model.parameters()))[0].fill_(float("nan"))
    path = ckpt.save_checkpoint(tmp_path / "nan.pt", model)
    with pytest.raises(DataError, match="NaN or infinity"):
        ckpt.load_model(path)


def _payload_with_config(path: Path, **config) -> Path:
    from needle.perception.model import preset
    text = preset("lite").model_copy(update=config).model_dump_json()
    torch.save({"format": ckpt.FORMAT, "version": ckpt.VERSION, "config": text, "meta": "{}", "state_dict": {}}, path)
    return path


def test_a_small_checkpoint_asking_for_a_huge_model_is_refused_before_anything_is_built(tmp_path):
    path = _payload_with_config(tmp_path / "huge.pt", dim=4096, head_channels=4096)
    assert path.stat().st_size < 4096
    with pytest.raises(DataError, match="dim = 4096, above the largest this build loads"):
        ckpt.load_model(path)


PEAK_PROBE = """
import json, resource, sys
from needle.perception.checkpoint import load_model
from needle.errors import DataError
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    load_model(sys.argv[1]); error = None
except DataError as exc:
    error = str(exc)
print(json.dumps({"grew_mb": (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024, "error": error}))
"""


def test_a_config_the_weights_do_not_fit_allocates_nothing(tmp_path):
    # within the size bounds, but a model of ~1 GB of float32 that the file's (empty) weights do not fit
    path = _payload_with_config(tmp_path / "misfit.pt", dim=1024, head_channels=1024, lite_widths=(1024, 1024, 1024))
    probe = subprocess.run([sys.executable, "-c", PEAK_PROBE, str(path)], capture_output=True, text=True,
                           timeout=300, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    result = json.loads(probe.stdout.strip().splitlines()[-1])
    assert result["error"] and "weights do not fit" in result["error"]
    assert result["grew_mb"] < 200, result


def test_a_legacy_checkpoint_loads_with_a_warning_and_the_stamp_command_adds_the_digest(tmp_path, tiny_model, capsys):
    path = ckpt.save_checkpoint(tmp_path / "legacy.pt", tiny_model, meta={"epochs": 1})
    payload = torch.load(path, weights_only=True)
    del payload["digest"]                           # as saved before digests existed
    torch.save(payload, path)
    with pytest.warns(ckpt.MissingDigestWarning, match=r"python -m needle.perception.checkpoint stamp"):
        ckpt.load_model(path)
    assert ckpt.main(["stamp", str(path)]) == 0
    assert "digest added" in capsys.readouterr().out
    stamped = torch.load(path, weights_only=True)
    assert stamped["config"] == payload["config"] and stamped["meta"] == payload["meta"]
    assert all(torch.equal(stamped["state_dict"][k], v) for k, v in payload["state_dict"].items())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ckpt.load_model(path)
    assert ckpt.main(["stamp", str(path)]) == 0 and "already has a valid digest" in capsys.readouterr().out


@pytest.mark.parametrize("name", ["lite.pt", "lite_v3.pt", "lite_v4.pt"])
def test_the_shipped_checkpoints_carry_a_valid_digest(name):
    payload = torch.load(SHIPPED / name, weights_only=True)
    assert payload.get("digest") == ckpt.tensor_digest(payload["config"], payload["state_dict"])


# ------------------------------------------------------------------ scenario numbers
@pytest.mark.parametrize("table,key,value", [("world", "physics_dt", "1e-300"), ("source", "fps", "1e9"),
                                             ("source", "fps", "1e-9")])
def test_numbers_that_never_progress_are_refused(table, key, value):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")) as error:
        loads_toml(f"[{table}]\n{key} = {value}\n", Scenario, source="s.toml")
    assert "progress" in str(error.value) and "\n" not in str(error.value)


@pytest.mark.parametrize("duration", ["nan", "inf", "1e9", "0", "-5"])
def test_duration_on_the_command_line_meets_the_schema(duration, tmp_path, capsys):
    code = _finishes(lambda: cli_main(["run", "--duration", duration, "--no-video", "--check"]), timeout=120)
    assert code.get("value") == 2, code
    assert "clock.duration" in _one_line_error(capsys)


# ------------------------------------------------------------------ datasets
def _write_sequence(folder: Path, frames: int = 4, fmt: str = "png", boxes=None, meta=None) -> Path:
    folder.mkdir(parents=True)
    for k in range(1, frames + 1):
        image = ((np.arange(32 * 48).reshape(32, 48) * (k + 3)) % 251).astype(np.uint8)
        cv2.imwrite(str(folder / f"{k:08d}.{fmt}"), image)
    boxes = boxes or ["10,10,8,8"] * frames
    (folder / "groundtruth.txt").write_text("\n".join(boxes) + "\n")
    if meta is not None:
        (folder / "meta.json").write_text(meta)
    return folder


def _dataset(root: Path, names=("a", "b"), **kwargs) -> Path:
    for name in names:
        _write_sequence(root / name, **kwargs)
    (root / "list.txt").write_text("".join(n + "\n" for n in names))
    return root


def test_truncated_jpeg_frames_are_counted_and_refused_before_evaluating(tmp_path, capsys):
    root = _dataset(tmp_path / "data", fmt="jpg")
    for name in ("a/00000002.jpg", "b/00000003.jpg"):
        frame = root / name
        frame.write_bytes(frame.read_bytes()[:-200])
    assert cv2.imread(str(root / "a/00000002.jpg")) is not None      # OpenCV decodes it, grey at the bottom
    assert cli_main(["eval", "--data", str(root), "--out", str(tmp_path / "out"), "--tracker", "ncc"]) == 2
    line = _one_line_error(capsys)
    assert "2 of 8 frames are unreadable or truncated" in line and "truncated JPEG" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("box", ["10,10,0,8", "10,10,8,-3"])
def test_boxes_without_area_are_refused_with_a_count(tmp_path, box):
    folder = _write_sequence(tmp_path / "s", boxes=["10,10,8,8", box, box, "10,10,8,8"])
    with pytest.raises(DataError, match=r"2 of 4 boxes have zero or negative width/height \(first: box 2"):
        load_sequence(folder)


@pytest.mark.parametrize("meta", ['{"mm_per_px": [true, true]}', '{"mm_per_px": [Infinity, 1]}',
                                  '{"mm_per_px": [NaN, 0.1]}', '{"fps": Infinity}', '{"frame_step": true}'])
def test_bad_meta_values_are_refused(tmp_path, meta):
    folder = _write_sequence(tmp_path / "s", meta=meta)
    with pytest.raises(DataError, match="meta.json"):
        load_sequence(folder)


@pytest.mark.parametrize("name", ["../outside", "/tmp", "a/../../outside"])
def test_list_paths_outside_the_dataset_are_refused(tmp_path, name):
    _write_sequence(tmp_path / "outside")
    root = _dataset(tmp_path / "data", names=("a",))
    (root / "list.txt").write_text(f"a\n{name}\n")
    with pytest.raises(DataError, match="1 of 2 names point outside the dataset"):
        load_dataset(root)


def test_a_symlinked_sequence_leading_out_of_the_dataset_is_refused(tmp_path):
    _write_sequence(tmp_path / "outside")
    root = _dataset(tmp_path / "data", names=("a",))
    (root / "b").symlink_to(tmp_path / "outside")
    (root / "list.txt").write_text("a\nb\n")
    with pytest.raises(DataError, match="outside the dataset"):
        load_dataset(root)


def _unblock(fifo: Path):
    def unblock():
        try:
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))   # a writer that closes: the reader sees EOF
        except OSError:
            pass
    return unblock


@pytest.mark.parametrize("command", ["eval", "track"])
def test_a_fifo_named_like_a_frame_is_refused_not_waited_on(tmp_path, capsys, command):
    root = _dataset(tmp_path / "data", names=("a",))
    fifo = root / "a" / "00000003.png"
    fifo.unlink()
    os.mkfifo(fifo)
    data = root if command == "eval" else root / "a"
    args = [command, "--data", str(data), "--out", str(tmp_path / "out"), "--tracker", "ncc"]
    if command == "track":
        args.append("--no-video")
    outcome = _finishes(lambda: cli_main(args), timeout=60, unblock=_unblock(fifo))
    assert outcome.get("value") == 2, outcome
    assert "not regular files" in _one_line_error(capsys)


def test_special_files_are_refused_where_text_is_read(tmp_path):
    folder = _write_sequence(tmp_path / "s")
    os.mkfifo(folder / "absence.label")
    outcome = _finishes(lambda: load_sequence(folder), timeout=30, unblock=_unblock(folder / "absence.label"))
    assert isinstance(outcome.get("error"), DataError) and "FIFO" in str(outcome["error"])


# ------------------------------------------------------------------ outputs written whole or not at all
def test_track_outputs_are_whole_or_absent_when_the_disk_fills(tmp_path, monkeypatch, capsys):
    folder = _write_sequence(tmp_path / "s", frames=6)
    out = tmp_path / "out"
    real_open = io.open

    class HalfWriter:
        """Writes half of what it is given, then fails as a full disk does."""

        def __init__(self, stream):
            self._stream = stream

        def write(self, data):
            self._stream.write(data[: len(data) // 2])
            self._stream.flush()
            raise OSError(28, "No space left on device")

        def __getattr__(self, name):
            return getattr(self._stream, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._stream.close()

    def full_disk_open(file, mode="r", *args, **kwargs):
        stream = real_open(file, mode, *args, **kwargs)
        name = str(getattr(stream, "name", file))
        if "w" in mode and (str(out) in name or isinstance(file, int)):
            return HalfWriter(stream)
        return stream

    monkeypatch.setattr(io, "open", full_disk_open)
    monkeypatch.setattr("builtins.open", full_disk_open)
    code = cli_main(["track", "--data", str(folder), "--out", str(out), "--tracker", "ncc", "--no-video"])
    monkeypatch.undo()
    assert code == 2
    assert "No space left on device" in _one_line_error(capsys)
    for name in ("track.csv", "boxes.txt", "confidence.txt", "summary.json"):
        assert not (out / name).exists(), name
    assert not list(out.glob(".*.tmp"))


# ------------------------------------------------------------------ run logs and replay
@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("run")
    text = BASE.split("[[injections]]")[0].format(name="integrity", tracker="simulated", duration=2.0,
                                                   transport="direct", extra="")
    (folder / "s.toml").write_text(text)
    assert cli_main(["run", str(folder / "s.toml"), "--out", str(folder / "run"), "--json"]) in (0, 1)
    return folder / "run"


def _copy_run(run: Path, to: Path) -> Path:
    to.mkdir()
    for item in run.iterdir():
        if item.is_file():
            (to / item.name).write_bytes(item.read_bytes())
    return to


def test_replay_of_an_intact_log_reproduces(logged_run):
    from needle.scenarios.analysis.replay import replay
    result = replay(logged_run)
    assert result.plans > 10 and not result.truncated


def test_replay_with_nothing_to_check_fails_and_says_so(logged_run, tmp_path, capsys):
    from needle.scenarios.record.runlog import LOG_NAME, RunLog
    run = _copy_run(logged_run, tmp_path / "empty")
    (run / LOG_NAME).unlink()
    with RunLog(run / LOG_NAME, metadata={"scenario": "empty"}) as log:
        log.write("run/start", 0.0, {"note": "stopped before the loop ran"})
        log.write("run/end", 0.1, {"reason": "operator stop"})
    assert cli_main(["replay", str(run)]) == 2
    assert "nothing to check" in _one_line_error(capsys)


def test_replay_of_a_damaged_log_says_damaged_not_crashed(logged_run, tmp_path, capsys):
    from needle.scenarios.record.runlog import LOG_NAME
    run = _copy_run(logged_run, tmp_path / "damaged")
    data = bytearray((run / LOG_NAME).read_bytes())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(64)
    (run / LOG_NAME).write_bytes(bytes(data))
    assert cli_main(["replay", str(run)]) == 2
    line = _one_line_error(capsys)
    assert "damaged" in line and "not cut short by a crash" in line and "plan steps" in line


def test_replay_of_a_broken_scenario_json_is_one_line(logged_run, tmp_path, capsys):
    run = _copy_run(logged_run, tmp_path / "broken")
    text = (run / "scenario.json").read_text()
    (run / "scenario.json").write_text(text[: len(text) // 2])
    assert cli_main(["replay", str(run)]) == 2
    assert "scenario.json: not valid JSON" in _one_line_error(capsys)


BOMB_PROBE = """
import json, resource, sys
from needle.scenarios.record.runlog import read_run_log
error = None
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    count = sum(1 for _ in read_run_log(sys.argv[1]))
except Exception as exc:
    error = f"{type(exc).__name__}: {exc}"
print(json.dumps({"grew_mb": (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024, "error": error}))
"""


def _zstd_of_zeros(megabytes: int, declare_size: bool) -> bytes:
    import zstandard
    compressor = zstandard.ZstdCompressor(level=3)
    sink = io.BytesIO()
    with compressor.stream_writer(sink, size=megabytes * 2**20 if declare_size else -1, closefd=False) as writer:
        block = bytes(2**20)
        for _ in range(megabytes):
            writer.write(block)
    return sink.getvalue()


@pytest.mark.parametrize("claimed", ["the real size", "a small size"])
def test_a_decompression_bomb_in_a_log_is_refused_with_bounded_memory(logged_run, tmp_path, claimed):
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk
    from needle.scenarios.record.runlog import LOG_NAME

    megabytes = 768
    bomb = _zstd_of_zeros(megabytes, declare_size=True)
    assert len(bomb) < 64 * 1024
    data = (logged_run / LOG_NAME).read_bytes()
    after_first_chunk = _end_of_first_chunk(data)    # its channel records name the topics read before the bomb
    builder = RecordBuilder()
    Chunk(compression="zstd", data=bomb, message_start_time=0, message_end_time=0, uncompressed_crc=0,
          uncompressed_size=megabytes * 2**20 if claimed == "the real size" else 4096).write(builder)
    path = tmp_path / "bomb.mcap"
    path.write_bytes(data[:after_first_chunk] + builder.end() + data[after_first_chunk:])
    probe = subprocess.run([sys.executable, "-c", BOMB_PROBE, str(path)], capture_output=True, text=True, timeout=300)
    result = json.loads(probe.stdout.strip().splitlines()[-1])
    assert result["error"] and result["error"].startswith("LogDamagedError"), result
    assert result["grew_mb"] < 100, result          # the bomb expands to 768 MB


def _end_of_first_chunk(data: bytes) -> int:
    """Offset just after the first top-level Chunk record of an MCAP file."""
    offset = 8                                       # magic
    while True:
        opcode, length = struct.unpack("<BQ", data[offset:offset + 9])
        offset += 9 + length
        if opcode == 0x06:
            return offset


# ------------------------------------------------------------------ the tip server
def test_the_tip_server_bounds_its_clients_and_drops_the_stalest_for_a_new_one():
    from needle.drivers.igtl.latest_server import LatestMessageServer
    server = LatestMessageServer(port=0, idle_timeout=30.0, max_clients=3)
    sockets = []
    try:
        for _ in range(6):
            sockets.append(socket.create_connection(("127.0.0.1", server.port)))
            time.sleep(0.05)
        deadline = time.monotonic() + 5
        while server.accepted < 6 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert server.accepted == 6 and server.client_count == 3
        assert len(server.dropped) == 3 and all("made room" in why for _, why in server.dropped)
        server.publish("Status", b"x" * 58)
        newest = sockets[-1]
        newest.settimeout(5)
        assert newest.recv(64)                      # the newest client is served
    finally:
        for sock in sockets:
            sock.close()
        server.close()


def test_torch_requirement_is_at_least_2_6():
    import tomllib
    requirements = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert "torch>=2.6" in requirements
