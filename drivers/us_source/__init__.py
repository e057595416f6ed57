"""Ultrasound image sources. Each produces `needle.types.Frame`s with acquisition timestamps:

- `SimulatedScanner`: renders the simulated world at the probe's current pose,
- `ReplaySource`: a GOT-10k sequence folder or a video file (OpenCV), at the recorded rate or as
  fast as possible,
- `OpenIGTLinkSource`: IMAGE messages (+ probe TRANSFORM) from a PLUS server, with stall detection.
"""
from needle.drivers.us_source.base import ImageSource
from needle.drivers.us_source.config import SourceConfig, open_source
from needle.drivers.us_source.igtl_client import IgtlSourceConfig, OpenIGTLinkSource
from needle.drivers.us_source.replay import ReplaySource
from needle.drivers.us_source.simulated import SimulatedScanner

__all__ = ["IgtlSourceConfig", "ImageSource", "OpenIGTLinkSource", "ReplaySource", "SimulatedScanner",
           "SourceConfig", "open_source"]
