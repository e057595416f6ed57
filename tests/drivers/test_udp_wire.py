"""Our loopback bus's datagrams are python-can's `udp_multicast` wire format, byte for byte, both ways:
this fails if python-can changes the format (its interface internals are imported here, in a test only)."""
import can
import pytest
from can.interfaces.udp_multicast import utils as python_can_wire

from needle.drivers.can.udp_wire import pack_message, unpack_message

MESSAGES = [can.Message(arbitration_id=0x181, data=[1, 2, 3, 4, 5, 6, 7, 8], is_extended_id=False, timestamp=12.5),
            can.Message(arbitration_id=0x000, data=[0x02, 0x00], is_extended_id=False),
            can.Message(arbitration_id=0x80, data=b"", is_extended_id=False, channel="vcan0")]


@pytest.mark.parametrize("message", MESSAGES, ids=["tpdo", "nmt", "sync"])
def test_same_bytes_as_python_can(message):
    assert pack_message(message) == python_can_wire.pack_message(message)


@pytest.mark.parametrize("message", MESSAGES, ids=["tpdo", "nmt", "sync"])
def test_reads_what_python_can_writes(message):
    back = unpack_message(python_can_wire.pack_message(message), timestamp=99.0)
    assert back.timestamp == 99.0
    assert (back.arbitration_id, bytes(back.data), back.is_extended_id) == (
        message.arbitration_id, bytes(message.data), message.is_extended_id)


@pytest.mark.parametrize("datagram", [b"\x00\x01garbage", b"\x93\x01\x02\x03", b"\x81\xa3foo\x01"],
                         ids=["not msgpack", "a list", "unknown field"])
def test_a_datagram_that_is_no_message_raises(datagram):
    with pytest.raises(Exception):
        unpack_message(datagram, timestamp=0.0)
