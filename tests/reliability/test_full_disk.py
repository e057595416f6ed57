"""A disk that fills up during a run: the run quick-stops (LOG_STORAGE), writes metrics.json and
report.png where the disk still takes them, and ends with one line, never a traceback. The log keeps
what was flushed before and `needle replay` reads it.

The full disk is simulated where the OS would refuse: the run log's file refuses writes once the
disk's room is used up (and its buffered tail on close, as a BufferedWriter's close does on a full
disk); with `stays_full`, metrics.json and report.png are refused too."""
from __future__ import annotations

import errno
import json
import pathlib
from pathlib import Path

import pytest

from needle.cli import main
from needle.scenarios.record import runlog
from needle.scenarios.analysis.replay import replay
from needle.scenarios.record.runlog import LOG_NAME, read_run_log

from matrix import BASE

SCENARIO = BASE.split("[[injections]]")[0].format(name="fulldisk", tracker="simulated", duration=60.0,
                                                   transport="direct", extra="")
ROOM = 48_000          # bytes the log may still write: the disk fills during the approach


def _no_space():
    return OSError(errno.ENOSPC, "No space left on device")


class FullDisk:
    def __init__(self, room: int, stays_full: bool):
        self.left = room
        self.full = False
        self.stays_full = stays_full

    def open(self, path, mode="r", *args, **kwargs):
        handle = open(path, mode, *args, **kwargs)
        return _FillingFile(handle, self) if set(mode) & set("wxa+") else handle     # reading is not affected


class _FillingFile:
    def __init__(self, real, disk: FullDisk):
        self._real, self._disk = real, disk

    def write(self, data):
        if self._disk.full or len(data) > self._disk.left:
            self._disk.full = True
            raise _no_space()
        self._disk.left -= len(data)
        return self._real.write(data)

    def flush(self):
        if self._disk.full:
            raise _no_space()
        self._real.flush()

    def close(self):
        self._real.close()
        if self._disk.full:
            raise _no_space()          # the buffered tail could not be written

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __getattr__(self, name):
        return getattr(self._real, name)


@pytest.fixture
def full_disk(monkeypatch):
    def make(stays_full: bool) -> FullDisk:
        disk = FullDisk(ROOM, stays_full)
        monkeypatch.setattr(runlog, "open", disk.open, raising=False)
        if stays_full:
            write_text = pathlib.Path.write_text

            def refuse_when_full(self, *args, **kwargs):
                if disk.full:
                    raise _no_space()
                return write_text(self, *args, **kwargs)

            import matplotlib.figure
            savefig = matplotlib.figure.Figure.savefig

            def refuse_figure(self, *args, **kwargs):
                if disk.full:
                    raise _no_space()
                return savefig(self, *args, **kwargs)

            monkeypatch.setattr(pathlib.Path, "write_text", refuse_when_full)
            monkeypatch.setattr(matplotlib.figure.Figure, "savefig", refuse_figure)
        return disk
    return make


def _run(tmp_path, capsys) -> tuple[int, str, str, Path]:
    scenario = tmp_path / "fulldisk.toml"
    scenario.write_text(SCENARIO)
    out = tmp_path / "run"
    code = main(["run", str(scenario), "--out", str(out), "--no-video"])      # a traceback fails the test here
    captured = capsys.readouterr()
    return code, captured.out, captured.err, out


def _log_reads_to_its_last_flush(out: Path) -> None:
    records = list(read_run_log(out / LOG_NAME))
    assert any(r.topic == "control/plan" for r in records)
    assert not any(r.topic == "run/end" for r in records)
    result = replay(out)
    assert result.truncated and result.plans > 0


def test_full_disk_quick_stops_and_writes_metrics_where_it_can(tmp_path, capsys, full_disk):
    disk = full_disk(stays_full=False)
    code, stdout, stderr, out = _run(tmp_path, capsys)
    assert disk.full
    assert code == 1 and "Traceback" not in stderr
    metrics = json.loads((out / "metrics.json").read_text())
    (fault,) = [f for f in metrics["faults"] if f["code"] == "LOG_STORAGE"]
    assert "No space left on device" in metrics["log_storage_error"]
    assert metrics["final_mode"] == "QUICK_STOP" and metrics["event_counts"].get("QUICK_STOP", 0) >= 1
    assert (out / "report.png").stat().st_size > 0
    # the result line names the real end: the fault and its time
    assert f"stopped by LOG_STORAGE at {fault['t']:.1f} s" in stdout
    assert stderr.strip().splitlines()[-1].startswith("fulldisk: target not reached: LOG_STORAGE")
    _log_reads_to_its_last_flush(out)


def test_a_disk_that_stays_full_ends_with_one_line_naming_what_was_lost(tmp_path, capsys, full_disk):
    disk = full_disk(stays_full=True)
    code, stdout, stderr, out = _run(tmp_path, capsys)
    assert disk.full
    assert code == 2 and "Traceback" not in stderr
    (line,) = [l for l in stderr.strip().splitlines() if l.strip()][-1:]
    assert line.startswith("needle run: error: ") and "metrics.json and report.png" in line
    assert "No space left on device" in line and "log.mcap after its last flush" in line
    assert not (out / "metrics.json").exists() and not (out / "report.png").exists()
    _log_reads_to_its_last_flush(out)
