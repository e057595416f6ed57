"""Streaming tip tracker: `Tracker.init(frame, box)`, then `Tracker.track(frame)` per frame
-> TipObservation (docs/ARCHITECTURE.md, "Boundary types").

Frames are duck-typed: anything with `.image` (H x W uint8, or H x W x 3) and `.t_acquired` (s), such as
needle.types.Frame; a bare numpy image is accepted too (t_acquired = 0).

Cropping. The template is cut once at init around the initial box; every search crop is centred on the
last estimate. Both use ONE resampling scale, fixed at init: search region side =
clip(search_factor * sqrt(w * h), min_search_px, max_search_px) image px, resampled to search_size; the
template region is the same scale at template_size. A fixed scale keeps template and search pixels
commensurate for the cross-correlation, and an ultrasound needle tip does not change size the way
natural objects do. search_factor 4 (OSTrack's value) with the 64 px floor gives a tip box of ~20 px a
search region of ~3 boxes in each direction; at 30 frames/s even 20 mm/s insertion (~2 px/frame at
0.3 mm/px) stays well inside it, and the floor keeps context around tiny boxes.

Motion. The tracker keeps the MotionQueue of its own past outputs (top-left corners), zero-padded at
the start, and feeds the T x 2 descriptor to every forward pass, as in the paper. Only trusted frames
(calibrated confidence >= low_confidence) add motion; every other frame repeats the last trusted
corner, so the prompt never carries a coasted box or a noise peak. A motion model therefore needs every
frame of a sequence: `require_every_frame` refuses sparse exports for it.

Confidence. The model's raw score-map peak goes through the checkpoint's calibration
(perception/calibration.py) to the probability that the tip is within 1 mm; `low_confidence` is a
threshold on that probability. Each TipObservation carries both values and a status (needle/types.py).

Coasting (off by default). While low, the reported box moves with the trusted motion for at most
`lost_after_frames` frames and never leaves the image or its valid (non-black) area; then "lost".

Re-detection. After `redetect_after` low frames the tracker looks wider (perception/redetect.py): the
init template over the whole frame at reduced scale, or along a needle axis the caller sets with
`set_axis`; every candidate is moved to the distal end of its bright line and checked with a forward
pass. It costs up to `redetect_candidates` forward passes on the frames where it runs, none otherwise.
"""
from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
import torch
from pydantic import Field

from needle.config import StrictModel
from needle.errors import UserError
from needle.perception import redetect
from needle.perception.calibration import IDENTITY, Calibration
from needle.perception.model import MambaXCTrack, MotionQueue
from needle.perception.threads import cpu_threads
from needle.types import NeedleAxis, TipObservation


# A re-detection candidate the model is not confident about is taken only when the image shows a tip
# there: template correlation and tip-end cue (perception/redetect.py) at least these.
REDETECT_MIN_MATCH = 0.5
REDETECT_MIN_TIP_CUE = 0.6
# The needle's distal direction (for the tip-end cue) is re-measured every this many trusted frames.
DIRECTION_REFRESH_FRAMES = 15
NOMINAL_FPS = 30.0      # the scanner's frame rate the re-detection reach is written for


