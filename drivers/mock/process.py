"""Mock drives in their own process, the way separate drive hardware sits beside the controller.

In one process the mock drives' receive, servo and heartbeat threads share the controller's interpreter
lock: while the control thread renders a frame or solves the MPC, a SYNC can wait milliseconds before a
mock drive answers it, which real drives never do. Here the rig (`MockRig`, wall clock, its servo
thread stepping the axes) runs in a spawned process on a bus that crosses processes (python-can's
`udp_multicast`, or `socketcan` on a vcan / real interface).

The physical result of the drives, each axis' position and velocity, is what the simulated world needs
to place the needle and the probe: the child publishes it into shared memory after every servo step,
and `MirroredAxis` reads it there in place of the world's own StageAxis (which the world then no longer
steps; the axes move only on CANopen commands).
"""
from __future__ import annotations

from typing import Iterable, Mapping

from needle.child_process import SPAWN, ChildProcess, error_reply, serve
from needle.drivers.can.config import AxisConfig, BusConfig
from needle.drivers.can.errors import DriveError
from needle.drivers.sim.axis import AxisState, StageAxis

# per axis in the shared array: position, velocity, setpoint, setpoint velocity, limit min, limit max, enabled
FIELDS = 7
START_TIMEOUT_S = 60.0
IN_PROCESS_INTERFACES = ("virtual",)     # python-can interfaces that do not cross process boundaries


class MirroredAxis:
    """Read-only view of an axis that a mock drive in another process moves (same reads as StageAxis)."""

    def __init__(self, axis: StageAxis, shared, index: int):
        self.name = axis.name
        self.limits = axis.limits
        self.gains = axis.gains
        self._shared = shared
        self._base = index * FIELDS

    @property
    def state(self) -> AxisState:
        v = self._shared[self._base:self._base + FIELDS]
        return AxisState(position=v[0], velocity=v[1], setpoint=v[2], setpoint_velocity=v[3],
                         at_limit_min=bool(v[4]), at_limit_max=bool(v[5]))

    @property
    def position(self) -> float:
        return self._shared[self._base]

    @property
    def velocity(self) -> float:
        return self._shared[self._base + 1]

    @property
    def following_error(self) -> float:
        return self._shared[self._base + 2] - self._shared[self._base]

    @property
    def enabled(self) -> bool:
        return bool(self._shared[self._base + 6])

    def step(self, dt: float) -> None:
        pass        # the drive process steps the real axis

    def command(self, setpoint: float, velocity: float = 0.0) -> None:
        raise DriveError(f"axis '{self.name}' is driven by a mock drive process: command it over CANopen")

    def hold(self) -> None:
        self.command(self.position)


class RemoteDrive:
    """What the controller process may do to one mock drive: inject and clear faults (tests, scenarios)."""

    def __init__(self, rig: "MockRigProcess", name: str):
        self._rig = rig
        self.name = name

    def inject(self, kind, cycles: int = 1, side: str = "max") -> None:
        self._rig._request("inject", self.name, str(getattr(kind, "value", kind)), cycles, side)

    def clear(self, kind=None) -> None:
        self._rig._request("clear", self.name, None if kind is None else str(getattr(kind, "value", kind)))


class MockRigProcess:
    """`MockRig` in a spawned process; `axes` (e.g. the world's) are handed over and replaced by
    `mirrors`, which follow the drives' axes through shared memory."""

    def __init__(self, bus: BusConfig, axes: Mapping[str, StageAxis], configs: Iterable[AxisConfig],
                 servo_period: float = 0.002):
        if bus.interface in IN_PROCESS_INTERFACES:
            raise DriveError(f"mock drives in their own process need a CAN interface that crosses processes "
                             f"(udp_multicast, or socketcan on vcan0 / can0); '{bus.interface}' reaches only "
                             "its own process")
        self.configs = tuple(configs)
        self._shared = SPAWN.Array("d", FIELDS * len(self.configs), lock=False)
        axes = {c.name: axes[c.name] for c in self.configs}
        for index, c in enumerate(self.configs):
            _publish_axis(self._shared, index, axes[c.name])
        self.mirrors = {c.name: MirroredAxis(axes[c.name], self._shared, i) for i, c in enumerate(self.configs)}
        self.drives = {c.name: RemoteDrive(self, c.name) for c in self.configs}
        self._child = ChildProcess(_serve, (bus, axes, self.configs, self._shared, servo_period),
                                   "mock drive process", DriveError)

    def start(self) -> "MockRigProcess":
        self._child.start()
        self._child.receive(START_TIMEOUT_S, "start")
        return self

    def _request(self, *message) -> None:
        self._child.request(*message)

    def close(self) -> None:
        self._child.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


def _publish_axis(shared, index: int, axis: StageAxis) -> None:
    s, b = axis.state, index * FIELDS
    shared[b:b + FIELDS] = [s.position, s.velocity, s.setpoint, s.setpoint_velocity,
                            float(s.at_limit_min), float(s.at_limit_max), float(axis.enabled)]


def _serve(conn, bus: BusConfig, axes: dict, configs: tuple, shared, servo_period: float) -> None:
    """The drive process: the rig on the wall clock; answers inject / clear from the controller."""
    from needle.drivers.mock.rig import MockRig

    order = [c.name for c in configs]

    def publish() -> None:
        for index, name in enumerate(order):
            _publish_axis(shared, index, axes[name])

    def inject(name, kind, cycles, side) -> tuple:
        rig.drives[name].inject(kind, cycles=cycles, side=side)
        return ("ok",)

    def clear(name, kind) -> tuple:
        rig.drives[name].clear(kind)
        return ("ok",)

    try:
        rig = MockRig(bus, axes, configs, simulated=False, steps_axes=True, servo_period=servo_period,
                      after_step=publish).start()
    except Exception as exc:
        conn.send(error_reply(f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ok",))
    try:
        serve(conn, {"inject": inject, "clear": clear})     # until the controller closes or is gone
    finally:
        rig.close()
