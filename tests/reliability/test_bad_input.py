"""Bad input: every case gets a clear error (or, for a live stream, a warning event) that names the
input and the problem, and nothing already recorded is lost. Cases already covered elsewhere are
listed in docs/fault_matrix.md and not repeated here. Property-based (hypothesis) where the input
has a structure to vary."""
import pickle
import re
import socket
import struct
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from needle.cli import main as cli_main
from needle.config import loads_toml
from needle.types import Frame
from needle.errors import ConfigError, DataError, UserError
from needle.geometry import ImageGeometry
from needle.scenarios.run.frame_check import FrameCheck
from needle.scenarios.schema import Scenario, load_scenario

from fuzzing import SETTINGS
from matrix import BASE
from waiting import wait_for

ROOT = Path(__file__).resolve().parents[2]

# ------------------------------------------------------------------ scenario / config files
# (section, key, a value of the wrong type) for keys the loader must check
WRONG_TYPES = [("insertion", "speed", '"fast"'), ("insertion", "retract", '"maybe"'), ("clock", "cycles_per_frame", "2.5"),
               ("clock", "duration", "[1, 2]"), ("drives", "transport", "3"),
               ("output", "video", '"no"'), ("output", "video", "0"),
               ("tracker", "latency", "{ a = 1 }"), ("world", "insertion_angle_deg", '"steep"'), ("insertion", "target_offset", "[1, 2]")]
OUT_OF_RANGE = [("insertion", "speed", "0.02"), ("insertion", "speed", "0.0"), ("insertion", "target_depth", "-0.01"),
                ("clock", "cycles_per_frame", "0"), ("clock", "duration", "1e9"), ("tracker", "latency", "5.0"),
                ("output", "flush_every", "0")]


def _scenario_text(section: str, key: str, value: str) -> str:
    return f"[{section}]\n{key} = {value}\n"


@pytest.mark.parametrize("section,key,value", WRONG_TYPES + OUT_OF_RANGE)
def test_bad_scenario_value_names_file_and_key(tmp_path, section, key, value):
    path = tmp_path / "bad.toml"
    path.write_text(_scenario_text(section, key, value))
    with pytest.raises(ConfigError) as error:
        load_scenario(path)
    assert str(path) in str(error.value) and f"{section}.{key}" in str(error.value)


@given(section=st.sampled_from(["", "world", "insertion", "tracker", "clock", "drives", "output", "control.mpc"]),
       key=st.from_regex(r"[a-z][a-z_]{2,12}", fullmatch=True))
@SETTINGS
def test_unknown_keys_are_named(section, key):
    known = set(Scenario.model_fields) if not section else None
    if known is not None and key in known:
        return
    text = (f"[{section}]\n" if section else "") + f"{key}zz = 1\n"
    with pytest.raises(ConfigError) as error:
        loads_toml(text, Scenario, source="generated.toml")
    assert "generated.toml" in str(error.value) and f"{key}zz" in str(error.value)


@given(st.text(alphabet=st.characters(codec="utf-8"), max_size=80))
@SETTINGS
def test_garbage_scenario_text_is_a_config_error(text):
    try:
        loads_toml(text, Scenario, source="garbage.toml")
    except ConfigError as error:
        assert "garbage.toml" in str(error)


def test_missing_scenario_file_and_missing_checkpoint(tmp_path, capsys):
    with pytest.raises(UserError, match=re.escape(str(tmp_path / "absent.toml"))):
        load_scenario(tmp_path / "absent.toml")
    path = tmp_path / "needs_model.toml"
    text = BASE.split("[[injections]]")[0].format(name="m", tracker="mambaxctrack", duration=2.0,
                                                   transport="direct", extra="")
    path.write_text(text.replace('kind = "mambaxctrack"', f'kind = "mambaxctrack"\ncheckpoint = "{tmp_path / "nope.pt"}"'))
    assert cli_main(["run", str(path), "--out", str(tmp_path / "run")]) != 0
    err = capsys.readouterr().err
    assert "nope.pt" in err and "not found" in err and "Traceback" not in err


