"""Master and mock drives on the virtual bus: state machine, CSP tracking, encoder values."""
from __future__ import annotations

import math

import pytest

from needle.config import validate
from needle.drivers.can import DriveError, MotionRefused, StageBusConfig
from needle.drivers.can import cia402 as ds
from needle.drivers.can.config import default_axes
from needle.drivers.mock.drive import SERVO_PERIOD
from needle.types import AXES, AxisStatus
from needle.errors import ConfigError

V = 0.01   # m/s
DISCRETE = V * SERVO_PERIOD   # the mock's 1 ms servo loop leads/lags its setpoint by up to v * h


def ramp(t0):
    return lambda t: {name: (V * (t - t0), V) for name in AXES}


def test_all_axes_reach_operation_enabled_and_back(bench):
    b = bench()
    assert all(a.state == ds.NOT_READY for a in b.bus.axes.values())   # no TPDO seen yet
    b.step(1)
    assert all(a.state == ds.SWITCH_ON_DISABLED for a in b.bus.axes.values())
    b.bus.enable()
    assert all(a.state == ds.OPERATION_ENABLED for a in b.bus.axes.values())
    assert all(d.state == ds.OPERATION_ENABLED for d in b.rig.drives.values())
    samples = b.step(1)[-1]
    assert set(samples) == set(AXES)
    assert all(s.status & AxisStatus.ENABLED for s in samples.values())
    assert b.bus.disable()
    assert all(a.state == ds.SWITCH_ON_DISABLED for a in b.bus.axes.values())
    with pytest.raises(MotionRefused):
        b.bus.set_target("needle", 0.001)


def test_motion_refused_before_enable(bench):
    b = bench()
    with pytest.raises(MotionRefused, match="needle"):
        b.bus.set_target("needle", 0.001)


def test_csp_ramp_with_feedforward_lags_one_cycle(bench):
    b = bench()
    b.bus.enable()
    t0 = b.clock.now()
    history = b.step(60, ramp(t0))
    dt = b.config.cycle_period
    for samples in history[40:]:   # after the start-up transient
        s = samples["needle"]
        # the target sent with SYNC k is reached at SYNC k+1 (linear interpolation in the drive)
        assert s.position == pytest.approx(V * (s.t - t0 - dt), abs=DISCRETE + 2e-6)
        assert s.velocity == pytest.approx(V, abs=3e-5)
        assert s.status & AxisStatus.MOVING
    # the drive's own following error (0x60F4) is ~0 with velocity feed-forward
    assert abs(b.bus.axes["needle"].feedback.following_error) <= (DISCRETE + 2e-6) * 1e6


def test_csp_ramp_without_feedforward_has_v_over_kp_following_error(bench):
    b = bench(velocity_feedforward=False)
    b.bus.enable()
    history = b.step(80, ramp(b.clock.now()))
    kp = b.rig.drives["needle"].axis.gains.kp
    # v / kp = 0.25 mm in continuous time, less one servo step of the discrete loop
    expected_counts = (V / kp - DISCRETE) * b.config.axis("needle").counts_per_metre
    ferr = b.bus.axes["needle"].feedback.following_error
    assert ferr == pytest.approx(expected_counts, abs=3)
    assert history[-1]["needle"].velocity == pytest.approx(V, abs=1e-5)


def test_encoder_values_are_the_quantised_axis_position_at_sync(bench):
    b = bench()
    b.bus.enable()
    axis = b.rig.drives["probe_y"].axis
    t0 = b.clock.now()
    for _ in range(30):
        t = b.clock.now()
        b.bus.set_target("probe_y", 0.003 * math.sin(2 * math.pi * (t - t0)), 0.0)
        before = axis.position
        sample = b.bus.cycle()["probe_y"]
        b.clock.advance(b.config.cycle_period)
        assert sample.t == t
        assert sample.position == round(before * 1e6) / 1e6


def test_sim_clock_runs_are_deterministic(bench):
    def run():
        b = bench()
        b.bus.enable()
        history = b.step(40, lambda t: {"needle": (0.002 * math.sin(8 * t), 0.016 * math.cos(8 * t))})
        return [(s["needle"].t, s["needle"].position, s["needle"].velocity) for s in history]

    assert run() == run()


def test_software_limits_clamp_setpoints(bench):
    b = bench()
    b.bus.enable()
    limit = b.config.axis("probe_x").soft_limit_max
    b.bus.set_target("probe_x", limit + 0.05)
    assert any(e.code == "SETPOINT_CLAMPED" for e in b.bus.events)
    assert b.bus.axes["probe_x"]._target_counts == b.config.axis("probe_x").to_counts(limit)