class TrackerConfig(StrictModel):
    search_factor: float = Field(4.0, gt=0)
    min_search_px: float = Field(64.0, gt=0)
    max_search_px: float = Field(1024.0, gt=0)
    device: str = "auto"                          # "auto": CUDA when present, else CPU
    # CPU threads of the tracker's own forward passes, torch intra-op and the numba scan together
    # (perception/threads.py; restored afterwards; None = leave both as they are). Two where the machine
    # has them: the scan is most of a lite frame and splits well over two cores, and with idle OpenMP
    # workers sleeping two threads are faster than one. The closed loop asks for 1 (perception/backends/image.py):
    # there the estimator, MPC, simulator and drives share the cores with the tracker.
    threads: Optional[int] = Field(default_factory=lambda: min(2, os.cpu_count() or 1), ge=1)
    # A frame is "low" below this CALIBRATED confidence: the estimated probability that the tip is within
    # the checkpoint calibration's correctness radius (1 mm). A checkpoint without calibration compares
    # its raw score with it (and the tracker warns at load).
    low_confidence: float = Field(0.5, ge=0, le=1)
    # Coasting: while low, report the last trusted box moved by the motion of the last `coast_history`
    # trusted frames (frozen when coasting starts), for at most `lost_after_frames` frames and never with
    # its centre outside the image's valid (non-black) area; then "lost". Off by default: an evaluation
    # must not hide a motion extrapolator inside the learned tracker.
    coast: bool = False
    coast_history: int = Field(10, ge=1, description="trusted frames whose mean motion is the coast velocity")
    lost_after_frames: int = Field(15, ge=1, description="consecutive low frames before the status is lost")
    # Re-detection: after `redetect_after` consecutive low frames (and every `redetect_every` low frames
    # after that) search wider, over the whole frame at `redetect_scale` or along the caller's needle
    # axis, and check up to `redetect_candidates` places with a forward pass each.
    redetect: bool = True
    redetect_after: int = Field(5, ge=1)
    redetect_every: int = Field(5, ge=1)
    redetect_candidates: int = Field(6, ge=1)
    redetect_scale: float = Field(0.5, gt=0, le=1)
    # A candidate replaces the current estimate only if its score (mean of calibrated confidence,
    # template correlation and the tip-end cue, each in [0, 1]) beats the current one's by this much.
    redetect_margin: float = Field(0.05, ge=0, le=1)
    # A search over the whole frame (no needle axis set) keeps to where the tip can have gone since it
    # was last seen with confidence: within `redetect_reach_boxes` tip-box sides of that place, plus
    # `redetect_reach_boxes_per_s` sides per second since (at the scanner's nominal 30 frames/s). A tip
    # moves with the stages, a few mm/s; a bright line end across the frame is not where it went.
    # None (the default, and the closed loop's): the whole frame. `needle eval --tracker-config
    # perception/evaluation/settings/redetect-reach.toml` sets the reach chosen on validation data.
    redetect_reach_boxes: Optional[float] = Field(None, gt=0)
    redetect_reach_boxes_per_s: float = Field(2.0, ge=0)
    # One dummy forward at the first init, so that JIT compilation / kernel-cache loading (numba,
    # CUDA) happens before the first real frame rather than as a latency spike in the loop.
    warm_up: bool = True


def uses_motion(model_config) -> bool:
    """Whether a model reads the motion prompt (and so needs every frame of a sequence)."""
    return model_config.motion_tokens > 0


def require_every_frame(sequences, tracker_label: str) -> None:
    """Refuse sparse exports for a tracker with a motion prompt: the prompt is one displacement per frame,
    and a folder that stores every k-th frame would feed it k-frame displacements without a word."""
    for sequence in sequences:
        raw = np.asarray(sequence.raw_index)
        steps = np.unique(np.diff(raw)) if len(raw) > 1 else np.array([1])
        if sequence.frame_step > 1 or np.any(steps != 1):
            step = sequence.frame_step if sequence.frame_step > 1 else int(steps.max())
            raise UserError(f"sequence {sequence.name} stores one frame in {step} (meta.json frame_step "
                            f"{sequence.frame_step}), but {tracker_label}'s motion prompt needs every frame: "
                            "re-export it with `needle synth ... --frame-step 1`, or evaluate a tracker without "
                            "motion (v4, ncc)")


def _image_of(frame) -> tuple[np.ndarray, float, int]:
    if isinstance(frame, np.ndarray):
        image, t, index = frame, 0.0, -1
    else:
        image, t, index = frame.image, float(frame.t_acquired), int(getattr(frame, "index", -1))
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.shape[2] == 3 else image[..., 0]
    if image.ndim != 2:
        raise UserError(f"tracker: expected an H x W (or H x W x 3) image, got shape {image.shape}")
    return image, t, index


