"""The `canopen` stage transport: the project's CANopen master (drivers/can) to CiA 402 drives on one
python-can bus: mock drives backed by the world's axes (in this process or their own), and drives the
project did not write, whose encoders the world follows."""
from __future__ import annotations

from typing import Callable, Optional

from needle.drivers.can import BusConfig, DriveError, StageBus, StageBusConfig
from needle.drivers.can.config import AxisDriveSection
from needle.drivers.mock import MockRig
from needle.drivers.mock.process import MockRigProcess
from needle.drivers.sim.axis import AxisState, StageAxis
from needle.types import AXES, AxisStatus, EncoderSample
from needle.events import Event, Fault


def stage_bus_config(drives, cycle: float, limits, simulated: bool = True) -> StageBusConfig:
    """The master's configuration from a scenario's `[drives]` table: the bus, and per axis the drive
    as `[drives.axes.<axis>]` describes it (node id, EDS, scaling, inversion, homing, limits, mode);
    soft limits default to the control layer's position limits. On the sim clock the master may wait
    longer for a cycle's TPDOs (wall time does not count there; a loaded machine must not look like a
    dropped frame)."""
    bus = BusConfig(interface=drives.interface, channel=drives.channel, port=drives.port)
    axes = []
    for name in AXES:
        limit = getattr(limits, name)
        section = drives.axes.get(name, AxisDriveSection())
        axes.append(section.axis_config(name, (limit.position_min, limit.position_max)))
    return StageBusConfig(bus=bus, axes=tuple(axes), mode=drives.mode, configure_pdos=drives.configure_pdos,
                          velocity_feedforward=drives.velocity_feedforward,
                          cycle_period=cycle, pdo_wait=2.0 if simulated else 0.25)


class EncoderFollowedAxis(StageAxis):
    """A world axis that a drive the project did not write moves: the simulated world places the
    needle and the probe where that drive's encoder says (each cycle's EncoderSample), so a dry run
    with third-party drives images what they do. Same reads as StageAxis; commands go over CANopen."""

    def __init__(self, axis: StageAxis):
        super().__init__(axis.name, axis.limits, axis.gains,
                         AxisState(position=axis.position, setpoint=axis.position), enabled=False)

    def follow(self, sample: EncoderSample) -> None:
        # setpoint = position: the drive's own following error (0x60F4) is in the master's samples
        self.state = AxisState(position=sample.position, velocity=sample.velocity, setpoint=sample.position,
                               setpoint_velocity=sample.velocity,
                               at_limit_min=bool(sample.status & AxisStatus.LIMIT_MIN),
                               at_limit_max=bool(sample.status & AxisStatus.LIMIT_MAX))
        self.enabled = bool(sample.status & AxisStatus.ENABLED)

    def step(self, dt: float) -> None:
        pass            # the drive moves the axis

    def command(self, setpoint: float, velocity: float = 0.0) -> None:
        raise DriveError(f"axis '{self.name}' is a drive on the CAN bus: command it over CANopen")


class CanStages:
    """CANopen master (StageBus) to mock drives backed by the world's axes, on one python-can bus."""

    transport = "canopen"

    def __init__(self, world, clock, config: StageBusConfig, mocks: tuple[str, ...],
                 on_event: Optional[Callable[[Event], None]] = None, mock_process: bool = False):
        self.world = world
        self.clock = clock
        self.config = config
        self.stopped = False
        mocked = tuple(a for a in config.axes if a.name in mocks)
        self.rig = None
        if mocked and mock_process:
            # the drives move their own copies of the axes; the world follows them through shared memory
            self.rig = MockRigProcess(config.bus, world.axes, mocked)
            world.axes.update(self.rig.mirrors)
        elif mocked:
            self.rig = MockRig(config.bus, {a.name: world.axes[a.name] for a in mocked}, mocked,
                               simulated=bool(getattr(clock, "is_simulated", False)), steps_axes=False)
        # axes without a mock drive are real (or third-party) drives: the world follows their encoders
        self.followed = {a.name: EncoderFollowedAxis(world.axes[a.name]) for a in config.axes if a.name not in mocks}
        world.axes.update(self.followed)
        self.bus = StageBus(config, clock, on_event=on_event)
        # sim clock, drives in this process: the runner steps the world; while the master parks the
        # drives at close, this object does
        self._world_steps_axes = bool(mocked) and not mock_process and bool(getattr(clock, "is_simulated", False))

    def _step_world(self, samples) -> None:
        for axis in self.world.axes.values():
            axis.step(self.config.cycle_period)

    def start(self) -> None:
        if self.rig is not None:
            self.rig.start()
        self.bus.start()
        self.bus.enable()

    @property
    def sends_commands(self) -> bool:
        """Whether setpoints reach the drives now (not after a fault or a quick stop)."""
        return not self.bus.faulted and not self.stopped

    def command(self, command) -> None:
        # after a fault or a quick stop the drives refuse setpoints until reset: send none
        if self.sends_commands:
            self.bus.command(command)

    def cycle(self) -> dict[str, EncoderSample]:
        samples = self.bus.cycle()
        for name, axis in self.followed.items():
            if name in samples:
                axis.follow(samples[name])
        return samples

    def quick_stop(self, reason: str) -> None:
        self.stopped = True
        self.bus.quick_stop_all(reason)

    def after_step(self) -> None:
        pass

    def faults(self) -> list[Fault]:
        return self.bus.faults()

    def inject(self, kind: str, axis: str, cycles: int = 1) -> None:
        """A MockFault for one drive (`cycles`: how many SYNCs a TPDO loss / delay burst lasts)."""
        from needle.drivers.mock import MockFault

        if self.rig is None or axis not in self.rig.drives:
            raise ValueError(f"injection '{kind}': axis '{axis}' is not a mock drive")
        self.rig.drives[axis].inject(MockFault(kind), cycles=cycles)

    def close(self) -> None:
        try:
            self.bus.close(each_cycle=self._step_world if self._world_steps_axes else None)
        finally:
            if self.rig is not None:
                self.rig.close()
