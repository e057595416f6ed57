"""OpenIGTLink client source: B-mode IMAGE messages from a PLUS server (or anything that speaks
OpenIGTLink), with the probe TRANSFORM when the server sends one, and stall detection.

Timestamps: OpenIGTLink stamps each message with the sender's unix time of acquisition. The frame's
`t_acquired` is that instant on the run's clock: arrival time on `clock` minus the message's age
(`time.time() - message.timestamp`, never negative), so the estimator sees the real transport
latency. This assumes the sender's clock is synchronised to ours (NTP/PTP, as in a lab set-up).

Stall: no IMAGE for `stall_timeout` seconds -> `stalled` is True and one STREAM_STALLED warning
event is emitted (STREAM_RESUMED when images come back). pyigtl reconnects by itself.
"""
from __future__ import annotations

import time
from typing import Callable, Optional

import cv2
import numpy as np
import pyigtl
from pydantic import Field

from needle.config import StrictModel
from needle.drivers.can.clock import WallClock
from needle.drivers.types import Frame
from needle.drivers.us_source.base import SourceBase
from needle.events import Event, Severity
from needle.geometry import ProbePose, ImageGeometry

POLL = 0.005   # s between looks at pyigtl's inbox


class IgtlSourceConfig(StrictModel):
    host: str = Field("127.0.0.1", description="PLUS server address")
    port: int = Field(18944, ge=1, le=65535)
    image_device: str = "Image_Reference"
    probe_transform_device: Optional[str] = Field("ProbeToReference", description="TRANSFORM giving the probe "
                                                  "pose in the reference frame (None: ignore)")
    stall_timeout: float = Field(1.0, gt=0, description="s without an image before the stream counts as stalled")
    read_timeout: float = Field(0.1, gt=0, description="s read() waits for an image before returning None")


class OpenIGTLinkSource(SourceBase):
    def __init__(self, config: IgtlSourceConfig | None = None, clock=None,
                 on_event: Optional[Callable[[Event], None]] = None):
        self.config = config or IgtlSourceConfig()
        self.clock = clock or WallClock()
        self.on_event = on_event
        self.events: list[Event] = []
        self.source_id = f"igtl:{self.config.host}:{self.config.port}/{self.config.image_device}"
        self.client = pyigtl.OpenIGTLinkClient(host=self.config.host, port=self.config.port, start_now=True)
        self.index = 0
        self.probe_pose: Optional[ProbePose] = None
        self._last_arrival = time.monotonic()   # a never-starting stream stalls too
        self._stalled = False

    @property
    def connected(self) -> bool:
        return self.client.is_connected()

    @property
    def stalled(self) -> bool:
        self._check_stall()
        return self._stalled

    def _event(self, code: str, message: str, severity: Severity) -> None:
        event = Event(self.clock.now(), "drivers.us_source.igtl", code, message, severity)
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)

    def _check_stall(self) -> None:
        silent = time.monotonic() - self._last_arrival
        if not self._stalled and silent > self.config.stall_timeout:
            self._stalled = True
            self._event("STREAM_STALLED", f"{self.source_id}: no image for {silent:.2f} s "
                        f"(timeout {self.config.stall_timeout} s)", Severity.WARNING)

    def _take(self, device: str):
        with self.client.lock_incoming_messages:
            return self.client.incoming_messages.pop(device, None)

    def read(self, timeout: Optional[float] = None) -> Optional[Frame]:
        """The newest image (older ones waiting in pyigtl's inbox are superseded), or None if none
        arrived within `timeout` (default config.read_timeout)."""
        timeout = self.config.read_timeout if timeout is None else timeout
        end = time.monotonic() + timeout
        while True:
            self._update_probe()
            message = self._take(self.config.image_device)
            if message is not None:
                self._update_probe()   # PLUS sends the transform of the same instant alongside
                problem = _image_problem(message)
                if problem is None:
                    return self._frame(message)
                # a message this source cannot use is dropped with a warning, never a crash
                self._event("MESSAGE_REJECTED", f"{self.source_id}: {problem}", Severity.WARNING)
            self._check_stall()
            if time.monotonic() >= end:
                return None
            time.sleep(POLL)

    def _update_probe(self) -> None:
        device = self.config.probe_transform_device
        if device:
            message = self._take(device)
            if message is not None:
                matrix = np.asarray(getattr(message, "matrix", None), dtype=float) \
                    if getattr(message, "message_type", "") == "TRANSFORM" else np.zeros(0)
                if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
                    self._event("MESSAGE_REJECTED", f"{self.source_id}: '{device}' is a "
                                f"{getattr(message, 'message_type', type(message).__name__)} message without a "
                                "finite 4x4 matrix, not a TRANSFORM (probe pose unchanged)", Severity.WARNING)
                    return
                translation = matrix[:3, 3] * 1e-3
                self.probe_pose = ProbePose(*map(float, translation))

    def _frame(self, message) -> Frame:
        arrival_mono = time.monotonic()
        age = max(0.0, time.time() - float(message.timestamp))
        image, spacing = _plane(message)
        self._last_arrival = arrival_mono
        if self._stalled:
            self._stalled = False
            self._event("STREAM_RESUMED", f"{self.source_id}: images again", Severity.INFO)
        geometry = ImageGeometry(width_px=image.shape[1], height_px=image.shape[0],
                                 spacing_x=spacing[0], spacing_z=spacing[1])
        frame = Frame(image=image, t_acquired=self.clock.now() - age, geometry=geometry,
                      probe_pose=self.probe_pose, source_id=self.source_id, index=self.index)
        self.index += 1
        return frame

    def close(self) -> None:
        self.client.stop()


