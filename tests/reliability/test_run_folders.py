"""Run folders cannot be crossed: each is claimed by one run before anything is written in it, default
names are unique (time plus a random suffix), and names from scenario or suite files stay one path
component inside the runs folder."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from needle.errors import ConfigError, UserError
from needle.scenarios.analysis.replay import replay

from matrix import BASE
from fuzzing import SETTINGS

SCENARIO = BASE.split("[[injections]]")[0].format(name="{name}", tracker="simulated", duration=60.0,
                                                   transport="direct", extra="")


def folder_name(name: str) -> str:
    from needle.scenarios.record.run_folder import folder_name as safe_name
    return safe_name(name)


def _scenario(tmp_path: Path, name: str = "crossed") -> Path:
    path = tmp_path / f"{''.join(c for c in name if c.isalnum()) or 'scenario'}.toml"
    path.write_text(SCENARIO.replace('name = "{name}"', f"name = {json.dumps(name)}"))
    return path


def _start(scenario: Path, seed: int, cwd: Path, out: Path | None = None) -> subprocess.Popen:
    command = [sys.executable, "-m", "needle.cli", "run", str(scenario), "--seed", str(seed), "--duration", "1.5",
               "--no-video"] + (["--out", str(out)] if out is not None else [])
    return subprocess.Popen(command, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=300)
    return proc.returncode, out, err


def _seed_of(folder: Path) -> int:
    return json.loads((folder / "scenario.json").read_text())["scenario"]["seed"]


def test_two_runs_started_together_keep_their_own_records(tmp_path):
    """Two `needle run` of one scenario started at once (default folders: the same name and second):
    two folders, each with its own settings, and `needle replay` reproduces each."""
    scenario = _scenario(tmp_path)
    procs = [_start(scenario, seed, tmp_path) for seed in (1, 2)]
    results = [_finish(p) for p in procs]
    for code, _, err in results:
        assert code in (0, 1) and "Traceback" not in err, err
    folders = sorted((tmp_path / "runs").iterdir())
    assert len(folders) == 2
    assert sorted(_seed_of(f) for f in folders) == [1, 2]
    for folder in folders:
        assert (folder / "metrics.json").is_file()
        result = replay(folder)
        assert result.reproduced, result.summary()


def test_two_runs_into_the_same_out_one_is_refused_and_the_other_intact(tmp_path):
    scenario = _scenario(tmp_path)
    out = tmp_path / "shared"
    procs = {seed: _start(scenario, seed, tmp_path, out=out) for seed in (1, 2)}
    results = {seed: _finish(p) for seed, p in procs.items()}
    winners = [seed for seed, (code, _, _) in results.items() if code in (0, 1)]
    losers = [seed for seed, (code, _, _) in results.items() if code == 2]
    assert len(winners) == 1 and len(losers) == 1, results
    err = results[losers[0]][2]
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and str(out) in err
    assert _seed_of(out) == winners[0]
    assert json.loads((out / "metrics.json").read_text())["scenario"] == "crossed"
    result = replay(out)
    assert result.reproduced, result.summary()


def test_default_folders_made_in_the_same_second_differ(tmp_path, monkeypatch):
    from needle.scenarios.record import run_folder
    from needle.scenarios.record.run_folder import new_run_folder

    monkeypatch.setattr(run_folder.time, "strftime", lambda fmt: "20261218-120000")
    first, second = new_run_folder(tmp_path, "default"), new_run_folder(tmp_path, "default")
    assert first != second and first.is_dir() and second.is_dir()
    assert first.name.startswith("default-20261218-120000-")


def test_a_second_recorder_in_a_claimed_folder_is_refused_and_writes_nothing(tmp_path):
    from needle.drivers.sim.world import World
    from needle.scenarios.record.recorder import RunRecorder
    from needle.scenarios.run.checks import check_scenario
    from needle.scenarios.schema import load_scenario

    scenario = load_scenario(_scenario(tmp_path))
    checked = check_scenario(scenario)
    world = World(checked.world_config, seed=scenario.seed)
    first = RunRecorder(tmp_path / "run", scenario, checked.control_config, world)
    before = (tmp_path / "run" / "scenario.json").read_bytes()
    other = scenario.model_copy(update={"seed": 99})
    with pytest.raises(UserError, match="another run already uses this folder"):
        RunRecorder(tmp_path / "run", other, checked.control_config, world)
    assert (tmp_path / "run" / "scenario.json").read_bytes() == before
    first.log.close()


@pytest.mark.parametrize("name", ["../../escaped", "/tmp/absolute", "a/../../b", "..", ".hidden", "x\x00y", ""])
def test_names_from_files_stay_one_path_component(name):
    safe = folder_name(name)
    assert safe and "/" not in safe and "\x00" not in safe and not safe.startswith(".")
    assert Path(safe).name == safe and len(Path(safe).parts) == 1


@given(st.text(max_size=200))
@SETTINGS
def test_any_name_becomes_one_safe_path_component(name):
    safe = folder_name(name)
    assert safe and not safe.startswith(".") and len(Path(safe).parts) == 1 and Path(safe).name == safe
    assert all(c.isascii() and (c.isalnum() or c in "._-") for c in safe)


def test_a_scenario_name_with_dot_dots_stays_inside_runs(tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    scenario = _scenario(tmp_path, name="../../escaped")
    code, _, err = _finish(_start(scenario, 1, work))
    assert code in (0, 1) and "Traceback" not in err, err
    (folder,) = (work / "runs").iterdir()
    assert folder.name.startswith("_.._escaped-") and (folder / "metrics.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["escaped.toml", "work"]


SUITE = """
name = "../suite-escape"
base = "{base}"
[[runs]]
name = "../../up"
[[runs]]
name = "/etc/absolute"
"""


def test_suite_run_names_stay_inside_the_suite_folder(tmp_path, monkeypatch):
    from needle.scenarios.run import runner
    from needle.scenarios.run.runner import RunResult
    from needle.scenarios.run.suite import run_suite

    (tmp_path / "base.toml").write_text(SCENARIO.replace('name = "{name}"', 'name = "base"'))
    suite = tmp_path / "escape.toml"
    suite.write_text(SUITE.format(base="base.toml"))
    used = []

    def fake_run(scenario, out, checkpoint=None, progress=None):
        used.append(Path(out))
        return RunResult(Path(out), {"end_reason": "target reached", "target_reached": True}, "target reached")

    monkeypatch.setattr(runner, "run_scenario", fake_run)
    monkeypatch.chdir(tmp_path)
    assert run_suite(str(suite), None, None, json_output=True) == 0
    (suite_folder,) = (tmp_path / "runs").iterdir()
    assert suite_folder.name.startswith("suite-.._suite-escape-")
    assert [p.parent.resolve() for p in used] == [suite_folder, suite_folder]
    assert [p.name for p in used] == ["_.._up__fused", "_etc_absolute__fused"]


def test_suite_runs_that_would_share_a_folder_are_refused_at_check(tmp_path):
    from needle.scenarios.run.suite import checked

    (tmp_path / "base.toml").write_text(SCENARIO.replace('name = "{name}"', 'name = "base"'))
    suite = tmp_path / "dup.toml"
    suite.write_text('name = "dup"\nbase = "base.toml"\n[[runs]]\nname = "a/b"\n[[runs]]\nname = "a_b"\n')
    with pytest.raises(ConfigError, match=r"runs 'a/b__fused' and 'a_b__fused' would share the run folder"):
        checked(str(suite))
