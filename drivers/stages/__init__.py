"""The stage transports: how the runner reaches the stage axes, in-process (`direct.py`) or over
CANopen (`canopen.py`), one file per backend behind one interface (`StageTransport`).

Both give the runner the same four calls per drive cycle: `command` each StageCommand, `cycle()`
(-> EncoderSamples of that cycle), and on a fault `quick_stop(reason)`. With CANopen the mock drives
(canopen LocalNodes on the python-can bus) command the axes from the RPDOs and answer with TPDOs, so
the controller sees real CANopen traffic. The mock drives share this process (the world steps the
physical axes), or, with `mock_process`, run in their own process like separate hardware (they step
the axes; the world reads them back, see drivers/mock/process.py). Axes not in `drives.mocks` are
drives the project did not write (real hardware, or tests/drivers/peers/cia402_e35.py): each is
described by its `[drives.axes.<axis>]` table and the world follows its encoder.
"""
from __future__ import annotations

from typing import Protocol

from needle.types import EncoderSample
from needle.events import Fault


class StageTransport(Protocol):
    """What the runner calls, whatever carries the commands to the axes."""

    transport: str                      # the scenario's drives.transport name

    def start(self) -> None: ...
    @property
    def sends_commands(self) -> bool: ...          # False after a quick stop or a drive fault
    def command(self, command) -> None: ...        # one StageCommand
    def cycle(self) -> dict[str, EncoderSample]: ...   # one drive cycle: the axes' samples
    def quick_stop(self, reason: str) -> None: ...
    def after_step(self) -> None: ...              # after each world step (sim clock)
    def faults(self) -> list[Fault]: ...
    def inject(self, kind: str, axis: str, cycles: int = 1) -> None: ...   # a mock drive fault
    def close(self) -> None: ...
