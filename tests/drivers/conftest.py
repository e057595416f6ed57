"""Fixtures for the driver tests: a master and mock drives on a private virtual CAN bus."""
from __future__ import annotations

import itertools
import os

import pytest

from needle.drivers.can import BusConfig, SimClock, StageBus, StageBusConfig
from needle.drivers.mock import MockRig

_channels = itertools.count()


def fresh_channel() -> str:
    """A virtual bus name no other test (or helper process) shares."""
    return f"test-{os.getpid()}-{next(_channels)}"


class Bench:
    """Master + mock rig on one virtual bus, sim clock unless told otherwise."""

    def __init__(self, clock=None, simulated=True, **overrides):
        self.config = StageBusConfig(bus=BusConfig(channel=fresh_channel()), **overrides)
        self.rig = MockRig.for_stage_bus(self.config, simulated=simulated).start()
        self.clock = clock or SimClock()
        self.bus = StageBus(self.config, self.clock)
        self.bus.start()

    def step(self, n: int = 1, targets=None):
        """n cycles; `targets(t)` -> {axis: (position, velocity)} each cycle. Returns the samples."""
        history = []
        for _ in range(n):
            t = self.clock.now()
            if targets is not None:
                for axis, (position, velocity) in targets(t).items():
                    self.bus.set_target(axis, position, velocity)
            history.append(self.bus.cycle())
            self.clock.advance(self.config.cycle_period)
        return history

    def close(self):
        self.bus.close()
        self.rig.close()


@pytest.fixture
def bench():
    made = []

    def make(**kwargs):
        b = Bench(**kwargs)
        made.append(b)
        return b

    yield make
    for b in made:
        b.close()


@pytest.fixture
def channel() -> str:
    return fresh_channel()
