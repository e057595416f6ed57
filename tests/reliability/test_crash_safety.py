"""A run killed with SIGKILL mid-insertion leaves a log that reads up to its last flush, `needle
replay` reads it, and a second run into the same folder is refused without touching the first."""
import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from matrix import BASE

from needle.scenarios.analysis.replay import replay
from needle.scenarios.record.runlog import LOG_NAME, read_run_log

SCENARIO = BASE.split("[[injections]]")[0].format(name="crash", tracker="simulated", duration=60.0,
                                                   transport="direct", extra="")
FRAME = 1.0 / 30.0


def _modes(log: Path) -> list:
    try:
        return [r.payload["value"]["mode"] for r in read_run_log(log) if r.topic == "control/plan"]
    except Exception:       # the header may not be on disk yet
        return []


def test_sigkill_mid_insertion_leaves_a_replayable_log(tmp_path):
    scenario = tmp_path / "crash.toml"
    scenario.write_text(SCENARIO)
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "needle.cli", "run", str(scenario), "--out", str(out), "--json"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120.0
        inserting = 0
        while time.monotonic() < deadline and proc.poll() is None:
            inserting = _modes(out / LOG_NAME).count("INSERT")
            if inserting >= 15:          # half a second into the insertion
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.stderr.read().decode()
        assert inserting >= 15, "the run never reached the insertion"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "metrics.json").exists()          # it really died mid-run

    records = list(read_run_log(out / LOG_NAME))
    plans = [r.payload["at"] for r in records if r.topic == "control/plan"]
    assert len(plans) >= 15 + 90                        # approach (~3 s) + insertion, up to the cut
    # contiguous: one plan per frame period from the first to the last, nothing missing in between
    assert np.allclose(np.diff(plans), FRAME, atol=1e-6)
    assert not any(r.topic == "run/end" for r in records)
    result = replay(out)
    assert result.truncated and result.plans == len(plans) and result.reproduced

    # a second run into the same folder is refused, and the first run's log is untouched
    before = hashlib.sha256((out / LOG_NAME).read_bytes()).hexdigest()
    second = subprocess.run([sys.executable, "-m", "needle.cli", "run", str(scenario), "--out", str(out),
                             "--duration", "1"], capture_output=True, text=True, timeout=120)
    assert second.returncode != 0
    assert str(out) in second.stderr and "not empty" in second.stderr and "Traceback" not in second.stderr
    assert hashlib.sha256((out / LOG_NAME).read_bytes()).hexdigest() == before
