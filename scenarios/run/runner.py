"""The closed loop: world -> scanner -> tracker -> estimator -> supervisor -> MPC -> ruckig -> drives.

One frame period is `cycles_per_frame` drive cycles (commands out, SYNC, encoder samples in, the
world steps) and one image: the scanner renders it, the tracker runs on it, the observation
reaches the estimator after its latency, and the control layer plans the next frame period.

This module is the wiring and the cycle. What depends on the clock (`sim` or `realtime`: pacing,
which cycles acquire and plan, inline or background tracking, overrun detection) is the run's clock
policy, chosen once at set-up (scenarios/run/clock_policy.py; docs/ARCHITECTURE.md, Clocks).

Every input the control layer receives and every decision it makes goes into the run log as it
happens (the `control/*` topics), so `needle replay` can feed the same inputs to a fresh control
layer and check that it decides the same. Ground truth (`truth/*`) is logged for metrics only.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from needle.control.controller import ControlLoop
from needle.control.kinematics import ImagingModel
from needle.control.supervisor import Mode, Trigger
from needle.drivers.can.clock import SimClock, WallClock
from needle.drivers.igtl.run_stream import RunStream
from needle.drivers.sim.world import World
from needle.drivers.stages.canopen import CanStages, stage_bus_config
from needle.drivers.stages.direct import DirectStages
from needle.drivers.us_source.config import open_source
from needle.events import Event, Fault
from needle.perception.backends.background import BackgroundTracker, TrackerProcess
from needle.scenarios.record.recorder import RunRecorder
from needle.scenarios.run.checks import check_scenario
from needle.scenarios.run.clock_policy import ClockPolicy, RealtimeClockPolicy, SimClockPolicy
from needle.scenarios.run.frame_check import FrameCheck
from needle.scenarios.run.injections import InjectionPlan
from needle.scenarios.run.stop_signals import deferred, raise_if_stopped, uninterrupted
from needle.scenarios.run.target_tracking import TissueTarget
from needle.scenarios.run.tracker_choice import build_tracker
from needle.scenarios.run.tracker_feed import TrackerFeed
from needle.scenarios.schema import Scenario
from needle.types import TrackingStatus

SETTLE_AFTER_STOP = 1.0   # s the run goes on after a quick stop, to record the axes coming to rest


@dataclass
class RunResult:
    out: Path
    metrics: dict
    end_reason: str
    events: list[Event] = field(default_factory=list)


class ClosedLoopRun:
    def __init__(self, scenario: Scenario, out: Path, checkpoint: Optional[Path] = None,
                 progress: Optional[Callable[[dict], None]] = None):
        if checkpoint is not None:
            scenario = scenario.model_copy(update={"tracker": scenario.tracker.model_copy(update={"checkpoint": checkpoint})})
        self.scenario = scenario
        self.out = Path(out)
        self.progress = progress
        # the needle calibration (its calibration insertion is tracked as in the run) comes first: the
        # run's clock starts after it
        checked = check_scenario(scenario, calibrate=scenario.control_defaults)
        self.calibration = checked.calibration
        self.policy = self._clock_policy()
        self.clock = self.policy.clock
        self.injections = InjectionPlan(scenario.injections)
        self.world = World(checked.world_config, seed=scenario.seed)
        self.control_config = checked.control_config
        self.geometry = self.world.geometry
        self.imaging = ImagingModel.from_config(self.control_config.probe, self.geometry)
        self.recorder = RunRecorder(self.out, scenario, self.control_config, self.world)
        self.recorder.calibration = self.calibration     # for metrics.json: the calibration against the hidden truth
        self.recorder.on_storage_error = self._on_storage_error
        self.frame_check = FrameCheck(self.geometry)
        self.loop = ControlLoop(self.control_config, self.geometry, on_event=self._on_event,
                                estimator=scenario.compare.estimator)
        self.loop.set_homed(True)
        self.target = (TissueTarget(self.imaging, self.control_config.supervisor.target,
                                    self.control_config.needle.direction)
                       if scenario.insertion.target_tracking and scenario.control_defaults else None)
        # the OpenIGTLink port is taken before the drives are: a port in use leaves nothing half open
        self.igtl = None if scenario.igtl is None else RunStream(scenario.igtl, self.control_config.needle.direction)
        self.stages = self._stages()
        self.source = open_source(scenario.source, world=self.world, clock=self.clock, on_event=self._on_event)
        self.feed = TrackerFeed(self._tracker(), background=self.policy.background_tracker,
                                latency=scenario.tracker.latency, clock=self.clock, loop=self.loop,
                                recorder=self.recorder, on_event=self._on_event,
                                filter_observation=lambda obs, frame: self.injections.filter_observation(self, obs, frame))
        self.cycle_index = 0
        self._plan_compute = 0.0           # s the last control step took (the policy's overrun check)
        self.injections.attach(self)

    # ---------------------------------------------------------------- wiring
    def _clock_policy(self) -> ClockPolicy:
        """Sim clock or real time, decided here once; the clock (and the sleep that paces a real-time
        run) is built with the rest of the wiring."""
        clock = self.scenario.clock
        if clock.mode == "realtime":
            return RealtimeClockPolicy(WallClock(origin=time.monotonic()), clock.cycles_per_frame,
                                       self.scenario.frame_period, restamp_frames=self.scenario.source.kind == "sim",
                                       sleep=time.sleep)
        return SimClockPolicy(clock.cycles_per_frame, SimClock())

    def _stages(self):
        drives = self.scenario.drives
        if drives.transport == "direct":
            return DirectStages(self.world, self.clock, on_event=self._on_event)
        config = stage_bus_config(drives, self.scenario.drive_cycle, self.control_config.limits,
                                  simulated=self.policy.simulated)
        return CanStages(self.world, self.clock, config, drives.mocks, on_event=self._on_event,
                         mock_process=drives.mock_process)

    def _tracker(self):
        section = self.scenario.tracker
        if not self.policy.background_tracker:
            return build_tracker(section, self.world, self.imaging, self.scenario.seed)
        if section.kind == "simulated":      # reads the world's ground truth: stays in this process
            return BackgroundTracker(build_tracker(section, self.world, self.imaging, self.scenario.seed), self.clock)
        return TrackerProcess(section, self.clock, frame_shape=(self.geometry.height_px, self.geometry.width_px))

    def _on_event(self, event: Event) -> None:
        self.recorder.event(event)
        if isinstance(event, Fault) and event.source.startswith(("drivers", "scenarios")):
            # a driver fault reaches the supervisor as well, which then holds every motion
            self.recorder.journal("fault", event.t, event)
            self.loop.supervisor.report_fault(event)

    def _on_storage_error(self, error: Exception) -> None:
        # the log stops at its last flush; the run stops the stages and keeps its series in memory
        self._on_event(Fault(self.clock.now(), "scenarios.recorder", "LOG_STORAGE", str(error),
                             reaction="quick stop of every axis; the log keeps what was flushed before"))

    def _stall(self, seconds: float, dt: float) -> None:
        """A control step that overran by `seconds`: the drives get no new setpoints meanwhile (they
        hold the last ones), the world and the encoders go on; then the overrun is a fault."""
        t = self.clock.now()
        for _ in range(max(1, int(math.ceil(seconds / dt - 1e-9)))):
            self._drive_cycle((), dt)
        self._overrun(t, seconds)

    def _overrun(self, t: float, seconds: float) -> None:
        self._on_event(Fault(self.clock.now(), "scenarios.runner", "STEP_OVERRUN",
                             f"control step at t = {t:.3f} s took {seconds * 1e3:.1f} ms (period "
                             f"{self.scenario.frame_period * 1e3:.1f} ms)", data={"step_s": seconds},
                             reaction="quick stop of every axis"))

    # ---------------------------------------------------------------- the loop
    def run(self) -> RunResult:
        scenario = self.scenario
        cycles = scenario.clock.cycles_per_frame
        dt = scenario.drive_cycle
        end_reason = "duration"
        self.policy.hold_collector()
        try:
            self.stages.start()
            self._drive_cycle(commands=(), dt=0.0)            # first encoder samples
            frame = self._acquire()
            truth = self.world.ground_truth()
            self.feed.init(frame, truth.box)                   # the operator marks the tip once
            self.recorder.journal("init", frame.t_acquired, {"box": truth.box})
            self._follow_target(frame)
            step = self._plan(frame, observation=None, truth=truth)
            started = False
            reached_at: Optional[float] = None
            stopped_at: Optional[float] = None
            self.policy.start_schedule(self.cycle_index, dt)
            with deferred():             # a stop signal is acted on between drive cycles
                while True:
                    t = self.clock.now()
                    if not started and t >= scenario.insertion.start_delay:
                        self._request(Trigger.START, t)
                        started = True
                    for k in range(cycles):
                        raise_if_stopped()
                        # when the drives are to reach these setpoints: a cycle after this one's SYNC
                        due = self.policy.sync_due(self.cycle_index, dt) + dt
                        commands = self.loop.cycle(due)
                        self.recorder.journal("cycle", due, {"commands": commands}, sent=self.stages.sends_commands)
                        self._drive_cycle(commands, dt)
                        self.injections.each_cycle(self)
                        if k == self.policy.acquire_slot:
                            frame, observation, truth = self._frame()
                        if k == self.policy.plan_slot:
                            step = self._plan(frame, observation, truth)
                    t = self.clock.now()
                    stall = self.injections.stall_due(t)
                    if stall > 0:
                        self._stall(stall, dt)
                    elif self.policy.overran(self._plan_compute):
                        self._overrun(t, self._plan_compute)
                    t = self.clock.now()
                    if self.injections.operator_stop_due(t):
                        self._on_event(Fault(t, "scenarios.operator", "OPERATOR_STOP", "operator stop requested",
                                             reaction="quick stop of every axis"))
                    if step.mode is Mode.QUICK_STOP or step.mode is Mode.FAULT:
                        if stopped_at is None:
                            stopped_at = t
                            self.stages.quick_stop(f"supervisor in {step.mode.value}")
                        if t - stopped_at >= SETTLE_AFTER_STOP:
                            cause = next((e for e in self.recorder.events if isinstance(e, Fault)), None)
                            end_reason = f"stopped ({step.mode.value})" + (f": {cause.code}" if cause is not None else "")
                            break
                    if step.mode is Mode.TARGET_REACHED and reached_at is None:
                        reached_at = t
                    if reached_at is not None and not scenario.insertion.retract and t - reached_at >= scenario.insertion.hold:
                        end_reason = "target reached"
                        break
                    if scenario.insertion.retract and started and step.mode is Mode.IDLE and reached_at is not None:
                        end_reason = "retracted"
                        break
                    if t >= scenario.clock.duration:
                        end_reason = "duration"
                        break
        except KeyboardInterrupt as interrupt:      # Ctrl-C, or SIGTERM / SIGHUP (scenarios/run/stop_signals.py)
            end_reason = str(interrupt) or "interrupted by the operator"
            self.stages.quick_stop(end_reason)
            raise
        finally:
            with uninterrupted():                 # a second signal does not cut the run's end short
                self.policy.release_collector()
                self.stages.close()
                self.source.close()
                if self.igtl is not None:
                    self.igtl.close()
                self.feed.close()
                metrics = self.recorder.close(end_reason)
        return RunResult(self.out, metrics, end_reason, self.recorder.events)

    def _frame(self):
        """The frame period's image: acquired, checked, handed to the tracker."""
        frame = self.injections.filter_frame(self, self._acquire())
        if frame is not None and not self.frame_check.accept(frame, self.clock.now(), self._on_event):
            frame = None
        truth = self.world.ground_truth()
        observation = None
        if frame is not None:
            self.loop.add_frame(frame.t_acquired, now=self.clock.now())
            self.recorder.journal("frame", frame.t_acquired, {})
            self._follow_target(frame)
            observation = self.feed.track(frame)
        return frame, observation, truth

    def _follow_target(self, frame) -> None:
        """The target moves with the tissue the image shows; the control layer steers to where it is now."""
        if self.target is None or frame is None:
            return
        pose = self.world.probe_pose() if frame.probe_pose is None else frame.probe_pose
        point = self.target.update(frame, pose)
        self.loop.set_target(point, frame.t_acquired)
        self.recorder.journal("target", frame.t_acquired, {"point": [float(v) for v in point]})

    def _acquire(self):
        """The next image, stamped as the clock policy has it."""
        frame = self.source.read()
        return None if frame is None else self.policy.stamp(frame)

    def _request(self, trigger: Trigger, t: float) -> None:
        self.loop.request(trigger)
        self.recorder.journal("request", t, {"trigger": trigger.value})

    def _drive_cycle(self, commands, dt: float) -> None:
        started = time.perf_counter()
        slept = 0.0
        for command in commands:
            self.stages.command(command)
        if dt > 0:
            # the setpoints are ready: the SYNC goes out when the policy has the cycle due
            slept = self.policy.wait_for_cycle(self.cycle_index, dt, self._record_cycle_deadline)
        samples = self.injections.filter_samples(self, self.stages.cycle())
        if dt > 0:
            self.policy.pass_cycle(dt, self._step_plant)
        self.cycle_index += 1
        for sample in samples.values():
            self.loop.add_encoder(sample, now=self.clock.now())
            self.recorder.journal("encoder", sample.t, sample)
        self.recorder.cycle_time(time.perf_counter() - started - slept)
        self.feed.after_cycle(self.clock.now())

    def _record_cycle_deadline(self, slack: float, t: float) -> None:
        self.recorder.deadline("drive_cycle", slack, t)

    def _step_plant(self, seconds: float) -> None:
        self.world.step(seconds)
        self.stages.after_step()

    def _plan(self, frame, observation, truth):
        t = self.clock.now()
        started = time.perf_counter()
        step = self.loop.plan(t)
        compute = time.perf_counter() - started
        self._plan_compute = compute
        self.recorder.timing("plan", compute)
        self.recorder.timing("mpc", step.mpc.solve_time)
        self.recorder.journal("plan", t, {"mode": step.mode.value})
        self.recorder.frame(t, frame, observation, step, truth, self.world)
        if self.igtl is not None:
            self.igtl.publish(step)
        if self.scenario.tracker.recentre_when_lost and step.estimate is not None \
                and step.estimate.status is not TrackingStatus.TRACKING and frame is not None:
            pose = self.world.probe_pose() if frame.probe_pose is None else frame.probe_pose
            u, v = self.imaging.world_to_pixel(step.estimate.tip_position, pose)
            if math.isfinite(u) and math.isfinite(v):
                self.feed.recentre(u, v)
        if self.progress is not None:
            self.progress({"t": t, "mode": step.mode.value, "depth_mm": 1e3 * self.world.axes["needle"].position,
                           "remaining_mm": 1e3 * step.remaining,
                           "error_mm": 1e3 * float(np.linalg.norm(step.estimate.tip_position - np.asarray(truth.tip_world)))
                           if step.estimate is not None else float("nan")})
        if self.recorder.frames % self.scenario.output.flush_every == 0:
            self.recorder.flush()
        return step


def run_scenario(scenario: Scenario, out: Path, checkpoint: Optional[Path] = None,
                 progress: Optional[Callable[[dict], None]] = None) -> RunResult:
    return ClosedLoopRun(scenario, out, checkpoint, progress).run()
