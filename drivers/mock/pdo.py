"""The mock drive's process data: RPDOs received between SYNCs take effect at the next SYNC, TPDOs go
out at the SYNC by transmission type, and the PDO faults (dropped / late TPDOs, ignored RPDOs)."""
from __future__ import annotations

import threading

import canopen

from needle.drivers.mock.faults import Faults, MockFault
from needle.drivers.mock.supervision import Supervision


class PdoPlumbing:
    def __init__(self, node: canopen.LocalNode, lock: threading.RLock, faults: Faults, supervision: Supervision):
        self.node, self.lock, self.faults, self.supervision = node, lock, faults, supervision
        self.ready = False                          # maps loaded for this OPERATIONAL
        self._pending: dict[tuple[int, int], bytes] = {}
        self._callbacks_added = False
        self._sync_count = 0                        # SYNCs since OPERATIONAL (TPDO types 2..240)
        self._sent: dict[int, bytes] = {}           # last data of each TPDO (type 0: send on change)
        self._delayed: list[tuple[int, bytes]] = []

    def reset(self) -> None:
        self._pending, self._delayed, self._sync_count = {}, [], 0
        self.ready = False

    def load_maps(self) -> None:
        """PDO layout as configured (by the master's SDO writes, else the EDS defaults)."""
        self.node.rpdo.read(from_od=False)
        self.node.tpdo.read(from_od=False)
        self._sync_count = 0
        self._sent = {}
        if not self._callbacks_added:
            for pdo in self.node.rpdo.map.values():
                pdo.add_callback(self._on_rpdo)
            self._callbacks_added = True
        self.ready = True

    def _on_rpdo(self, pdo) -> None:
        with self.lock:
            if MockFault.DROP_RPDO in self.faults:
                return
            expected = sum(var.length for var in pdo.map) // 8
            if len(pdo.data) != expected:
                self.supervision.rpdo_length_error(len(pdo.data), expected, pdo.cob_id)
                return
            self.supervision.rpdo_length_ok()
            for var in pdo.map:
                if var.length:
                    self._pending[(var.index, var.subindex)] = bytes(var.get_data())

    def apply_received(self) -> None:
        """At the SYNC: the RPDO data received since the last one into the object dictionary."""
        pending, self._pending = self._pending, {}
        for (index, subindex), data in pending.items():
            self.node.data_store.setdefault(index, {})[subindex] = data

    def send(self) -> None:
        """At the SYNC, the actual values stored: the TPDOs due (by transmission type)."""
        self._sync_count += 1
        frames = []
        for pdo in self.node.tpdo.map.values():
            kind = pdo.trans_type
            if not pdo.enabled or kind is None:
                continue
            for var in pdo.map:
                if var.length:
                    var.set_data(self.node.get_data(var.index, var.subindex))
            data = bytes(pdo.data)
            if 1 <= kind <= 240:       # synchronous: every kind-th SYNC
                due = self._sync_count % kind == 0
            elif kind == 0 or kind >= 254:
                # acyclic synchronous / event-driven: when the data changed (the mock samples its
                # actual values at the SYNC only, so an event-driven TPDO goes out at the SYNC after a change)
                due = data != self._sent.get(pdo.cob_id)
            else:                      # 252/253: on remote request only
                due = False
            if due:
                self._sent[pdo.cob_id] = data
                frames.append((pdo.cob_id, data))
        if MockFault.DROP_TPDO in self.faults:
            return
        network = self.node.network
        if MockFault.DELAY_TPDO in self.faults:
            late, self._delayed = self._delayed, frames
            for cob_id, data in late:
                network.send_message(cob_id, data)
            return
        for cob_id, data in self._delayed + frames:
            network.send_message(cob_id, data)
        self._delayed = []
