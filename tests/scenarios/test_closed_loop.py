"""The closed loop end to end on short scenarios: run folder, metrics, replay, transports, injections."""
import json

import pytest

from needle.cli import main
from needle.errors import ConfigError
from needle.scenarios.analysis.replay import replay
from needle.scenarios.record.runlog import read_run_log
from needle.scenarios.schema import load_scenario
from scenario_builder import short_scenario

CURVED = {"curvature": 0.5, "axial_loss": 0.03}    # the bent needle with axial lag the estimator must handle



def scenario_file(tmp_path, tracker="simulated", transport="direct", extra=""):
    path = tmp_path / f"short_{tracker}_{transport}.toml"
    path.write_text(short_scenario(tracker=tracker, duration=25.0, world=CURVED, insertion={"hold": 0.5},
                                   drives={"transport": transport, "channel": f"test-{tmp_path.name}"},
                                   video=None, extra=extra))
    return path


def run(tmp_path, path, name="run", *flags):
    """A run to its end: exit 0 when it reaches the target; 1 (and the reason in metrics.json) when a
    --duration cut stops it first."""
    out = tmp_path / name
    assert main(["run", str(path), "--out", str(out), "--json", *flags]) == (1 if "--duration" in flags else 0)
    return out, json.loads((out / "metrics.json").read_text())


def test_short_run_writes_a_complete_folder_and_replays(tmp_path):
    out, metrics = run(tmp_path, scenario_file(tmp_path))
    for name in ("log.mcap", "metrics.json", "report.png", "overlay.mp4", "scenario.json"):
        assert (out / name).stat().st_size > 0, name
    assert metrics["end_reason"] == "target reached"
    assert metrics["limit_violations"] == 0
    assert abs(metrics["targeting"]["along_path_mm"]) < 1.0
    assert metrics["tip_in_beam_fraction"] > 0.9
    assert metrics["estimate_error_mm"]["rms"] < 1.0
    modes = [m["mode"] for m in metrics["mode_timeline"]]
    assert modes[:4] == ["IDLE", "HOMING", "APPROACH", "INSERT"] and modes[-1] == "TARGET_REACHED"
    for axis in ("needle", "probe_x", "probe_y", "probe_z"):
        report = metrics["axes"][axis]
        assert report["max_command_velocity_mm_s"] <= report["velocity_limit_mm_s"] * 1.001
        assert report["max_command_acceleration_mm_s2"] <= report["acceleration_limit_mm_s2"] * 1.001
    topics = {record.topic for record in read_run_log(out / "log.mcap")}
    assert {"control/encoder", "control/plan", "control/cycle", "control/observation", "truth/frame", "events"} <= topics
    result = replay(out)
    assert result.reproduced and result.plans == metrics["frames"] and not result.truncated


def test_replay_detects_changed_decisions(tmp_path):
    out, _ = run(tmp_path, scenario_file(tmp_path), "run", "--duration", "4")
    scenario = json.loads((out / "scenario.json").read_text())
    scenario["control"]["limits"]["probe_x"]["max_velocity"] *= 0.5    # a different controller
    (out / "scenario.json").write_text(json.dumps(scenario))
    assert not replay(out).reproduced


def test_ci_suite_compares_estimators(tmp_path, capsys):
    assert main(["run", "--suite", "ci", "--out", str(tmp_path / "suite")]) == 0
    rows = json.loads((tmp_path / "suite" / "suite.json").read_text())["rows"]
    by = {row["estimator"]: row for row in rows}
    assert set(by) == {"fused", "open_loop"}
    # 3 % of 10 mm of stage travel lost in the tissue: kinematics alone stops ~0.3 mm short
    assert abs(by["fused"]["along_path_mm"]) < abs(by["open_loop"]["along_path_mm"])
    assert by["open_loop"]["along_path_mm"] < -0.2
    assert "Mean |along-path targeting error|" in (tmp_path / "suite" / "comparison.md").read_text()


def test_tip_invisible_is_detected_and_reacquired(tmp_path):
    extra = "[[injections]]\nkind = \"tip_invisible\"\nt = 5.0\nduration = 1.0\n"
    _, metrics = run(tmp_path, scenario_file(tmp_path, extra=extra), "occluded", "--no-video")
    losses = [loss for loss in metrics["tracking_losses"] if abs(loss["t_start"] - 5.0) < 0.05]
    assert losses and losses[0]["detection_delay_s"] is not None and losses[0]["detection_delay_s"] < 0.6
    assert losses[0]["time_to_reacquire_s"] is not None and losses[0]["time_to_reacquire_s"] < 1.5
    assert metrics["limit_violations"] == 0 and metrics["end_reason"] == "target reached"


def test_ncc_tracker_closes_the_loop_on_images(tmp_path):
    _, metrics = run(tmp_path, scenario_file(tmp_path, tracker="ncc"), "ncc", "--no-video")
    assert metrics["tracker"] == "ncc" and metrics["limit_violations"] == 0
    assert metrics["frames"] > 100


def test_canopen_transport_runs_real_traffic(tmp_path):
    out, metrics = run(tmp_path, scenario_file(tmp_path, transport="canopen"), "can", "--no-video", "--duration", "6")
    assert metrics["transport"] == "canopen" and metrics["limit_violations"] == 0
    assert "INSERT" in [m["mode"] for m in metrics["mode_timeline"]]
    assert replay(out).reproduced


def test_bad_scenario_names_file_and_key(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[insertion]\nspeed = 0.02\n[tracker]\nkind = \"magic\"\n")
    with pytest.raises(ConfigError) as error:
        load_scenario(path)
    text = str(error.value)
    assert str(path) in text and "insertion.speed" in text and "tracker.kind" in text and "ncc" in text
    path.write_text("[worlds]\nmedium = \"tissue\"\n")
    with pytest.raises(ConfigError, match="unknown key 'worlds'"):
        load_scenario(path)


def test_embedded_default_scenario_is_the_documented_one():
    scenario = load_scenario(None)
    assert (scenario.world.medium, scenario.world.case, scenario.world.insertion_angle_deg) == ("tissue", "in_plane_moving", 30.0)
    assert scenario.insertion.speed == pytest.approx(0.001) and scenario.world.curvature > 0
    invisible = [i for i in scenario.injections if i.kind == "tip_invisible"]
    assert len(invisible) == 1 and invisible[0].duration == pytest.approx(2.0)
