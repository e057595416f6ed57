"""GOT-10k style tracking datasets (docs/ARCHITECTURE.md, "Formats"): one reader and one writer for
the whole project.

A sequence folder holds `NNNNNNNN.jpg|png` frames (1-based, 8 digits, grayscale), `groundtruth.txt`
(one `x,y,w,h` line per frame, pixels, 0-based top-left origin; the tip is the box centre; present
also when the tip is invisible), optional `absence.label` (one 0/1 per line, 1 = tip not visible) and
optional `meta.json` (`mm_per_px: [sx, sy]`, `fps`, free-form category fields). A root holds the
sequence folders and `list.txt`, plus optional split lists (`train.txt`, `val.txt`, `test.txt`).

Sparse exports: when `meta.json` has `frame_step: k > 1`, only every k-th raw frame has an image
(raw frames 0, k, 2k, ...; `groundtruth.txt` has one line per stored image) and the full-rate
trajectory lives in `groundtruth_fullrate.txt` / `absence_fullrate.label`, because the motion prompt
needs the raw-frame history. Folders written by other tools simply have no side files.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

import cv2
import numpy as np

from needle.errors import DataError

FRAME_PATTERN = re.compile(r"^(\d{8})\.(jpg|jpeg|png)$", re.IGNORECASE)
GROUNDTRUTH = "groundtruth.txt"
ABSENCE = "absence.label"
META = "meta.json"
FULLRATE_GROUNDTRUTH = "groundtruth_fullrate.txt"
FULLRATE_ABSENCE = "absence_fullrate.label"
LIST = "list.txt"
SPLITS = ("train", "val", "test")
RESERVED_META = ("mm_per_px", "fps", "frame_step")   # meta.json keys that are not category fields

# The meta.json keys `needle eval` groups sequences by (docs/datasets.md), each with the other spellings
# it accepts. Keys compare case-insensitively, with '-' and ' ' read as '_'; the canonical key wins.
GROUP_KEYS: dict[str, tuple[str, ...]] = {
    "medium": ("medium", "media", "tissue", "tissue_type", "material", "phantom_type"),
    "case": ("case", "insertion_case", "scenario", "condition"),
}


@dataclass(frozen=True)
class GroupLabel:
    """A sequence's label along one grouping dimension: `value` None when meta.json has none;
    `key` is the meta.json key it was read from; `problem` says why a present key was unusable."""

    value: str | None
    key: str | None = None
    problem: str | None = None


def _normalised_key(key: str) -> str:
    return key.strip().lower().replace("-", "_").replace(" ", "_")


def group_label(meta: Mapping, dimension: str) -> GroupLabel:
    """The label of `dimension` ('medium' or 'case') in a meta.json mapping, read from the canonical key
    or one of its accepted spellings (GROUP_KEYS). A value must be a name (text, number or boolean)."""
    spellings = GROUP_KEYS[dimension]
    by_normal = {}
    for key in meta:
        by_normal.setdefault(_normalised_key(str(key)), key)
    for spelling in spellings:
        key = by_normal.get(spelling)
        if key is None:
            continue
        value = meta[key]
        if isinstance(value, (str, int, float)):   # bool is an int
            text = str(value).strip()
            if text:
                return GroupLabel(text, key)
            return GroupLabel(None, key, f"'{key}' is empty")
        return GroupLabel(None, key, f"'{key}' is a {type(value).__name__}, not a name")
    return GroupLabel(None)


def read_frame(path: Path) -> np.ndarray:
    """One frame file as an H x W uint8 array; a file that is not a complete JPEG/PNG is a DataError."""
    require_regular_file(path, "frame")
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise DataError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    problem = frame_problem(path, data)
    image = None if problem else cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise DataError(f"{path}: cannot be read as an image ({problem or 'corrupt image data'})")
    return image


def audit_frames(sequences) -> None:
    """Check every frame file of `sequences` (header and end marker, no decoding) before a long run
    starts, and refuse with the count of bad frames rather than stopping at the first mid-way."""
    bad, total = [], 0
    for sequence in sequences:
        for path in sequence.frame_paths:
            total += 1
            problem = frame_problem(path)
            if problem:
                bad.append((path, problem))
    if bad:
        path, problem = bad[0]
        raise DataError(f"{len(bad)} of {total} frames are unreadable or truncated (first: {path}: {problem}); "
                        "re-export or remove those sequences")


@dataclass(frozen=True)
class Sequence:
    """One loaded sequence. Arrays are per stored image; `raw_*` are per raw (full-rate) frame."""

    name: str
    path: Path
    frame_paths: tuple[Path, ...]
    boxes: np.ndarray            # (N, 4) float64, x, y, w, h
    absent: np.ndarray           # (N,) bool
    meta: dict = field(default_factory=dict)
    raw_boxes: np.ndarray | None = None   # (M, 4); equals `boxes` when frame_step == 1
    raw_absent: np.ndarray | None = None  # (M,)
    raw_index: np.ndarray | None = None   # (N,) raw frame index of each stored image

    def __len__(self) -> int:
        return len(self.frame_paths)

    @property
    def mm_per_px(self) -> tuple[float, float] | None:
        value = self.meta.get("mm_per_px")
        return None if value is None else (float(value[0]), float(value[1]))

    @property
    def fps(self) -> float | None:
        value = self.meta.get("fps")
        return None if value is None else float(value)

    @property
    def frame_step(self) -> int:
        return int(self.meta.get("frame_step", 1))

    @property
    def categories(self) -> dict:
        """Free-form category fields of meta.json (preset, case, angle_deg, speed_mm_s, ...)."""
        return {k: v for k, v in self.meta.items() if k not in RESERVED_META}

    def group(self, dimension: str) -> GroupLabel:
        """This sequence's 'medium' or 'case' label from meta.json (see `group_label`)."""
        return group_label(self.meta, dimension)

    @property
    def centres(self) -> np.ndarray:
        return self.boxes[:, :2] + self.boxes[:, 2:] / 2.0

    def load_image(self, index: int) -> np.ndarray:
        """Stored image `index` (0-based) as an H x W uint8 array."""
        path = self.frame_paths[index]
        image = read_frame(path)
        if index > 0:
            first = self._first_shape()
            if image.shape != first:
                raise DataError(f"{path}: image is {image.shape[1]}x{image.shape[0]} px but the sequence's first "
                                f"frame is {first[1]}x{first[0]} px (all frames of a sequence must have one size)")
        return image

    def _first_shape(self) -> tuple[int, int]:
        cached = self.__dict__.get("_shape")
        if cached is None:
            cached = read_frame(self.frame_paths[0]).shape
            object.__setattr__(self, "_shape", cached)
        return cached

    def images(self) -> Iterable[np.ndarray]:
        for index in range(len(self)):
            yield self.load_image(index)


