"""OpenIGTLink client source: B-mode IMAGE messages from a PLUS server (or anything that speaks
OpenIGTLink), with the probe TRANSFORM when the server sends one, and stall detection.

Connection (drivers/igtl/receiver.py): CRC-64 checked, messages above `max_message_bytes` refused,
and after the server goes away (a PLUS restart) the client reconnects with back-off from
`reconnect_initial` to `reconnect_max` seconds, never spinning. Every change is an event:
IGTL_CONNECTED / IGTL_DISCONNECTED, STREAM_STALLED / STREAM_RESUMED, MESSAGE_REJECTED.

Images: one 2-D frame (k = 1) per message. Grey uint8 is taken as is. Converted explicitly:
- RGB / RGBA -> luminance Y = 0.299 R + 0.587 G + 0.114 B (ITU-R BT.601), with `rgb_to_luminance`;
- any other scalar type (uint16, int16, float32, ...) only with `intensity_window = [low, high]`:
  low -> 0, high -> 255, linear between, clipped (a fixed window, never per-frame stretching, so
  the same tissue keeps the same grey from frame to frame).
Everything else (3-D volumes, 2 components, other types without a window) is rejected with an event.
The image's orientation and origin (IMAGE's ijk-to-world matrix) go to `Frame.image_to_reference`,
the full probe TRANSFORM to `Frame.probe_to_reference` (metres); `Frame.probe_pose` is its translation.

Timestamps: OpenIGTLink stamps each message with the sender's unix time of acquisition. The frame's
`t_acquired` is that instant on the run's clock: arrival time on `clock` minus the message's age at
arrival (never negative), so the estimator sees the real transport latency. This assumes the
sender's clock is synchronised to ours (NTP/PTP, as in a lab set-up). A timestamp of 0 (sender
does not stamp) or one more than `max_timestamp_age` away from ours: the arrival time is used,
with a TIMESTAMP_UNUSABLE event (once, until usable stamps come back).
"""
from __future__ import annotations

import time
from typing import Callable, Optional

import numpy as np
from pydantic import Field, model_validator

from needle.config import StrictModel
from needle.drivers.can.clock import WallClock
from needle.drivers.igtl.receiver import IgtlReceiver, Received
from needle.types import Frame
from needle.drivers.us_source.base import SourceBase
from needle.events import Event, Severity
from needle.geometry import ImageGeometry, ProbePose

POLL = 0.005   # s between looks at the receiver's inbox
LUMINANCE = np.array([0.299, 0.587, 0.114])
MM = 1e-3


class IgtlSourceConfig(StrictModel):
    host: str = Field("127.0.0.1", description="PLUS server address")
    port: int = Field(18944, ge=1, le=65535)
    image_device: str = "Image_Reference"
    probe_transform_device: Optional[str] = Field("ProbeToReference", description="TRANSFORM giving the probe "
                                                  "pose in the reference frame (None: ignore)")
    stall_timeout: float = Field(1.0, gt=0, description="s without an image before the stream counts as stalled")
    read_timeout: float = Field(0.1, gt=0, description="s read() waits for an image before returning None")
    max_message_bytes: int = Field(64 << 20, gt=0, description="larger messages are refused (the connection "
                                                               "is re-established)")
    reconnect_initial: float = Field(0.1, gt=0, description="s before the first reconnection attempt")
    reconnect_max: float = Field(2.0, gt=0, description="s between attempts at most (doubling up to it)")
    rgb_to_luminance: bool = Field(True, description="convert RGB/RGBA images to luminance (BT.601)")
    intensity_window: Optional[tuple[float, float]] = Field(
        None, description="[low, high] grey window for non-uint8 images (uint16, float32, ...): low -> 0, "
                          "high -> 255; without it such images are rejected")
    max_timestamp_age: float = Field(5.0, gt=0, description="s a message timestamp may differ from our clock "
                                                            "before the arrival time is used instead")

    @model_validator(mode="after")
    def _check(self):
        if self.intensity_window is not None and not self.intensity_window[0] < self.intensity_window[1]:
            raise ValueError(f"intensity_window {list(self.intensity_window)}: low must be below high")
        if self.reconnect_max < self.reconnect_initial:
            raise ValueError(f"reconnect_max ({self.reconnect_max}) must be at least reconnect_initial "
                             f"({self.reconnect_initial})")
        return self


class Unusable(ValueError):
    """An IMAGE message this source cannot turn into a frame (the reason is the message)."""


