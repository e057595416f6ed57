"""needle bench control: how long the control layer takes per step.

A closed-loop insertion against an ideal plant (the stages are where their setpoints say) with a
bending needle and the simulated tracker (with the tip's echo), timed part by part: the estimator (observation update
and estimate query), the MPC solve at the configured horizon, the ruckig update, the safety checks,
and the whole control work of one frame (plan + the drive cycles until the next frame), against
the 33 ms frame period. Targets (not tests): MPC p99 <= 2 ms, estimator update <= 0.2 ms.
"""
from __future__ import annotations

import argparse
import platform
import time
from dataclasses import dataclass

import numpy as np

from needle.config import validate

from needle.control.config import ControlConfig
from needle.control.controller import ControlLoop
from needle.control.mpc import AXES
from needle.drivers.sim.simulated_tracker import SimulatedTracker, SimulatedTrackerConfig
from needle.control.supervisor import Mode, Trigger

FRAME_PERIOD = 1.0 / 30.0
MPC_P99_TARGET = 2e-3
ESTIMATOR_TARGET = 0.2e-3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--horizon", type=int, default=None, metavar="N", help="MPC horizon (default: the config's)")
    parser.add_argument("--solver", default=None, help="casadi QP plugin (default: the config's)")
    parser.add_argument("--seconds", type=float, default=None, help="simulated seconds of insertion (default 12)")


@dataclass(frozen=True)
class _Sample:
    """An encoder sample (the fields control reads from needle.types.EncoderSample)."""

    t: float
    axis: str
    position: float
    velocity: float


def _stats(pairs) -> dict:
    """Wall-clock and thread-CPU statistics of (wall, cpu) pairs, in ms. On a shared machine the
    wall-clock tail includes time the process was not running; the CPU time does not."""
    if not pairs:
        return {"n": 0}
    wall, cpu = (np.asarray(v, float) * 1e3 for v in zip(*pairs))
    return {"median_ms": float(np.median(wall)), "p99_ms": float(np.percentile(wall, 99)), "max_ms": float(wall.max()),
            "cpu_median_ms": float(np.median(cpu)), "cpu_p99_ms": float(np.percentile(cpu, 99)), "n": int(wall.size)}


class _Clock:
    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), time.thread_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.wall, time.thread_time() - self.cpu

    @property
    def pair(self):
        return (self.wall, self.cpu)


