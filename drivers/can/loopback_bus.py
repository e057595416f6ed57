"""The cross-process CAN bus of dry runs: CAN frames as UDP multicast datagrams on this machine's
loopback only, in python-can's `udp_multicast` wire format (one msgpack map per frame).

python-can's own `UdpMulticastBus` binds its socket to every address and joins the group on the
default (external) interface: any host on the network segment can inject frames, and one datagram
that is not msgpack ends python-can's receive thread (the bus then hears nothing and closing it
raises). It has no option to choose the interface, so the project opens its own socket here:

- bound to the group address itself (not to every address), the group joined on 127.0.0.1 only,
  sent through 127.0.0.1 with TTL 0 (never leaves the host) and IP_MULTICAST_ALL off (no datagram
  of a group this socket did not join on loopback);
- every member of the bus binds the bus port, so a member's datagrams come from 127.x.x.x:port; a
  datagram from another source (another local program, a stray test tool) is a foreign sender:
  dropped and counted, never decoded;
- a datagram that does not decode to a CAN frame is dropped and counted (never raised on the
  receive thread);
- `claim=True` (the master) also holds 127.0.0.1:port exclusively for the life of the bus: a
  second run on the same port is refused when it opens its bus, with a message naming the port
  (the claim goes away with the process, even when it is killed).

What it cannot tell apart: another local program that itself binds the group address and the bus
port (that needs intent, not an accident), and, as on a real CAN bus, which member sent a frame.
"""
from __future__ import annotations

import ipaddress
import select
import socket
import threading
import time
from typing import Optional

import can
from can import BusABC, CanProtocol, Message
from needle.drivers.can.errors import DriveError
from needle.drivers.can.udp_wire import pack_message, unpack_message

LOOPBACK = "127.0.0.1"
MAX_DATAGRAM = 4096
IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)     # Linux; absent from older Pythons' socket module


class PortInUse(DriveError):
    """The bus port is already claimed (another run, or another program on this machine)."""


class LoopbackMulticastBus(BusABC):
    def __init__(self, channel: str, port: int, claim: bool = False, can_filters=None, **kwargs):
        try:
            group = ipaddress.ip_address(channel)
        except ValueError:
            group = None
        if group is None or group.version != 4 or not group.is_multicast:
            raise DriveError(f"udp_multicast channel '{channel}': an IPv4 multicast group is needed "
                             "(224.0.0.0/4, e.g. 239.74.163.2)")
        super().__init__(channel, can_filters=can_filters, **kwargs)
        self.group, self.port = str(group), int(port)
        self._can_protocol = CanProtocol.CAN_20
        self._lock = threading.Lock()
        self.malformed = 0                                 # datagrams that are no CAN frame
        self.foreign: dict[tuple[str, int], int] = {}      # sender -> datagrams dropped
        self._reported_malformed = 0
        self._reported_foreign: dict[tuple[str, int], int] = {}
        self._claim = claim_port(self.port) if claim else None
        try:
            self._socket = _member_socket(self.group, self.port)
        except OSError as exc:
            if self._claim is not None:
                self._claim.close()
            raise DriveError(f"udp_multicast {self.group}:{self.port}: cannot join the group on loopback "
                             f"({exc.strerror or exc})") from None
        self.channel_info = f"udp_multicast {self.group}:{self.port} on loopback"

    # --- python-can's bus interface ------------------------------------------------------------
    def send(self, msg: Message, timeout: Optional[float] = None) -> None:
        try:
            self._socket.sendto(pack_message(msg), (self.group, self.port))
        except OSError as exc:
            raise can.CanOperationError(f"udp_multicast {self.group}:{self.port}: cannot send ({exc})") from exc

    def _recv_internal(self, timeout: Optional[float]):
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                ready, _, _ = select.select([self._socket], [], [], left)
            except (OSError, ValueError) as exc:   # closed by shutdown() meanwhile
                raise can.CanOperationError(f"udp_multicast {self.group}:{self.port}: {exc}") from exc
            if not ready:
                return None, False
            try:
                data, sender = self._socket.recvfrom(MAX_DATAGRAM)
            except OSError as exc:
                raise can.CanOperationError(f"udp_multicast {self.group}:{self.port}: {exc}") from exc
            message = self._frame(data, sender, time.time())
            if message is not None:
                return message, False
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    def _frame(self, data: bytes, sender, stamp: float) -> Optional[Message]:
        """The CAN frame in a datagram, or None (counted) for a foreign sender or a malformed datagram."""
        host, port = sender[0], sender[1]
        if port != self.port or not host.startswith("127."):      # IPv4 loopback is 127.0.0.0/8
            with self._lock:
                self.foreign[(host, port)] = self.foreign.get((host, port), 0) + 1
            return None
        try:
            message = unpack_message(data, stamp)
            if message.is_fd or not isinstance(message.data, (bytes, bytearray)):
                raise ValueError("not a classic CAN frame")
        except Exception:       # whatever a datagram holds, it must not end the receive thread
            with self._lock:
                self.malformed += 1
            return None
        return message

    def shutdown(self) -> None:
        super().shutdown()
        for sock in (self._socket, self._claim):
            if sock is not None:
                try:
                    sock.close()
                except OSError:
                    pass

    def fileno(self) -> int:
        return self._socket.fileno()

    # --- what was dropped ----------------------------------------------------------------------
    def drain_dropped(self) -> list[tuple[str, str, dict]]:
        """(code, message, data) for datagrams dropped since they were last reported: CAN_DATAGRAM_MALFORMED
        and CAN_FOREIGN_SENDER (per sender), each at its first drop and then whenever the count has
        doubled, so a flood costs a few log lines, not one per cycle."""
        with self._lock:
            malformed, foreign = self.malformed, dict(self.foreign)
        out = []
        if malformed >= 2 * self._reported_malformed and malformed > self._reported_malformed:
            out.append(("CAN_DATAGRAM_MALFORMED",
                        f"udp_multicast {self.group}:{self.port}: {malformed - self._reported_malformed} datagram(s) "
                        f"that are no CAN frame dropped ({malformed} in all)",
                        {"new": malformed - self._reported_malformed, "count": malformed}))
            self._reported_malformed = malformed
        for (host, port), count in sorted(foreign.items()):
            before = self._reported_foreign.get((host, port), 0)
            if count > before and count >= 2 * before:
                out.append(("CAN_FOREIGN_SENDER",
                            f"udp_multicast {self.group}:{self.port}: {count - before} datagram(s) from {host}:{port}, "
                            f"which is no member of this bus (members send from port {self.port}), dropped "
                            f"({count} in all)", {"sender": f"{host}:{port}", "new": count - before, "count": count}))
                self._reported_foreign[(host, port)] = count
        return out


def claim_port(port: int) -> socket.socket:
    """127.0.0.1:port held without SO_REUSEADDR: the second claim of a port fails at once."""
    claim = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        claim.bind((LOOPBACK, port))
    except OSError as exc:
        claim.close()
        raise PortInUse(f"drives.port {port}: UDP port {port} is already in use on this machine (another run's CAN "
                        f"bus, or another program; {exc.strerror}): runs side by side need their own drives.port") from None
    return claim


def _member_socket(group: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)     # every member binds the bus port
        loopback = socket.inet_aton(LOOPBACK)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, loopback)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)  # the other members are on this host
        try:
            sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
        except OSError:
            pass        # not Linux: binding to the group and joining on loopback still confine it
        sock.bind((group, port))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + loopback)
    except OSError:
        sock.close()
        raise
    return sock
