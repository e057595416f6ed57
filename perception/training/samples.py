"""Training samples, built the way the streaming tracker sees its inputs (paper Sec. IV-A).

One sample per stored frame whose raw index is a multiple of `sample_every` (the paper: every 10th
frame of each video). Each sample has
- the template: the sequence's first frame cropped around its ground-truth box, exactly as
  `Tracker.init` crops it (same scale rule, same `crop` function);
- the search crop: around the previous raw frame's ground-truth tip (where the tracker would centre
  it), with the paper's augmentations: position shifting, scaling and blur;
- the motion descriptor: the preceding T raw frames' top-left displacements (the full-rate
  trajectory, not the sampled frames), with Gaussian noise, through the tracker's own MotionQueue code;
- the target box in search-crop pixels and the visibility flag (absence.label);
- optional robustness augmentations (off in the presets, on in the `randomised` experiment):
  photometric jitter of the search crop (gain, gamma, additive noise: another scanner's display), and
  absent samples, a search crop centred away from the tip (half of them back along the shaft, where a
  tracker that lost the tip tends to sit) whose target is "no tip here" (`present` False).
Randomness comes from (seed, epoch, index), so a run is reproducible with any number of workers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from pydantic import Field, model_validator

from needle.config import StrictModel
from needle.perception.datasets.got10k import Sequence
from needle.perception.model.config import ModelConfig
from needle.perception.model.motion import descriptor_from_boxes
from needle.perception.tracker import TrackerConfig, box_to_crop, crop, search_region_side


class AugmentConfig(StrictModel):
    shift_fraction: float = Field(0.25, ge=0, le=0.5, description="max search-centre shift, fraction of the side")
    scale_log_range: float = Field(0.15, ge=0, le=0.7, description="search side scaled by exp(U(-r, r))")
    blur_probability: float = Field(0.3, ge=0, le=1)
    blur_sigma_max: float = Field(1.5, ge=0, le=5, description="px")
    motion_noise_px: float = Field(0.5, ge=0, le=10, description="SD of noise on the history's corners, px")
    gain_log_range: float = Field(0.0, ge=0, le=1, description="search crop's contrast scaled by exp(U(-r, r))")
    gamma_log_range: float = Field(0.0, ge=0, le=1, description="search crop's gamma exp(U(-r, r))")
    noise_probability: float = Field(0.0, ge=0, le=1, description="chance of additive Gaussian noise")
    noise_sigma_max: float = Field(8.0, ge=0, le=64, description="its SD ~ U(0, max), grey levels")
    absent_probability: float = Field(0.0, ge=0, le=1, description="chance of a crop that misses the tip")
    # Beyond the square crop's corner (0.71 sides) plus a box: the tip is outside whatever the direction.
    absent_distance: tuple[float, float] = Field((0.8, 1.4), description="its centre's distance from the tip, "
                                                 "in search sides")
    # Zoom: the template and the search crop of a sample both taken from a region `zoom` times wider
    # (log-uniform in the range), the box enlarged with them, so that the box keeps its share of the
    # crop. The needle, the tip and the speckle then look finer relative to the box than the renderer
    # draws them, as on a scanner with a finer beam or a display with more pixels per mm: the fast
    # renderer's grain is at least 0.7 / 1.1 display px (axial / lateral PSF), a beamformed image's
    # can be below that. (1, 1): off.
    zoom_range: tuple[float, float] = Field((1.0, 1.0), description="crop-and-box enlargement range (>= 1)")

    @model_validator(mode="after")
    def _zoom_order(self) -> "AugmentConfig":
        lo, hi = self.zoom_range
        if not 1.0 <= lo <= hi <= 4.0:
            raise ValueError(f"zoom_range {self.zoom_range} must satisfy 1 <= low <= high <= 4")
        return self


@dataclass(frozen=True)
class SampleRef:
    sequence: int
    stored: int   # stored-image index
    raw: int      # raw frame index


def shaft_direction(sequence: Sequence) -> np.ndarray | None:
    """Distal direction from the true trajectory (first to last tip), None for a tip that hardly moves."""
    travel = sequence.raw_boxes[-1, :2] - sequence.raw_boxes[0, :2]
    length = float(np.linalg.norm(travel))
    return travel / length if length > 5.0 else None


def displaced_centre(centre, side: float, shaft: np.ndarray | None, rng: np.random.Generator,
                     distance: tuple[float, float]) -> tuple[float, float]:
    """A search centre `distance` search sides (uniform in the range) from `centre`: half of the time
    back along the shaft (where a tracker that lost the tip sits), otherwise in a random direction."""
    length = float(rng.uniform(*distance)) * side
    if shaft is not None and rng.random() < 0.5:
        direction = -shaft
    else:
        angle = rng.uniform(0, 2 * math.pi)
        direction = np.array([math.cos(angle), math.sin(angle)])
    return float(centre[0] + length * direction[0]), float(centre[1] + length * direction[1])


def photometric(search: np.ndarray, aug: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Contrast, gamma and noise jitter of a uint8 crop (identity when the ranges are 0)."""
    if aug.gain_log_range == 0 and aug.gamma_log_range == 0 and aug.noise_probability == 0:
        return search
    values = search.astype(np.float32) / 255.0
    gain = float(np.exp(rng.uniform(-aug.gain_log_range, aug.gain_log_range)))
    gamma = float(np.exp(rng.uniform(-aug.gamma_log_range, aug.gamma_log_range)))
    values = np.clip(values * gain, 0.0, 1.0) ** gamma * 255.0
    if rng.random() < aug.noise_probability:
        values = values + rng.normal(0.0, rng.uniform(0.0, aug.noise_sigma_max), values.shape)
    return np.clip(values, 0, 255).astype(np.uint8)


