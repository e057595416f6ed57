"""Fault and visibility injections of a scenario, at their times (scenario `[[injections]]`).

Each kind acts where the real failure would, and the controller learns of it only through its
normal inputs (docs/fault_matrix.md has the whole table: fault -> detection -> reaction -> test):
- the world: an occluder hides the tip (`tip_invisible`);
- the image stream: frames stop, freeze (the last frame again, same timestamp), arrive corrupted
  (noise, black, wrong size), or their timestamps step back (`clock_backwards`);
- the encoder samples of one axis: their timestamps step back (`encoder_clock_backwards`: the
  drive's or the interface's clock), on either transport;
- the tracker's output: no tip, NaN / inf, off-image, confidently wrong (a jump, `tracker_wrong`; a
  point of the shaft behind the tip, `tracker_on_shaft`; one fixed image point, `tracker_fixed_point`;
  while the tip is out of the beam, the point where the shaft crosses the imaging plane,
  `tracker_shaft_crossing`: the false lock of out-of-plane imaging);
- the mock drives and the bus (drives.transport = "canopen"): heartbeat loss, over-current EMCY,
  following error (a jammed mechanism), frozen or jumping encoder, TPDO loss or delay bursts, and
  an interface that stops sending (python-can raises CanError: bus-off);
- the control computer: the QP solver fails (`mpc_failure`), a control step overruns its period
  (`step_overrun`: the drives get no new setpoints meanwhile);
- the run log's storage: the disk fills up or turns unwritable (the OS refuses the writes;
  the run log's storage shim, `RunLog.storage`, refuses them here);
- the operator: a stop request.
`t` is when it starts; `duration` how long it lasts (0: a one-off event, or until the end of the
run for the drive faults that latch). `axis` names the drive for drive faults.
"""
from __future__ import annotations

import errno
from dataclasses import replace

import numpy as np

from needle.types import Frame

WORLD_KINDS = {"tip_invisible"}
FRAME_KINDS = {"frames_stopped", "frames_frozen", "frames_corrupt", "frames_black", "frames_wrong_size",
               "clock_backwards"}
TRACKER_KINDS = {"tracker_failure", "tracker_nan", "tracker_inf", "tracker_off_image", "tracker_wrong",
                 "tracker_on_shaft", "tracker_fixed_point", "tracker_shaft_crossing"}
# injection kind -> MockFault the drive is given
DRIVE_KINDS = {"heartbeat_loss": "heartbeat_stop", "emcy_overcurrent": "over_current",
               "following_error": "following_error", "frozen_encoder": "frozen_encoder",
               "encoder_jump": "encoder_jump", "can_frame_loss": "drop_tpdo", "can_frame_delay": "delay_tpdo"}
BURST_KINDS = {"can_frame_loss", "can_frame_delay"}     # last `duration` (in drive cycles on the wire)
BUS_KINDS = {"can_bus_off"}
SAMPLE_KINDS = {"encoder_clock_backwards"}
CONTROL_KINDS = {"mpc_failure", "step_overrun"}
STORAGE_KINDS = {"log_storage_full": errno.ENOSPC, "log_unwritable": errno.EROFS}
_STORAGE_TEXT = {errno.ENOSPC: "no space left on device", errno.EROFS: "read-only file system"}
OPERATOR_KINDS = {"operator_stop"}
CAN_ONLY = set(DRIVE_KINDS) | BUS_KINDS
SUPPORTED = (WORLD_KINDS | FRAME_KINDS | TRACKER_KINDS | SAMPLE_KINDS | set(DRIVE_KINDS) | BUS_KINDS | CONTROL_KINDS
             | set(STORAGE_KINDS) | OPERATOR_KINDS)

CLOCK_STEP = 0.5            # s the scanner's clock steps back by (`clock_backwards`)
DEFAULT_STALL = 0.1         # s a `step_overrun` with duration 0 stalls the control step
WRONG_SIZE = (240, 320)     # px (rows, columns) of a `frames_wrong_size` frame (another scanner preset)
BURST_PDO_WAIT = 0.1        # wall s the sim-clock master waits for TPDOs during a loss/delay burst
SHAFT_BEHIND = 0.01         # m along the shaft behind the tip a `tracker_on_shaft` detection sits
WRONG_CONFIDENCE = 0.95     # the confidence a confidently wrong tracker reports


