"""CiA 402 stage drives over CANopen (the `canopen` library on python-can).

`StageBus` is the master: one python-can bus (any interface, from configuration), one `Cia402Axis`
per stage axis, SYNC-driven cyclic synchronous position, a heartbeat watchdog, EMCY handling and
the quick-stop-every-axis reaction to faults. See `drivers/mock` for the drives it talks to in tests.

Sim-clock dry run (deterministic; the runner owns time)::

    config = StageBusConfig(bus=BusConfig(interface="virtual", channel="dry-run"))
    rig = MockRig(config.bus, world.axes, config.axes, steps_axes=False).start()   # world steps axes
    clock = SimClock()
    bus = StageBus(config, clock, on_event=log.write)
    bus.start(); bus.enable()
    while running:
        for command in stage_commands:          # needle.types.StageCommand
            bus.command(command)                # raises MotionRefused once a fault is latched
        samples = bus.cycle()                   # {axis: EncoderSample at this SYNC's time}
        world.step(config.cycle_period); clock.advance(config.cycle_period)

Hardware: the same code with `BusConfig(interface="socketcan", channel="can0")`, `WallClock()`,
no MockRig, and `bus.run_until(...)` (or the runner's own loop) pacing cycles in real time.
CSP convention: the target sent with SYNC k is reached at SYNC k+1 (the drive interpolates over
the cycle), so send the setpoint for t + cycle_period.
"""
from needle.drivers.can.clock import SimClock, WallClock
from needle.drivers.can.config import AxisConfig, BusConfig, StageBusConfig
from needle.drivers.can.errors import DriveError, MotionRefused
from needle.drivers.can.stage_bus import StageBus

__all__ = ["AxisConfig", "BusConfig", "DriveError", "MotionRefused", "SimClock", "StageBus",
           "StageBusConfig", "WallClock"]
