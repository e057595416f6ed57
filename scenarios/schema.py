"""Scenario files (TOML, validated on load; docs/ARCHITECTURE.md, "Formats").

A scenario names the bench (the simulated world), the insertion (speed, target), the tracker, the
controller settings, the clock, the drives and their transport, the image source and the injections.
Every table is optional except what differs from the defaults; unknown keys are errors that name the
file and the key. `[control]` is the control layer's own ControlConfig; while `control_defaults` is
true the runner fills in what the bench and `[insertion]` define (needle entry/direction calibration,
target point, insertion speed, cycle times: scenarios/run/control_setup.py RUNNER_FILLS), and a scenario that
sets one of those under `[control]` is refused rather than silently overwritten. Injections must
start inside the run. `needle run --check` validates a scenario (and its reachability) without running.
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

from pydantic import Field, ValidationInfo, field_validator, model_validator

from needle.config import StrictModel, load_toml, loads_toml, validate
from needle.control.config import INSERTION_SPEED_MAX, INSERTION_SPEED_MIN, ControlConfig
from needle.drivers.sim.simulated_tracker import SimulatedTrackerConfig
from needle.drivers.can.config import AxisDriveSection, default_node_id
from needle.drivers.sim.world import WorldConfig
from needle.types import AXES
from needle.drivers.igtl.server import IgtlServerConfig
from needle.drivers.us_source.config import SourceConfig

SCENARIO_DIR = Path(__file__).resolve().parent
DEFAULT_SCENARIO = SCENARIO_DIR / "default.toml"

# Bounds that guarantee a run progresses: every frame costs frame_period / physics_dt integration
# substeps, so a vanishing physics step or frame period (or a frame period of years) never gets through.
FRAME_RATE_MIN, FRAME_RATE_MAX = 1.0, 1000.0     # frames/s of the image source
PHYSICS_DT_MIN = 1e-5                            # s; the default is 1e-3


class InsertionConfig(StrictModel):
    speed: float = Field(1e-3, ge=INSERTION_SPEED_MIN, le=INSERTION_SPEED_MAX,
                         description=f"insertion speed, m/s ({INSERTION_SPEED_MIN * 1e3:g} to "
                                     f"{INSERTION_SPEED_MAX * 1e3:g} mm/s, the control layer's range)")
    target_depth: float = Field(0.05, gt=0, le=0.3,
                                description="target point = entry + target_depth * direction (nominal path), m")
    target_offset: tuple[float, float, float] = Field((0.0, 0.0, 0.0),
                                                      description="added to the nominal target point, m")
    calibration_error: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="error of the needle-base registration the controller is given (its entry "
                                     "point minus the true one), m: what kinematics alone cannot see")
    target_tracking: bool = Field(True, description="the target moves with the tissue motion the image shows "
                                                    "(a speckle patch below it, tracked in every image)")
    start_delay: float = Field(0.5, ge=0, description="s of imaging before START is given")
    retract: bool = Field(False, description="retract after holding at the target")
    hold: float = Field(1.0, ge=0, description="s held at the target before the run ends (or retracts)")


class CalibrationSection(StrictModel):
    """How the controller gets the needle's calibration (scenarios/run/bench_calibration.py): the stage's
    registration with errors of the stated sizes, refined by a short tracked calibration insertion."""

    method: Literal["insertion", "registration"] = Field(
        "insertion", description="insertion: the registration refined by a tracked calibration insertion (in-plane "
                                 "heading and intercept, lag time); registration: the registration alone, lag_prior")
    direction_error_deg: float = Field(1.5, ge=0, le=10, description="registration error of the needle direction, deg")
    entry_error: float = Field(1e-3, ge=0, le=0.01, description="registration error of the entry point, m")
    lag_prior: float = Field(0.3, ge=0, le=10, description="lag time constant assumed where none is identified, s")
    stroke: float = Field(5e-3, gt=0, le=0.02, description="calibration insertion length, m")
    speed: float = Field(2e-3, ge=INSERTION_SPEED_MIN, le=INSERTION_SPEED_MAX,
                         description="calibration insertion speed, m/s")
    settle: float = Field(0.3, ge=0, le=5, description="s imaged at rest before the calibration insertion")
    dwell: float = Field(2.0, ge=0, le=10, description="s imaged after it stops (the lag shows here)")


class TrackerSection(StrictModel):
    kind: Literal["mambaxctrack", "ncc", "simulated"] = "mambaxctrack"
    checkpoint: Optional[Path] = Field(None, description="default: the shipped model")
    latency: float = Field(0.03, ge=0, le=1,
                           description="sim clock: modelled tracker compute time, s (real time: measured)")
    threads: Optional[int] = Field(None, ge=1, description="CPU threads of the tracker, torch and the numba scan (default 1: the loop shares the cores)")
    recentre_when_lost: bool = Field(True, description="re-centre the tracker's search on the estimate when lost")
    simulated: SimulatedTrackerConfig = Field(default_factory=SimulatedTrackerConfig)


class ClockSection(StrictModel):
    mode: Literal["sim", "realtime"] = "sim"
    cycles_per_frame: int = Field(3, ge=1, le=20,
                                  description="drive (CSP/SYNC) cycles per image frame: 3 at 30 frames/s = 90 Hz")
    duration: float = Field(120.0, gt=0, le=3600, description="the run ends after this much time at the latest, s")


AxisName = Literal["needle", "probe_x", "probe_y", "probe_z"]


class DrivesSection(StrictModel):
    transport: Literal["direct", "canopen"] = Field(
        "direct", description="direct: the controller commands the simulated axes in-process; "
                              "canopen: real CANopen traffic to mock (or real) drives")
    interface: str = Field("virtual", description="python-can interface (virtual, socketcan, ...)")
    channel: str = Field("needle-run", description="python-can channel (e.g. can0, vcan0, a multicast group)")
    port: Optional[int] = Field(None, ge=1, le=65535, description="udp_multicast: UDP port (runs side by side "
                                                                  "need different ports)")
    mocks: tuple[str, ...] = Field(("needle", "probe_x", "probe_y", "probe_z"),
                                   description="axes served by mock drives on the same bus")
    mock_process: bool = Field(False, description="run the mock drives in their own process, like separate "
                                                  "hardware (needs interface = 'udp_multicast' or 'socketcan')")
    mode: Literal["csp", "pp"] = Field("csp", description="position mode of every axis unless its own table "
                                                          "says otherwise")
    configure_pdos: bool = Field(True, description="write the PDO layout to the drives by SDO at start "
                                                   "(false: use the mapping in each drive's EDS)")
    velocity_feedforward: bool = Field(True, description="send the setpoint velocity as 0x60B1 where a "
                                                         "drive has it")
    axes: dict[AxisName, AxisDriveSection] = Field(
        default_factory=dict, description="per axis: [drives.axes.<axis>] node_id, eds, counts_per_metre, "
                                          "invert, homing_method, soft_limit_min/max, mode, ...")

    @field_validator("axes")
    @classmethod
    def _drives_consistent(cls, axes: dict, info: ValidationInfo) -> dict:
        ids = {name: (axes[name].node_id if name in axes else None) or default_node_id(name) for name in AXES}
        clash = sorted({node for node in ids.values() if list(ids.values()).count(node) > 1})
        if clash:
            raise ValueError(f"node id {clash[0]} is used by more than one axis "
                             f"({', '.join(n for n, i in ids.items() if i == clash[0])}); give each axis its own node_id")
        for name in info.data.get("mocks", ()):
            if name in axes and axes[name].eds is not None:
                raise ValueError(f"axis '{name}' is served by a mock drive (drives.mocks), which has its own EDS; "
                                 "remove its 'eds' or remove the axis from drives.mocks")
        return axes


InjectionKind = Literal["tip_invisible", "tracker_failure", "tracker_nan", "tracker_off_image",
                        "tracker_wrong", "frames_stopped", "frames_frozen", "frames_corrupt",
                        "heartbeat_loss", "emcy_overcurrent", "following_error", "frozen_encoder",
                        "can_frame_loss", "mpc_failure", "step_overrun", "clock_backwards", "operator_stop",
                        "can_frame_delay", "can_bus_off", "encoder_jump", "frames_black", "frames_wrong_size",
                        "tracker_inf", "log_storage_full", "log_unwritable", "encoder_clock_backwards",
                        "tracker_on_shaft", "tracker_fixed_point", "tracker_shaft_crossing"]


class Injection(StrictModel):
    kind: InjectionKind
    t: float = Field(ge=0, description="start, s of run time")
    duration: float = Field(0.0, ge=0, description="s (0 for one-off events)")
    axis: str = Field("probe_x", description="for drive faults")


class ComparisonSection(StrictModel):
    estimator: Literal["fused", "open_loop", "tracker_only"] = Field(
        "fused", description="fused: Kalman fusion; open_loop: encoder kinematics only; "
                             "tracker_only: raw observations, no fusion")


class OutputSection(StrictModel):
    video: bool = True
    video_every: int = Field(1, ge=1, description="write every k-th frame to the overlay video")
    flush_every: int = Field(1, ge=1, description="flush the log every k frames")


class Scenario(StrictModel):
    name: str = "scenario"
    description: str = ""
    seed: int = Field(0, ge=0, le=2**32 - 1, description="seeds every random draw of the run (numpy's range)")
    world: WorldConfig = WorldConfig()
    insertion: InsertionConfig = InsertionConfig()
    calibration: CalibrationSection = CalibrationSection()
    tracker: TrackerSection = TrackerSection()
    control: ControlConfig = ControlConfig()
    control_defaults: bool = Field(True, description="fill control's needle calibration, target and speed "
                                                     "from the bench and [insertion]")
    clock: ClockSection = ClockSection()
    drives: DrivesSection = DrivesSection()
    source: SourceConfig = SourceConfig()
    compare: ComparisonSection = ComparisonSection()
    injections: tuple[Injection, ...] = ()
    output: OutputSection = OutputSection()
    igtl: Optional[IgtlServerConfig] = Field(None, description="stream the tip estimate, tracking status and "
                                             "controller mode to 3D Slicer over OpenIGTLink during the run "
                                             "([igtl] port = 18945; needle run --igtl-port N)")

    @model_validator(mode="after")
    def _mock_process_needs(self):
        d = self.drives
        if d.mock_process and d.transport == "canopen":
            if d.interface == "virtual":
                raise ValueError("drives.mock_process = true needs a CAN interface that crosses processes: set "
                                 "drives.interface = 'udp_multicast' (channel: a multicast group such as "
                                 "'239.74.163.2') or 'socketcan' (channel 'vcan0' / 'can0'); 'virtual' "
                                 "reaches only its own process")
            if self.clock.mode != "realtime":
                raise ValueError("drives.mock_process = true runs the mock drives on the wall clock: set "
                                 "clock.mode = 'realtime' (or mock_process = false for the deterministic sim clock)")
        return self

    @field_validator("world")
    @classmethod
    def _physics_step_progresses(cls, world: WorldConfig) -> WorldConfig:
        if world.physics_dt < PHYSICS_DT_MIN:
            raise ValueError(f"physics_dt = {world.physics_dt:g} s is below {PHYSICS_DT_MIN:g} s: the simulation "
                             "would take too many substeps per frame to progress (default 1e-3)")
        return world

    @field_validator("source")
    @classmethod
    def _frame_rate_progresses(cls, source: SourceConfig, info: ValidationInfo) -> SourceConfig:
        world = info.data.get("world")
        fps = source.fps or (world.image.fps if world is not None else None)
        if fps is not None and not FRAME_RATE_MIN <= fps <= FRAME_RATE_MAX:
            key = "fps" if source.fps else "world.image.fps"
            raise ValueError(f"{key} = {fps:g} frames/s is outside {FRAME_RATE_MIN:g} to {FRAME_RATE_MAX:g}: "
                             "the run would never progress (or never see a frame)")
        return source

    @field_validator("injections")
    @classmethod
    def _injections_inside_the_run(cls, injections, info):
        clock = info.data.get("clock")
        for index, injection in enumerate(injections):
            if clock is not None and injection.t >= clock.duration:
                raise ValueError(f"injection {index} ({injection.kind}) starts at t = {injection.t:g} s, at or after "
                                 f"the run's end (clock.duration {clock.duration:g} s): it would never fire")
        return injections

    @property
    def frame_period(self) -> float:
        return 1.0 / (self.source.fps or self.world.image.fps)

    @property
    def drive_cycle(self) -> float:
        return self.frame_period / self.clock.cycles_per_frame


def revalidated(scenario: Scenario, source: str) -> Scenario:
    """`scenario` after changes made with model_copy (which skips validation), validated again as a
    whole, so a command-line override meets the same checks as the file: a ConfigError naming `source`."""
    return validate(Scenario, scenario.model_dump(exclude_unset=True), source=source)


def load_scenario(path: str | Path | None) -> Scenario:
    """A scenario file, or the embedded default scenario when `path` is None."""
    if path is None:
        return loads_toml(DEFAULT_SCENARIO.read_text(), Scenario, source="embedded default scenario")
    return load_toml(path, Scenario)
