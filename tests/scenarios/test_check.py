"""Honest configuration: `needle run --check` validates without running, every shipped scenario and
suite passes it, targets out of reach are refused at load with one line naming the key and the
limit, keys the runner would overwrite and injections outside the run are refused, the schema and
the control layer share one insertion-speed range, and a run that does not reach its target exits
non-zero with the reason in one line and in metrics.json."""
import json
import subprocess
import sys

import pytest

from needle.cli import main
from needle.control.config import INSERTION_SPEED_MAX, INSERTION_SPEED_MIN, SupervisorConfig
from needle.errors import ConfigError
from needle.scenarios.run.checks import check_scenario
from needle.scenarios.run.runner import run_scenario
from needle.scenarios.schema import SCENARIO_DIR, InsertionConfig, load_scenario
from needle.scenarios.run.suite import SUITE_DIR, expand

SHIPPED_SCENARIOS = sorted(SCENARIO_DIR.glob("*.toml"))
SHIPPED_SUITES = sorted(p.stem for p in SUITE_DIR.glob("*.toml"))


@pytest.mark.parametrize("path", SHIPPED_SCENARIOS, ids=[p.name for p in SHIPPED_SCENARIOS])
def test_every_shipped_scenario_passes_check(path, capsys):
    assert main(["run", str(path), "--check"]) == 0
    assert "OK" in capsys.readouterr().out


@pytest.mark.parametrize("suite", SHIPPED_SUITES)
def test_every_shipped_suite_passes_check(suite, capsys):
    assert main(["run", "--suite", suite, "--check"]) == 0
    assert f"suite {suite}: OK" in capsys.readouterr().out


def test_check_makes_no_folder(tmp_path):
    out = tmp_path / "never"
    assert main(["run", "--check", "--out", str(out)]) == 0
    assert not out.exists()


def test_one_insertion_speed_range_for_schema_and_control():
    schema = {m.__class__.__name__: m for m in InsertionConfig.model_fields["speed"].metadata}
    assert schema["Ge"].ge == INSERTION_SPEED_MIN and schema["Le"].le == INSERTION_SPEED_MAX
    assert SupervisorConfig().insertion_speed_range == (INSERTION_SPEED_MIN, INSERTION_SPEED_MAX)


def test_paper_grid_first_scenario_runs(tmp_path):
    """It used to fail at once: the schema allowed 0.4 mm/s, the control layer refused it."""
    _, scenarios = expand(SUITE_DIR / "paper-grid.toml")
    name, scenario = scenarios[0]
    assert scenario.insertion.speed == pytest.approx(0.4e-3)
    check_scenario(scenario)
    short = scenario.model_copy(update={"clock": scenario.clock.model_copy(update={"duration": 3.0})})
    result = run_scenario(short, tmp_path / name)
    assert result.metrics["frames"] > 30 and result.metrics["limit_violations"] == 0
    assert "INSERT" in [m["mode"] for m in result.metrics["mode_timeline"]]


def _write(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _one_line_error(path, *flags):
    proc = subprocess.run([sys.executable, "-m", "needle.cli", "run", str(path), *flags],
                          capture_output=True, text=True)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    return lines[0]


def test_a_target_beyond_the_needle_travel_is_refused_at_load(tmp_path):
    path = _write(tmp_path, "[insertion]\ntarget_depth = 0.12\n")
    line = _one_line_error(path, "--check")
    assert "insertion.target_depth" in line and "control.limits.insertion_depth_limit 100.0 mm" in line
    out = tmp_path / "run"
    line = _one_line_error(path, "--out", str(out))       # a run is refused the same way, before any folder
    assert "insertion_depth_limit" in line and not out.exists()


def test_a_target_whose_path_leaves_the_probe_workspace_is_refused_at_load(tmp_path):
    path = _write(tmp_path, '[world]\ncase = "out_of_plane"\n[insertion]\ntarget_depth = 0.075\n')
    line = _one_line_error(path, "--check")
    assert "insertion.target_depth" in line and "control.limits.probe_y.position_max 30.0 mm" in line


def test_keys_the_runner_fills_are_refused(tmp_path):
    path = _write(tmp_path, "[control.supervisor]\ninsertion_speed = 0.002\n")
    line = _one_line_error(path, "--check")
    assert "control.supervisor.insertion_speed" in line and "insertion.speed" in line
    # with control_defaults = false the runner fills nothing and the value is used as written
    scenario = load_scenario(_write(tmp_path, "control_defaults = false\n[control.supervisor]\ninsertion_speed = 0.002\n",
                                    "own.toml"))
    assert check_scenario(scenario).control_config.supervisor.insertion_speed == pytest.approx(0.002)


def test_a_speed_outside_the_control_range_names_both_keys(tmp_path):
    path = _write(tmp_path, "[insertion]\nspeed = 0.0045\n[control.supervisor]\ninsertion_speed_range = [0.0005, 0.004]\n")
    line = _one_line_error(path, "--check")
    assert "insertion.speed 4.5 mm/s" in line and "control.supervisor.insertion_speed_range" in line


def test_an_injection_after_the_run_is_refused(tmp_path):
    path = _write(tmp_path, '[clock]\nduration = 10.0\n[[injections]]\nkind = "tip_invisible"\nt = 12.0\nduration = 1.0\n')
    with pytest.raises(ConfigError, match="injection 0 .tip_invisible. starts at t = 12 s.*clock.duration 10 s"):
        load_scenario(path)
    # a run cut by --duration keeps only the injections inside it, and says so
    scenario = load_scenario(None)
    cut = scenario.model_copy(update={"clock": scenario.clock.model_copy(update={"duration": 5.0})})
    with pytest.raises(ConfigError, match="never fire"):
        check_scenario(cut)


def test_a_run_that_misses_its_target_exits_non_zero_and_says_why(tmp_path):
    path = _write(tmp_path, '[tracker]\nkind = "simulated"\n[output]\nvideo = false\n[clock]\nduration = 2.0\n'
                            '[[injections]]\nkind = "tip_invisible"\nt = 1.0\nduration = 0.5\n')
    out = tmp_path / "run"
    line = _one_line_error(path, "--out", str(out), "--json")
    assert line.startswith("scenario: target not reached: the run's duration (2 s) ran out")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["target_reached"] is False and metrics["outcome"] == line.split(": ", 1)[1]
