"""OpenIGTLink in the ways a lab breaks it: PLUS restarts, images the tracker cannot use as sent,
timestamps of 0, corrupted and oversized messages, malformed bytes; the tip server with several,
late and stuck clients; and a pyigtl client watching a `needle run`."""
from __future__ import annotations

import json
import socket
import struct
import threading
import time

import numpy as np
import pyigtl
import pytest

from needle.cli import main
from needle.control.supervisor import Mode
from needle.types import TrackingStatus
from needle.drivers.igtl import IgtlServerConfig, PlusLikeServer, TipPublisher
from needle.drivers.igtl.latest_server import LatestMessageServer
from needle.drivers.igtl.receiver import HEADER
from needle.drivers.us_source import IgtlSourceConfig, OpenIGTLinkSource
from waiting import wait_for

DEVICE = "Image_Reference"




def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _codes(source) -> list[str]:
    return [e.code for e in source.events]


def _image(value=7, shape=(1, 12, 16), dtype=np.uint8, **kwargs) -> pyigtl.ImageMessage:
    return pyigtl.ImageMessage(np.full(shape, value, dtype), device_name=DEVICE, **kwargs)


def _read_frame(source, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        frame = source.read(0.1)
        if frame is not None:
            return frame
    return None


class RawServer:
    """A TCP server that sends given bytes to each connection in turn (then keeps it open)."""

    def __init__(self, payloads: list[bytes]):
        self.payloads = list(payloads)
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(4)
        self.listener.settimeout(0.2)
        self.port = self.listener.getsockname()[1]
        self.connections = 0
        self._stop = threading.Event()
        self._open: list[socket.socket] = []
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        while not self._stop.is_set():
            try:
                conn, _ = self.listener.accept()
            except socket.timeout:
                continue
            self.connections += 1
            self._open.append(conn)
            if self.payloads:
                conn.sendall(self.payloads.pop(0))

    def close(self):
        self._stop.set()
        self.thread.join(timeout=2)
        for conn in self._open:
            conn.close()
        self.listener.close()


def test_plus_restart_client_reconnects_with_back_off_and_reports_stall_and_resume():
    port = _free_port()
    config = IgtlSourceConfig(port=port, stall_timeout=0.3, read_timeout=0.1, reconnect_initial=0.05,
                              reconnect_max=0.4)
    plus = PlusLikeServer(port=port)
    source = OpenIGTLinkSource(config)
    try:
        assert plus.wait_for_client()
        plus.server.send_message(_image(1), wait=True)
        assert _read_frame(source) is not None
        plus.close()                                   # PLUS goes away
        assert wait_for(lambda: (source.read(0.05), not source.connected)[1])
        attempts_before, cpu_before, t_before = source.receiver.attempts, time.process_time(), time.monotonic()
        outage = 1.5
        end = time.monotonic() + outage
        while time.monotonic() < end:
            source.read(0.1)                           # the consumer keeps polling, as the runner does
        attempts = source.receiver.attempts - attempts_before
        cpu = time.process_time() - cpu_before
        elapsed = time.monotonic() - t_before
        # back-off 0.05 -> 0.4 s: a handful of attempts, not one per poll (the old client retried every
        # 10 ms and busy-looped on the dead socket)
        assert 1 <= attempts <= elapsed / 0.05 / 2 + 2, attempts
        print(f"outage {elapsed:.2f} s: {attempts} connect attempts, process CPU {cpu:.3f} s")
        assert "IGTL_DISCONNECTED" in _codes(source) and "STREAM_STALLED" in _codes(source)
        plus = PlusLikeServer(port=port)               # PLUS is back on the same port
        assert plus.wait_for_client(timeout=3.0)
        plus.server.send_message(_image(2), wait=True)
        frame = _read_frame(source)
        assert frame is not None and frame.image[0, 0] == 2
        codes = _codes(source)
        assert codes.count("IGTL_CONNECTED") == 2
        assert codes.index("IGTL_DISCONNECTED") < codes.index("STREAM_STALLED") < codes.index("STREAM_RESUMED")
    finally:
        source.close()
        plus.close()


@pytest.fixture
def plus_and_source():
    made = []

    def make(**config):
        plus = PlusLikeServer(port=0)
        source = OpenIGTLinkSource(IgtlSourceConfig(port=plus.port, read_timeout=0.5, **config))
        made.append((plus, source))
        assert plus.wait_for_client()
        return plus, source

    yield make
    for plus, source in made:
        source.close()
        plus.close()


def test_rgb_becomes_luminance(plus_and_source):
    plus, source = plus_and_source()
    rgb = np.zeros((1, 8, 10, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 200, 100, 50          # Y = 0.299*200 + 0.587*100 + 0.114*50
    plus.server.send_message(pyigtl.ImageMessage(rgb, device_name=DEVICE), wait=True)
    frame = _read_frame(source)
    assert frame is not None and frame.image.shape == (8, 10) and frame.image.dtype == np.uint8
    assert np.all(frame.image == round(0.299 * 200 + 0.587 * 100 + 0.114 * 50))


def test_rgb_rejected_when_conversion_is_off(plus_and_source):
    plus, source = plus_and_source(rgb_to_luminance=False)
    plus.server.send_message(pyigtl.ImageMessage(np.zeros((1, 8, 10, 3), np.uint8), device_name=DEVICE), wait=True)
    assert source.read(0.5) is None
    assert any("colour components" in e.message for e in source.events if e.code == "MESSAGE_REJECTED")


def test_uint16_needs_a_window_and_is_mapped_by_it(plus_and_source):
    plus, source = plus_and_source()
    values = np.array([[[0, 1000, 2000, 3000, 4000, 5000]] * 3], np.uint16)     # (1, 3, 6)
    plus.server.send_message(pyigtl.ImageMessage(values, device_name=DEVICE), wait=True)
    assert source.read(0.5) is None
    assert any("intensity_window" in e.message for e in source.events if e.code == "MESSAGE_REJECTED")

    plus2, windowed = plus_and_source(intensity_window=(1000.0, 3000.0))
    plus2.server.send_message(pyigtl.ImageMessage(values, device_name=DEVICE), wait=True)
    frame = _read_frame(windowed)
    assert frame is not None
    assert frame.image[0].tolist() == [0, 0, 128, 255, 255, 255]   # 2000 -> 127.5 rounds to 128


def test_float32_through_the_window_and_volumes_rejected(plus_and_source):
    plus, source = plus_and_source(intensity_window=(0.0, 1.0))
    plus.server.send_message(pyigtl.ImageMessage(np.full((1, 4, 5), 0.5, np.float32), device_name=DEVICE), wait=True)
    frame = _read_frame(source)
    assert frame is not None and np.all(frame.image == 128)
    plus.server.send_message(pyigtl.ImageMessage(np.zeros((3, 4, 5), np.uint8), device_name=DEVICE), wait=True)
    assert source.read(0.5) is None
    assert any("3x4x5 volume" in e.message for e in source.events if e.code == "MESSAGE_REJECTED")


def test_image_orientation_origin_and_probe_pose_are_kept(plus_and_source):
    plus, source = plus_and_source()
    angle = np.radians(30)
    ijk = np.eye(4)
    ijk[:3, :3] = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]) \
        @ np.diag([0.3, 0.25, 1.0])                                 # mm per pixel, rotated about y
    ijk[:3, 3] = [10.0, -5.0, 40.0]                                  # origin of pixel (0, 0), mm
    probe = np.eye(4)
    probe[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]             # 90 deg about z
    probe[:3, 3] = [1.0, 2.0, 3.0]
    plus.server.send_message(pyigtl.TransformMessage(probe, device_name="ProbeToReference"), wait=True)
    plus.server.send_message(pyigtl.ImageMessage(np.zeros((1, 6, 8), np.uint8), ijk_to_world_matrix=ijk,
                                                 device_name=DEVICE), wait=True)
    frame = _read_frame(source)
    assert frame is not None
    expected = ijk.copy()
    expected[:3, :] *= 1e-3
    np.testing.assert_allclose(frame.image_to_reference, expected, atol=1e-6)
    assert frame.pixel_spacing == pytest.approx((3e-4, 2.5e-4), rel=1e-5)
    np.testing.assert_allclose(frame.probe_to_reference[:3, :3], probe[:3, :3], atol=1e-6)
    assert frame.probe_pose.position == pytest.approx([1e-3, 2e-3, 3e-3])
    assert "PROBE_ROTATED" in _codes(source)


def _with_timestamp(message: pyigtl.MessageBase, seconds: int, fraction: int = 0) -> bytes:
    packed = bytearray(message.pack())
    packed[34:42] = struct.pack("> II", seconds, fraction)        # the header's timestamp (CRC covers the body)
    return bytes(packed)


def test_timestamp_zero_uses_arrival_time_with_an_event():
    server = RawServer([_with_timestamp(_image(9), 0)])
    source = OpenIGTLinkSource(IgtlSourceConfig(port=server.port, read_timeout=0.5))
    try:
        frame = _read_frame(source)
        t_read = source.clock.now()
        assert frame is not None
        assert t_read - 1.0 < frame.t_acquired <= t_read         # arrival, not 1970 (-1.8e9 s)
        events = [e for e in source.events if e.code == "TIMESTAMP_UNUSABLE"]
        assert len(events) == 1 and "is 0" in events[0].message
    finally:
        source.close()
        server.close()


def test_crc_mismatch_is_rejected_and_the_next_message_passes():
    bad = bytearray(_image(5).pack())
    bad[-1] ^= 0xFF                                                 # one pixel flipped in transit
    server = RawServer([bytes(bad) + _image(6).pack()])
    source = OpenIGTLinkSource(IgtlSourceConfig(port=server.port, read_timeout=0.5))
    try:
        frame = _read_frame(source)
        assert frame is not None and frame.image[0, 0] == 6
        assert any("CRC mismatch" in e.message for e in source.events if e.code == "MESSAGE_REJECTED")
        assert server.connections == 1                              # framing was intact: no reconnection
    finally:
        source.close()
        server.close()


def test_oversized_message_is_refused_then_good_images_resume():
    big = _image(1, shape=(1, 64, 64)).pack()                       # 4 kB of pixels
    server = RawServer([big, _image(3).pack()])
    source = OpenIGTLinkSource(IgtlSourceConfig(port=server.port, read_timeout=0.5, max_message_bytes=2000,
                                                reconnect_initial=0.05))
    try:
        frame = _read_frame(source)
        assert frame is not None and frame.image[0, 0] == 3 and server.connections == 2
        lost = [e.message for e in source.events if e.code == "IGTL_DISCONNECTED"]
        assert lost and "more than the limit 2000" in lost[0]
    finally:
        source.close()
        server.close()


def test_malformed_bytes_then_good_images_resume(capfd):
    garbage = bytes(np.random.default_rng(1).integers(0, 256, 300, dtype=np.uint8))
    server = RawServer([garbage, _image(4).pack()])
    source = OpenIGTLinkSource(IgtlSourceConfig(port=server.port, read_timeout=0.5, reconnect_initial=0.05))
    try:
        frame = _read_frame(source)
        assert frame is not None and frame.image[0, 0] == 4
        assert "Traceback" not in capfd.readouterr().err
    finally:
        source.close()
        server.close()


# --------------------------------------------------------------------------- the tip server
class RawClient:
    """Reads every message a server sends, as (device, type, body)."""

    def __init__(self, port: int, read: bool = True):
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.messages: list[tuple[str, str, bytes]] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        if read:
            self.thread.start()

    def _exact(self, n, between_messages=False):
        data = b""
        while len(data) < n and not self._stop.is_set():
            try:
                chunk = self.sock.recv(n - len(data))
            except socket.timeout:
                if between_messages and not data:
                    raise
                continue
            except OSError:
                return None
            if not chunk:
                return None
            data += chunk
        return data

    def _run(self):
        self.sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                header = self._exact(HEADER.size, between_messages=True)
            except socket.timeout:
                continue
            if header is None:
                return
            _, kind, device, _, _, size, _ = HEADER.unpack(header)
            body = self._exact(size)
            self.messages.append((device.rstrip(b"\0").decode(), kind.rstrip(b"\0").decode(), body))

    def devices(self):
        return [d for d, _, _ in self.messages]

    def close(self):
        self._stop.set()
        self.sock.close()


def test_tip_server_serves_several_clients_and_a_late_one_gets_only_the_latest():
    publisher = TipPublisher(IgtlServerConfig(port=0))
    first = RawClient(publisher.port)
    try:
        assert wait_for(lambda: publisher.server.client_count == 1)
        for k in range(50):
            publisher.publish_tip([0.001 * k, 0.0, 0.0], "tracking")
        late = RawClient(publisher.port)
        assert wait_for(lambda: publisher.server.client_count == 2)
        assert wait_for(lambda: len(late.messages) >= 2)
        time.sleep(0.2)
        assert sorted(late.devices()) == ["NeedleTipToReference", "TrackingStatus"]   # no backlog
        transform = pyigtl.TransformMessage()
        transform.unpack({"header_version": 1, "message_type": "TRANSFORM", "device_name": "NeedleTipToReference",
                          "timestamp": 0.0, "body_size": 48}, late.messages[late.devices().index("NeedleTipToReference")][2])
        assert transform.matrix[0, 3] == pytest.approx(49.0)        # mm: the newest tip
        publisher.publish_tip([0.1, 0.0, 0.0], "lost")
        assert wait_for(lambda: late.devices().count("TrackingStatus") == 2 and first.devices()[-1] == "TrackingStatus")
        assert first.devices().count("NeedleTipToReference") >= 2    # the first client got it all too
    finally:
        first.close()
        publisher.close()


def test_a_client_that_stops_reading_is_dropped_and_the_others_keep_receiving():
    server = LatestMessageServer(port=0, idle_timeout=0.3)
    stuck = RawClient(server.port, read=False)
    reader = RawClient(server.port)
    try:
        assert wait_for(lambda: server.client_count == 2)
        for k in range(40):       # more than socket buffers hold; newest per device
            blob = pyigtl.ImageMessage(np.full((1, 1000, 2000), k, np.uint8), device_name=f"Big{k % 4}").pack()
            server.publish(f"Big{k % 4}", blob)
            time.sleep(0.02)
        assert wait_for(lambda: server.client_count == 1, timeout=5.0)
        assert server.dropped and "idle_timeout" in server.dropped[0][1]
        server.publish("Small", pyigtl.StringMessage("x", device_name="Small").pack())
        assert wait_for(lambda: "Small" in reader.devices(), timeout=5.0)
    finally:
        stuck.close()
        reader.close()
        server.close()


@pytest.mark.parametrize("started_by", ["--igtl-port", "[igtl] table"])
def test_a_pyigtl_client_watches_a_run(tmp_path, started_by):
    port = _free_port()
    if started_by == "--igtl-port":
        args = ["--igtl-port", str(port)]
    else:
        scenario = tmp_path / "watched.toml"
        scenario.write_text(f'name = "watched"\n[igtl]\nport = {port}\nhost = "127.0.0.1"\n')
        args = [str(scenario)]
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
    seen: dict[str, list] = {"NeedleTipToReference": [], "TrackingStatus": [], "ControllerMode": []}
    stop = threading.Event()

    def watch():
        while not stop.is_set():
            for name, values in seen.items():
                message = client.wait_for_message(name, timeout=0.01)
                if message is not None:
                    values.append(message.matrix.copy() if name == "NeedleTipToReference" else message.string)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        code = main(["run", *args, "--out", str(tmp_path / "run"), "--duration", "3", "--no-video", "--json"])
    finally:
        stop.set()
        watcher.join(timeout=2)
        client.stop()
    assert code in (0, 1)           # a 3-s cut run does not reach its target
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["frames"] > 10
    assert seen["NeedleTipToReference"] and seen["TrackingStatus"] and seen["ControllerMode"]
    tip = seen["NeedleTipToReference"][-1]
    assert tip.shape == (4, 4) and np.all(np.isfinite(tip)) and np.linalg.norm(tip[:3, 3]) > 1.0   # mm
    assert set(seen["ControllerMode"]) <= {mode.value for mode in Mode}
    assert set(seen["TrackingStatus"]) <= {status.value for status in TrackingStatus}
