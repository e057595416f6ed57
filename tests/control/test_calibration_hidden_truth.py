"""The controller never reads the simulated world's parameters: the control package and the module
that wires its settings import nothing of the simulator, and perturbing the world's hidden truth while
the calibration's inputs stay the same changes nothing the controller is given."""
import ast
import inspect
from pathlib import Path

import numpy as np
import pytest

import needle.control
import needle.scenarios
from needle.control.calibration import NeedleCalibration
from needle.control.kinematics import ImagingModel
from needle.drivers.sim.world import World
from needle.scenarios.run.bench_calibration import needle_calibration
from needle.scenarios.run.control_setup import BenchKnowledge, control_config_for
from needle.scenarios.schema import load_scenario

CONTROL = Path(needle.control.__file__).resolve().parent
WIRING = Path(needle.scenarios.__file__).resolve().parent / "run" / "control_setup.py"


def _imports(path: Path) -> set[str]:
    """Every module a file imports, at any level (function-local imports too)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_control_package_imports_no_driver_and_no_simulator():
    files = sorted(CONTROL.glob("*.py"))
    assert len(files) > 10
    for path in files:
        bad = {name for name in _imports(path) if name.startswith(("needle.drivers", "needle.scenarios"))}
        assert not bad, f"{path.name} imports {sorted(bad)}"


def test_controller_wiring_imports_no_simulator():
    imports = _imports(WIRING)
    assert not {name for name in imports if name.startswith("needle.drivers")}
    # it is handed the scenario's file and what the bench knows, no world
    assert list(inspect.signature(control_config_for).parameters) == ["scenario", "bench"]


def _bench(calibration, target=(0.0, 0.0, 0.05)) -> BenchKnowledge:
    return BenchKnowledge(calibration=calibration, slice_thickness=3e-3, probe_contact_z=0.0, target=target,
                          static_probe=False)


CALIBRATION = NeedleCalibration((-0.06, 0.0002, 0.03), (0.866, 0.01, 0.4999), 0.45, "insertion", samples=100)

# keys of the world the controller must not see (its needle, its tissue), each perturbed
HIDDEN = {"insertion_angle_deg": 41.0, "entry": (-0.05, 0.001, 0.02), "lag_time": 1.3, "curvature": 2.5,
          "bevel_roll_deg": 70.0, "axial_loss": 0.1, "slip_step": 0.002, "tissue_motion_amplitude": (0.0, 0.0, 0.002),
          "initial_depth": 0.03, "medium": "phantom", "case": "out_of_plane"}


@pytest.mark.parametrize("key", sorted(HIDDEN))
def test_perturbing_the_hidden_truth_changes_nothing_the_controller_sees(key):
    scenario = load_scenario(None)
    before = control_config_for(scenario, _bench(CALIBRATION))
    perturbed = scenario.model_copy(update={"world": scenario.world.model_copy(update={key: HIDDEN[key]})})
    assert getattr(perturbed.world, key) != getattr(scenario.world, key)
    after = control_config_for(perturbed, _bench(CALIBRATION))
    assert after == before


def test_the_calibration_is_what_the_controller_sees():
    scenario = load_scenario(None)
    config = control_config_for(scenario, _bench(CALIBRATION))
    assert config.needle.entry_point == pytest.approx(CALIBRATION.entry_point)
    assert config.needle.direction == pytest.approx(np.asarray(CALIBRATION.direction) / np.linalg.norm(CALIBRATION.direction))
    assert config.needle.axial_lag_time == CALIBRATION.lag_time
    other = NeedleCalibration(CALIBRATION.entry_point, CALIBRATION.direction, 0.2, "insertion")
    assert control_config_for(scenario, _bench(other)).needle.axial_lag_time == 0.2


def _calibrate(scenario, **world):
    scenario = scenario.model_copy(update={"world": scenario.world.model_copy(update=world)})
    truth = World(scenario.world, seed=scenario.seed)
    return needle_calibration(scenario, truth, ImagingModel.from_config(scenario.control.probe, truth.geometry))


def test_the_lag_is_measured_not_read():
    """With the calibration insertion the identified lag follows the tissue's (it is measured); with the
    registration alone it is the stated prior whatever the tissue does."""
    scenario = load_scenario(None)
    scenario = scenario.model_copy(update={"tracker": scenario.tracker.model_copy(update={"kind": "simulated"})})
    slow, fast = _calibrate(scenario, lag_time=1.2), _calibrate(scenario, lag_time=0.1)
    assert slow.method == fast.method == "insertion"
    assert slow.lag_time > fast.lag_time + 0.5
    registration_only = scenario.model_copy(update={"calibration": scenario.calibration.model_copy(
        update={"method": "registration"})})
    assert _calibrate(registration_only, lag_time=1.2).lag_time == _calibrate(registration_only, lag_time=0.1).lag_time \
        == scenario.calibration.lag_prior


def test_registration_errors_have_the_stated_size():
    scenario = load_scenario(None)
    truth = World(scenario.world, seed=scenario.seed)
    reg = truth.registration(1.5, 1e-3, seed=4)
    angle = np.degrees(np.arccos(np.clip(np.dot(reg.direction, truth.direction), -1, 1)))
    assert angle == pytest.approx(1.5, abs=1e-6)
    assert np.linalg.norm(np.asarray(reg.entry) - truth.entry) == pytest.approx(1e-3, rel=1e-6)
    assert truth.registration(1.5, 1e-3, seed=5).direction != reg.direction


def test_the_stick_slip_is_measured_and_sets_the_blind_advance_budget():
    """The tissue's stick-slip, seen by the calibration insertion, raises the blind-advance budget and the
    slip allowance (a stuck tip must not read as a false lock), never lowers them, and never beyond the cap."""
    scenario = load_scenario(None)
    # a simulated tracker with the shipped tracker's in-domain scatter (~0.1 mm); at its default 1.5 px the
    # sawtooth drowns in the noise and the budget stays the configured one (the safe side)
    tracker = scenario.tracker.model_copy(update={"kind": "simulated", "simulated": scenario.tracker.simulated.model_copy(
        update={"pixel_sigma": 0.4})})
    scenario = scenario.model_copy(update={"tracker": tracker})
    smooth, sticky = _calibrate(scenario, slip_step=0.0), _calibrate(scenario, slip_step=0.0015)
    assert smooth.stick_slip < 0.3e-3 < 0.75e-3 < sticky.stick_slip < 2.25e-3   # the slips are 0.75-2.25 mm
    defaults = scenario.control
    assert control_config_for(scenario, _bench(smooth)).supervisor.blind_advance == defaults.supervisor.blind_advance
    config = control_config_for(scenario, _bench(sticky))
    assert config.supervisor.blind_advance == pytest.approx(1.5 * sticky.stick_slip)
    assert config.plausibility.slip_allowance == config.supervisor.blind_advance
    huge = NeedleCalibration(CALIBRATION.entry_point, CALIBRATION.direction, 0.4, "insertion", stick_slip=0.01)
    assert control_config_for(scenario, _bench(huge)).supervisor.blind_advance == defaults.supervisor.blind_advance_max


def test_a_slip_between_the_two_budgets_raises_only_the_smaller():
    """0.5 mm measured asks for 0.75 mm: above the 0.5 mm slip allowance, below the 1 mm blind advance."""
    scenario = load_scenario(None)
    defaults = scenario.control
    assert defaults.plausibility.slip_allowance < 0.75e-3 < defaults.supervisor.blind_advance
    mid = NeedleCalibration(CALIBRATION.entry_point, CALIBRATION.direction, 0.4, "insertion", stick_slip=0.5e-3)
    config = control_config_for(scenario, _bench(mid))
    assert config.plausibility.slip_allowance == pytest.approx(0.75e-3)
    assert config.supervisor.blind_advance == defaults.supervisor.blind_advance