class OpenIGTLinkSource(SourceBase):
    def __init__(self, config: IgtlSourceConfig | None = None, clock=None,
                 on_event: Optional[Callable[[Event], None]] = None):
        self.config = c = config or IgtlSourceConfig()
        self.clock = clock or WallClock()
        self.on_event = on_event
        self.events: list[Event] = []
        self.source_id = f"igtl:{c.host}:{c.port}/{c.image_device}"
        self.receiver = IgtlReceiver(c.host, c.port, c.max_message_bytes, c.reconnect_initial, c.reconnect_max)
        self.index = 0
        self.probe_pose: Optional[ProbePose] = None
        self.probe_to_reference: Optional[np.ndarray] = None
        self._last_arrival = time.monotonic()   # a never-starting stream stalls too
        self._stalled = False
        self._timestamp_unusable = False
        self._probe_rotated = False

    @property
    def connected(self) -> bool:
        return self.receiver.connected

    @property
    def stalled(self) -> bool:
        self._check_stall()
        return self._stalled

    def _event(self, code: str, message: str, severity: Severity) -> None:
        event = Event(self.clock.now(), "drivers.us_source.igtl", code, message, severity)
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)

    def _drain(self) -> None:
        """What the receive thread saw, as events on the caller's thread."""
        for happening in self.receiver.happenings():
            severity = Severity.INFO if happening.code == "CONNECTED" else Severity.WARNING
            code = "MESSAGE_REJECTED" if happening.code == "MESSAGE_REJECTED" else f"IGTL_{happening.code}"
            self._event(code, f"{self.source_id}: {happening.message}", severity)

    def _check_stall(self) -> None:
        silent = time.monotonic() - self._last_arrival
        if not self._stalled and silent > self.config.stall_timeout:
            self._stalled = True
            self._event("STREAM_STALLED", f"{self.source_id}: no image for {silent:.2f} s "
                        f"(timeout {self.config.stall_timeout} s)", Severity.WARNING)

    def read(self, timeout: Optional[float] = None) -> Optional[Frame]:
        """The newest image (older ones are superseded in the receiver), or None if none arrived
        within `timeout` (default config.read_timeout)."""
        timeout = self.config.read_timeout if timeout is None else timeout
        end = time.monotonic() + timeout
        while True:
            self._drain()
            self._update_probe()
            received = self.receiver.take(self.config.image_device)
            if received is not None:
                self._update_probe()   # PLUS sends the transform of the same instant alongside
                try:
                    return self._frame(received)
                except Unusable as exc:
                    # a message this source cannot use is dropped with a warning, never a crash
                    self._event("MESSAGE_REJECTED", f"{self.source_id}: {exc}", Severity.WARNING)
            self._check_stall()
            if time.monotonic() >= end:
                return None
            time.sleep(POLL)

    def _update_probe(self) -> None:
        device = self.config.probe_transform_device
        if not device:
            return
        received = self.receiver.take(device)
        if received is None:
            return
        message = received.message
        kind = getattr(message, "message_type", type(message).__name__)
        matrix = np.asarray(getattr(message, "matrix", None), dtype=float) if kind == "TRANSFORM" else np.zeros(0)
        if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
            self._event("MESSAGE_REJECTED", f"{self.source_id}: '{device}' is a {kind} message without a "
                        "finite 4x4 matrix, not a TRANSFORM (probe pose unchanged)", Severity.WARNING)
            return
        pose = matrix.copy()
        pose[:3, 3] *= MM
        pose.setflags(write=False)
        self.probe_to_reference = pose
        self.probe_pose = ProbePose(*map(float, pose[:3, 3]))
        angle = _rotation_angle_deg(pose[:3, :3])
        if angle > 1.0 and not self._probe_rotated:
            self._event("PROBE_ROTATED", f"{self.source_id}: probe pose rotated {angle:.1f} deg from the reference "
                        "axes; the controller's imaging model takes the probe axes parallel to the reference: "
                        "it uses the translation (the full pose is in frame.probe_to_reference)", Severity.WARNING)
        self._probe_rotated = angle > 1.0

    def _frame(self, received: Received) -> Frame:
        image, spacing, image_to_reference = _plane(received.message, self.config)
        now_mono = time.monotonic()
        since_arrival = now_mono - received.arrival
        age = self._age_at_arrival(received, since_arrival)
        self._last_arrival = received.arrival
        if self._stalled:
            self._stalled = False
            self._event("STREAM_RESUMED", f"{self.source_id}: images again", Severity.INFO)
        geometry = ImageGeometry(width_px=image.shape[1], height_px=image.shape[0],
                                 spacing_x=spacing[0], spacing_z=spacing[1])
        frame = Frame(image=image, t_acquired=self.clock.now() - since_arrival - age, geometry=geometry,
                      probe_pose=self.probe_pose, source_id=self.source_id, index=self.index,
                      image_to_reference=image_to_reference, probe_to_reference=self.probe_to_reference)
        self.index += 1
        return frame

    def _age_at_arrival(self, received: Received, since_arrival: float) -> float:
        stamp = float(getattr(received.message, "timestamp", 0.0) or 0.0)
        age = (time.time() - since_arrival) - stamp
        usable = stamp > 0 and abs(age) <= self.config.max_timestamp_age
        if not usable and not self._timestamp_unusable:
            why = "is 0 (the sender does not stamp its messages)" if stamp <= 0 else \
                f"is {age:+.1f} s from this machine's clock (limit {self.config.max_timestamp_age} s)"
            self._event("TIMESTAMP_UNUSABLE", f"{self.source_id}: the image timestamp {why}; using the arrival "
                        "time as the acquisition time", Severity.WARNING)
        self._timestamp_unusable = not usable
        return max(0.0, age) if usable else 0.0

    def close(self) -> None:
        self.receiver.close()


