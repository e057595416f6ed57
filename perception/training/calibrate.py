"""Fit and measure the tracker's confidence calibration on dataset frames.

Samples (raw confidence, correct?) come from two places:
- streaming: the tracker run over a full-rate sequence exactly as deployed (coasting and re-detection
  off, so every frame is the model's own answer). In domain nearly all of these are correct;
- probes: on every `probe_every`-th stored frame, one extra forward pass with the search region
  displaced from the true tip by a random distance of 0 to 1 search-region sides, half of them along
  the needle's shaft (the failure the calibration must recognise: sitting on the shaft, or searching
  where the tip is not). The motion prompt of a probe is the true full-rate history, as in training, so
  probes also work on sparse exports, where streaming a motion model would be wrong.
The mixture sets the base rate the calibration learns; the figures report streaming and probe frames
separately as well as pooled.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from needle.perception.calibration import (CORRECT_WITHIN_MM, FITS, IDENTITY, Calibration, correct_frames,
                                           expected_calibration_error, reliability_table)
from needle.perception.datasets.got10k import Sequence
from needle.perception.evaluation.runner import frames_of
from needle.perception.model.motion import descriptor_from_boxes
from needle.perception.tracker import Tracker, TrackerConfig, uses_motion
from needle.perception.training.samples import displaced_centre, shaft_direction

STREAMING, PROBE = 0, 1
KINDS = {"streaming": STREAMING, "probe": PROBE}


@dataclass
class CalibrationSamples:
    raw: list[float] = field(default_factory=list)
    correct: list[bool] = field(default_factory=list)
    kind: list[int] = field(default_factory=list)
    sequences: list[str] = field(default_factory=list)

    def add(self, raw: float, correct: bool, kind: int) -> None:
        self.raw.append(float(raw))
        self.correct.append(bool(correct))
        self.kind.append(kind)

    def arrays(self, kind: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        raw, correct, kinds = np.asarray(self.raw), np.asarray(self.correct), np.asarray(self.kind)
        keep = np.ones(len(raw), bool) if kind is None else kinds == KINDS[kind]
        return raw[keep], correct[keep]

    def __len__(self) -> int:
        return len(self.raw)


def _bare_config(threads: int | None) -> TrackerConfig:
    return TrackerConfig(coast=False, redetect=False, threads=threads)


def collect_samples(model, sequences: list[Sequence], probe_every: int = 2, seed: int = 0,
                    within_mm: float = CORRECT_WITHIN_MM, max_frames: int | None = None,
                    threads: int | None = 1, progress: Callable[[str], None] | None = None) -> CalibrationSamples:
    """Streaming samples from the full-rate sequences (when the model has a motion prompt, sparse ones
    give probes only) and displaced probes from all of them."""
    rng = np.random.default_rng(seed)
    samples = CalibrationSamples()
    needs_every_frame = uses_motion(model.config)
    for sequence in sequences:
        if progress:
            progress(sequence.name)
        samples.sequences.append(sequence.name)
        tracker = Tracker(model, _bare_config(threads), IDENTITY)
        stream = not (needs_every_frame and sequence.frame_step > 1)
        shaft = shaft_direction(sequence)
        spacing = sequence.mm_per_px
        for index, frame in enumerate(frames_of(sequence)):
            if max_frames is not None and index >= max_frames:
                break
            truth = sequence.boxes[index]
            if index == 0:
                tracker.init(frame, tuple(truth))
                continue
            if index % probe_every == 0:
                raw_frame = int(sequence.raw_index[index])
                history = sequence.raw_boxes[max(0, raw_frame - model.config.motion_length - 1): raw_frame]
                motion = descriptor_from_boxes(history, model.config.motion_length, model.config.motion) \
                    if model.config.motion_tokens else None
                truth_centre = (truth[0] + truth[2] / 2, truth[1] + truth[3] / 2)
                centre = displaced_centre(truth_centre, tracker.search_side, shaft, rng, (0.0, 1.0))
                box, raw = tracker.locate(frame.image, centre, motion)
                samples.add(raw, correct_frames([box], [truth], spacing, within_mm)[0], PROBE)
            if stream:
                observation = tracker.track(frame)
                samples.add(observation.raw_confidence,
                            correct_frames([observation.box], [truth], spacing, within_mm)[0], STREAMING)
    return samples


def calibration_figures(samples: CalibrationSamples, calibration: Calibration, bins: int = 10) -> dict:
    """ECE of the raw score and of `calibration`, on streaming, probe and all samples, with the
    reliability tables of all samples."""
    figures: dict = {"frames": {}, "ece_raw": {}, "ece_calibrated": {}, "accuracy": {}}
    for kind in (None, "streaming", "probe"):
        label = kind or "all"
        raw, correct = samples.arrays(kind)
        figures["frames"][label] = int(len(raw))
        if not len(raw):
            continue
        figures["accuracy"][label] = float(correct.mean())
        figures["ece_raw"][label] = expected_calibration_error(raw, correct, bins)
        figures["ece_calibrated"][label] = expected_calibration_error(calibration.apply(raw), correct, bins)
    raw, correct = samples.arrays()
    figures["reliability_raw"] = reliability_table(raw, correct, bins)
    figures["reliability_calibrated"] = reliability_table(calibration.apply(raw), correct, bins) if len(raw) else []
    return figures


def fit_calibration(samples: CalibrationSamples, method: str = "isotonic", source: str = "",
                    within_mm: float = CORRECT_WITHIN_MM) -> Calibration:
    raw, correct = samples.arrays()
    if correct.all() or not correct.any():
        warnings.warn(f"calibration data {source}: every frame is {'correct' if correct.all() else 'wrong'}; "
                      "the fit cannot separate right from wrong", UserWarning, stacklevel=2)
    fitted_on = {"data": source, "sequences": len(samples.sequences), "frames": int(len(raw)),
                 "streaming_frames": int(len(samples.arrays("streaming")[0])),
                 "probe_frames": int(len(samples.arrays("probe")[0])), "fraction_correct": float(correct.mean())}
    calibration = FITS[method](raw, correct, fitted_on=fitted_on)
    return calibration.model_copy(update={"correct_within_mm": within_mm})