# ---------------------------------------------------------------------------------------------- reading

def require_regular_file(path: Path, what: str = "file") -> Path:
    """Refuse FIFOs, devices, sockets and folders where a file is read: opening a FIFO blocks until a
    writer appears, and a device (/dev/zero) never ends."""
    path = Path(path)
    if not path.is_file():
        kind = ("a FIFO" if path.is_fifo() else "a device" if path.is_char_device() or path.is_block_device()
                else "a socket" if path.is_socket() else "a folder" if path.is_dir() else "missing")
        raise DataError(f"{path}: {what} is {kind}, not a regular file")
    return path


def read_text_file(path: Path) -> str:
    """A dataset text file (ground truth, labels, lists, meta.json) as UTF-8 text, or a DataError."""
    try:
        return require_regular_file(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not UTF-8 text (byte {exc.start}); write it as plain UTF-8") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot be read ({exc.strerror or exc})") from None


def frame_problem(path: Path, data: bytes | None = None) -> str | None:
    """Why a frame file cannot be used as it is (not a regular file, empty, cut short), or None. A
    truncated JPEG still decodes (the missing rows come out grey), so the end marker is checked."""
    if not path.is_file():
        return "not a regular file"
    if data is None:
        try:
            with open(path, "rb") as handle:
                head = handle.read(8)
                handle.seek(max(0, path.stat().st_size - 64))
                tail = handle.read()
        except OSError as exc:
            return f"cannot be read ({exc.strerror or exc})"
    else:
        head, tail = data[:8], data[-64:]
    if not head:
        return "empty file"
    if head[:2] == b"\xff\xd8":
        return None if tail.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9") else "truncated JPEG (no end-of-image marker)"
    if head == b"\x89PNG\r\n\x1a\n":
        return None if tail[-8:-4] == b"IEND" else "truncated PNG (no IEND chunk)"
    return "not a JPEG or PNG file"


