"""SIGTERM and SIGHUP stop a run the way Ctrl-C does: the runner quick-stops the stages, writes the
end record, metrics.json and report.png, and the command exits 128 + the signal number.

A script that starts `needle run ... &` leaves SIGINT ignored in that run (POSIX shells do so for
background jobs), so from a script SIGTERM is the way to stop it; an ignored SIGINT stays ignored.
Only the first signal stops the run: once it is stopping, or while the run's end is being written
(`uninterrupted`), further signals are noted and ignored, so a second Ctrl-C or a repeated `kill`
cannot cut the end record or the metrics short.
"""
from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))
REASONS = {"SIGINT": "interrupted by the operator"}


class StopSignal(KeyboardInterrupt):
    """A stop signal arrived; `str()` is the run's end reason."""

    def __init__(self, signum: int):
        self.signum = signum
        name = signal.Signals(signum).name
        super().__init__(REASONS.get(name, f"stopped by {name}"))


class _State:
    received: int | None = None
    protected = 0


_state = _State()


def _handler(signum, frame) -> None:
    if _state.received is not None or _state.protected:
        return          # already stopping, or writing the run's end: nothing to interrupt
    _state.received = signum
    raise StopSignal(signum)


@contextmanager
def stop_on_signals():
    """While the block runs, SIGTERM, SIGHUP and (unless ignored) SIGINT raise StopSignal once."""
    if threading.current_thread() is not threading.main_thread():
        yield           # signal handlers belong to the main thread; elsewhere leave them alone
        return
    previous = {}
    for signum in SIGNALS:
        current = signal.getsignal(signum)
        if signum == signal.SIGINT and current is signal.SIG_IGN:
            continue    # a background job: Ctrl-C at the terminal is not meant for it
        previous[signum] = current
        signal.signal(signum, _handler)
    _state.received, _state.protected = None, 0
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


@contextmanager
def uninterrupted():
    """The run's end (closing the drives, the log, metrics, report): a stop signal does not cut it short."""
    _state.protected += 1
    try:
        yield
    finally:
        _state.protected -= 1
