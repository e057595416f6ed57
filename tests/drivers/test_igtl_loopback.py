"""OpenIGTLink loopback on 127.0.0.1: a PLUS-like server streams frames that our client turns into
Frames; our tip server's TRANSFORM/STRING reach a plain pyigtl client."""
from __future__ import annotations

import time

import numpy as np
import pyigtl
import pytest

from needle.drivers.igtl import IgtlServerConfig, PlusLikeServer, TipPublisher
from needle.types import Frame
from needle.drivers.us_source import IgtlSourceConfig, OpenIGTLinkSource
from needle.geometry import ImageGeometry, ProbePose
from waiting import wait_for


def _frame(k: int) -> Frame:
    image = np.full((48, 64), k * 10, dtype=np.uint8)
    image[10:20, 5 + k:15 + k] = 255
    return Frame(image=image, t_acquired=0.0, geometry=ImageGeometry(64, 48, 3e-4, 2.5e-4),
                 probe_pose=ProbePose(0.001 * k, 0.002, 0.003))




def _stream_codes(source):
    return [e.code for e in source.events if e.code.startswith("STREAM_")]


def test_plus_like_stream_arrives_as_frames_with_probe_pose():
    with PlusLikeServer(port=0) as plus:
        source = OpenIGTLinkSource(IgtlSourceConfig(port=plus.port, stall_timeout=0.3, read_timeout=2.0))
        try:
            assert plus.wait_for_client()
            received = []
            for k in range(3):
                sent_at = time.time() - 0.05   # acquired 50 ms before sending
                plus.send(_frame(k), timestamp=sent_at)
                frame = source.read()
                t_read = source.clock.now()
                assert frame is not None
                received.append((frame, t_read))
            for k, (frame, t_read) in enumerate(received):
                assert frame.image.shape == (48, 64) and frame.image.dtype == np.uint8
                np.testing.assert_array_equal(frame.image, _frame(k).image)
                assert frame.pixel_spacing == pytest.approx((3e-4, 2.5e-4), rel=1e-5)
                assert frame.probe_pose.position == pytest.approx([0.001 * k, 0.002, 0.003], abs=1e-9)
                assert frame.t_acquired <= t_read - 0.049   # stamped at acquisition: >= 50 ms old
                assert frame.t_acquired > t_read - 5.0
                assert frame.index == k
            assert not source.stalled
            # the stream stops: a stall is detected by timeout and reported once
            assert source.read(timeout=0.5) is None
            assert source.stalled
            assert _stream_codes(source) == ["STREAM_STALLED"]
            plus.send(_frame(5))
            assert source.read(timeout=2.0) is not None
            assert _stream_codes(source) == ["STREAM_STALLED", "STREAM_RESUMED"]
        finally:
            source.close()


def test_tip_publisher_reaches_a_pyigtl_client():
    publisher = TipPublisher(IgtlServerConfig(port=0, send_image=True))
    try:
        assert publisher.server.host == "127.0.0.1"
        client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=publisher.port)
        try:
            assert wait_for(lambda: publisher.connected)
            publisher.publish_tip([0.01, -0.002, 0.045], "tracking", direction=[0.0, 0.5, 0.866])
            transform = client.wait_for_message("NeedleTipToReference", timeout=5)
            status = client.wait_for_message("TrackingStatus", timeout=5)
            assert transform is not None and status is not None
            assert transform.matrix[:3, 3] == pytest.approx([10.0, -2.0, 45.0], abs=1e-4)   # mm
            assert transform.matrix[:3, 2] == pytest.approx([0.0, 0.5, 0.866], abs=1e-3)
            assert status.string == "tracking"
            annotated = np.zeros((30, 40), dtype=np.uint8)
            annotated[5, 7] = 255
            publisher.publish_image(annotated, (3e-4, 2.5e-4))
            image = client.wait_for_message("AnnotatedImage", timeout=5)
            assert image is not None
            np.testing.assert_array_equal(np.squeeze(image.image), annotated)
        finally:
            client.stop()
    finally:
        publisher.close()


def test_tip_publisher_binds_localhost_by_default():
    assert IgtlServerConfig().host == "127.0.0.1"
