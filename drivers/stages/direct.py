"""The `direct` stage transport: the simulated axes commanded in-process, no bus in between."""
from __future__ import annotations

from typing import Callable, Optional

from needle.types import AxisStatus, EncoderSample
from needle.events import Event, Fault, Severity


class DirectStages:
    """The simulated axes commanded in-process (the drive's position loop lives in StageAxis)."""

    transport = "direct"

    def __init__(self, world, clock, on_event: Optional[Callable[[Event], None]] = None):
        self.world = world
        self.clock = clock
        self.on_event = on_event
        self.stopped = False

    def start(self) -> None:
        pass

    @property
    def sends_commands(self) -> bool:
        """Whether setpoints reach the axes now (not after a quick stop)."""
        return not self.stopped

    def command(self, command) -> None:
        if self.sends_commands:
            self.world.axes[command.axis].command(command.position, command.velocity)

    def cycle(self) -> dict[str, EncoderSample]:
        t = self.clock.now()
        status = AxisStatus.ENABLED | AxisStatus.HOMED | (AxisStatus.QUICK_STOP if self.stopped else AxisStatus.NONE)
        return {name: EncoderSample(t, name, axis.position, axis.velocity, status)
                for name, axis in self.world.axes.items()}

    def quick_stop(self, reason: str) -> None:
        if not self.stopped:
            self.stopped = True
            self.after_step()
            if self.on_event:
                self.on_event(Event(self.clock.now(), "drivers.stages", "QUICK_STOP",
                                    f"quick stop of every axis ({reason})", Severity.WARNING))

    def after_step(self) -> None:
        # A quick stop brakes each axis at its acceleration limit and holds it where it comes to rest:
        # the setpoint follows the braking axis with zero velocity.
        if self.stopped:
            for axis in self.world.axes.values():
                axis.command(axis.position, 0.0)

    def faults(self) -> list[Fault]:
        return []

    def inject(self, kind: str, axis: str, cycles: int = 1) -> None:
        raise ValueError(f"injection '{kind}' needs drives.transport = 'canopen' (mock drives)")

    def close(self) -> None:
        pass