def run(args: argparse.Namespace) -> dict:
    quick = bool(getattr(args, "quick", False))
    seconds = getattr(args, "seconds", None) or (3.0 if quick else 12.0)
    mpc = {}
    if getattr(args, "horizon", None) is not None:
        mpc["horizon"] = int(args.horizon)
    if getattr(args, "solver", None):
        mpc["solver"] = args.solver
    default_cycle = ControlConfig().trajectory.cycle
    cycles_per_frame = max(1, int(round(FRAME_PERIOD / default_cycle)))
    cycle = FRAME_PERIOD / cycles_per_frame  # a whole number of drive cycles per frame
    config = validate(ControlConfig, {"mpc": mpc, "trajectory": {"cycle": cycle}}, source="needle bench control")

    times = {k: [] for k in ("estimator_update", "estimator_estimate", "mpc_solve", "ruckig_update",
                             "safety_cycle", "plan_step", "frame_work")}
    loop = ControlLoop(config)
    loop.set_homed(True)
    solve = loop.mpc.solve

    def timed_solve(t_solve, problem):  # the loop's own solves, timed where they happen
        with _Clock() as c:
            result = solve(t_solve, problem)
        times["mpc_solve"].append(c.pair)
        return result

    loop.mpc.solve = timed_solve
    # with the tip's echo, as the shipped tracker gives it: the update then times the elevation fit
    # and the stick-slip smoother of its samples (control/stick.py) as a run does
    tracker = SimulatedTracker(SimulatedTrackerConfig(latency=0.03, latency_jitter=0.01, dropout_probability=0.05,
                                                      outlier_probability=0.02, echo_peak=200.0),
                               loop.estimator.imaging,
                               seed=int(getattr(args, "seed", 0)))
    needle = loop.supervisor.needle
    bend = np.array([1.0e-3, 0.0, -0.5e-3])
    setpoint = {"needle": (0.0, 0.0), "probe_x": (0.005, 0.0), "probe_y": (0.001, 0.0), "probe_z": (0.002, 0.0)}

    mpc_failures = 0
    in_flight = []
    loop.request(Trigger.START)
    t, k, insert_time = 0.0, 0, None
    total_frames = int((seconds + 6.0) / FRAME_PERIOD)
    for frame in range(total_frames):
        frame_clock = _Clock().__enter__()
        # encoders: the ideal plant is where its setpoints are
        for axis in AXES:
            loop.add_encoder(_Sample(t, axis, *setpoint[axis]))
        pose = loop.estimator.imaging.probe_pose(*(setpoint[a][0] for a in AXES[1:]))
        tip = needle.kinematic_tip(setpoint["needle"][0]) + bend
        loop.add_frame(t)
        in_flight.append(tracker.observe(t, tip, pose, frame).observation)
        for obs in [o for o in in_flight if o.t_arrival <= t + 1e-12]:
            in_flight.remove(obs)
            with _Clock() as c:
                loop.add_observation(obs, now=t)
            times["estimator_update"].append(c.pair)
        with _Clock() as c:
            loop.estimator.estimate(t)
        times["estimator_estimate"].append(c.pair)
        with _Clock() as c:
            step = loop.plan(t)
        times["plan_step"].append(c.pair)
        if step.mode in (Mode.APPROACH, Mode.INSERT, Mode.RETRACT, Mode.SEARCH):
            mpc_failures += not step.mpc.success
        if step.mode is Mode.INSERT and insert_time is None:
            insert_time = t
        for _ in range(cycles_per_frame):
            k += 1
            with _Clock() as c:
                proposed = loop.trajectory.update(k * cycle)
            times["ruckig_update"].append(c.pair)
            with _Clock() as c:
                verdict = loop.safety.check_commands(k * cycle, loop.mode, proposed, step.estimate, cycle)
            times["safety_cycle"].append(c.pair)
            for fault in verdict.faults:
                loop.supervisor.report_fault(fault)
            setpoint = {c.axis: (c.position, c.velocity) for c in verdict.commands}
        frame_clock.__exit__()
        times["frame_work"].append(frame_clock.pair)
        t = (frame + 1) * FRAME_PERIOD
        if insert_time is not None and t - insert_time > seconds:
            break

    stats = {name: _stats(values) for name, values in times.items()}
    frame_p99 = stats["frame_work"]["p99_ms"] / 1e3
    modes = [e.data.get("to") for e in loop.events if e.code == "MODE_CHANGE"]
    return {
        "machine": f"{platform.processor() or platform.machine()} ({platform.python_implementation()} "
                   f"{platform.python_version()})",
        "mpc": {"solver": config.mpc.solver, "horizon": config.mpc.horizon, "dt_s": config.mpc.dt,
                "solve": stats["mpc_solve"], "failures": mpc_failures,
                "p99_target_ms": MPC_P99_TARGET * 1e3,
                "p99_meets_target": stats["mpc_solve"].get("p99_ms", np.inf) <= MPC_P99_TARGET * 1e3},
        "estimator": {"observation_update": stats["estimator_update"], "estimate_query": stats["estimator_estimate"],
                      "target_ms": ESTIMATOR_TARGET * 1e3,
                      "median_meets_target": stats["estimator_update"].get("median_ms", np.inf) <= ESTIMATOR_TARGET * 1e3},
        "ruckig_update": stats["ruckig_update"],
        "safety_check_per_cycle": stats["safety_cycle"],
        "plan_step": stats["plan_step"],
        "control_work_per_frame": {**stats["frame_work"], "cycles_per_frame": cycles_per_frame,
                                   "frame_period_ms": FRAME_PERIOD * 1e3,
                                   "p99_headroom_ms": (FRAME_PERIOD - frame_p99) * 1e3,
                                   "p99_fraction_of_frame": frame_p99 / FRAME_PERIOD},
        "run": {"simulated_s": t, "modes": modes, "faults": sum(e.severity.value == "fault" for e in loop.events)},
    }