def _rotation_angle_deg(rotation: np.ndarray) -> float:
    cosine = (np.trace(rotation) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def _plane(message, config: IgtlSourceConfig) -> tuple[np.ndarray, tuple[float, float], np.ndarray]:
    """H x W uint8 image, (lateral, axial) spacing in m and the pixel -> reference matrix (m) of an
    IMAGE message, or Unusable. PLUS sends 2-D frames as voxels (k=1, j=rows, i=columns)."""
    kind = getattr(message, "message_type", type(message).__name__)
    device = getattr(message, "device_name", "?")
    if kind != "IMAGE" or not hasattr(message, "image"):
        raise Unusable(f"'{device}' sent a {kind} message, expected IMAGE")
    voxels = np.asarray(message.image)
    matrix = np.asarray(message.ijk_to_world_matrix, dtype=float)
    components = voxels.shape[3] if voxels.ndim == 4 else 1
    if voxels.ndim not in (3, 4) or voxels.shape[0] != 1:
        raise Unusable(f"IMAGE '{device}' is a {'x'.join(map(str, voxels.shape[:3]))} volume (k x rows x "
                       "columns), expected one 2-D frame (k = 1)")
    image = voxels[0]
    if components in (3, 4):
        if not config.rgb_to_luminance:
            raise Unusable(f"IMAGE '{device}' has {components} colour components; set rgb_to_luminance = true")
        image = image[..., :3].astype(np.float64) @ LUMINANCE
        if voxels.dtype == np.uint8:
            image = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    elif components != 1:
        raise Unusable(f"IMAGE '{device}' has {components} components per pixel (expected 1 grey or 3/4 colour)")
    if image.dtype != np.uint8:
        if config.intensity_window is None:
            raise Unusable(f"IMAGE '{device}' is {voxels.dtype} (not uint8); set source.igtl.intensity_window "
                           "= [low, high] to map its values to 0..255")
        low, high = config.intensity_window
        scaled = (image.astype(np.float64) - low) * (255.0 / (high - low))
        image = np.clip(np.rint(np.nan_to_num(scaled, nan=0.0)), 0, 255).astype(np.uint8)
    if image.ndim != 2 or image.size == 0 or min(image.shape) < 2:
        raise Unusable(f"IMAGE '{device}' is {'x'.join(map(str, image.shape)) or 'empty'} px, not a 2-D frame")
    spacing_ijk = np.linalg.norm(matrix[:3, :3], axis=0) * MM
    spacing = (float(spacing_ijk[0]), float(spacing_ijk[1]))
    if not all(np.isfinite(v) and v > 0 for v in spacing) or not np.all(np.isfinite(matrix)):
        raise Unusable(f"IMAGE '{device}' has pixel spacing {spacing} m (must be finite and > 0)")
    to_reference = matrix.copy()
    to_reference[:3, :] *= MM              # mm -> m (rotation columns carry the spacing)
    to_reference.setflags(write=False)
    image = np.ascontiguousarray(image)
    image.setflags(write=False)
    return image, spacing, to_reference
