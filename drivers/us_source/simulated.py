"""Simulated scanner: the world's renderer at the probe's current pose (a thin adaptor; the image
formation lives in drivers/sim/render.py). The runner steps the world; `read()` images it now."""
from __future__ import annotations

from typing import Optional

from needle.drivers.sim.media import preset
from needle.drivers.sim.render import Renderer
from needle.types import Frame
from needle.drivers.us_source.base import SourceBase


class SimulatedScanner(SourceBase):
    def __init__(self, world, renderer: Optional[Renderer] = None, fps: Optional[float] = None,
                 source_id: str = "sim", seed: int = 0):
        self.world = world
        self.renderer = renderer or Renderer(world.geometry, preset(world.config.medium), seed=seed)
        self.fps = float(fps if fps is not None else world.config.image.fps)
        self.source_id = source_id
        self.index = 0
        self._last_t: Optional[float] = None

    @property
    def frame_period(self) -> float:
        return 1.0 / self.fps

    def due(self, t: Optional[float] = None) -> bool:
        """True when a frame is due at world time t (default: now) at the scanner's frame rate."""
        t = self.world.t if t is None else t
        return self._last_t is None or t - self._last_t >= self.frame_period - 1e-9

    def read(self) -> Frame:
        """One frame of the world as it is now; t_acquired is the world's (sim) time."""
        frame = self.renderer.frame(self.world.snapshot(), index=self.index, source_id=self.source_id)
        self._last_t = frame.t_acquired
        self.index += 1
        return frame

    def __iter__(self):
        raise TypeError("SimulatedScanner has no end: call read() after stepping the world")
