"""`needle bench can` building blocks: the traffic count matches the PDO layout (per cycle, 4 axes:
1 SYNC + 2 RPDOs + 2 TPDOs per axis, plus heartbeats) and a fault-to-stop run ends stopped."""
from __future__ import annotations

import pytest

from needle.drivers.can import benchmark as bench
from needle.drivers.mock import MockFault


def test_traffic_per_cycle_matches_the_pdo_layout(channel):
    figures = bench._traffic("virtual", channel, rate=100.0, seconds=0.2, simulated=True)
    by_service = figures["frames_per_cycle_by_service"]
    assert by_service["sync"] == 1
    assert by_service["rpdo"] == 8 and by_service["tpdo"] == 8
    # 4 heartbeats every 50 ms = 0.8 per 10 ms cycle
    assert by_service["heartbeat"] == pytest.approx(0.8, abs=0.25)
    assert figures["frames_per_s_at_rate"] == pytest.approx(100 * figures["frames_per_cycle"])


def test_fault_to_stop_on_the_sim_clock(channel):
    result = bench._fault_to_stop("virtual", channel, rate=100.0, speed=0.01, kind=MockFault.OVER_CURRENT,
                                  simulated=True)
    assert result["fault"] == "EMCY"
    assert result["detect_ms"] == pytest.approx(0.0)      # the EMCY of the SYNC the fault hit
    assert 0 < result["fault_to_stop_ms"] < 1000
