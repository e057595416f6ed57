"""OpenIGTLink server that publishes the tip estimate to 3D Slicer.

- TRANSFORM `NeedleTipToReference`: 4x4, translation = tip in W (the reference frame), millimetres
  as OpenIGTLink/Slicer expect; rotation = identity, or the needle direction as the z axis if given,
- STRING `TrackingStatus`: tracking / searching / lost (+ anything the caller adds),
- STRING `ControllerMode` (during a run): the supervisor's mode,
- IMAGE `AnnotatedImage` (optional): the frame with overlays, spacing in mm.

`TipPublisher` serves any number of clients, newest message per device only (latest_server.py).

pyigtl's OpenIGTLinkServer binds 127.0.0.1 by default, but any other address goes through a
network-interface lookup, and it installs process-wide SIGINT/SIGTERM handlers (which fails outside
the main thread). `BoundIgtlServer` binds exactly the configured address (127.0.0.1 unless told
otherwise) and leaves signal handling alone. Port 0 picks a free port (see `.port`).
"""
from __future__ import annotations

import socketserver
from typing import Optional

import numpy as np
import pyigtl
from pydantic import Field
from pyigtl.comm import OpenIGTLinkBase, TCPRequestHandler

from needle.config import StrictModel
from needle.drivers.igtl.latest_server import LatestMessageServer
from needle.errors import UserError


class IgtlServerConfig(StrictModel):
    host: str = Field("127.0.0.1", description="address to bind; 127.0.0.1 keeps it on this machine")
    port: int = Field(18945, ge=0, le=65535, description="TCP port (PLUS usually has 18944; 0 = any free port)")
    tip_device: str = "NeedleTipToReference"
    status_device: str = "TrackingStatus"
    image_device: str = "AnnotatedImage"
    send_image: bool = False
    mode_device: str = Field("ControllerMode", description="STRING with the supervisor's mode during a run")
    idle_timeout: float = Field(5.0, gt=0, description="s a client may leave data unread before it is dropped")
    max_clients: int = Field(8, ge=1, le=64, description="clients served at once; one more connecting drops "
                                                         "the one that has gone longest without taking data")


class BoundIgtlServer(pyigtl.OpenIGTLinkServer):
    """pyigtl server bound to an explicit address, without signal handlers."""

    allow_reuse_address = True

    def __init__(self, host: str = "127.0.0.1", port: int = 0, start_now: bool = True):
        OpenIGTLinkBase.__init__(self)
        self.host = host
        try:
            socketserver.TCPServer.__init__(self, (host, port), TCPRequestHandler)
        except OSError as exc:
            raise UserError(f"OpenIGTLink server {host}:{port}: cannot bind ({exc.strerror})") from None
        self.port = self.server_address[1]
        self._previous_signal_handlers = {}
        if start_now:
            self.start()

    def stop(self) -> None:
        self._close_server()


def tip_matrix(tip_world, direction=None) -> np.ndarray:
    """4x4 homogeneous transform in millimetres: translation = tip; z axis = needle direction."""
    matrix = np.eye(4)
    matrix[:3, 3] = np.asarray(tip_world, dtype=float) * 1e3
    if direction is not None:
        z = np.asarray(direction, dtype=float)
        z = z / np.linalg.norm(z)
        helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        matrix[:3, 0], matrix[:3, 1], matrix[:3, 2] = x, np.cross(z, x), z
    return matrix


def image_message(image: np.ndarray, spacing_m: tuple[float, float], device: str,
                  timestamp: Optional[float] = None) -> pyigtl.ImageMessage:
    """A 2-D image as PLUS sends it: voxels (k=1, j=rows, i=columns), spacing in mm."""
    matrix = np.diag([spacing_m[0] * 1e3, spacing_m[1] * 1e3, 1.0, 1.0])
    voxels = np.ascontiguousarray(image[np.newaxis, ...])
    return pyigtl.ImageMessage(voxels, ijk_to_world_matrix=matrix, timestamp=timestamp, device_name=device)


class TipPublisher:
    """Publishes tip estimates, status strings (and optionally annotated images) to every connected
    OpenIGTLink client (3D Slicer), newest message per device only. Never waits on a client: a slow
    or absent Slicer cannot stall the control loop."""

    def __init__(self, config: IgtlServerConfig | None = None):
        self.config = config or IgtlServerConfig()
        self.server = LatestMessageServer(self.config.host, self.config.port, self.config.idle_timeout,
                                          self.config.max_clients)
        self.sent = 0

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def connected(self) -> bool:
        return self.server.client_count > 0

    def _publish(self, message) -> None:
        self.server.publish(message.device_name, message.pack())
        self.sent += 1

    def publish_tip(self, tip_world, status: str, direction=None, timestamp: Optional[float] = None) -> None:
        """`tip_world`: (3,) metres in W; `status`: e.g. needle.types.TrackingStatus value."""
        c = self.config
        self._publish(pyigtl.TransformMessage(tip_matrix(tip_world, direction), timestamp=timestamp,
                                              device_name=c.tip_device))
        self.publish_status(str(getattr(status, "value", status)), timestamp=timestamp)

    def publish_status(self, text: str, device: Optional[str] = None, timestamp: Optional[float] = None) -> None:
        self._publish(pyigtl.StringMessage(text, timestamp=timestamp, device_name=device or self.config.status_device))

    def publish_image(self, image: np.ndarray, spacing_m: tuple[float, float],
                      timestamp: Optional[float] = None) -> None:
        if not self.config.send_image:
            return
        self._publish(image_message(image, spacing_m, self.config.image_device, timestamp))

    def close(self) -> None:
        self.server.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
