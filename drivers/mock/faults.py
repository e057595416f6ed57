"""Faults a mock drive can be told to have, and what each one does on the wire.

| kind            | the drive does                                            | the master sees / does            |
|-----------------|-----------------------------------------------------------|-----------------------------------|
| FOLLOWING_ERROR | mechanism jams; error > 0x6065 for 0x6066 -> FAULT        | EMCY 0x8611 -> quick stop all     |
| OVER_CURRENT    | FAULT at once                                             | EMCY 0x2310 -> quick stop all     |
| LIMIT_SWITCH    | limit switch input active (as a real end-of-travel hit)   | EMCY 0x8612 -> quick stop all     |
| HEARTBEAT_STOP  | stops producing heartbeats, keeps running                 | HEARTBEAT_LOST after the timeout  |
| FROZEN_ENCODER  | position actual stops changing, velocity actual reads 0   | ENCODER_FROZEN -> quick stop all  |
| DROP_TPDO       | sends no TPDOs for `cycles` SYNCs                         | STALE samples; PDO_TIMEOUT after  |
|                 |                                                           | max_missed_cycles                 |
| DELAY_TPDO      | sends each TPDO pair one SYNC late for `cycles` SYNCs     | STALE samples (age known from the |
|                 |                                                           | SYNC counter); PDO_TIMEOUT likewise|
| ENCODER_JUMP    | position actual jumps by ENCODER_JUMP_M and stays offset  | ENCODER_JUMP (control safety:     |
|                 | (lost counts, a slipped encoder coupling)                 | a step no axis can make) -> stop  |
| DROP_RPDO       | ignores received RPDOs for `cycles` SYNCs (keeps the old  | following error grows; the drive  |
|                 | setpoint, as after lost frames)                           | faults if it exceeds the window   |

A drive fault (FAULT state) needs the master's fault reset once the cause is gone;
`MockDrive.clear()` removes an injected cause.
"""
from __future__ import annotations

from enum import Enum


class MockFault(str, Enum):
    FOLLOWING_ERROR = "following_error"
    OVER_CURRENT = "over_current"
    LIMIT_SWITCH = "limit_switch"
    HEARTBEAT_STOP = "heartbeat_stop"
    FROZEN_ENCODER = "frozen_encoder"
    DROP_TPDO = "drop_tpdo"
    DELAY_TPDO = "delay_tpdo"
    DROP_RPDO = "drop_rpdo"
    ENCODER_JUMP = "encoder_jump"


ENCODER_JUMP_M = 0.005   # m the reported position jumps by (ENCODER_JUMP)
Faults = dict[MockFault, dict]      # a drive's injected faults: kind -> {"cycles", "side", "at", "position"}
SYNC_COUNTED = (MockFault.DROP_TPDO, MockFault.DELAY_TPDO, MockFault.DROP_RPDO)   # last `cycles` SYNCs


def count_down(faults: Faults) -> None:
    """One SYNC has passed: the SYNC-counted faults that have run their cycles are gone."""
    for kind in SYNC_COUNTED:
        entry = faults.get(kind)
        if entry is not None:
            entry["cycles"] -= 1
            if entry["cycles"] <= 0:
                del faults[kind]