class InjectionPlan:
    def __init__(self, injections):
        unsupported = sorted({i.kind for i in injections} - SUPPORTED)
        if unsupported:
            from needle.errors import ConfigError
            raise ConfigError(f"injections: kind(s) {', '.join(unsupported)} not supported by this runner "
                              f"(supported: {', '.join(sorted(SUPPORTED))})")
        self.injections = tuple(injections)
        self._fired: set[int] = set()
        self._last_frame: Frame | None = None
        self._rng = np.random.default_rng(12345)
        self._bursts: list[float] = []          # end times of CAN bursts in progress
        self._fixed_box = None                  # tracker_fixed_point: the box it is stuck on

    def _active(self, kinds, t: float):
        return [i for i in self.injections if i.kind in kinds and i.t <= t < i.t + max(i.duration, 1e-9)]

    def _due(self, kinds, t: float):
        """One-off injections of these kinds whose time has come (each returned once)."""
        due = []
        for index, injection in enumerate(self.injections):
            if injection.kind in kinds and index not in self._fired and t >= injection.t:
                self._fired.add(index)
                due.append(injection)
        return due

    def check_times(self, duration: float) -> None:
        """An injection that starts at or after the run's end would never fire: say so before the run."""
        for index, injection in enumerate(self.injections):
            if injection.t >= duration:
                from needle.errors import ConfigError
                raise ConfigError(f"injections[{index}] ({injection.kind}) starts at t = {injection.t:g} s, at or "
                                  f"after the run's end (clock.duration {duration:g} s): it would never fire")

    def check_transport(self, transport: str) -> None:
        """Drive and bus faults need mock drives on a real bus: say so before the run starts."""
        if transport != "canopen":
            kinds = sorted({i.kind for i in self.injections if i.kind in CAN_ONLY})
            if kinds:
                from needle.errors import ConfigError
                raise ConfigError(f"injections: {', '.join(kinds)} need drives.transport = \"canopen\" "
                                  "(mock drives on a CAN bus)")

    # ------------------------------------------------------------- set-up
    def apply_to_world(self, world_config):
        """tip_invisible: an occluder shadows the tip for the interval (physics, not a label)."""
        extra = tuple((i.t, i.t + i.duration) for i in self.injections if i.kind == "tip_invisible")
        if not extra:
            return world_config
        return world_config.model_copy(update={"occlusions": tuple(world_config.occlusions) + extra})

    def attach(self, run) -> None:
        """Hooks that must sit inside components: the MPC's QP solver."""
        if any(i.kind == "mpc_failure" for i in self.injections):
            def failing() -> bool:
                return bool(self._active({"mpc_failure"}, run.clock.now()))

            run.loop.mpc.wrap_solver(lambda solver: _FailingSolver(solver, failing))

    # ------------------------------------------------------------- per drive cycle
    def each_cycle(self, run) -> None:
        t = run.clock.now()
        for injection in self._due(set(DRIVE_KINDS), t):
            if injection.kind in BURST_KINDS:
                cycles = max(1, int(round(injection.duration / run.scenario.drive_cycle)))
                run.stages.inject(DRIVE_KINDS[injection.kind], injection.axis, cycles=cycles)
                self._start_burst(run, injection.t + injection.duration)
            else:
                run.stages.inject(DRIVE_KINDS[injection.kind], injection.axis)
        for _ in self._due(BUS_KINDS, t):
            _break_interface(run.stages)
        for injection in self._due(set(STORAGE_KINDS), t):
            code = STORAGE_KINDS[injection.kind]
            run.recorder.log.storage.fail_with(code, f"{errno.errorcode[code]}: {_STORAGE_TEXT[code]} (injected)")
        self._end_bursts(run, t)

    def _start_burst(self, run, until: float) -> None:
        """Sim clock: the master need not wait its full pdo_wait for TPDOs the burst holds back."""
        bus = getattr(run.stages, "bus", None)
        if bus is None or not bus.simulated:
            return
        bus.shorten_pdo_wait(BURST_PDO_WAIT)
        self._bursts.append(until + 2 * run.scenario.drive_cycle)

    def _end_bursts(self, run, t: float) -> None:
        if self._bursts and all(t >= end for end in self._bursts):
            run.stages.bus.restore_pdo_wait()
            self._bursts.clear()

    def operator_stop_due(self, t: float) -> bool:
        return bool(self._due(OPERATOR_KINDS, t))

    def stall_due(self, t: float) -> float:
        """Seconds the control step that just ran overran its period (`step_overrun`)."""
        return sum(i.duration or DEFAULT_STALL for i in self._due({"step_overrun"}, t))

    # ------------------------------------------------------------- encoder samples
    def filter_samples(self, run, samples: dict) -> dict:
        if not self.injections:
            return samples
        for injection in self._active(SAMPLE_KINDS, run.clock.now()):
            sample = samples.get(injection.axis)
            if sample is not None:
                samples = {**samples, injection.axis: replace(sample, t=sample.t - CLOCK_STEP)}
        return samples

    # ------------------------------------------------------------- the image stream
    def filter_frame(self, run, frame: Frame) -> Frame | None:
        t = frame.t_acquired
        active = {i.kind for i in self._active(FRAME_KINDS, t)}
        if "frames_stopped" in active:
            return None
        if "frames_frozen" in active and self._last_frame is not None:
            return self._last_frame          # the same image and timestamp again
        if "frames_corrupt" in active:
            frame = replace(frame, image=self._rng.integers(0, 256, frame.image.shape, dtype=np.uint8))
        if "frames_black" in active:
            frame = replace(frame, image=np.zeros_like(frame.image))
        if "frames_wrong_size" in active:
            frame = replace(frame, image=self._rng.integers(0, 64, WRONG_SIZE, dtype=np.uint8))
        if "clock_backwards" in active:
            frame = replace(frame, t_acquired=t - CLOCK_STEP)
        self._last_frame = frame
        return frame

    # ------------------------------------------------------------- the tracker's output
    def filter_observation(self, run, observation, frame):
        active = {i.kind for i in self._active(TRACKER_KINDS, frame.t_acquired)}
        if not active:
            return observation
        x, y, w, h = observation.box
        if "tracker_nan" in active:
            return replace(observation, box=(float("nan"), float("nan"), w, h), confidence=float("nan"))
        if "tracker_inf" in active:
            return replace(observation, box=(float("inf"), -float("inf"), w, h), confidence=float("inf"))
        if "tracker_off_image" in active:
            return replace(observation, box=(-500.0, -500.0, w, h), confidence=0.9)
        if "tracker_wrong" in active:
            return replace(observation, box=(x + 80.0, y + 40.0, w, h), confidence=WRONG_CONFIDENCE)
        if "tracker_on_shaft" in active:
            u, v = _shaft_pixel(run, frame)
            return replace(observation, box=(u - w / 2.0, v - h / 2.0, w, h), confidence=WRONG_CONFIDENCE)
        if "tracker_shaft_crossing" in active:
            crossing = _crossing_pixel(run, frame)
            if crossing is not None:
                u, v = crossing
                return replace(observation, box=(u - w / 2.0, v - h / 2.0, w, h), confidence=WRONG_CONFIDENCE)
            return observation
        if "tracker_fixed_point" in active:
            if self._fixed_box is None:
                self._fixed_box = observation.box
            return replace(observation, box=self._fixed_box, confidence=WRONG_CONFIDENCE)
        return replace(observation, confidence=0.0)   # tracker_failure: no tip found


