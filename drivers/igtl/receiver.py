"""OpenIGTLink client connection: TCP framing, CRC-64 check, a size limit, and reconnection with
back-off. Messages are decoded with pyigtl's message classes; the socket handling is our own, since
pyigtl's client neither notices a server that went away (it reads empty data in a busy loop and
keeps `connected` True) nor checks the CRC or bounds a message's size.

A receive thread keeps, per device, only the newest message (a consumer that reads slower than the
server sends gets the latest, never a backlog) and queues what happened (connected, lost, rejected
messages) for the consumer to turn into events on its own thread.
"""
from __future__ import annotations

import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Optional

from pyigtl.messages import CRC64, MessageBase

HEADER = struct.Struct("> H 12s 20s II Q Q")      # version, type, device, timestamp (s, frac), size, CRC
RECV_TIMEOUT = 0.25                                # s a blocking read waits before looking at `stop`


@dataclass(frozen=True)
class Received:
    message: Any            # a pyigtl message (ImageMessage, TransformMessage, ...)
    arrival: float          # time.monotonic() when its last byte arrived


@dataclass(frozen=True)
class Happening:
    code: str               # CONNECTED, DISCONNECTED, MESSAGE_REJECTED
    message: str
    arrival: float


class _Closed(Exception):
    """The server closed the connection (or it broke)."""


class IgtlReceiver:
    def __init__(self, host: str, port: int, max_message_bytes: int, reconnect_initial: float,
                 reconnect_max: float, connect_timeout: float = 1.0):
        self.host, self.port = host, port
        self.max_message_bytes = max_message_bytes
        self.reconnect_initial, self.reconnect_max = reconnect_initial, reconnect_max
        self.connect_timeout = connect_timeout
        self._lock = threading.Lock()
        self._latest: dict[str, Received] = {}
        self._happenings: deque[Happening] = deque(maxlen=256)
        self._stop = threading.Event()
        self._connected = False
        self.connections = 0            # successful connects so far
        self.attempts = 0               # connect attempts so far
        self._thread = threading.Thread(target=self._run, name="igtl-receiver", daemon=True)
        self._thread.start()

    @property
    def connected(self) -> bool:
        return self._connected

    def take(self, device: str) -> Optional[Received]:
        with self._lock:
            return self._latest.pop(device, None)

    def happenings(self) -> list[Happening]:
        with self._lock:
            items = list(self._happenings)
            self._happenings.clear()
        return items

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    # --- the receive thread ----------------------------------------------------------------------
    def _note(self, code: str, message: str) -> None:
        with self._lock:
            self._happenings.append(Happening(code, message, time.monotonic()))

    def _run(self) -> None:
        backoff = self.reconnect_initial
        where = f"{self.host}:{self.port}"
        while not self._stop.is_set():
            self.attempts += 1
            try:
                sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout)
            except OSError:
                # no server (yet, or again): wait, doubling up to reconnect_max; never spin
                self._stop.wait(backoff)
                backoff = min(backoff * 2.0, self.reconnect_max)
                continue
            backoff = self.reconnect_initial
            self.connections += 1
            self._connected = True
            self._note("CONNECTED", f"connected to {where}" + (" again" if self.connections > 1 else ""))
            try:
                sock.settimeout(RECV_TIMEOUT)
                self._receive_all(sock)
                reason = "closed by this client"
            except _Closed as exc:
                reason = str(exc)
            finally:
                self._connected = False
                sock.close()
            if not self._stop.is_set():
                self._note("DISCONNECTED", f"connection to {where} lost ({reason}); reconnecting")
                self._stop.wait(backoff)

    def _receive_all(self, sock: socket.socket) -> None:
        while not self._stop.is_set():
            header = self._read(sock, HEADER.size, idle_ok=True)
            if header is None:
                continue
            version, kind, device, seconds, fraction, size, crc = HEADER.unpack(header)
            try:
                kind_name = kind.decode("ascii").rstrip("\0 ")
                device_name = device.decode("utf-8").rstrip("\0 ")
                valid = kind_name.isprintable() and kind_name and version in (1, 2, 3)
            except UnicodeDecodeError:
                valid = False
            if not valid:
                # the byte stream is out of step: nothing after this can be framed; start afresh
                raise _Closed(f"malformed header (type {kind!r}, version {version}): resynchronising by reconnecting")
            if size > self.max_message_bytes:
                raise _Closed(f"{kind_name} '{device_name}' announces {size} bytes, more than the limit "
                              f"{self.max_message_bytes} (max_message_bytes): resynchronising by reconnecting")
            body = self._read(sock, size)
            if CRC64(body) != crc:
                self._note("MESSAGE_REJECTED", f"{kind_name} '{device_name}': CRC mismatch ({size} bytes), dropped")
                continue
            message = MessageBase.create_message(kind_name)
            if message is None:
                continue        # a type this client has no use for (STATUS, POINT, ...)
            try:
                fields = MessageBase.parse_header(header)
                message.unpack(fields, body)
            except Exception as exc:    # pyigtl raises whatever its struct / numpy calls raise
                self._note("MESSAGE_REJECTED", f"{kind_name} '{device_name}' cannot be decoded "
                                               f"({type(exc).__name__}: {exc})")
                continue
            with self._lock:
                self._latest[device_name] = Received(message, time.monotonic())

    def _read(self, sock: socket.socket, n: int, idle_ok: bool = False) -> Optional[bytes]:
        """Exactly n bytes. `idle_ok`: None when nothing at all arrived within one receive timeout
        (between messages); once a message has begun it must complete."""
        chunks, got = [], 0
        while got < n:
            try:
                chunk = sock.recv(min(n - got, 1 << 20))
            except socket.timeout:
                if self._stop.is_set():
                    raise _Closed("stopping") from None
                if idle_ok and got == 0:
                    return None
                continue
            except OSError as exc:
                raise _Closed(f"{type(exc).__name__}: {exc}") from None
            if not chunk:
                raise _Closed("server closed the connection")
            chunks.append(chunk)
            got += len(chunk)
        return b"".join(chunks)