def test_homing_on_current_position_rereferences_the_encoder(bench):
    b = bench()
    b.rig.drives["needle"].axis.reset(0.0123)
    b.bus.enable()
    b.bus.home(axes=["needle"])
    samples = b.step(2)[-1]
    assert samples["needle"].position == pytest.approx(0.0, abs=1e-6)
    assert samples["needle"].status & AxisStatus.HOMED
    b.bus.set_target("needle", 0.001)   # back in CSP and accepting motion
    b.step(80, lambda t: {"needle": (0.001, 0.0)})
    assert b.rig.drives["needle"].axis.position == pytest.approx(0.0133, abs=5e-6)


def test_homing_on_the_negative_limit_switch(bench):
    axes = tuple(a.model_copy(update={"homing_method": 17}) if a.name == "probe_z" else a
                 for a in default_axes())
    b = bench(axes=axes)
    axis = b.rig.drives["probe_z"].axis
    axis.reset(axis.limits.travel_min + 0.002)   # 2 mm above the switch
    b.bus.enable()
    b.bus.home(axes=["probe_z"], timeout=2.0)
    assert b.rig.drives["probe_z"].axis.position == pytest.approx(axis.limits.travel_min, abs=1e-6)
    assert b.step(1)[-1]["probe_z"].position == pytest.approx(0.0, abs=1e-6)


def test_unsupported_homing_method_is_reported(bench):
    axes = tuple(a.model_copy(update={"homing_method": 1}) if a.name == "needle" else a for a in default_axes())
    b = bench(axes=axes)
    b.bus.enable()
    with pytest.raises(DriveError, match="homing did not complete.*needle"):
        b.bus.home(axes=["needle"], timeout=0.2)
    assert not b.bus.axes["needle"].homed


def test_profile_position_fallback_reaches_target(bench):
    b = bench(mode="pp")
    b.bus.enable()
    b.bus.set_target("probe_x", 0.004)
    assert b.bus.run_until(lambda: abs(b.rig.drives["probe_x"].axis.position - 0.004) < 2e-6
                           and b.bus.axes["probe_x"].feedback.statusword & ds.SW_TARGET_REACHED, 3.0)


def test_profile_position_takes_the_latest_setpoint_when_updated_every_cycle(bench):
    b = bench(mode="pp")
    b.bus.enable()
    for target in (0.001, 0.002, 0.003):   # bit 4 must fall between set-points or the drive sees no edge
        b.bus.set_target("probe_y", target)
        b.step(1)
    b.step(1)   # the last one was pending behind the edge
    assert b.rig.drives["probe_y"].motion.pp_target == pytest.approx(0.003)


def test_duplicate_node_ids_are_a_config_error():
    axes = [{"name": "needle", "node_id": 1}, {"name": "probe_x", "node_id": 1}]
    with pytest.raises(ConfigError, match="duplicate node_id"):
        validate(StageBusConfig, {"axes": axes}, source="stage.toml")


def test_counts_conversion_honours_invert():
    cfg = StageBusConfig().axis("needle").model_copy(update={"invert": True, "counts_per_metre": 2e6})
    assert cfg.to_counts(0.001) == -2000
    assert cfg.to_metres(-2000) == pytest.approx(0.001)


@pytest.mark.skipif(not __import__("os").path.exists("/sys/class/net/vcan0"),
                    reason="needs a SocketCAN vcan0 interface (ip link add dev vcan0 type vcan)")
def test_the_same_code_runs_on_socketcan_vcan0():
    from needle.drivers.can import BusConfig, SimClock, StageBus
    from needle.drivers.mock import MockRig

    config = StageBusConfig(bus=BusConfig(interface="socketcan", channel="vcan0"))
    rig = MockRig.for_stage_bus(config).start()
    bus = StageBus(config, SimClock())
    try:
        bus.start()
        bus.enable()
        assert all(a.state == ds.OPERATION_ENABLED for a in bus.axes.values())
    finally:
        bus.close()
        rig.close()


def test_stage_bus_configuration_from_toml():
    from needle.config import loads_toml

    text = """
cycle_period = 0.005
[bus]
interface = "socketcan"
channel = "can0"
[[axes]]
name = "needle"
node_id = 5
counts_per_metre = 2e6
"""
    config = loads_toml(text, StageBusConfig, source="stage.toml")
    assert (config.bus.interface, config.bus.channel) == ("socketcan", "can0")
    assert config.axis("needle").node_id == 5 and len(config.axes) == 1
    with pytest.raises(ConfigError, match="stage.toml: unknown key 'bus.bitrat'"):
        loads_toml('[bus]\nbitrat = 500000\n', StageBusConfig, source="stage.toml")
