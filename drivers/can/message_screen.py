"""Screens every frame the master receives for what the drives may send: the COB-IDs of the axes'
TPDOs, EMCY, heartbeat and SDO responses, each with its expected length. canopen drops a frame it cannot
decode with a log line (a PDO or EMCY of the wrong length; a heartbeat uses its first byte only);
this says which frame and why, as an Event of the bus (CAN_FRAME_REJECTED:
a known ID with the wrong length, e.g. a TPDO that cannot be decoded; CAN_FRAME_UNEXPECTED: an ID
no drive of this bus uses). Both are reported once per (ID, length) with a count, from the control
thread (`drain`), never from python-can's receive thread. A bus that drops datagrams before they are
frames (the loopback udp_multicast bus: malformed datagrams, foreign senders) is reported the same way."""
from __future__ import annotations

import threading

import can

EMCY_BASE, HEARTBEAT_BASE, SDO_RESPONSE_BASE, SDO_REQUEST_BASE = 0x80, 0x700, 0x580, 0x600
MASTER_SENT = {0x000, 0x080}          # NMT and SYNC (sent by masters; another master's are not ours)


class MessageScreen(can.Listener):
    def __init__(self):
        self.expected: dict[int, tuple[int, ...]] = {}   # COB-ID -> allowed lengths
        self.names: dict[int, str] = {}
        self._own: set[int] = set()
        self._pending: dict[tuple[int, int], int] = {}
        self._reported: set[tuple[int, int]] = set()
        self._lock = threading.Lock()
        self._bus = None

    def watch(self, bus) -> None:
        """Also report what `bus` dropped before it became a frame (if it keeps such counts)."""
        self._bus = bus if hasattr(bus, "drain_dropped") else None

    def expect(self, node_id: int, axis: str, tpdos: dict[int, int]) -> None:
        """`tpdos`: COB-ID -> mapped length in bytes of each enabled TPDO of this node."""
        for cob_id, length in tpdos.items():
            self.expected[cob_id], self.names[cob_id] = (length,), f"TPDO of '{axis}'"
        self.expected[EMCY_BASE + node_id], self.names[EMCY_BASE + node_id] = (8,), f"EMCY of '{axis}'"
        self.expected[HEARTBEAT_BASE + node_id], self.names[HEARTBEAT_BASE + node_id] = (1,), f"heartbeat of '{axis}'"
        self.expected[SDO_RESPONSE_BASE + node_id], self.names[SDO_RESPONSE_BASE + node_id] = (8,), f"SDO response of '{axis}'"

    def own(self, cob_ids) -> None:
        """COB-IDs this master sends (RPDOs, SDO requests): interfaces that loop every frame back to
        its sender (python-can's udp_multicast) hand them to us too; they are ours, not foreign."""
        self._own.update(cob_ids)

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or not self.expected:
            return
        allowed = self.expected.get(msg.arbitration_id)
        if allowed is not None and msg.dlc in allowed:
            return
        if allowed is None and (msg.arbitration_id in MASTER_SENT or msg.arbitration_id in self._own):
            return
        with self._lock:
            key = (msg.arbitration_id, msg.dlc)
            self._pending[key] = self._pending.get(key, 0) + 1

    def drain(self) -> list[tuple[str, str, dict]]:
        """(code, message, data) for each (ID, length) seen since the last drain and not yet reported."""
        with self._lock:
            pending, self._pending = self._pending, {}
        out = self._bus.drain_dropped() if self._bus is not None else []
        for (cob_id, dlc), count in sorted(pending.items()):
            if (cob_id, dlc) in self._reported:
                continue
            self._reported.add((cob_id, dlc))
            allowed = self.expected.get(cob_id)
            if allowed is not None:
                out.append(("CAN_FRAME_REJECTED", f"CAN frame 0x{cob_id:03X} ({self.names[cob_id]}) with {dlc} data "
                            f"bytes, expected {' or '.join(map(str, allowed))}: malformed", {"cob_id": cob_id, "dlc": dlc,
                                                                                        "count": count}))
            else:
                out.append(("CAN_FRAME_UNEXPECTED", f"CAN frame 0x{cob_id:03X} ({dlc} bytes): no drive of this bus "
                            "uses this ID; ignored", {"cob_id": cob_id, "dlc": dlc, "count": count}))
        return out
