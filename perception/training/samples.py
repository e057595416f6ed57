"""Training samples, built the way the streaming tracker sees its inputs (paper Sec. IV-A).

One sample per stored frame whose raw index is a multiple of `sample_every` (the paper: every 10th
frame of each video). Each sample has
- the template: the sequence's first frame cropped around its ground-truth box, exactly as
  `Tracker.init` crops it (same scale rule, same `crop` function);
- the search crop: around the previous raw frame's ground-truth tip (where the tracker would centre
  it), with the paper's augmentations: position shifting, scaling and blur;
- the motion descriptor: the preceding T raw frames' top-left displacements (the full-rate
  trajectory, not the sampled frames), with Gaussian noise, through the tracker's own MotionQueue code;
- the target box in search-crop pixels and the visibility flag (absence.label).
Randomness comes from (seed, epoch, index), so a run is reproducible with any number of workers.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from pydantic import Field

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


@dataclass(frozen=True)
class SampleRef:
    sequence: int
    stored: int   # stored-image index
    raw: int      # raw frame index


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

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.refs)

    def _side(self, sequence: Sequence) -> float:
        return search_region_side(sequence.boxes[0], self.tracker)

    def template(self, s: int) -> np.ndarray:
        if s not in self._templates:
            sequence = self.sequences[s]
            box = sequence.boxes[0]
            side = self._side(sequence) * self.model.template_size / self.model.search_size
            centre = (box[0] + box[2] / 2, box[1] + box[3] / 2)
            self._templates[s] = crop(sequence.load_image(0), centre, side, self.model.template_size)
        return self._templates[s]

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
        if aug is not None:
            side *= float(np.exp(rng.uniform(-aug.scale_log_range, aug.scale_log_range)))
            centre = centre + rng.uniform(-aug.shift_fraction, aug.shift_fraction, 2) * side
            if aug.motion_noise_px > 0:
                history[:, :2] += rng.normal(0.0, aug.motion_noise_px, (len(history), 2))
        search = crop(image, tuple(centre), side, self.model.search_size)
        if aug is not None and rng.random() < aug.blur_probability:
            search = cv2.GaussianBlur(search, (0, 0), float(rng.uniform(0.3, aug.blur_sigma_max)))
        box = np.asarray(box_to_crop(raw_boxes[ref.raw], tuple(centre), side, self.model.search_size),
                         dtype=np.float32)
        motion = descriptor_from_boxes(history, self.model.motion_length, self.model.motion) \
            if self.model.motion_tokens else np.zeros((0, 2), np.float32)
        return {
            "template": torch.from_numpy(self.template(ref.sequence)).float().div(255).unsqueeze(0),
            "search": torch.from_numpy(search).float().div(255).unsqueeze(0),
            "motion": torch.from_numpy(np.ascontiguousarray(motion, dtype=np.float32)),
            "box": torch.from_numpy(box),
            "visible": torch.tensor(not bool(sequence.raw_absent[ref.raw])),
            "scale": torch.tensor(side / self.model.search_size, dtype=torch.float32),   # image px per search px
        }