def search_region_side(box, config: TrackerConfig) -> float:
    """Side (image px) of the square search region for an initial box; the template region is the same
    scale at template_size. Shared with the training samples so both see the same crops."""
    w, h = float(box[2]), float(box[3])
    return float(np.clip(config.search_factor * math.sqrt(w * h), config.min_search_px, config.max_search_px))


def crop(image: np.ndarray, centre: tuple[float, float], side: float, size: int) -> np.ndarray:
    """Square region of `side` image px centred on `centre` (continuous px), resampled to size x size.
    Outside the image is black (what a B-mode scanner shows outside its field of view)."""
    scale = size / side
    x0, y0 = centre[0] - side / 2, centre[1] - side / 2
    # continuous coords: dst = scale * (src - x0); pixel index = continuous - 0.5 on both sides
    matrix = np.array([[scale, 0.0, scale * (0.5 - x0) - 0.5], [0.0, scale, scale * (0.5 - y0) - 0.5]])
    return cv2.warpAffine(image, matrix, (size, size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def box_to_crop(box, centre: tuple[float, float], side: float, size: int) -> tuple[float, float, float, float]:
    """Image-px box -> px of the size x size crop of `side` image px centred on `centre` (training targets)."""
    scale = size / side
    x0, y0 = centre[0] - side / 2, centre[1] - side / 2
    return ((box[0] - x0) * scale, (box[1] - y0) * scale, box[2] * scale, box[3] * scale)


def box_from_crop(box, centre: tuple[float, float], side: float, size: int) -> tuple[float, float, float, float]:
    """Inverse of `box_to_crop`: a box decoded in crop px -> image px."""
    scale = side / size
    x0, y0 = centre[0] - side / 2, centre[1] - side / 2
    return (x0 + box[0] * scale, y0 + box[1] * scale, box[2] * scale, box[3] * scale)


class Tracker:
    def __init__(self, model: MambaXCTrack, config: TrackerConfig | None = None,
                 calibration: Calibration | None = None):
        self.config = config or TrackerConfig()
        device = self.config.device
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.model_config = model.config
        self.calibration = calibration or IDENTITY
        self.name = f"mambaxctrack-{model.config.name}"      # TipTracker protocol (needle/types.py)
        self.queue = MotionQueue(model.config.motion_length, model.config.motion)
        self._template_state = None
        self._warm = not self.config.warm_up
        self._box: tuple[float, float, float, float] | None = None
        self._side = 0.0
        self._axis: NeedleAxis | None = None
        self._reset_sequence_state()

    def _reset_sequence_state(self) -> None:
        self._corner = (0.0, 0.0)         # the last corner the motion prompt was given
        self._trusted_frames = 0
        self._low_run = 0                 # consecutive low frames
        self._coast_velocity = None       # (dx, dy) px/frame, frozen at the start of a coast
        self._mask = None                 # valid-image area of the init frame
        self._matcher = None              # full-frame template matcher for re-detection
        self._direction = None            # distal direction of the needle at init (unit vector) or None
        self._scale = 1.0                 # tip box side / the reference box the image cues are written for
        self._trusted_centre = None       # where the tip was last seen with confidence (the init box first)
        self._since_trusted = 0           # frames since then

    @classmethod
    def from_checkpoint(cls, path: str | Path, config: TrackerConfig | None = None) -> "Tracker":
        from needle.perception.checkpoint import load_model, stored_calibration
        model, meta = load_model(path)
        return cls(model, config, stored_calibration(meta, path, warn=True))

    @property
    def uses_motion(self) -> bool:
        return uses_motion(self.model_config)

    def _torch_threads(self):
        return cpu_threads(self.config.threads, scan=self.device.type == "cpu")

    @property
    def box(self):
        return self._box

    @property
    def search_side(self) -> float:
        """Side (image px) of the search region, fixed at init."""
        return self._side

    def set_axis(self, axis: NeedleAxis | None) -> None:
        """The needle's expected image line for re-detection (None: search the whole frame)."""
        if axis is not None and not isinstance(axis, NeedleAxis):
            raise UserError(f"tracker set_axis: expected a NeedleAxis or None, got {type(axis).__name__}")
        self._axis = axis

    def _to_tensor(self, patch: np.ndarray) -> torch.Tensor:
        tensor = torch.from_numpy(patch).to(self.device, dtype=torch.float32).div_(255.0)
        tensor = tensor.view(1, 1, *patch.shape)
        channels = self.model_config.in_channels
        return tensor.expand(1, channels, *patch.shape) if channels > 1 else tensor

    def init(self, frame, box) -> None:
        """Start a sequence on `frame` with the tip box (x, y, w, h) px."""
        image, _, _ = _image_of(frame)
        x, y, w, h = (float(v) for v in box)
        if not (w > 0 and h > 0 and all(math.isfinite(v) for v in (x, y, w, h))):
            raise UserError(f"tracker init: box {tuple(box)} must have finite values and w, h > 0")
        cfg, mcfg = self.config, self.model_config
        self._side = search_region_side((x, y, w, h), cfg)
        template_side = self._side * mcfg.template_size / mcfg.search_size
        centre = (x + w / 2, y + h / 2)
        patch = crop(image, centre, template_side, mcfg.template_size)
        with torch.inference_mode(), self._torch_threads():
            self._template_state = self.model.prepare_template(self._to_tensor(patch))
            if not self._warm:
                search = torch.zeros(1, mcfg.in_channels, mcfg.search_size, mcfg.search_size, device=self.device)
                motion = torch.zeros(1, mcfg.motion_length, 2, device=self.device) if mcfg.motion_tokens else None
                self.model.track_maps(self._template_state, search, motion)
                self._warm = True
        self._box = (x, y, w, h)
        self.queue.reset(self._box)
        self._reset_sequence_state()
        self._corner = (x, y)
        self._scale = math.sqrt(w * h) / redetect.REFERENCE_BOX_PX
        self._trusted_centre = centre
        if cfg.coast or cfg.redetect:
            self._mask = redetect.valid_image_mask(image)
        if cfg.redetect:
            self._matcher = redetect.TemplateMatcher.from_frame(image, centre, template_side, cfg.redetect_scale)
            self._direction = redetect.distal_direction(redetect.smooth(image, self._scale), centre, self._scale)

    @staticmethod
    def _keep_in_image(box, shape):
        """The next search is centred on the estimate, but never off the image: a tracker that has
        wandered outside (on noise, with the tip invisible) must still see the image to re-acquire."""
        x, y, w, h = box
        cx = min(max(x + w / 2, 0.0), float(shape[1]))
        cy = min(max(y + h / 2, 0.0), float(shape[0]))
        return (cx - w / 2, cy - h / 2, w, h)

    def recentre(self, box) -> None:
        """Search around `box` (x, y, w, h) from the next frame on, e.g. where a state estimator predicts
        a lost tip. The template, the crop scale and the motion history stay as they are."""
        x, y, w, h = (float(v) for v in box)
        if not all(math.isfinite(v) for v in (x, y, w, h)):
            raise UserError(f"tracker recentre: box {tuple(box)} must be finite")
        if self._box is None:
            raise UserError("tracker: call init(frame, box) before recentre(box)")
        width, height = self._box[2], self._box[3]
        self._box = (x + w / 2 - width / 2, y + h / 2 - height / 2, width, height)

    def locate(self, image: np.ndarray, centre: tuple[float, float],
               motion: np.ndarray | None = None) -> tuple[tuple[float, float, float, float], float]:
        """One forward pass with the search region centred on `centre` (image px), with the current
        template and the tracker's motion prompt (or `motion`, a T x 2 descriptor); changes no state.
        -> (box in image px, raw confidence)."""
        mcfg = self.model_config
        patch = crop(image, centre, self._side, mcfg.search_size)
        if mcfg.motion_tokens:
            descriptor = self.queue.descriptor() if motion is None else np.asarray(motion, dtype=np.float32)
            motion = torch.from_numpy(np.ascontiguousarray(descriptor)).to(self.device).unsqueeze(0)
        else:
            motion = None
        with torch.inference_mode(), self._torch_threads():
            maps = self.model.track_maps(self._template_state, self._to_tensor(patch), motion)
            boxes, confidence = self.model.decode(maps)
        bx, by, bw, bh = box_from_crop(boxes[0].tolist(), centre, self._side, mcfg.search_size)
        return (bx, by, max(bw, 1e-3), max(bh, 1e-3)), float(confidence[0])

    def track(self, frame) -> TipObservation:
        if self._template_state is None:
            raise UserError("tracker: call init(frame, box) before track(frame)")
        start = time.perf_counter()
        image, t_acquired, index = _image_of(frame)
        cfg = self.config
        x, y, w, h = self._box
        box, raw = self.locate(image, (x + w / 2, y + h / 2))
        confidence = self.calibration.apply(raw)
        if confidence >= cfg.low_confidence:
            status = "tracking"
            self._low_run, self._coast_velocity = 0, None
        else:
            self._low_run += 1
            self._since_trusted += 1
            found = self._redetect(image, box, confidence) if self._redetect_due() else None
            if found is not None:
                box, raw, confidence = found
                status = "redetected"
                if confidence >= cfg.low_confidence:
                    self._low_run, self._coast_velocity = 0, None
            elif cfg.coast:
                box, status = self._coast(image.shape)
            else:
                status = "lost" if self._low_run > cfg.lost_after_frames else "low"
        trusted = confidence >= cfg.low_confidence
        # The motion prompt hears only what the model saw with confidence: other frames (low, coasted,
        # lost) repeat the last trusted corner, i.e. "no motion", so neither a coasted box nor a noise
        # peak can drive the model along its own extrapolation (the walk up the shaft).
        if trusted:
            self._corner = (box[0], box[1])
            self._trusted_centre, self._since_trusted = (box[0] + box[2] / 2, box[1] + box[3] / 2), 0
            self._trusted_frames += 1
            if self._matcher is not None and self._trusted_frames % DIRECTION_REFRESH_FRAMES == 0:
                self._refresh_direction(image, box)
        self.queue.push((*self._corner, box[2], box[3]))
        self._box = self._keep_in_image(box, image.shape)
        return TipObservation(t_acquired=t_acquired, box=box, confidence=float(confidence),
                              latency=time.perf_counter() - start, frame_index=index,
                              raw_confidence=float(raw), status=status)

    def _reach(self) -> float | None:
        """How far (px) from where it was last trusted a whole-frame search may place the tip; None: anywhere."""
        cfg = self.config
        if cfg.redetect_reach_boxes is None or self._axis is not None or self._trusted_centre is None:
            return None
        side = self._scale * redetect.REFERENCE_BOX_PX      # the init box's side
        return side * (cfg.redetect_reach_boxes + cfg.redetect_reach_boxes_per_s * self._since_trusted / NOMINAL_FPS)

    def _coast(self, shape) -> tuple[tuple[float, float, float, float], str]:
        """Bounded coasting: the box that was reported last (trusted or coasted) moved by the frozen
        velocity of the trusted history, while allowed; otherwise held in place as "lost"."""
        cfg = self.config
        x, y, w, h = self._box
        if self._coast_velocity is None:
            self._coast_velocity = self.queue.recent_displacement(cfg.coast_history) if self._low_run == 1 else (0.0, 0.0)
        moved = (x + self._coast_velocity[0], y + self._coast_velocity[1], w, h)
        centre = (moved[0] + w / 2, moved[1] + h / 2)
        in_view = 0 <= centre[0] < shape[1] and 0 <= centre[1] < shape[0] and \
            (self._mask is None or redetect.inside(self._mask, centre))
        if self._low_run <= cfg.lost_after_frames and in_view:
            return moved, "coasting"
        # once stopped, a coast never resumes until the tip is seen: no velocity, and the low run at its
        # limit so that the next low frame is "lost" as well
        self._coast_velocity = (0.0, 0.0)
        self._low_run = max(self._low_run, cfg.lost_after_frames)
        return (x, y, w, h), "lost"

    def _refresh_direction(self, image: np.ndarray, box) -> None:
        """Re-estimate the needle's distal direction at a trusted tip (at init the shaft may be only a few
        px long). Kept as it was where no line is seen."""
        centre = (box[0] + box[2] / 2, box[1] + box[3] / 2)
        window, local = redetect.smooth_window(image, centre, self._side, self._scale)
        found = redetect.distal_direction(window, local, self._scale)
        if found is not None:
            self._direction = found

    def _redetect_due(self) -> bool:
        cfg = self.config
        return cfg.redetect and self._matcher is not None and self._low_run >= cfg.redetect_after and \
            (self._low_run - cfg.redetect_after) % cfg.redetect_every == 0

    def _redetect(self, image, current_box, current_confidence):
        """Search wider and return (box, raw, calibrated) of a better place than the current estimate, or
        None. Candidates: the template's best matches over the whole frame at reduced scale (within a
        band around the needle axis when one is set), the distal end of the bright line along the axis,
        and the current estimate itself; each one is first moved along the needle to the distal end of
        its bright line (the tip is where the line stops, not any point on it), then checked with a
        forward pass and scored by the mean of calibrated confidence, template correlation and the
        tip-end cue; the best one is taken if it beats the current estimate by `redetect_margin` and
        either the model is confident there or both image cues say "tip"."""
        cfg = self.config
        smoothed = redetect.smooth(image, self._scale)
        direction = redetect.axis_direction(self._axis) if self._axis is not None else self._direction
        response = self._matcher.response(image)
        separation = self._side / 4
        # in order of trust: the axis' line end, the current estimate, then the template's matches
        starts = [(current_box[0] + current_box[2] / 2, current_box[1] + current_box[3] / 2)]
        if self._axis is not None:
            end = redetect.axis_line_end(smoothed, self._axis, self._scale, self._mask)
            if end is not None:
                starts.insert(0, end)
        starts += [(u, v) for u, v, _ in self._matcher.peaks(
            response, cfg.redetect_candidates, separation, self._mask, self._axis, band_px=self._side / 2)]

        def cues(box) -> tuple[float, float]:
            centre = (box[0] + box[2] / 2, box[1] + box[3] / 2)
            match = max(self._matcher.value_at(response, centre), 0.0)
            tip_cue = redetect.endness(smoothed, centre, direction, self._scale) if direction is not None else 0.0
            return match, tip_cue

        def score(box, confidence) -> float:
            return (confidence + sum(cues(box))) / 3.0

        reach = self._reach()
        best, best_score = None, score(current_box, current_confidence)
        baseline = best_score
        seen: list[tuple[float, float]] = []
        for point in starts:
            if direction is not None:
                point = redetect.distal_end(smoothed, point, direction, self._scale, self._mask)
            if any(math.dist(point, p) < separation / 2 for p in seen):
                continue
            if reach is not None and math.dist(point, self._trusted_centre) > reach:
                continue
            seen.append(point)
            if len(seen) > cfg.redetect_candidates:
                break
            box, raw = self.locate(image, point)
            confidence = self.calibration.apply(raw)
            value = score(box, confidence)
            if value > best_score:
                best, best_score = (box, raw, confidence), value
        if best is None or best_score < baseline + cfg.redetect_margin:
            return None
        # A jump needs the model's word (a confident candidate) or, without it, an image that shows a tip
        # there: a line that ends (tip-end cue) and looks like the template. Otherwise (the tip shadowed
        # or out of plane) the best candidate is only the best noise, and staying is better than jumping.
        match, tip_cue = cues(best[0])
        if best[2] >= cfg.low_confidence or (match >= REDETECT_MIN_MATCH and tip_cue >= REDETECT_MIN_TIP_CUE):
            return best
        return None
