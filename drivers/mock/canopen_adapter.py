"""What the mock drive needs from a canopen LocalNode beyond its plain public API, one function per need.

The mock runs its own heartbeat on the sim clock, so it must keep canopen from starting the wall-clock
heartbeat thread a LocalNode starts by itself, and it sends the NMT state byte itself. Each function
says which canopen behaviour it relies on; tests/drivers/test_canopen_adapter.py checks that behaviour
on a real LocalNode, so a canopen upgrade that changes it fails there rather than inside the drive.
"""
from __future__ import annotations

import canopen
from canopen.nmt import NMT_COMMANDS, NMT_STATES

_STATE_CODES = {name: code for code, name in NMT_STATES.items()}


def drop_heartbeat_write_handler(node: canopen.LocalNode) -> None:
    """Stop the node from (re)starting canopen's heartbeat thread when 0x1017 is written.

    LocalNode registers its NMT slave's `on_write` as a write callback, and that callback starts a
    wall-clock periodic heartbeat on every 0x1017 write. LocalNode can add write callbacks but has no
    way to remove one, so this is the single access to its private callback list.
    """
    node._write_callbacks.remove(node.nmt.on_write)


def enter_pre_operational(node: canopen.LocalNode) -> None:
    """Put the node in PRE-OPERATIONAL the way a received NMT command does, starting no heartbeat.

    The public `nmt.state` setter starts canopen's wall-clock heartbeat on INITIALISING ->
    PRE-OPERATIONAL; the NMT command handler (`nmt.on_command`, public) only changes the state (and
    refreshes a heartbeat that is already running), which leaves the heartbeat to the mock.
    """
    node.nmt.on_command(0, bytes([NMT_COMMANDS["PRE-OPERATIONAL"], node.id]), 0.0)


def nmt_state_code(node: canopen.LocalNode) -> int:
    """The node's NMT state as the byte its heartbeat carries (CiA 301: 0x7F PRE-OPERATIONAL, 0x05
    OPERATIONAL, ...). canopen shows the state by name (`nmt.state`); NMT_STATES maps codes to names."""
    return _STATE_CODES[node.nmt.state]
