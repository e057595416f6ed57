"""The append-only MCAP run log: round trip, crash (SIGKILL) safety, no overwrite, unwritable storage."""
import errno
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass

import numpy as np
import pytest

from needle.errors import DataError, UserError
from needle.scenarios.record.runlog import LogStorageError, RunLog, read_run_log


@dataclass(frozen=True)
class Sample:
    t: float
    value: np.ndarray


def test_round_trip_of_dataclasses_and_arrays(tmp_path):
    with RunLog(tmp_path / "log.mcap", metadata={"scenario": "unit"}) as log:
        for i in range(5):
            log.write("estimate", i * 0.1, Sample(i * 0.1, np.array([i, np.nan])))
            log.write("mode", i * 0.1, {"mode": "INSERT"})
            log.flush()
    records = list(read_run_log(tmp_path / "log.mcap"))
    assert [r.topic for r in records[:2]] == ["estimate", "mode"]
    assert records[4].payload == {"t": 0.2, "value": [2.0, None]}
    assert records[-1].t == pytest.approx(0.4)


def test_a_second_run_never_overwrites_the_first(tmp_path):
    RunLog(tmp_path / "log.mcap").close()
    size = (tmp_path / "log.mcap").stat().st_size
    with pytest.raises(UserError, match="already exists"):
        RunLog(tmp_path / "log.mcap")
    assert (tmp_path / "log.mcap").stat().st_size == size


def test_sigkill_leaves_everything_flushed_readable(tmp_path):
    path = tmp_path / "log.mcap"
    script = textwrap.dedent(f"""
        import sys, time
        from needle.scenarios.record.runlog import RunLog
        log = RunLog({str(path)!r})
        i = 0
        while True:
            log.write("tick", i * 0.01, {{"i": i}})
            log.flush()
            if i == 200:
                print("ready", flush=True)
            i += 1
            time.sleep(0.0005)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    ticks = [r.payload["i"] for r in read_run_log(path) if r.topic == "tick"]
    assert len(ticks) > 200
    assert ticks == list(range(len(ticks)))   # contiguous: nothing before the cut is lost


def test_truncated_mid_record_reads_up_to_the_cut(tmp_path):
    path = tmp_path / "log.mcap"
    with RunLog(path) as log:
        for i in range(50):
            log.write("tick", i, {"i": i})
            log.flush()
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    for fraction in (0.3, 0.5, 0.8):
        cut.write_bytes(data[: int(len(data) * fraction)])
        ticks = [r.payload["i"] for r in read_run_log(cut)]
        assert 5 < len(ticks) <= 50 and ticks == list(range(len(ticks)))


def test_garbage_is_refused(tmp_path):
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all" * 10)
    with pytest.raises(DataError, match="not a readable MCAP"):
        list(read_run_log(tmp_path / "junk.mcap"))


def test_unwritable_location_is_a_storage_error(tmp_path):
    (tmp_path / "not_a_folder").write_text("a file where the run folder should be")
    with pytest.raises(LogStorageError, match="cannot create the run log"):
        RunLog(tmp_path / "not_a_folder" / "log.mcap")


def test_full_disk_is_a_storage_error_and_keeps_what_was_flushed(tmp_path):
    log = RunLog(tmp_path / "log.mcap")
    log.write("tick", 0.0, {"i": 0})
    log.flush()
    log.storage.fail_with(errno.ENOSPC)     # the disk fills up mid-run
    log.write("tick", 0.1, {"i": 1})        # buffered in the open chunk: nothing reaches the file yet
    with pytest.raises(LogStorageError, match="writing the run log failed .*No space left on device"):
        log.flush()
    with pytest.raises(LogStorageError, match="finishing the run log failed"):
        log.close()
    assert [r.payload for r in read_run_log(tmp_path / "log.mcap") if r.topic == "tick"] == [{"i": 0}]
