"""The heartbeat consumer the canopen master lacks: timeouts on the run's clock."""
from __future__ import annotations

from needle.drivers.can import SimClock
from needle.drivers.can.watchdog import HeartbeatWatchdog


def test_loss_reported_once_after_the_timeout_and_cleared_by_a_beat():
    clock = SimClock()
    lost = []
    dog = HeartbeatWatchdog(0.15, clock, on_lost=lambda node, last, now: lost.append((node, last, now)))
    dog.arm([1, 2])
    clock.advance(0.1)
    dog.beat(2)
    assert dog.check() == []
    clock.advance(0.06)               # node 1: 0.16 s silent, node 2: 0.06 s
    assert dog.check() == [(1, 0.0)]
    assert lost == [(1, 0.0, clock.now())]
    clock.advance(0.01)
    assert dog.check() == []          # reported once
    assert dog.is_lost(1) and not dog.is_lost(2)
    dog.beat(1)
    dog.beat(2)
    assert not dog.is_lost(1)
    clock.advance(0.149)
    assert dog.check() == []
    clock.advance(0.002)
    assert sorted(n for n, _ in dog.check()) == [1, 2]


def test_unknown_nodes_are_ignored_and_rearming_restarts_the_timeout():
    clock = SimClock()
    dog = HeartbeatWatchdog(0.1, clock)
    dog.beat(9)                       # not supervised
    assert dog.last_beat(9) is None
    dog.arm([3])
    clock.advance(0.2)
    assert dog.check() == [(3, 0.0)]
    dog.arm([3])
    assert not dog.is_lost(3) and dog.check() == []