def test_injection_kinds_are_checked_before_the_run(tmp_path):
    text = BASE.format(name="x", tracker="simulated", duration=2.0, transport="direct", extra="", kind="heartbeat_loss",
                       t=1.0, length=0.0, axis="needle")
    from needle.scenarios.run.runner import ClosedLoopRun
    with pytest.raises(ConfigError, match='heartbeat_loss need drives.transport = "canopen"'):
        ClosedLoopRun(loads_toml(text, Scenario, source="x.toml"), tmp_path / "run")
    with pytest.raises(ConfigError, match="injections.0.kind"):
        loads_toml(text.replace("heartbeat_loss", "gremlins"), Scenario, source="x.toml")


# ------------------------------------------------------------------ dataset folders
def _sequence(folder: Path, lines: str, frames: int = 3) -> Path:
    import cv2
    folder.mkdir(parents=True)
    for k in range(1, frames + 1):
        cv2.imwrite(str(folder / f"{k:08d}.png"), np.full((16, 24), 10 * k, np.uint8))
    (folder / "groundtruth.txt").write_text(lines)
    return folder


@given(st.lists(st.text(alphabet="0123456789.,-+eE \tnaif", max_size=24), min_size=0, max_size=5))
@SETTINGS
def test_any_groundtruth_text_loads_or_is_a_data_error(tmp_path_factory, lines):
    from needle.perception.datasets.got10k import load_sequence
    folder = _sequence(tmp_path_factory.mktemp("gt") / "seq", "\n".join(lines) + "\n")
    try:
        sequence = load_sequence(folder)
    except DataError as error:
        assert str(folder) in str(error)
    else:
        assert sequence.boxes.shape == (3, 4) and np.all(np.isfinite(sequence.boxes))


def test_dataset_root_with_a_broken_sequence_names_it(tmp_path):
    from needle.perception.datasets.got10k import load_dataset
    _sequence(tmp_path / "root" / "good", "1,2,3,4\n" * 3)
    _sequence(tmp_path / "root" / "bad", "1,2,3,4\n1,2,3\n1,2,3,4\n")
    with pytest.raises(DataError, match="bad"):
        load_dataset(tmp_path / "root")