def _parse_boxes(path: Path) -> np.ndarray:
    rows = []
    for number, line in enumerate(read_text_file(path).splitlines(), start=1):
        text = line.strip()
        if not text:
            continue
        parts = [p for p in re.split(r"[,\s]+", text) if p]
        if len(parts) != 4:
            raise DataError(f"{path}: line {number}: expected 4 numbers 'x,y,w,h', got {text!r}")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise DataError(f"{path}: line {number}: not numeric: {text!r} (expected 'x,y,w,h')") from None
        if not all(np.isfinite(values)):
            raise DataError(f"{path}: line {number}: non-finite value in {text!r}")
        rows.append(values)
    boxes = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
    flat = np.flatnonzero((boxes[:, 2] <= 0) | (boxes[:, 3] <= 0))
    if flat.size:
        # a box without area scores IoU 0 and a centre error of its corner: a silent wrong figure
        raise DataError(f"{path}: {flat.size} of {len(boxes)} boxes have zero or negative width/height "
                        f"(first: box {flat[0] + 1}, {boxes[flat[0]].tolist()}); every 'x,y,w,h' needs w, h > 0")
    return boxes


def _parse_flags(path: Path) -> np.ndarray:
    flags = []
    for number, line in enumerate(read_text_file(path).splitlines(), start=1):
        text = line.strip()
        if not text:
            continue
        if text not in ("0", "1"):
            raise DataError(f"{path}: line {number}: expected 0 or 1, got {text!r}")
        flags.append(text == "1")
    return np.asarray(flags, dtype=bool)


def _read_meta(folder: Path) -> dict:
    path = folder / META
    if not path.exists():
        return {}
    try:
        meta = json.loads(read_text_file(path))
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise DataError(f"{path}: expected a JSON object")
    spacing = meta.get("mm_per_px")
    if spacing is not None and not (isinstance(spacing, (list, tuple)) and len(spacing) == 2
                                    and all(_positive_number(v) for v in spacing)):
        raise DataError(f"{path}: 'mm_per_px' must be [sx, sy] with two positive finite numbers, got {spacing!r}")
    fps = meta.get("fps")
    if fps is not None and not _positive_number(fps):
        raise DataError(f"{path}: 'fps' must be a positive finite number, got {fps!r}")
    step = meta.get("frame_step", 1)
    if not (isinstance(step, int) and not isinstance(step, bool) and step >= 1):
        raise DataError(f"{path}: 'frame_step' must be an integer >= 1, got {step!r}")
    return meta


def _positive_number(value) -> bool:
    # json reads Infinity and NaN; true is an int to Python
    return isinstance(value, (int, float)) and not isinstance(value, bool) and bool(np.isfinite(value)) and value > 0


def is_sequence_folder(path: Path) -> bool:
    return (Path(path) / GROUNDTRUTH).is_file()


