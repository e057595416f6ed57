"""The trackers `needle eval` and `needle track` can run, by name, each with the settings it runs under
(recorded beside every figure, so that nobody reads a coasting tracker's numbers as the bare model's)."""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from needle.errors import UserError
from needle.types import TipTracker


@dataclass(frozen=True)
class TrackerChoice:
    name: str
    factory: Callable[[], TipTracker]   # a fresh tracker per sequence
    settings: dict                      # how it runs, for metrics.json and the tables
    uses_motion: bool                   # reads the motion prompt, so needs every frame of a sequence


def ncc_choice(name: str = "ncc") -> TrackerChoice:
    from needle.perception.baselines.ncc import NCCTracker

    return TrackerChoice(name, NCCTracker, {"kind": "ncc", "coast": None, "redetect": False, "reports_status": False,
                                            "note": "template matching; its confidence is the peak correlation; "
                                                    "it has no coasting, re-detection or status"},
                         uses_motion=False)


def model_choice(name: str, checkpoint: Path | None, config=None) -> TrackerChoice:
    """A MambaXCTrack checkpoint (default: the shipped model) under `config` (a TrackerConfig)."""
    from needle.perception.checkpoint import load_model, stored_calibration
    from needle.perception.shipped import default_checkpoint
    from needle.perception.tracker import Tracker, TrackerConfig, uses_motion

    path = Path(checkpoint) if checkpoint is not None else default_checkpoint()
    if not path.is_file():
        raise UserError(f"checkpoint {path} not found (train one with 'needle train' or pass --checkpoint FILE)")
    config = config or TrackerConfig()
    model, meta = load_model(path)     # fail early on a bad file, before any sequence runs
    calibration = stored_calibration(meta, path, warn=True)   # said once here, not once per sequence
    settings = {"kind": "mambaxctrack", "checkpoint": str(path), "model": model.config.name,
                "coast": config.coast, "lost_after_frames": config.lost_after_frames,
                "redetect": config.redetect, "redetect_reach_boxes": config.redetect_reach_boxes,
                "redetect_reach_boxes_per_s": config.redetect_reach_boxes_per_s, "low_confidence": config.low_confidence,
                "calibration": calibration.method, "correct_within_mm": calibration.correct_within_mm,
                "motion_prompt": uses_motion(model.config), "reports_status": True}

    def factory() -> Tracker:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*has no confidence calibration", category=UserWarning)
            return Tracker.from_checkpoint(path, config)
    return TrackerChoice(name, factory, settings, uses_motion(model.config))


def random_model_choice(preset_name: str, config=None) -> TrackerChoice:
    """An untrained model of a preset (smoke tests only: its boxes are meaningless)."""
    from needle.perception.model import build_model, preset
    from needle.perception.tracker import Tracker, TrackerConfig, uses_motion

    config = config or TrackerConfig()
    model = build_model(preset(preset_name))
    settings = {"kind": "mambaxctrack", "checkpoint": f"random:{preset_name}", "model": model.config.name,
                "coast": config.coast, "redetect": config.redetect, "low_confidence": config.low_confidence,
                "calibration": "identity", "motion_prompt": uses_motion(model.config), "reports_status": True}
    return TrackerChoice(f"random-{preset_name}", lambda: Tracker(model, config), settings, uses_motion(model.config))


def check_frames(choice: TrackerChoice, sequences) -> None:
    """A tracker with a motion prompt refuses sequences that store only every k-th frame."""
    if choice.uses_motion:
        from needle.perception.tracker import require_every_frame
        require_every_frame(sequences, choice.name)
