"""CiA 402 (drives and motion control) and CiA 301 facts shared by the master and the mock drive:
object indices, controlword commands, statusword decoding, EMCY codes and the project's PDO layout.

Transition tables and mode numbers come from `canopen.profiles.p402` so that there is one source.
"""
from __future__ import annotations

from canopen.profiles.p402 import OperationMode, State402

# --- object dictionary indices (CiA 301 / CiA 402) -------------------------------------------
HEARTBEAT_PRODUCER_TIME = 0x1017
COMMUNICATION_CYCLE_PERIOD = 0x1006
SYNC_COUNTER_OVERFLOW = 0x1019
SYNC_COUNTER_ECHO = 0x2010          # the mock drive's manufacturer object: the SYNC counter the TPDO values belong to
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
IDENTITY = 0x1018
SUPPORTED_DRIVE_MODES = 0x6502
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
FAULT_REACTION_OPTION = 0x605E
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
FOLLOWING_ERROR_WINDOW = 0x6065
FOLLOWING_ERROR_TIMEOUT = 0x6066
VELOCITY_ACTUAL = 0x606C
TARGET_POSITION = 0x607A
HOME_OFFSET = 0x607C
SOFTWARE_POSITION_LIMIT = 0x607D
MAX_PROFILE_VELOCITY = 0x607F
PROFILE_VELOCITY = 0x6081
PROFILE_ACCELERATION = 0x6083
PROFILE_DECELERATION = 0x6084
QUICK_STOP_DECELERATION = 0x6085
HOMING_METHOD = 0x6098
HOMING_SPEEDS = 0x6099
HOMING_ACCELERATION = 0x609A
VELOCITY_OFFSET = 0x60B1
INTERPOLATION_TIME_PERIOD = 0x60C2
FOLLOWING_ERROR_ACTUAL = 0x60F4
DIGITAL_INPUTS = 0x60FD

# --- PDOs ------------------------------------------------------------------------------------
# The layout is chosen per drive from its EDS (drivers/can/pdo_layout.py). Synchronous transmission
# (type 1): RPDOs take effect at the next SYNC, TPDOs answer every SYNC.
SYNCHRONOUS = 1

# --- controlword ----------------------------------------------------------------------------
CW_SHUTDOWN = State402.CW_SHUTDOWN                  # -> READY TO SWITCH ON
CW_SWITCH_ON = State402.CW_SWITCH_ON                # -> SWITCHED ON
CW_ENABLE_OPERATION = State402.CW_OPERATION_ENABLED  # -> OPERATION ENABLED
CW_DISABLE_VOLTAGE = State402.CW_DISABLE_VOLTAGE    # -> SWITCH ON DISABLED
CW_QUICK_STOP = State402.CW_QUICK_STOP              # -> QUICK STOP ACTIVE
CW_FAULT_RESET_BIT = 0x0080                         # rising edge: FAULT -> SWITCH ON DISABLED
CW_NEW_SETPOINT_BIT = 0x0010                        # profile position: new set-point / homing: start
CW_CHANGE_IMMEDIATELY_BIT = 0x0020
CW_HALT_BIT = 0x0100

# --- statusword -----------------------------------------------------------------------------
NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY_TO_SWITCH_ON = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

STATE_BITS = {  # the statusword value of each state's masked bits (bit 5 "quick stop" set where it is 1)
    NOT_READY: 0x0000,
    SWITCH_ON_DISABLED: 0x0040,
    READY_TO_SWITCH_ON: 0x0021,
    SWITCHED_ON: 0x0023,
    OPERATION_ENABLED: 0x0027,
    QUICK_STOP_ACTIVE: 0x0007,
    FAULT_REACTION_ACTIVE: 0x000F,
    FAULT: 0x0008,
}
SW_VOLTAGE_ENABLED = 1 << 4
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_OP_SPECIFIC_12 = 1 << 12   # CSP: drive follows the target; PP: set-point acknowledge; homing: attained
SW_OP_SPECIFIC_13 = 1 << 13   # CSP/PP: following error; homing: homing error


def state_from_statusword(statusword: int) -> str:
    for name, (mask, value) in State402.SW_MASK.items():
        if statusword & mask == value:
            return name
    return NOT_READY


def controlword_towards(state: str, target: str) -> int | None:
    """Controlword that makes the next CiA 402 transition from `state` toward `target`
    (None when already there or no transition is possible by command, e.g. FAULT REACTION)."""
    if state == target:
        return None
    direct = State402.TRANSITIONTABLE.get((state, target))
    if direct is not None:
        return direct
    if target in (SWITCH_ON_DISABLED, READY_TO_SWITCH_ON) and state in (OPERATION_ENABLED, SWITCHED_ON,
                                                                          QUICK_STOP_ACTIVE):
        return CW_DISABLE_VOLTAGE
    step = State402.next_state_indirect(state)
    if step is None or step == state:
        return None
    return State402.TRANSITIONTABLE.get((state, step))


# --- EMCY (CiA 301 / CiA 402 error codes) -------------------------------------------------------
EMCY_CONTINUOUS_OVER_CURRENT = 0x2310
EMCY_POSITION_SENSOR = 0x7320
EMCY_HEARTBEAT_ERROR = 0x8130
EMCY_FOLLOWING_ERROR = 0x8611
EMCY_REFERENCE_LIMIT = 0x8612      # used here for "limit switch active"
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_CURRENT = 0x02
ERROR_REGISTER_DEVICE_PROFILE = 0x20

EMCY_NAMES = {
    EMCY_CONTINUOUS_OVER_CURRENT: "continuous over-current",
    EMCY_POSITION_SENSOR: "position sensor fault",
    EMCY_HEARTBEAT_ERROR: "heartbeat / life guard error",
    EMCY_FOLLOWING_ERROR: "following error",
    EMCY_REFERENCE_LIMIT: "limit switch / reference limit",
}

CSP = OperationMode.CYCLIC_SYNCHRONOUS_POSITION
PROFILE_POSITION = OperationMode.PROFILED_POSITION
HOMING = OperationMode.HOMING

# bit of each mode in 0x6502 "supported drive modes"
MODE_SUPPORT_BIT = {PROFILE_POSITION: 0, HOMING: 5, CSP: 7}
MODE_NAMES = {PROFILE_POSITION: "PP", HOMING: "HM", CSP: "CSP"}
CIA402_PROFILE = 402        # 0x1000 low 16 bits
