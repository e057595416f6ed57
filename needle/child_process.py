"""A helper process spoken to over one pipe, for the parts of a real-time run that must not share the
control process's interpreter lock (the tracker, the mock drives).

Spawned, never forked: a fork would copy the parent's CAN receive threads, torch's thread pools and
their locks. Messages are tuples; every reply is a tuple whose first item is a tag, and a failure in
the child is `("error", text, is_user_error)`.
"""
from __future__ import annotations

import multiprocessing
from typing import Callable

SPAWN = multiprocessing.get_context("spawn")     # also for shared memory handed to a child


def error_reply(text: str, user_error: bool = False) -> tuple:
    return ("error", text, user_error)


def serve(conn, handlers: dict[str, Callable[..., tuple]]) -> None:
    """The child's side: answer each request `(tag, *args)` with `handlers[tag](*args)` until 'close'
    or until the parent is gone; a handler that raises answers with the error and its traceback."""
    import traceback

    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message[0] == "close":
            return
        try:
            handler = handlers.get(message[0])
            if handler is None:
                raise ValueError(f"unknown request '{message[0]}' (known: {', '.join(handlers)})")
            conn.send(handler(*message[1:]))
        except Exception:
            conn.send(error_reply(traceback.format_exc(limit=3)))


TERM_GRACE_S = 5.0     # s a child outlives a SIGTERM, so that its parent can first stop the run safely


def _child_main(target: Callable, conn, *args) -> None:
    """Stop signals are for the parent, which stops the run safely and then closes its helpers over
    the pipe; Ctrl-C (SIGINT) and SIGHUP reach the whole process group, and a child that died first
    would turn a clean stop into a fault. So the child ignores them, and ends TERM_GRACE_S after a
    SIGTERM (`kill -- -PGID`, or multiprocessing ending a daemon child). An orphan ends when its pipe closes."""
    import os
    import signal
    import threading

    def end_later(signum, frame) -> None:
        timer = threading.Timer(TERM_GRACE_S, os._exit, (128 + signum,))
        timer.daemon = True        # a child that finishes sooner is not held up by it
        timer.start()

    for name in ("SIGINT", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    signal.signal(signal.SIGTERM, end_later)
    target(conn, *args)


class ChildProcess:
    def __init__(self, target: Callable, args: tuple, name: str, failure: type[Exception],
                 user_failure: type[Exception] | None = None):
        """`target(conn, *args)` runs in the child. `failure`: raised here for a child that fails, ends
        or does not answer; `user_failure` for errors the child marks as the user's (e.g. a bad file)."""
        self.name = name
        self.failure = failure
        self.user_failure = user_failure or failure
        self._conn, self._child_conn = SPAWN.Pipe()
        self.process = SPAWN.Process(target=_child_main, args=(target, self._child_conn, *args), name=name,
                                     daemon=True)

    def start(self) -> None:
        self.process.start()
        self._child_conn.close()

    def send(self, *message) -> None:
        try:
            self._conn.send(message)
        except (OSError, ValueError):
            raise self.failure(f"{self.name} ended (exit code {self.process.exitcode}) before '{message[0]}'") from None

    def has_reply(self) -> bool:
        return self._conn.poll()

    def receive(self, timeout: float, what: str) -> tuple:
        if not self._conn.poll(timeout):
            raise self.failure(f"{self.name}: no answer to '{what}' within {timeout:.0f} s")
        try:
            reply = self._conn.recv()
        except (EOFError, OSError):
            raise self.failure(f"{self.name} ended (exit code {self.process.exitcode}) during '{what}'") from None
        if reply[0] == "error":
            if reply[2]:
                raise self.user_failure(reply[1])
            raise self.failure(f"{self.name}, '{what}': {reply[1]}")
        return reply

    def request(self, *message, timeout: float = 10.0) -> tuple:
        self.send(*message)
        return self.receive(timeout, message[0])

    def close(self) -> None:
        """Ask the child to stop ('close'), then make sure it has."""
        if self.process.is_alive():
            try:
                self._conn.send(("close",))
            except (OSError, ValueError):
                pass
            self.process.join(timeout=5.0)
            if self.process.is_alive():
                self.process.kill()
                self.process.join(timeout=5.0)
        self._conn.close()
