"""What the mock drive watches and reports: limit switches, following error, injected faults and PDO
length errors become faults and EMCY messages; on the sim clock it produces its heartbeat too."""
from __future__ import annotations

from typing import Callable, Optional

import canopen

from needle.drivers.can import cia402 as ds
from needle.drivers.can.config import AxisConfig
from needle.drivers.mock.canopen_adapter import nmt_state_code
from needle.drivers.mock.dictionary import DriveDictionary
from needle.drivers.mock.faults import Faults, MockFault
from needle.drivers.sim.axis import StageAxis

EMCY_PDO_LENGTH, EMCY_PDO_LENGTH_EXCEEDED = 0x8210, 0x8220     # CiA 301: PDO not processed (length)
ERROR_REGISTER_COMMUNICATION = 0x10
FAULT_STATES = (ds.FAULT, ds.FAULT_REACTION_ACTIVE)


class LimitSwitches:
    """The drive's limit switch inputs: the axis at a travel end, or a forced (injected) switch."""

    def __init__(self, axis: StageAxis, faults: Faults):
        self.axis = axis
        self.faults = faults
        self.before: Optional[str] = None

    def active(self) -> Optional[str]:
        forced = self.faults.get(MockFault.LIMIT_SWITCH)
        if forced is not None:
            return "min" if forced["side"] == "min" else "max"
        if self.axis.state.at_limit_min:
            return "min"
        if self.axis.state.at_limit_max:
            return "max"
        return None

    def update(self) -> tuple[Optional[str], bool]:
        """(the active switch, whether it just became active)."""
        limit = self.active()
        hit = limit is not None and limit != self.before
        self.before = limit
        return limit, hit

    def rearm(self) -> None:
        """Homed on a switch: it is no hit to report."""
        self.before = self.active()


class Supervision:
    """Faults and their EMCY. `on_fault` enters FAULT REACTION ACTIVE (the drive's state machine)."""

    def __init__(self, node: canopen.LocalNode, od: DriveDictionary, config: AxisConfig, axis: StageAxis,
                 faults: Faults, switches: LimitSwitches, on_fault: Callable[[], None],
                 note: Callable[[str], None]):
        self.node, self.od, self.config, self.axis = node, od, config, axis
        self.faults = faults
        self.switches = switches
        self.on_fault = on_fault
        self.note = note
        self.fault_code = 0
        self.following_error_flag = False
        self._ferr_time = 0.0
        self._pdo_length_error = False

    def fault_cause_present(self) -> bool:
        # a forced switch persists until cleared; a real end-of-travel hit may be reset to move away
        return MockFault.LIMIT_SWITCH in self.faults

    def check(self, state: str, homing: bool) -> None:
        """Once per SYNC: switch inputs to 0x60FD; over-current, a limit switch hit in operation,
        a following error beyond 0x6065 for longer than 0x6066 -> fault."""
        limit, hit = self.switches.update()
        self.od.put(ds.DIGITAL_INPUTS, (1 if limit == "min" else 0) | (2 if limit == "max" else 0))
        if state in FAULT_STATES:
            return
        if MockFault.OVER_CURRENT in self.faults:
            del self.faults[MockFault.OVER_CURRENT]   # a one-off event; the reset clears it
            self.fault(ds.EMCY_CONTINUOUS_OVER_CURRENT, ds.ERROR_REGISTER_CURRENT)
            return
        if hit and not homing and state == ds.OPERATION_ENABLED:
            self.fault(ds.EMCY_REFERENCE_LIMIT, ds.ERROR_REGISTER_GENERIC, data=limit.encode())
            return
        if state == ds.OPERATION_ENABLED and not homing:
            window = self.od.get(ds.FOLLOWING_ERROR_WINDOW)
            timeout = self.od.get(ds.FOLLOWING_ERROR_TIMEOUT) * 1e-3
            ferr = abs(self.config.to_counts(self.axis.following_error))
            self._ferr_time = self._ferr_time + self.od.cycle_period() if ferr > window else 0.0
            self.following_error_flag = ferr > window
            if ferr > window and self._ferr_time >= timeout:
                self.fault(ds.EMCY_FOLLOWING_ERROR, ds.ERROR_REGISTER_DEVICE_PROFILE)

    def on_enable(self) -> None:
        self._ferr_time = 0.0
        self.following_error_flag = False

    def fault(self, code: int, register: int, data: bytes = b"") -> None:
        register |= ds.ERROR_REGISTER_GENERIC      # CiA 301: bit 0 is set whenever any error is
        self.fault_code = code
        self.od.put(ds.ERROR_CODE, code)
        self.od.put(ds.ERROR_REGISTER, register)
        self.node.emcy.send(code, register, data[:5])
        self.on_fault()
        self.note(f"fault 0x{code:04X}")

    def reset_fault(self) -> None:
        """The master's fault reset (FAULT -> SWITCH ON DISABLED)."""
        self.fault_code = 0
        self.od.put(ds.ERROR_CODE, 0)
        self.od.put(ds.ERROR_REGISTER, 0)
        self.node.emcy.reset()

    def rpdo_length_error(self, received: int, expected: int, cob_id: int) -> None:
        """CiA 301: a PDO of the wrong length is not processed; EMCY 0x8210 (too short) or 0x8220 (too
        long), communication error in the error register."""
        self._pdo_length_error = True
        register = ds.ERROR_REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION | self.od.get(ds.ERROR_REGISTER)
        self.od.put(ds.ERROR_REGISTER, register)
        self.node.emcy.send(EMCY_PDO_LENGTH if received < expected else EMCY_PDO_LENGTH_EXCEEDED, register)
        self.note(f"RPDO 0x{cob_id:X} of {received} bytes (expected {expected}) not processed")

    def rpdo_length_ok(self) -> None:
        """An RPDO of the right length: a communication error from an earlier one is gone."""
        if not self._pdo_length_error:
            return
        self._pdo_length_error = False
        register = self.od.get(ds.ERROR_REGISTER) & ~ERROR_REGISTER_COMMUNICATION
        register = 0 if register == ds.ERROR_REGISTER_GENERIC and not self.fault_code else register
        self.od.put(ds.ERROR_REGISTER, register)
        if not self.fault_code:
            self.node.emcy.reset(register)


class SimHeartbeat:
    """Heartbeat production on the sim clock (the wall clock uses canopen's own heartbeat thread)."""

    def __init__(self, node: canopen.LocalNode, od: DriveDictionary, faults: Faults):
        self.node, self.od, self.faults = node, od, faults
        self.last: Optional[float] = None      # sim time of the last heartbeat; None: none since boot

    def produce(self, t: float) -> None:
        period = self.od.get(ds.HEARTBEAT_PRODUCER_TIME) * 1e-3
        if period <= 0 or MockFault.HEARTBEAT_STOP in self.faults:
            return
        if self.last is None or t - self.last >= period - 1e-9:
            self.node.network.send_message(0x700 + self.node.id, [nmt_state_code(self.node)])
            self.last = t
