"""A rack of mock drives on one bus: its own python-can connection (like separate hardware), one
SYNC subscription that steps every drive in a fixed order, and, with the wall clock, a servo thread
that advances the axes in real time between SYNCs."""
from __future__ import annotations

import threading
import time
from typing import Callable, Iterable, Mapping

import canopen

from needle.drivers.can.config import AxisConfig, BusConfig, StageBusConfig
from needle.drivers.mock.drive import MockDrive
from needle.drivers.sim.axis import StageAxis

SYNC_COB_ID = 0x80


class MockRig:
    def __init__(self, bus: BusConfig, axes: Mapping[str, StageAxis], configs: Iterable[AxisConfig],
                 simulated: bool = True, steps_axes: bool = True, servo_period: float = 0.002,
                 after_step: Callable[[], None] | None = None):
        """`axes`: the StageAxis behind each drive, by axis name (e.g. `world.axes`).
        `steps_axes=False` when the world steps its own axes (the drive then only commands them).
        `after_step`: called after every servo step of the wall-clock servo thread (publishes the axes)."""
        self.bus_config = bus
        self.simulated = simulated
        self.servo_period = servo_period
        self.after_step = after_step
        self.drives: dict[str, MockDrive] = {}
        for config in configs:
            if config.name not in axes:
                raise KeyError(f"MockRig: no StageAxis for axis '{config.name}'")
            self.drives[config.name] = MockDrive(config, axes[config.name], simulated, steps_axes)
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.1   # receive-thread poll: bounds how long close() waits
        self._servo: threading.Thread | None = None
        self._stop = threading.Event()

    @classmethod
    def for_stage_bus(cls, config: StageBusConfig, axes: Mapping[str, StageAxis] | None = None,
                      simulated: bool = True, **kwargs) -> "MockRig":
        """Mock drives matching a master configuration; fresh StageAxis objects if none are given."""
        axes = axes if axes is not None else {a.name: StageAxis(a.name) for a in config.axes}
        return cls(config.bus, axes, config.axes, simulated=simulated, **kwargs)

    def start(self) -> "MockRig":
        b = self.bus_config
        self.network.bus = b.open()
        self.network.connect()
        for drive in self.drives.values():
            drive.attach(self.network)
        self.network.subscribe(SYNC_COB_ID, self._on_sync)
        for drive in self.drives.values():
            drive.boot()
        if not self.simulated:
            self._stop.clear()
            self._servo = threading.Thread(target=self._servo_loop, name="mock-servo", daemon=True)
            self._servo.start()
        return self

    def _on_sync(self, can_id, data, timestamp) -> None:
        counter = data[0] if len(data) else 0
        # wall clock: python-can stamps frames with time.time() where they are sent or received; the
        # age lets each drive latch its encoder at the SYNC edge (sim clock: delivery is instantaneous)
        age = 0.0 if self.simulated or not timestamp else time.time() - timestamp
        for drive in self.drives.values():
            drive.on_sync(counter, sync_age=age)

    def _servo_loop(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(self.servo_period):
            now = time.monotonic()
            dt, last = now - last, now
            for drive in self.drives.values():
                left = dt
                while left > 0:   # sub-steps keep the servo loop stable after a late wake-up
                    h = min(left, self.servo_period)
                    drive.step(h)
                    left -= h
                drive.t = now
            if self.after_step is not None:
                self.after_step()

    def close(self) -> None:
        self._stop.set()
        if self._servo is not None:
            self._servo.join(timeout=1.0)
            self._servo = None
        for drive in self.drives.values():
            drive.node.nmt.stop_heartbeat()
        self.network.disconnect()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()
