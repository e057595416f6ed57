"""The public hooks fault injection acts through: the MPC's solver wrapper, the run log's storage
shim (tests/scenarios/test_runlog.py has the shim itself) and the CAN master's TPDO wait. The whole
runs with these faults, and their reactions, are rows of tests/reliability/test_fault_matrix.py."""
from __future__ import annotations

import itertools
import os
from types import SimpleNamespace

import numpy as np
import pytest

from needle.control.config import ControlConfig
from needle.control.mpc import MPCProblem, NeedleProbeMPC
from needle.drivers.can import BusConfig, SimClock, StageBus, StageBusConfig, WallClock
from needle.scenarios.record.runlog import LogStorageError, RunLog
from needle.scenarios.run.injections import BURST_PDO_WAIT, InjectionPlan
from needle.scenarios.schema import Injection

_channels = itertools.count()


def _problem(config: ControlConfig) -> MPCProblem:
    """At rest 10 mm in, the target 20 mm in: a plan the QP solves."""
    direction = np.asarray(config.needle.direction)
    tip = np.asarray(config.needle.entry_point) + 0.01 * direction
    return MPCProblem(np.array([0.01, tip[0], tip[1], config.supervisor.probe_contact_z]), np.zeros(4), np.zeros(4),
                      tip, 0.02, 1.0, (0.0, config.supervisor.insertion_speed),
                      np.zeros((config.mpc.horizon, 2)), config.supervisor.probe_contact_z)


def test_a_wrapped_solver_that_raises_is_a_failed_solve_with_the_braking_fallback():
    config = ControlConfig()
    events = []
    mpc = NeedleProbeMPC(config, on_event=events.append)
    problem = _problem(config)
    assert mpc.solve(0.0, problem).success
    failing = [True]
    calls = []

    class Refusing:
        def __init__(self, solver):
            self.solver = solver

        def __call__(self, **args):
            calls.append(args)
            if failing[0]:
                raise RuntimeError("refused by the test")
            return self.solver(**args)

        def stats(self):
            return self.solver.stats()

    mpc.wrap_solver(Refusing)
    result = mpc.solve(0.1, problem)
    assert calls and not result.success and "refused by the test" in result.status
    assert [e.code for e in events] == ["MPC_FAILED"]
    assert np.all(result.velocities == 0.0)       # at rest: the braking reference holds every axis
    failing[0] = False
    assert mpc.solve(0.2, problem).success        # the wrapper passes through to the solver it wraps
    assert len(calls) == 2


def test_a_storage_injection_makes_the_run_log_refuse_writes_from_its_time_on(tmp_path):
    clock = SimClock()
    log = RunLog(tmp_path / "log.mcap")
    run = SimpleNamespace(clock=clock, recorder=SimpleNamespace(log=log), stages=None,
                          scenario=SimpleNamespace(drive_cycle=0.01))
    plan = InjectionPlan([Injection(kind="log_unwritable", t=1.0)])
    plan.each_cycle(run)
    log.write("tick", 0.0, {"i": 0})
    log.flush()                                   # before its time: the storage takes it
    clock.advance(1.0)
    plan.each_cycle(run)
    log.write("tick", 1.0, {"i": 1})
    with pytest.raises(LogStorageError, match=r"EROFS: read-only file system \(injected\)"):
        log.flush()
    with pytest.raises(LogStorageError):
        log.close()


def _bus(clock) -> StageBus:
    channel = f"hooks-{os.getpid()}-{next(_channels)}"
    return StageBus(StageBusConfig(bus=BusConfig(channel=channel), pdo_wait=2.0), clock)


def test_the_pdo_wait_shortens_never_lengthens_and_restores():
    bus = _bus(SimClock())
    try:
        assert bus.pdo_wait == 2.0
        bus.shorten_pdo_wait(0.1)
        bus.shorten_pdo_wait(0.5)
        assert bus.pdo_wait == 0.1
        bus.restore_pdo_wait()
        assert bus.pdo_wait == 2.0
    finally:
        bus.close()


def _burst_run(bus, clock):
    injected = []
    stages = SimpleNamespace(bus=bus, inject=lambda kind, axis, cycles=None: injected.append((kind, axis, cycles)))
    run = SimpleNamespace(clock=clock, stages=stages, recorder=None, scenario=SimpleNamespace(drive_cycle=0.01))
    plan = InjectionPlan([Injection(kind="can_frame_loss", t=1.0, duration=0.3, axis="needle")])
    return run, plan, injected


def test_a_can_burst_shortens_the_sim_masters_pdo_wait_until_it_is_over():
    clock = SimClock()
    bus = _bus(clock)
    try:
        run, plan, injected = _burst_run(bus, clock)
        waits = {}
        for t in (0.5, 1.0, 1.2, 1.3, 1.35):      # the burst: 1.0 to 1.3 s, and two drive cycles after it
            clock.advance(t - clock.now())
            plan.each_cycle(run)
            waits[t] = bus.pdo_wait
        assert injected == [("drop_tpdo", "needle", 30)]
        assert waits == {0.5: 2.0, 1.0: BURST_PDO_WAIT, 1.2: BURST_PDO_WAIT, 1.3: BURST_PDO_WAIT, 1.35: 2.0}
    finally:
        bus.close()


def test_a_wall_clock_master_keeps_its_pdo_wait_through_a_burst():
    bus = _bus(WallClock())
    try:
        run, plan, injected = _burst_run(bus, SimClock(1.0))      # the run's time: the burst has started
        plan.each_cycle(run)
        assert injected and bus.pdo_wait == 2.0
    finally:
        bus.close()
