"""The closed loop with the shipped model: perception/checkpoints/lite.pt through the real tracker
(MambaXCTrack on rendered B-mode frames), a short insertion with the tip hidden for a while, no
video. It guards what `make run` shows: the target reached, the along-path error, the loss
detected and the tip re-acquired (confirmed), no limit violation."""
from needle.config import loads_toml
from needle.perception.shipped import DEFAULT_MODEL
from needle.scenarios.run.runner import run_scenario
from needle.scenarios.schema import Scenario
from scenario_builder import short_scenario

SHORT = short_scenario("shipped-model", seed=5, tracker="mambaxctrack", duration=15.0,
                       world={"curvature": 0.5, "axial_loss": 0.03}, insertion={"hold": 0.3},
                       extra='[[injections]]\nkind = "tip_invisible"\nt = 3.0\nduration = 0.7\n')


def test_the_shipped_model_closes_the_loop(tmp_path):
    assert DEFAULT_MODEL.name == "lite.pt" and DEFAULT_MODEL.is_file()   # the run uses it (no checkpoint set)
    scenario = loads_toml(SHORT, Scenario, source="shipped-model test")
    metrics = run_scenario(scenario, tmp_path / "run").metrics
    assert metrics["tracker"] == "mambaxctrack"
    assert metrics["target_reached"], metrics["outcome"]
    assert metrics["limit_violations"] == 0
    assert abs(metrics["targeting"]["along_path_mm"]) < 0.5
    losses = [loss for loss in metrics["tracking_losses"] if abs(loss["t_start"] - 3.0) < 0.05]
    assert losses and losses[0]["detection_delay_s"] is not None and losses[0]["detection_delay_s"] < 0.6
    assert losses[0]["time_to_reacquire_s"] is not None and losses[0]["time_to_reacquire_s"] < 1.5
    assert metrics["event_counts"].get("TIP_CONFIRMED", 0) >= 2       # at the start and after the loss
    assert metrics["mode_timeline"][-1]["mode"] == "TARGET_REACHED"