def _shaft_pixel(run, frame) -> tuple[float, float]:
    """Where a point of the true shaft SHAFT_BEHIND behind the tip shows in this frame's image."""
    shaft = run.world.shaft_points()
    steps = np.linalg.norm(np.diff(shaft, axis=0), axis=1)
    behind = np.concatenate([[0.0], np.cumsum(steps[::-1])])[::-1]     # arc length from each point to the tip
    point = shaft[int(np.argmin(np.abs(behind - SHAFT_BEHIND)))]
    pose = run.world.probe_pose() if frame.probe_pose is None else frame.probe_pose
    return run.world.geometry.probe_to_pixel(pose.world_to_probe(point))


def _crossing_pixel(run, frame) -> tuple[float, float] | None:
    """While the true tip is outside the beam: where the true shaft crosses this frame's imaging plane
    (None if the tip is in the beam or the shaft does not cross the plane)."""
    world = run.world
    pose = world.probe_pose() if frame.probe_pose is None else frame.probe_pose
    shaft = world.shaft_points()
    elevation = shaft[:, 1] - pose.y
    if abs(elevation[-1]) <= world.config.beam_half_width:
        return None
    sides = np.flatnonzero(np.sign(elevation[:-1]) != np.sign(elevation[1:]))
    if sides.size == 0:
        return None
    i = int(sides[-1])
    w = elevation[i] / (elevation[i] - elevation[i + 1])
    point = shaft[i] + w * (shaft[i + 1] - shaft[i])
    return world.geometry.probe_to_pixel(pose.world_to_probe(point))


class _FailingSolver:
    """The casadi QP solver, raising as a failing plugin does while `failing()` holds."""

    def __init__(self, solver, failing):
        self._solver = solver
        self._failing = failing

    def __call__(self, **args):
        if self._failing():
            raise RuntimeError("injected solver failure")
        return self._solver(**args)

    def stats(self):
        return self._solver.stats()


def _break_interface(stages) -> None:
    """The master's CAN interface goes bus-off: python-can raises CanError on every send."""
    bus = getattr(stages, "bus", None)
    if bus is None:
        raise ValueError("can_bus_off needs drives.transport = 'canopen'")
    bus.simulate_bus_off()
