"""The mock drive's own reads and writes of its object dictionary values, as integers.

Values live in the LocalNode's data store (what a master reads and writes over SDO and PDO). The drive
stores its actual values there directly: going through `LocalNode.set_data` would run the write
callbacks, which are for the master's writes (controlword, mode of operation, heartbeat time).
"""
from __future__ import annotations

import canopen
from canopen.objectdictionary import ODVariable

from needle.drivers.can import cia402 as ds


class DriveDictionary:
    def __init__(self, node: canopen.LocalNode):
        self.node = node

    def variable(self, index: int, subindex: int = 0) -> ODVariable:
        var = self.node.object_dictionary.get_variable(index, subindex)
        if var is None:
            raise KeyError(f"0x{index:04X}:{subindex:02X} is not in the mock drive's object dictionary")
        return var

    def get(self, index: int, subindex: int = 0) -> int:
        """The value as configured or stored, else the EDS default."""
        return self.variable(index, subindex).decode_raw(self.node.get_data(index, subindex))

    def put(self, index: int, value: int, subindex: int = 0) -> None:
        self.node.data_store.setdefault(index, {})[subindex] = self.variable(index, subindex).encode_raw(int(value))

    def cycle_period(self) -> float:
        """s: the communication cycle period (0x1006, µs), one SYNC interval."""
        return self.get(ds.COMMUNICATION_CYCLE_PERIOD) * 1e-6
