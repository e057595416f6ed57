"""The loopback bus's datagram: one CAN message as a msgpack map, the wire format of python-can's
`udp_multicast` interface, so that python-can's own bus and ours read each other's traffic.
Written here rather than imported from python-can's interface internals (not its public API);
tests/drivers/test_udp_wire.py holds the two to the same bytes."""
from __future__ import annotations

import msgpack
from can import Message

FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel",
          "dlc", "data", "is_fd", "bitrate_switch", "error_state_indicator")


def pack_message(message: Message) -> bytes:
    return msgpack.packb({name: getattr(message, name) for name in FIELDS}, use_bin_type=True)


def unpack_message(data: bytes, timestamp: float) -> Message:
    """The message in a datagram, stamped with its arrival time. Raises (TypeError, ValueError,
    msgpack's errors) on a datagram that is not a valid message."""
    fields = msgpack.unpackb(data, raw=False)
    if not isinstance(fields, dict):
        raise TypeError(f"a datagram must hold a msgpack map, not {type(fields).__name__}")
    return Message(check=True, **{**fields, "timestamp": timestamp})
