"""Mock drives backed by the simulated world's axes: the world steps them, the drives command them."""
from __future__ import annotations

import pytest

from needle.drivers.can import BusConfig, SimClock, StageBus, StageBusConfig
from needle.drivers.mock import MockFault, MockRig
from needle.drivers.sim.world import World


def test_csp_drives_the_world_axes_and_faults_stop_them(channel):
    world = World(seed=3)
    config = StageBusConfig(bus=BusConfig(channel=channel))
    rig = MockRig(config.bus, world.axes, config.axes, simulated=True, steps_axes=False).start()
    clock = SimClock()
    bus = StageBus(config, clock)
    try:
        bus.start()
        bus.enable()
        start = world.axes["needle"].position
        dt = config.cycle_period
        for _ in range(50):
            t = clock.now()
            bus.set_target("needle", start + 0.005 * t, 0.005)
            bus.set_target("probe_x", 0.002 * t, 0.002)
            samples = bus.cycle()
            world.step(dt)
            clock.advance(dt)
        assert world.axes["needle"].position == pytest.approx(start + 0.005 * clock.now(), abs=1e-4)
        assert samples["needle"].position == pytest.approx(world.axes["needle"].position, abs=1e-4)
        assert world.probe_pose().x == pytest.approx(0.002 * clock.now(), abs=5e-5)
        rig.drives["needle"].inject(MockFault.OVER_CURRENT)
        for _ in range(40):
            bus.cycle()
            world.step(dt)
            clock.advance(dt)
        assert bus.faulted and bus.all_stopped()
        assert abs(world.axes["needle"].velocity) < 1e-4 and abs(world.axes["probe_x"].velocity) < 1e-4
    finally:
        bus.close()
        rig.close()