# ------------------------------------------------------------------ checkpoints
class _Payload:
    """Unpickling this would create a file: the code a malicious checkpoint would run."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_pickle_that_would_execute_code_is_refused(tmp_path):
    import torch
    from needle.perception.checkpoint import load_model, read_checkpoint

    marker = tmp_path / "pwned"
    zipped = tmp_path / "evil.pt"
    torch.save({"format": "needle-mambaxctrack", "version": 1, "state_dict": _Payload(marker)}, zipped)
    raw = tmp_path / "evil.pkl"
    raw.write_bytes(pickle.dumps({"format": "needle-mambaxctrack", "x": _Payload(marker)}))
    for path in (zipped, raw):
        with pytest.raises(DataError, match="weights-only"):
            read_checkpoint(path)
        with pytest.raises(DataError):
            load_model(path)
    assert not marker.exists()          # nothing ran
    pickle.loads(pickle.dumps(_Payload(marker)))   # and the payload really would have
    assert marker.exists()


@given(st.binary(max_size=512))
@SETTINGS
def test_random_bytes_are_not_a_checkpoint(tmp_path_factory, data):
    from needle.perception.checkpoint import read_checkpoint
    path = tmp_path_factory.mktemp("ckpt") / "random.pt"
    path.write_bytes(data)
    with pytest.raises(DataError, match=re.escape(str(path))):
        read_checkpoint(path)


# ------------------------------------------------------------------ OpenIGTLink messages
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]




def test_igtl_wrong_type_and_bad_images_are_rejected_then_good_ones_pass():
    import pyigtl
    from needle.drivers.us_source.igtl_client import IgtlSourceConfig, OpenIGTLinkSource

    port = _free_port()
    server = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
    source = OpenIGTLinkSource(IgtlSourceConfig(port=port, read_timeout=0.5))
    try:
        assert wait_for(server.is_connected)
        bad = [pyigtl.StringMessage("not an image", device_name="Image_Reference"),
               pyigtl.TransformMessage(np.eye(4), device_name="Image_Reference"),
               pyigtl.ImageMessage(np.zeros((1, 1, 1), np.uint8), device_name="Image_Reference"),
               pyigtl.StringMessage("not a transform", device_name="ProbeToReference")]
        for message in bad:
            server.send_message(message, wait=True)
            assert source.read(0.5) is None
        server.send_message(pyigtl.ImageMessage(np.full((1, 12, 16), 7, np.uint8), device_name="Image_Reference"), wait=True)
        frame = source.read(1.0)
        assert frame is not None and frame.image.shape == (12, 16)
        rejected = [e.message for e in source.events if e.code == "MESSAGE_REJECTED"]
        assert len(rejected) == 4
        assert "STRING message, expected IMAGE" in rejected[0] and "TRANSFORM message, expected IMAGE" in rejected[1]
        assert "1x1 px" in rejected[2] and "'ProbeToReference'" in rejected[3]
    finally:
        source.close()
        server.stop()


def _image_bytes() -> bytes:
    import pyigtl
    return pyigtl.ImageMessage(np.full((1, 8, 8), 3, np.uint8), device_name="Image_Reference").pack()


@pytest.mark.parametrize("mangle", ["garbage", "short_body", "long_size", "wrong_type_name"])
def test_igtl_malformed_bytes_never_crash_the_client(mangle):
    from needle.drivers.us_source.igtl_client import IgtlSourceConfig, OpenIGTLinkSource

    message = bytearray(_image_bytes())
    if mangle == "garbage":
        payload = bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8))
    elif mangle == "short_body":
        payload = bytes(message[:-20])
    elif mangle == "long_size":      # header claims a body far larger than sent
        payload = bytes(message[:42]) + struct.pack(">Q", 1 << 40) + bytes(message[50:])
    else:
        payload = bytes(message[:2]) + b"\xff\xfeIMAGE\x00\x00\x00\x00\x00" + bytes(message[14:])
    port = _free_port()
    listener = socket.socket()
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind(("127.0.0.1", port))
    listener.listen(1)

    def serve():
        connection, _ = listener.accept()
        try:
            connection.sendall(payload)
            time.sleep(0.5)
        finally:
            connection.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    source = OpenIGTLinkSource(IgtlSourceConfig(port=port, read_timeout=0.3, stall_timeout=0.2))
    try:
        assert source.read(0.8) is None            # no frame, no exception
        assert any(e.code == "STREAM_STALLED" for e in source.events)
    finally:
        source.close()
        listener.close()
        thread.join(timeout=2)


# ------------------------------------------------------------------ CAN frames
def test_can_frames_with_unexpected_ids_or_lengths_are_reported_and_ignored():
    import importlib.util
    # the drivers' test bench (master + mock rig on a private virtual bus), under a name of its own
    spec = importlib.util.spec_from_file_location("drivers_bench", ROOT / "tests" / "drivers" / "conftest.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    Bench = module.Bench

    bench = Bench()
    try:
        bench.bus.enable()
        before = bench.step(2)[-1]
        intruder = can.Bus(interface="virtual", channel=bench.config.bus.channel)
        rng = np.random.default_rng(7)
        cases = [(0x555, b"\x01" * 8), (0x181, b"\x01\x02"), (0x281, b""), (0x81, b"\x10"), (0x701, b""),
                 (0x581, b"\xff"), (0x185, b"\x00" * 7), (0x7FF, b"")]
        cases += [(int(rng.integers(0x100, 0x7FF)), bytes(rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8)))
                  for _ in range(40)]
        try:
            for cob_id, data in cases:
                intruder.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
        finally:
            intruder.shutdown()
        time.sleep(0.3)
        after = bench.step(5)[-1]
        codes = [e.code for e in bench.bus.events]
        assert "CAN_FRAME_REJECTED" in codes and "CAN_FRAME_UNEXPECTED" in codes
        messages = " ".join(e.message for e in bench.bus.events)
        assert "0x181 (TPDO of 'needle') with 2 data bytes, expected 7" in messages
        assert "0x555 (8 bytes)" in messages and "0x185" in messages
        # nothing faulted, every axis still enabled and where it was
        assert not bench.bus.faults() and not bench.bus.faulted
        for axis, sample in after.items():
            assert sample.position == pytest.approx(before[axis].position, abs=1e-6)
    finally:
        bench.close()


# ------------------------------------------------------------------ frames reaching the runner
@given(shape=st.tuples(st.integers(0, 6), st.integers(0, 6)), dtype=st.sampled_from([np.uint8, np.float32, np.int16]),
       fill=st.integers(0, 255), t=st.sampled_from([0.0, 1.5, float("nan"), float("inf")]))
@SETTINGS
def test_frame_check_names_every_bad_frame(shape, dtype, fill, t):
    geometry = ImageGeometry(width_px=6, height_px=5, spacing_x=1e-4, spacing_z=1e-4)
    image = np.full(shape, fill, dtype=dtype)
    if image.size > 1:
        image.flat[0] = (fill + 1) % 256
    problem = FrameCheck(geometry).problem(Frame(image, t, geometry))
    good = shape == (5, 6) and dtype == np.uint8 and np.isfinite(t)
    assert (problem is None) == good, problem


# ------------------------------------------------------------------ the cross-process CAN bus
@pytest.mark.parametrize("channel", ["10.0.0.7", "ff15::1", "needle-can0", "", "239.74.163"])
def test_udp_multicast_channel_must_be_an_ipv4_multicast_group(channel):
    from needle.drivers.can import BusConfig
    from needle.drivers.can.errors import DriveError

    with pytest.raises(DriveError, match=rf"udp_multicast channel '{re.escape(channel)}': an IPv4 multicast group"):
        BusConfig(interface="udp_multicast", channel=channel, port=47999).open()


# ------------------------------------------------------------------ security
def test_no_shell_command_is_built_from_input():
    offenders = []
    for folder in ("needle", "perception", "control", "drivers", "scenarios"):
        for path in (ROOT / folder).rglob("*.py"):
            text = path.read_text()
            for pattern in (r"shell\s*=\s*True", r"os\.system\(", r"os\.popen\(", r"subprocess\.", r"(?<![.\w])eval\(",
                            r"(?<![.\w])exec\(", r"pickle\.loads?\(", r"weights_only\s*=\s*False"):
                if re.search(pattern, text):
                    offenders.append(f"{path.relative_to(ROOT)}: {pattern}")
    assert not offenders, offenders


def test_network_servers_bind_localhost_by_default():
    from needle.drivers.igtl.server import IgtlServerConfig
    from needle.drivers.us_source.igtl_client import IgtlSourceConfig

    assert IgtlServerConfig().host == "127.0.0.1" and IgtlSourceConfig().host == "127.0.0.1"
    listeners = []
    for path in ROOT.glob("*/**/*.py"):
        if "tests" in path.parts or ".venv" in path.parts:
            continue
        for match in re.finditer(r"""(?:bind|host\s*[:=][^=\n]*?)\(?\s*["'](0\.0\.0\.0|::|)["']""", path.read_text()):
            listeners.append(f"{path.relative_to(ROOT)}: {match.group(0)}")
    assert not listeners, listeners
