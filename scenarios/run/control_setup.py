"""The controller's settings from what the bench knows, never from the simulated world.

`BenchKnowledge` is everything of the bench the control layer is given: the needle calibration
(registration refined by the calibration insertion, control.calibration), the probe's elevation beam
width (its data sheet), the probe face's contact depth (measured with the probe on the skin), the
target point marked in the first image, and which of the paper's set-ups runs. This module imports
nothing of the simulator (tests/control/test_calibration_hidden_truth.py checks it), and
`control_config_for` reads no `scenario.world` key: the world's true needle direction, entry and lag
stay behind drivers.sim.
"""
from __future__ import annotations

from dataclasses import dataclass

from needle.config import validate
from needle.control.calibration import NeedleCalibration
from needle.control.config import STICK_SLIP_MARGIN, ControlConfig
from needle.errors import ConfigError

ENCODER_TIMEOUT_CYCLES = 3   # drive cycles an encoder sample may age before the safety layer faults

# Control keys the runner fills from the bench and [insertion] while control_defaults = true, and
# where each comes from: a scenario that sets one of them under [control] is refused (it would be
# overwritten without a word).
RUNNER_FILLS = {
    ("needle", "entry_point"): "the needle calibration ([calibration], insertion.calibration_error)",
    ("needle", "direction"): "the needle calibration ([calibration])",
    ("needle", "axial_lag_time"): "the needle calibration ([calibration]: identified by the calibration insertion)",
    ("probe", "slice_thickness"): "world.beam_half_width (the probe's data sheet)",
    ("supervisor", "target"): "insertion.target_depth and insertion.target_offset",
    ("supervisor", "insertion_speed"): "insertion.speed",
    ("supervisor", "probe_contact_z"): "world.probe_start",
    ("supervisor", "hold_time"): "insertion.hold and insertion.retract",
    ("mpc", "dt"): "the frame period (world.image.fps or source.fps)",
    ("trajectory", "cycle"): "the drive cycle (clock.cycles_per_frame)",
}


@dataclass(frozen=True)
class BenchKnowledge:
    """What the bench knows before the run starts (SI units, W)."""

    calibration: NeedleCalibration
    slice_thickness: float                       # elevation beam width of the probe, m
    probe_contact_z: float                       # probe face depth that keeps contact, m
    target: tuple[float, float, float]           # target point marked in the first image, m
    static_probe: bool                           # the paper's in-plane static set-up: no lateral following


def _refuse_overwritten(scenario) -> None:
    control = scenario.control
    for (section, key), origin in RUNNER_FILLS.items():
        if section in control.model_fields_set and key in getattr(control, section).model_fields_set:
            raise ConfigError(f"scenario {scenario.name}: control.{section}.{key} is filled by the runner from "
                              f"{origin} while control_defaults = true; set it there, or set control_defaults = false")


def _check_speed(scenario) -> None:
    """insertion.speed against what the control layer accepts, named by both keys."""
    speed, sup = scenario.insertion.speed, scenario.control.supervisor
    lo, hi = sup.insertion_speed_range
    if not lo <= speed <= hi:
        raise ConfigError(f"scenario {scenario.name}: insertion.speed {speed * 1e3:g} mm/s is outside "
                          f"control.supervisor.insertion_speed_range [{lo * 1e3:g}, {hi * 1e3:g}] mm/s")
    vmax = scenario.control.limits.needle.max_velocity
    if speed > vmax:
        raise ConfigError(f"scenario {scenario.name}: insertion.speed {speed * 1e3:g} mm/s exceeds "
                          f"control.limits.needle.max_velocity {vmax * 1e3:g} mm/s")


def control_config_for(scenario, bench: BenchKnowledge) -> ControlConfig:
    """The control settings of a scenario: the bench's knowledge (needle calibration, imaging slice,
    target, contact depth), the insertion speed and the cycle times, unless the file sets
    `control_defaults = false`. Reads [control], [insertion] and [clock] of the scenario, not [world]."""
    config = scenario.control
    if not scenario.control_defaults:
        return config
    _refuse_overwritten(scenario)
    _check_speed(scenario)
    data = config.model_dump(mode="python")
    data["needle"]["entry_point"] = tuple(float(v) for v in bench.calibration.entry_point)
    data["needle"]["direction"] = tuple(float(v) for v in bench.calibration.direction)
    data["needle"]["axial_lag_time"] = float(bench.calibration.lag_time)
    data["probe"]["slice_thickness"] = float(bench.slice_thickness)
    data["supervisor"]["target"] = tuple(float(v) for v in bench.target)
    data["supervisor"]["insertion_speed"] = scenario.insertion.speed
    data["supervisor"]["probe_contact_z"] = float(bench.probe_contact_z)
    data["supervisor"]["hold_time"] = scenario.insertion.hold if scenario.insertion.retract else None
    frame_period, drive_cycle = scenario.frame_period, scenario.drive_cycle
    data["mpc"]["dt"] = frame_period
    data["trajectory"]["cycle"] = drive_cycle
    # an encoder sample is stale after a few drive cycles, not after a fixed time: at a slow drive rate
    # the latest sample is a whole cycle old by design (at least the configured limit)
    data["safety"]["encoder_timeout"] = max(config.safety.encoder_timeout, ENCODER_TIMEOUT_CYCLES * drive_cycle)
    _allow_stick_slip(data, config, bench.calibration)
    if bench.static_probe and "lateral" not in config.mpc.weights.model_fields_set:
        data["mpc"]["weights"]["lateral"] = 0.0      # the paper's static case: the probe stays put laterally
    return validate(ControlConfig, data, source=f"scenario {scenario.name} [control]")


def stick_slip_budget(config: ControlConfig, calibration: NeedleCalibration) -> float | None:
    """The blind-advance budget and slip allowance a measured stick-slip asks for, m (None: nothing
    measured, or no more than both configured values allow already). The run's slips may be larger
    than the few the calibration insertion saw (a 5 mm stroke holds two or three): STICK_SLIP_MARGIN
    times the largest one measured. Friction holds the tip while the
    stage goes on until the tissue gives: with a budget below the slip the needle stops on a tip that is
    only stuck, waits, and the tissue never gives (TIP_UNCONFIRMED). The cap keeps a real false lock
    (a tracker stuck on the shaft) from spending more than blind_advance_max."""
    if not calibration.stick_slip:
        return None
    wanted = min(STICK_SLIP_MARGIN * calibration.stick_slip, config.supervisor.blind_advance_max)
    if wanted <= min(config.supervisor.blind_advance, config.plausibility.slip_allowance):
        return None
    return wanted


def _allow_stick_slip(data: dict, config: ControlConfig, calibration: NeedleCalibration) -> None:
    """Raise (never lower) the supervisor's blind-advance budget and the plausibility check's slip
    allowance to what the measured stick-slip asks for; the safety layer reads the same budget."""
    wanted = stick_slip_budget(config, calibration)
    if wanted is None:
        return
    data["supervisor"]["blind_advance"] = max(config.supervisor.blind_advance, wanted)
    data["plausibility"]["slip_allowance"] = max(config.plausibility.slip_allowance, wanted)
