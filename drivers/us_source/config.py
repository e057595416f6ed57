"""Which image source a run uses, as configuration (e.g. a scenario's `[source]` table):

    kind = "sim"                       # render the simulated world (needs the world)
    kind = "replay"; path = "data/quick/seq0001"; rate = "recorded"   # or a video file
    kind = "igtl"; igtl = { host = "127.0.0.1", port = 18944, image_device = "Image_Reference" }
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

from pydantic import Field, model_validator

from needle.config import StrictModel
from needle.drivers.us_source.igtl_client import IgtlSourceConfig
from needle.errors import ConfigError


class SourceConfig(StrictModel):
    kind: Literal["sim", "replay", "igtl"] = "sim"
    path: Optional[Path] = Field(None, description="replay: a GOT-10k sequence folder or a video file")
    rate: Literal["recorded", "fast"] = Field("fast", description="replay pacing")
    fps: Optional[float] = Field(None, gt=0, description="sim: frame rate (default: the world's); "
                                                         "replay: override the recorded rate")
    igtl: IgtlSourceConfig = Field(default_factory=IgtlSourceConfig)

    @model_validator(mode="after")
    def _path_for_replay(self):
        if self.kind == "replay" and self.path is None:
            raise ValueError("kind 'replay' needs 'path' (a sequence folder or a video file)")
        return self


def open_source(config: SourceConfig, world=None, clock=None, on_event=None):
    """Build the configured source. `world` is required for kind 'sim'."""
    if config.kind == "sim":
        if world is None:
            raise ConfigError("source kind 'sim' needs the simulated world (no world in this run)")
        from needle.drivers.us_source.simulated import SimulatedScanner
        return SimulatedScanner(world, fps=config.fps)
    if config.kind == "replay":
        from needle.drivers.us_source.replay import ReplaySource
        start = clock.now() if clock is not None else 0.0
        return ReplaySource(config.path, rate=config.rate, fps=config.fps, start_time=start)
    from needle.drivers.us_source.igtl_client import OpenIGTLinkSource
    return OpenIGTLinkSource(config.igtl, clock=clock, on_event=on_event)