def load_sequence(path: str | Path) -> Sequence:
    """Read one sequence folder; any problem is a DataError naming the file and what is wrong."""
    folder = Path(path)
    if not folder.is_dir():
        raise DataError(f"{folder}: not a folder (expected a GOT-10k sequence folder)")
    gt_path = folder / GROUNDTRUTH
    if not gt_path.exists():
        raise DataError(f"{folder}: no {GROUNDTRUTH} (a sequence folder needs one 'x,y,w,h' line per frame)")
    frames = sorted((p for p in folder.iterdir() if FRAME_PATTERN.match(p.name)),
                    key=lambda p: int(FRAME_PATTERN.match(p.name).group(1)))
    special = [p for p in frames if not p.is_file()]
    if special:
        raise DataError(f"{folder}: {len(special)} of {len(frames)} frame entries are not regular files "
                        f"(e.g. {special[0].name}: a FIFO, device or folder named like a frame)")
    if not frames:
        raise DataError(f"{folder}: no frames (expected files named 00000001.jpg or 00000001.png, ...)")
    numbers = [int(FRAME_PATTERN.match(p.name).group(1)) for p in frames]
    if numbers != list(range(1, len(frames) + 1)):
        missing = sorted(set(range(1, numbers[-1] + 1)) - set(numbers))[:5]
        raise DataError(f"{folder}: frame numbers must run 1..N without gaps (missing e.g. {missing})")
    boxes = _parse_boxes(gt_path)
    if len(boxes) != len(frames):
        raise DataError(f"{gt_path}: {len(boxes)} lines for {len(frames)} frames (need one 'x,y,w,h' per frame)")
    absent = np.zeros(len(frames), dtype=bool)
    if (folder / ABSENCE).exists():
        absent = _parse_flags(folder / ABSENCE)
        if len(absent) != len(frames):
            raise DataError(f"{folder / ABSENCE}: {len(absent)} lines for {len(frames)} frames")
    meta = _read_meta(folder)
    step = int(meta.get("frame_step", 1))
    raw_index = np.arange(len(frames)) * step
    raw_boxes, raw_absent = boxes, absent
    if (folder / FULLRATE_GROUNDTRUTH).exists():
        raw_boxes = _parse_boxes(folder / FULLRATE_GROUNDTRUTH)
        raw_absent = np.zeros(len(raw_boxes), dtype=bool)
        if (folder / FULLRATE_ABSENCE).exists():
            raw_absent = _parse_flags(folder / FULLRATE_ABSENCE)
            if len(raw_absent) != len(raw_boxes):
                raise DataError(f"{folder / FULLRATE_ABSENCE}: {len(raw_absent)} lines for {len(raw_boxes)} raw frames")
        if raw_index[-1] >= len(raw_boxes):
            raise DataError(f"{folder / FULLRATE_GROUNDTRUTH}: {len(raw_boxes)} raw frames, but {len(frames)} images "
                            f"with frame_step {step} need at least {raw_index[-1] + 1}")
        if not np.array_equal(raw_boxes[raw_index], boxes):
            raise DataError(f"{folder}: {GROUNDTRUTH} disagrees with {FULLRATE_GROUNDTRUTH} at the stored frames")
    elif step != 1:
        raise DataError(f"{folder}: meta.json says frame_step {step} but {FULLRATE_GROUNDTRUTH} is missing")
    return Sequence(name=folder.name, path=folder, frame_paths=tuple(frames), boxes=boxes, absent=absent,
                    meta=meta, raw_boxes=raw_boxes, raw_absent=raw_absent, raw_index=raw_index)


def sequence_names(root: str | Path, split: str | None = None) -> list[str]:
    """Names listed for `split` (train/val/test list file) or in list.txt; without lists, every
    sub-folder holding a groundtruth.txt, sorted."""
    root = Path(root)
    list_path = root / (f"{split}.txt" if split else LIST)
    if list_path.exists():
        names = [line.strip() for line in read_text_file(list_path).splitlines() if line.strip()]
        outside = [n for n in names if not _inside(root, n)]
        if outside:
            raise DataError(f"{list_path}: {len(outside)} of {len(names)} names point outside the dataset "
                            f"(e.g. {outside[0]!r}); list sequence folder names of {root} only")
        return names
    if split:
        raise DataError(f"{root}: no {split}.txt (the split list naming that split's sequence folders)")
    return sorted(p.name for p in root.iterdir() if p.is_dir() and is_sequence_folder(p))


def _inside(root: Path, name: str) -> bool:
    """`name` is one folder name whose real path lies inside `root` (no '..', no absolute path, no
    symlink out of the dataset)."""
    if Path(name).name != name or name in (".", "..") or "\\" in name:
        return False
    try:
        return (root / name).resolve().is_relative_to(root.resolve())
    except (OSError, RuntimeError, ValueError):
        return False


