"""Waiting on the wall clock in tests of threads, processes and sockets: poll a condition until it
holds or a generous timeout passes (these machines are shared; a test never times a condition)."""
import time


def wait_for(predicate, timeout: float = 5.0, poll: float = 0.01):
    """The predicate's first truthy value, or its last value once `timeout` seconds have passed."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    return predicate()