def sample_refs(sequences: list[Sequence], sample_every: int) -> list[SampleRef]:
    refs = []
    for s, sequence in enumerate(sequences):
        for stored, raw in enumerate(sequence.raw_index):
            if stored > 0 and raw % sample_every == 0:   # frame 0 is the template / init frame
                refs.append(SampleRef(s, stored, int(raw)))
    return refs


class TrackingSamples(torch.utils.data.Dataset):
    def __init__(self, sequences: list[Sequence], model: ModelConfig, tracker: TrackerConfig | None = None,
                 augment: AugmentConfig | None = None, sample_every: int = 10, seed: int = 0):
        self.sequences = sequences
        self.model = model
        self.tracker = tracker or TrackerConfig()
        self.augment = augment       # None: validation (no augmentation, no noise)
        self.refs = sample_refs(sequences, sample_every)
        self.seed = seed
        self.epoch = 0
        self._templates: dict[int, np.ndarray] = {}
        self._first_frames: dict[int, np.ndarray] = {}    # decoded once, for the zoomed templates

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.refs)

    def _side(self, sequence: Sequence) -> float:
        return search_region_side(sequence.boxes[0], self.tracker)

    def template(self, s: int, zoom: float = 1.0) -> np.ndarray:
        """The sequence's template: its first frame at the init box, widened by `zoom`. The unzoomed one
        is cached; a zoomed one is cropped per sample from the first frame, decoded once."""
        if zoom == 1.0 and s in self._templates:
            return self._templates[s]
        sequence = self.sequences[s]
        first = self._first_frames.get(s)
        if first is None:
            first = sequence.load_image(0)
            if zoom != 1.0:         # zoomed templates come back for every sample: keep the frame
                self._first_frames[s] = first
        box = sequence.boxes[0]
        side = zoom * self._side(sequence) * self.model.template_size / self.model.search_size
        centre = (box[0] + box[2] / 2, box[1] + box[3] / 2)
        patch = crop(first, centre, side, self.model.template_size)
        if zoom == 1.0:
            self._templates[s] = patch
        return patch

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        ref = self.refs[index]
        sequence = self.sequences[ref.sequence]
        rng = np.random.default_rng([self.seed, self.epoch, index])
        raw_boxes = sequence.raw_boxes
        previous = raw_boxes[ref.raw - 1]
        centre = np.array([previous[0] + previous[2] / 2, previous[1] + previous[3] / 2])
        side = self._side(sequence)
        history = raw_boxes[max(0, ref.raw - self.model.motion_length - 1): ref.raw].copy()
        image = sequence.load_image(ref.stored)
        aug = self.augment
        present = True
        zoom = 1.0
        target = np.asarray(raw_boxes[ref.raw], dtype=float)
        if aug is not None and aug.zoom_range[1] > 1.0:
            zoom = float(np.exp(rng.uniform(*np.log(aug.zoom_range))))
            side *= zoom
            # the box grows about its centre with the crops (it keeps its share of the search region)
            target = np.array([target[0] - (zoom - 1) * target[2] / 2, target[1] - (zoom - 1) * target[3] / 2,
                               zoom * target[2], zoom * target[3]])
        if aug is not None:
            side *= float(np.exp(rng.uniform(-aug.scale_log_range, aug.scale_log_range)))
            if rng.random() < aug.absent_probability:
                present = False
                centre = np.array(displaced_centre(centre, side, shaft_direction(sequence), rng, aug.absent_distance))
            else:
                centre = centre + rng.uniform(-aug.shift_fraction, aug.shift_fraction, 2) * side
            if aug.motion_noise_px > 0:
                history[:, :2] += rng.normal(0.0, aug.motion_noise_px, (len(history), 2))
        search = crop(image, tuple(centre), side, self.model.search_size)
        if aug is not None and rng.random() < aug.blur_probability:
            search = cv2.GaussianBlur(search, (0, 0), float(rng.uniform(0.3, aug.blur_sigma_max)))
        if aug is not None:
            search = photometric(search, aug, rng)
        box = np.asarray(box_to_crop(target, tuple(centre), side, self.model.search_size), dtype=np.float32)
        motion = descriptor_from_boxes(history, self.model.motion_length, self.model.motion) \
            if self.model.motion_tokens else np.zeros((0, 2), np.float32)
        return {
            "template": torch.from_numpy(self.template(ref.sequence, zoom)).float().div(255).unsqueeze(0),
            "search": torch.from_numpy(search).float().div(255).unsqueeze(0),
            "motion": torch.from_numpy(np.ascontiguousarray(motion, dtype=np.float32)),
            "box": torch.from_numpy(box),
            "visible": torch.tensor(not bool(sequence.raw_absent[ref.raw])),
            "present": torch.tensor(present),   # False: the crop misses the tip on purpose
            "scale": torch.tensor(side / self.model.search_size, dtype=torch.float32),   # image px per search px
        }
