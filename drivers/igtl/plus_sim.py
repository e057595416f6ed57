"""A PLUS-like OpenIGTLink server for dry runs and tests: streams Frames as IMAGE messages
(`Image_Reference`) and the probe pose as TRANSFORM (`ProbeToReference`), the way PLUS does."""
from __future__ import annotations

import time
from typing import Optional

import numpy as np
import pyigtl

from needle.drivers.igtl.server import BoundIgtlServer, image_message
from needle.types import Frame


class PlusLikeServer:
    def __init__(self, host: str = "127.0.0.1", port: int = 0, image_device: str = "Image_Reference",
                 transform_device: str = "ProbeToReference"):
        self.server = BoundIgtlServer(host, port)
        self.image_device = image_device
        self.transform_device = transform_device

    @property
    def port(self) -> int:
        return self.server.port

    def wait_for_client(self, timeout: float = 5.0) -> bool:
        end = time.monotonic() + timeout
        while not self.server.is_connected():
            if time.monotonic() > end:
                return False
            time.sleep(0.01)
        return True

    def send(self, frame: Frame, timestamp: Optional[float] = None, wait: bool = True) -> None:
        """Send the probe transform (if the frame has a pose) then the image; `timestamp` is the
        sender's unix time of acquisition (default: now)."""
        timestamp = time.time() if timestamp is None else timestamp
        if frame.probe_pose is not None:
            matrix = np.eye(4)
            matrix[:3, 3] = frame.probe_pose.position * 1e3
            self.server.send_message(pyigtl.TransformMessage(matrix, timestamp=timestamp,
                                                             device_name=self.transform_device), wait=wait)
        self.server.send_message(image_message(frame.image, frame.pixel_spacing, self.image_device, timestamp),
                                 wait=wait)

    def close(self) -> None:
        self.server.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
