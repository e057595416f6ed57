"""Which objects the master exchanges with a drive by PDO, chosen from the drive's own EDS, and the
check that the drive can carry them: every mismatch is a one-line DriveError naming the axis, the
object and how to fix it (never a KeyError from deep inside canopen).

Needed from every CiA 402 drive: controlword + target position (RPDO), statusword + position actual +
velocity actual (TPDO). Used where the drive has them:
- following error actual (0x60F4), else the master reports 0 and leaves following-error supervision
  to the drive (0x6065/0x6066),
- velocity offset (0x60B1, CSP velocity feed-forward), only when feed-forward is on,
- the SYNC counter echo: a manufacturer object of the project's mock drive (0x2010, UNSIGNED8, named
  "SYNC counter echo"). Another vendor's 0x2010 means something else and is not used; without the
  echo a TPDO counts as the answer to the last SYNC sent before it arrived (CiA 301 synchronous
  TPDOs are sent on reception of the SYNC).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import canopen
from canopen import objectdictionary

from needle.drivers.can import cia402 as ds
from needle.drivers.can.errors import DriveError

MAX_PDO_BITS = 64
ECHO_NAME = "sync counter echo"

REQUIRED_RX = (ds.CONTROLWORD, ds.TARGET_POSITION)
REQUIRED_TX = (ds.STATUSWORD, ds.POSITION_ACTUAL, ds.VELOCITY_ACTUAL)
NAMES = {ds.CONTROLWORD: "controlword", ds.TARGET_POSITION: "target position", ds.STATUSWORD: "statusword",
         ds.POSITION_ACTUAL: "position actual", ds.VELOCITY_ACTUAL: "velocity actual",
         ds.FOLLOWING_ERROR_ACTUAL: "following error actual", ds.VELOCITY_OFFSET: "velocity offset",
         ds.SYNC_COUNTER_ECHO: "SYNC counter echo"}


@dataclass(frozen=True)
class PdoLayout:
    """PDO number -> mapped object indices (sub-index 0), for RPDOs and TPDOs."""

    rpdo: dict[int, tuple[int, ...]]
    tpdo: dict[int, tuple[int, ...]]

    def rx_objects(self) -> set[int]:
        return {index for indices in self.rpdo.values() for index in indices}

    def tx_objects(self) -> set[int]:
        return {index for indices in self.tpdo.values() for index in indices}


def object_name(index: int) -> str:
    return f"0x{index:04X} ({NAMES.get(index, 'object')})"


def has_sync_echo(od: objectdictionary.ObjectDictionary) -> bool:
    """Whether the drive's 0x2010 is the project's SYNC counter echo (not another vendor's object)."""
    obj = od.get(ds.SYNC_COUNTER_ECHO)
    return (isinstance(obj, objectdictionary.ODVariable) and obj.name.strip().lower() == ECHO_NAME
            and obj.data_type == objectdictionary.UNSIGNED8 and obj.pdo_mappable)


def wanted_layout(od: objectdictionary.ObjectDictionary, feedforward: bool) -> PdoLayout:
    """The layout the master writes when it configures the PDOs itself (configure_pdos = true)."""
    rpdo = {1: REQUIRED_RX}
    if feedforward and ds.VELOCITY_OFFSET in od:
        rpdo[2] = (ds.VELOCITY_OFFSET,)
    tpdo1 = (ds.STATUSWORD, ds.POSITION_ACTUAL) + ((ds.SYNC_COUNTER_ECHO,) if has_sync_echo(od) else ())
    tpdo2 = (ds.VELOCITY_ACTUAL,) + ((ds.FOLLOWING_ERROR_ACTUAL,) if ds.FOLLOWING_ERROR_ACTUAL in od else ())
    return PdoLayout(rpdo=rpdo, tpdo={1: tpdo1, 2: tpdo2})


def load_od(eds: Path, node_id: int, who: str) -> objectdictionary.ObjectDictionary:
    try:
        return canopen.import_od(str(eds), node_id)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DriveError(f"{who}: cannot read the EDS {eds} ({type(exc).__name__}: {exc})") from None


def check_writable_layout(od, layout: PdoLayout, who: str) -> None:
    """Before configuring: the drive has these PDOs, every object exists and is PDO-mappable, and no
    PDO is longer than 8 bytes."""
    for kind, com_base, map_base, maps in (("RPDO", 0x1400, 0x1600, layout.rpdo),
                                           ("TPDO", 0x1800, 0x1A00, layout.tpdo)):
        for number, indices in maps.items():
            if com_base + number - 1 not in od or map_base + number - 1 not in od:
                raise DriveError(f"{who}: the EDS has no {kind}{number} (objects 0x{com_base + number - 1:04X}/"
                                 f"0x{map_base + number - 1:04X}); the master needs {kind}1 and {kind}2")
            entries = [sub for sub in od[map_base + number - 1].subindices.values() if sub.subindex > 0]
            if len(entries) < len(indices) or not all(sub.writable for sub in entries[:len(indices)]):
                raise DriveError(f"{who}: {kind}{number}'s mapping (0x{map_base + number - 1:04X}) has "
                                 f"{sum(sub.writable for sub in entries)} writable entries, the master needs "
                                 f"{len(indices)}; set drives.configure_pdos = false if the drive's own "
                                 "mapping carries the objects")
            bits = 0
            for index in indices:
                obj = od.get(index)
                if not isinstance(obj, objectdictionary.ODVariable):
                    raise DriveError(f"{who}: the EDS has no {object_name(index)}, which {kind}{number} must "
                                     "carry; this drive cannot be driven in cyclic position mode")
                if not obj.pdo_mappable:
                    raise DriveError(f"{who}: {object_name(index)} is not PDO-mappable in the EDS "
                                     f"({kind}{number} must carry it)")
                bits += len(obj)
            if bits > MAX_PDO_BITS:
                raise DriveError(f"{who}: {kind}{number} would be {bits} bits, more than one CAN frame "
                                 f"({MAX_PDO_BITS} bits)")


def used_layout(node: canopen.RemoteNode, who: str, source: str) -> PdoLayout:
    """The layout as the node's PDO maps now hold it (after configuring, or as read from the EDS),
    checked to carry every object the master needs."""
    rpdo = {n: tuple(v.index for v in m.map if v.length) for n, m in node.rpdo.map.items() if m.enabled}
    tpdo = {n: tuple(v.index for v in m.map if v.length) for n, m in node.tpdo.map.items() if m.enabled}
    layout = PdoLayout(rpdo=rpdo, tpdo=tpdo)
    for kind, needed, present in (("RPDO", REQUIRED_RX, layout.rx_objects()),
                                  ("TPDO", REQUIRED_TX, layout.tx_objects())):
        missing = [index for index in needed if index not in present]
        if missing:
            raise DriveError(f"{who}: {source} maps {', '.join(object_name(i) for i in missing)} in no enabled "
                             f"{kind}; set drives.configure_pdos = true so the master maps it")
    for number, pdo in node.tpdo.map.items():
        if pdo.enabled and pdo.trans_type is not None and pdo.trans_type != ds.SYNCHRONOUS \
                and set(tpdo[number]) & set(REQUIRED_TX):
            raise DriveError(f"{who}: {source} has TPDO{number} on transmission type {pdo.trans_type}; the "
                             "master needs its actual values at every SYNC (type 1); set drives.configure_pdos = true")
    return layout