def _image_problem(message) -> Optional[str]:
    """Why an IMAGE-device message cannot be a frame (None if it can)."""
    kind = getattr(message, "message_type", type(message).__name__)
    device = getattr(message, "device_name", "?")
    if kind != "IMAGE" or not hasattr(message, "image"):
        return f"'{device}' sent a {kind} message, expected IMAGE"
    try:
        image, spacing = _plane(message)
    except (ValueError, TypeError, IndexError, AttributeError, cv2.error) as exc:
        return f"IMAGE '{device}' cannot be read ({type(exc).__name__}: {exc})"
    if image.ndim != 2 or image.size == 0 or min(image.shape) < 2:
        return f"IMAGE '{device}' is {'x'.join(map(str, image.shape)) or 'empty'} px, not a 2-D frame"
    if not all(np.isfinite(v) and v > 0 for v in spacing):
        return f"IMAGE '{device}' has pixel spacing {spacing} m (must be finite and > 0)"
    return None


def _plane(message) -> tuple[np.ndarray, tuple[float, float]]:
    """H x W uint8 image and (lateral, axial) spacing in m from an IMAGE message. PLUS sends 2-D
    frames as voxels (k=1, j=rows, i=columns); pyigtl's own 2-D send arrives as (rows, cols, 1)."""
    voxels = np.asarray(message.image)
    matrix = np.asarray(message.ijk_to_world_matrix, dtype=float)
    spacing_ijk = np.linalg.norm(matrix[:3, :3], axis=0) * 1e-3
    if voxels.ndim == 4:                     # components last: colour -> grey
        voxels = voxels[..., :3].mean(axis=-1) if voxels.shape[-1] >= 3 else voxels[..., 0]
    if voxels.ndim == 3 and voxels.shape[0] == 1:
        image, spacing = voxels[0], (spacing_ijk[0], spacing_ijk[1])
    elif voxels.ndim == 3 and voxels.shape[2] == 1:
        image, spacing = voxels[:, :, 0], (spacing_ijk[1], spacing_ijk[2])
    elif voxels.ndim == 2:
        image, spacing = voxels, (spacing_ijk[0], spacing_ijk[1])
    else:
        image, spacing = voxels[voxels.shape[0] // 2], (spacing_ijk[0], spacing_ijk[1])  # a volume: middle slice
    if image.dtype != np.uint8:
        image = cv2.normalize(image.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    image = np.ascontiguousarray(image)
    image.setflags(write=False)
    return image, (float(spacing[0]), float(spacing[1]))
