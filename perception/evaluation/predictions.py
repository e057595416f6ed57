"""Per-frame predictions of `needle eval`, in the GOT-10k toolkit's results layout, so that anyone can
re-score a run with their own toolkit (the GOT-10k toolkit's ExperimentGOT10k reads them with
result_dir=<out>/results):

    <out>/results/GOT-10k/<tracker>/<sequence>/
        <sequence>_001.txt                one `x,y,w,h` line per frame (px); line 1 is the initialisation box
        <sequence>_time.txt               seconds of tracker compute per frame (line 1: the initialisation)
        <sequence>_001_confidence.value   the tracker's confidence per frame; line 1 is empty (the
                                          initialisation frame has none), as in VOT long-term results
        <sequence>_001_confidence_raw.value   the uncalibrated score, when the tracker reports one
        <sequence>_001_status.value       one word per frame (init, tracking, low, coasting, lost, redetected),
                                          when reported
Only the box file ends in `_NNN.txt`: the GOT-10k toolkit reads every `<sequence>_[0-9]*.txt` as boxes.

Boxes are written with the shortest text that reads back bit-identical, so a re-score reproduces
metrics.json exactly. Every file is written to a temporary name and renamed, so an interrupted
evaluation never leaves a half-written file under a final name.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np

from needle.errors import UserError

RESULTS_DIR = Path("results") / "GOT-10k"
REPETITION = "001"     # one run per sequence: the trackers are deterministic


def write_text_atomic(path: Path, text: str) -> None:
    """Write `text` (UTF-8) to `path` through a temporary file in the same folder and a rename."""
    write_bytes_atomic(path, text.encode("utf-8"))


def save_figure_atomic(figure, path: Path) -> None:
    """A matplotlib figure as a PNG under `path`, complete or not at all."""
    import io

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    write_bytes_atomic(path, buffer.getvalue())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file in the same folder and a rename; a failed write
    (disk full, read-only) leaves no file under `path` and is a UserError naming it."""
    path = Path(path)
    temporary = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.fchmod(handle, 0o666 & ~_umask())   # mkstemp makes 0600; a result file gets the usual mode
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException as exc:
        if temporary is not None:
            with contextlib.suppress(OSError):
                Path(temporary).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise UserError(f"{path}: cannot be written ({exc.strerror or exc}); nothing was left under that "
                            "name") from None
        raise


def _box_line(box) -> str:
    return ",".join(repr(float(v)) for v in box)


def check_tracker_label(name: str) -> str:
    """A tracker label becomes a folder name: refuse separators and names that are not a plain word."""
    if not name or name in (".", "..") or "/" in name or "\\" in name or name.startswith("."):
        raise UserError(f"tracker label {name!r}: must be a plain name (no '/', not starting with '.'), "
                        "because the predictions go to results/GOT-10k/<label>/")
    return name


def sequence_folder(out: Path, tracker: str, sequence: str) -> Path:
    return Path(out) / RESULTS_DIR / check_tracker_label(tracker) / sequence


def write_sequence_predictions(out: Path, tracker: str, run) -> Path:
    """Write one tracker's run on one sequence (a runner.SequenceRun); returns its folder."""
    folder = sequence_folder(out, tracker, run.sequence)
    stem = f"{run.sequence}_{REPETITION}"
    write_text_atomic(folder / f"{stem}.txt", "".join(_box_line(b) + "\n" for b in np.asarray(run.boxes)))
    write_text_atomic(folder / f"{run.sequence}_time.txt", "".join(f"{t:.8f}\n" for t in run.frame_seconds))
    write_text_atomic(folder / f"{stem}_confidence.value", _values(run.confidences))
    if run.raw_confidences is not None:
        write_text_atomic(folder / f"{stem}_confidence_raw.value", _values(run.raw_confidences))
    if run.statuses is not None:
        write_text_atomic(folder / f"{stem}_status.value", "".join(f"{s}\n" for s in run.statuses))
    return folder


def _values(values) -> str:
    values = np.asarray(values, dtype=float)
    return "\n" + "".join(f"{v:.6f}\n" for v in values[1:])


def write_predictions(out: Path, results: dict) -> Path:
    """Every tracker's runs (runner.TrackerResult by name); returns the results root."""
    for name, result in results.items():
        for run in result.runs:
            write_sequence_predictions(out, name, run)
    return Path(out) / RESULTS_DIR