def load_dataset(root: str | Path, split: str | None = None) -> list[Sequence]:
    """Load a dataset root (or a single sequence folder, returned as a one-element list)."""
    root = Path(root)
    if not root.exists():
        raise DataError(f"{root}: no such folder (give a dataset root or a sequence folder with --data)")
    if is_sequence_folder(root):
        return [load_sequence(root)]
    if not root.is_dir():
        raise DataError(f"{root}: not a folder")
    names = sequence_names(root, split)
    if not names:
        raise DataError(f"{root}: no sequences (expected sequence folders with {GROUNDTRUTH}, listed in {LIST})")
    missing = [n for n in names if not (root / n).is_dir()]
    if missing:
        raise DataError(f"{root}: listed sequence folder(s) missing: {', '.join(missing[:5])}")
    return [load_sequence(root / name) for name in names]


# ---------------------------------------------------------------------------------------------- writing

def _format_box(box) -> str:
    # repr() of a Python float is the shortest exact text, so a written box reads back bit-identical.
    return ",".join(repr(float(v)) for v in box)


class SequenceWriter:
    """Write one sequence folder. Call `add` for every raw frame, in order; an image is stored for raw
    frames 0, k, 2k, ... (k = frame_step) and must be given for those (it is ignored for the others).

        with SequenceWriter(root / "seq_0001", meta={"mm_per_px": [...], "fps": 30}) as writer:
            for ...: writer.add(box, absent, image)
    """

    def __init__(self, folder: str | Path, meta: Mapping | None = None, frame_step: int = 1,
                 image_format: str = "jpg", jpeg_quality: int = 92):
        if frame_step < 1:
            raise ValueError("frame_step must be >= 1")
        if image_format not in ("jpg", "png"):
            raise ValueError("image_format must be 'jpg' or 'png'")
        self.folder = Path(folder)
        if self.folder.exists() and any(self.folder.iterdir()):
            raise DataError(f"{self.folder}: sequence folder exists and is not empty (refusing to overwrite)")
        self.folder.mkdir(parents=True, exist_ok=True)
        self.meta = dict(meta or {})
        self.frame_step = frame_step
        self.image_format = image_format
        self._params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if image_format == "jpg" else []
        self._raw_boxes: list[str] = []
        self._raw_absent: list[bool] = []
        self._stored = 0

    def add(self, box, absent: bool, image: np.ndarray | None = None) -> None:
        raw = len(self._raw_boxes)
        if raw % self.frame_step == 0:
            if image is None:
                raise ValueError(f"raw frame {raw} needs an image (frame_step {self.frame_step})")
            if image.dtype != np.uint8 or image.ndim != 2:
                raise ValueError("images must be H x W uint8 grayscale")
            self._stored += 1
            path = self.folder / f"{self._stored:08d}.{self.image_format}"
            if not cv2.imwrite(str(path), image, self._params):
                raise DataError(f"{path}: could not write image")
        self._raw_boxes.append(_format_box(box))
        self._raw_absent.append(bool(absent))

    def close(self) -> None:
        stored = slice(0, None, self.frame_step)
        boxes, absent = self._raw_boxes[stored], self._raw_absent[stored]
        (self.folder / GROUNDTRUTH).write_text("".join(b + "\n" for b in boxes))
        (self.folder / ABSENCE).write_text("".join(f"{int(a)}\n" for a in absent))
        meta = dict(self.meta)
        if self.frame_step > 1:
            meta["frame_step"] = self.frame_step
            (self.folder / FULLRATE_GROUNDTRUTH).write_text("".join(b + "\n" for b in self._raw_boxes))
            (self.folder / FULLRATE_ABSENCE).write_text("".join(f"{int(a)}\n" for a in self._raw_absent))
        (self.folder / META).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")

    def __enter__(self) -> "SequenceWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # Write the ground truth even when the caller failed part-way: what was recorded is kept.
        self.close()


def write_lists(root: str | Path, splits: Mapping[str, Iterable[str]]) -> None:
    """Write list.txt (all sequences) and one `<split>.txt` per split."""
    root = Path(root)
    everything: list[str] = []
    for split, names in splits.items():
        names = list(names)
        everything += names
        (root / f"{split}.txt").write_text("".join(n + "\n" for n in names))
    (root / LIST).write_text("".join(n + "\n" for n in everything))
