"""SIGTERM and SIGHUP stop a run the way Ctrl-C does: the runner quick-stops the stages, writes the
end record, metrics.json and report.png, and the command exits 128 + the signal number.

A script that starts `needle run ... &` leaves SIGINT ignored in that run (POSIX shells do so for
background jobs), so from a script SIGTERM is the way to stop it; an ignored SIGINT stays ignored.
Only the first signal stops the run; later ones are ignored, so a second Ctrl-C or a repeated `kill`
cannot cut the end record or the metrics short.

Where the signal is acted on: the handler raises StopSignal at once only where no state can be left
half-written. Inside the control loop (`deferred`) it only marks the stop, and the loop raises it at
the start of its next drive cycle (`raise_if_stopped`), so a stop never lands in the middle of a log
record, a CAN exchange or a controller update. While a run's end is being written (`uninterrupted`)
it is marked too, and whoever goes on afterwards (the suite, before its next run) raises it: a signal
that comes while one run is closing still stops the suite.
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
    received: int | None = None     # the first stop signal
    pending = False                 # received but not raised yet (deferred or uninterrupted)
    protected = 0                   # depth of uninterrupted()
    deferred = 0                    # depth of deferred()


_state = _State()


def _handler(signum, frame) -> None:
    if _state.received is not None:
        return          # already stopping: nothing more to do
    _state.received = signum
    if _state.protected or _state.deferred:
        _state.pending = True       # acted on at the next safe point
        return
    raise StopSignal(signum)


def raise_if_stopped() -> None:
    """A safe point: raise the StopSignal a signal marked while it could not be raised."""
    if _state.pending and not _state.protected:
        _state.pending = False
        raise StopSignal(_state.received)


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
    _state.received, _state.pending, _state.protected, _state.deferred = None, False, 0, 0
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


@contextmanager
def deferred():
    """The control loop: a stop signal is raised at its next `raise_if_stopped`, not wherever it lands."""
    _state.deferred += 1
    try:
        yield
    finally:
        _state.deferred -= 1


@contextmanager
def uninterrupted():
    """The run's end (closing the drives, the log, metrics, report): a stop signal does not cut it short."""
    _state.protected += 1
    try:
        yield
    finally:
        _state.protected -= 1
