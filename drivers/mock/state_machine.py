"""The CiA 402 device control state machine: where a controlword leads from each state, and the
statusword bits that show the state. What happens on entering a state (stop ramps, fault reset) is
the drive's (drivers/mock/drive.py)."""
from __future__ import annotations

from typing import Callable

from needle.drivers.can import cia402 as ds

VOLTAGE_ENABLED_STATES = (ds.SWITCHED_ON, ds.OPERATION_ENABLED, ds.QUICK_STOP_ACTIVE, ds.FAULT_REACTION_ACTIVE)
QUICK_STOP_OPTIONS_STAYING = (5, 6, 7, 8)   # 0x605A: stay in QUICK STOP ACTIVE after the stop


def next_state(state: str, controlword: int, previous: int, *, fault_cause_present: bool,
               stopped: bool, quick_stop_option: Callable[[], int]) -> str:
    """The state the controlword leads to (`previous`: the controlword before it, for the fault reset
    edge). `stopped`: a quick stop ramp is over; `quick_stop_option` reads 0x605A (only when needed)."""
    shutdown = controlword & 0x87 == 0x06
    switch_on = controlword & 0x8F == 0x07
    enable = controlword & 0x8F == 0x0F
    disable_voltage = controlword & 0x82 == 0x00
    quick_stop = controlword & 0x86 == 0x02
    fault_reset = bool(controlword & ds.CW_FAULT_RESET_BIT) and not previous & ds.CW_FAULT_RESET_BIT
    if state == ds.FAULT:
        return ds.SWITCH_ON_DISABLED if fault_reset and not fault_cause_present else state
    if state == ds.FAULT_REACTION_ACTIVE:
        return state
    if disable_voltage:
        return ds.SWITCH_ON_DISABLED
    if state == ds.SWITCH_ON_DISABLED:
        return ds.READY_TO_SWITCH_ON if shutdown else state
    if state == ds.READY_TO_SWITCH_ON:
        # enable operation from READY TO SWITCH ON is transition 3 then 4
        return (ds.SWITCHED_ON if switch_on else ds.OPERATION_ENABLED if enable
                else ds.SWITCH_ON_DISABLED if quick_stop else state)
    if state == ds.SWITCHED_ON:
        return (ds.OPERATION_ENABLED if enable else ds.READY_TO_SWITCH_ON if shutdown
                else ds.SWITCH_ON_DISABLED if quick_stop else state)
    if state == ds.OPERATION_ENABLED:
        return (ds.QUICK_STOP_ACTIVE if quick_stop else ds.SWITCHED_ON if switch_on
                else ds.READY_TO_SWITCH_ON if shutdown else state)
    if state == ds.QUICK_STOP_ACTIVE and enable and stopped:
        if quick_stop_option() in QUICK_STOP_OPTIONS_STAYING:
            return ds.OPERATION_ENABLED   # transition 16
    return state


def state_bits(state: str) -> int:
    """The statusword bits of the state itself (plus remote: the drive always follows the bus)."""
    sw = ds.STATE_BITS[state] | ds.SW_REMOTE
    if state in VOLTAGE_ENABLED_STATES:
        sw |= ds.SW_VOLTAGE_ENABLED
    return sw
