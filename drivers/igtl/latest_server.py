"""An OpenIGTLink (TCP) server for any number of clients, where only the newest message of each
device waits to be sent: a client that connects late, or reads slowly, gets the current tip and
status, never a backlog of old ones. A client that stops reading for `idle_timeout` seconds while
data waits for it, or that closes, is dropped; the others are not held up by it. At most
`max_clients` are connected at once (each holds a socket); when one more connects, the client that
has gone longest without taking data is dropped to make room, so an idle client never holds a place
that a working one needs.

Publishing never blocks: it replaces the waiting message of that device for every client and wakes
the server thread, which alone touches the sockets (non-blocking, one selector).
"""
from __future__ import annotations

import selectors
import socket
import threading
import time
from dataclasses import dataclass, field

from needle.errors import UserError

SELECT_TIMEOUT = 0.2     # s: the server thread looks at idle clients at least this often


@dataclass
class _Client:
    address: tuple
    pending: dict[str, bytes]                  # device -> newest packed message not yet begun
    out: memoryview = field(default_factory=lambda: memoryview(b""))   # the message being sent
    progress: float = field(default_factory=time.monotonic)           # last time bytes went out


class LatestMessageServer:
    def __init__(self, host: str = "127.0.0.1", port: int = 0, idle_timeout: float = 5.0, max_clients: int = 8):
        if max_clients < 1:
            raise ValueError("max_clients must be >= 1")
        self.idle_timeout = idle_timeout
        self.max_clients = max_clients
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((host, port))
        except OSError as exc:
            self._listener.close()
            raise UserError(f"OpenIGTLink server {host}:{port}: cannot bind ({exc.strerror})") from None
        self._listener.listen(8)
        self._listener.setblocking(False)
        self.host, self.port = host, self._listener.getsockname()[1]
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._lock = threading.Lock()
        self._latest: dict[str, bytes] = {}
        self._clients: dict[socket.socket, _Client] = {}
        self.accepted = 0
        self.dropped: list[tuple[tuple, str]] = []     # (client address, why)
        self._stop = threading.Event()
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ)
        self._selector.register(self._wake_r, selectors.EVENT_READ)
        self._thread = threading.Thread(target=self._run, name="igtl-server", daemon=True)
        self._thread.start()

    @property
    def client_count(self) -> int:
        with self._lock:
            return len(self._clients)

    def publish(self, device: str, packed: bytes) -> None:
        with self._lock:
            self._latest[device] = packed
            for client in self._clients.values():
                client.pending[device] = packed
        try:
            self._wake_w.send(b"\0")
        except (BlockingIOError, OSError):
            pass     # a wake-up is already waiting (or the server is closing)

    def close(self) -> None:
        self._stop.set()
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass
        self._thread.join(timeout=2.0)
        for sock in list(self._clients):
            sock.close()
        self._listener.close()
        self._wake_r.close()
        self._wake_w.close()
        self._selector.close()

    # --- the server thread -------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._selector.select(SELECT_TIMEOUT):
                sock = key.fileobj
                if sock is self._listener:
                    self._accept()
                elif sock is self._wake_r:
                    try:
                        while self._wake_r.recv(4096):
                            pass
                    except (BlockingIOError, OSError):
                        pass
                else:
                    self._serve(sock)
            self._flush_all()

    def _accept(self) -> None:
        try:
            sock, address = self._listener.accept()
        except (BlockingIOError, OSError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            full = len(self._clients) >= self.max_clients
            # the longest without taking data; among equals, the longest connected (dicts keep order)
            stalest = min(self._clients, key=lambda s: self._clients[s].progress) if full else None
        if stalest is not None:
            idle = time.monotonic() - self._clients[stalest].progress
            self._drop(stalest, f"made room for a new client (max_clients {self.max_clients}); "
                                f"it had taken no data for {idle:.1f} s")
        with self._lock:
            # the current value of each device, not what was published before it
            self._clients[sock] = _Client(address, dict(self._latest))
            self.accepted += 1
        self._selector.register(sock, selectors.EVENT_READ)

    def _serve(self, sock: socket.socket) -> None:
        """Readable: a client may send (Slicer sends STATUS / GET_ messages); we read and discard.
        Empty read: the client closed."""
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return
        except OSError as exc:
            self._drop(sock, f"{type(exc).__name__}: {exc}")
            return
        if not data:
            self._drop(sock, "client closed the connection")

    def _flush_all(self) -> None:
        now = time.monotonic()
        with self._lock:
            clients = list(self._clients.items())
        for sock, client in clients:
            try:
                self._flush(sock, client, now)
            except OSError as exc:
                self._drop(sock, f"{type(exc).__name__}: {exc}")

    def _flush(self, sock: socket.socket, client: _Client, now: float) -> None:
        while True:
            if not client.out:
                with self._lock:
                    if not client.pending:
                        client.progress = now
                        return
                    device = next(iter(client.pending))
                    client.out = memoryview(client.pending.pop(device))
            try:
                sent = sock.send(client.out)
            except BlockingIOError:
                sent = 0
            if sent:
                client.out = client.out[sent:]
                client.progress = now
                continue
            if now - client.progress > self.idle_timeout:
                self._drop(sock, f"read nothing for {now - client.progress:.1f} s (idle_timeout {self.idle_timeout} s)")
            return

    def _drop(self, sock: socket.socket, why: str) -> None:
        with self._lock:
            client = self._clients.pop(sock, None)
        if client is None:
            return
        self.dropped.append((client.address, why))
        try:
            self._selector.unregister(sock)
        except (KeyError, ValueError):
            pass
        sock.close()
