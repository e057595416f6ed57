"""SIGTERM and SIGHUP stop a run as Ctrl-C does (quick stop, end record, metrics.json, report.png), in
sim-clock and real-time runs, also when the run was started in the background with SIGINT ignored."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from needle.scenarios.record.runlog import LOG_NAME, read_run_log

from matrix import BASE

# the needle holds at the target until the duration ends: the run is still going when the signal comes
SIM = BASE.split("[[injections]]")[0].format(name="signalled", tracker="simulated", duration=60.0,
                                              transport="direct", extra="").replace("hold = 0.5", "hold = 1000.0")
REALTIME = SIM.replace("[clock]\nduration = 60.0\n", '[clock]\nduration = 60.0\nmode = "realtime"\ncycles_per_frame = 1\n')


def _background_run(scenario: Path, out: Path) -> subprocess.Popen:
    """`needle run ... &` from a script: SIGINT ignored in the run (as a POSIX shell leaves it)."""
    return subprocess.Popen([sys.executable, "-m", "needle.cli", "run", str(scenario), "--out", str(out), "--no-video"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))


def _plans(out: Path) -> list[str]:
    try:
        return [r.payload["value"]["mode"] for r in read_run_log(out / LOG_NAME) if r.topic == "control/plan"]
    except Exception:       # the header may not be on disk yet
        return []


def _signal_when(proc: subprocess.Popen, out: Path, signum: int, mode: str | None, steps: int,
                 realtime: bool = False) -> tuple[str, str]:
    """Send `signum` once the log holds `steps` plan steps (in `mode`, or in any mode). A real-time run
    that a loaded machine stopped with a fault before that (it ended on its own, safely) leaves
    nothing to test: skipped, with its fault."""
    def reached() -> bool:
        plans = _plans(out)
        return (plans.count(mode) if mode else len(plans)) >= steps

    try:
        deadline = time.monotonic() + 180.0
        while time.monotonic() < deadline and proc.poll() is None:
            if reached():
                break
            time.sleep(0.2)
        if realtime and proc.poll() is not None:
            err = proc.communicate()[1]
            assert "Traceback" not in err, err
            faults = json.loads((out / "metrics.json").read_text()).get("faults") or [] \
                if (out / "metrics.json").is_file() else []
            if faults:
                pytest.skip(f"this machine could not hold real time until the signal: {faults[0]['code']} "
                            f"at {faults[0]['t']:.2f} s stopped the run first")
            if proc.returncode == 2 and "OPERATION ENABLED within" in err:
                pytest.skip(f"this machine could not start the drives in time: {err.strip().splitlines()[-1]}")
            raise AssertionError(err)
        assert proc.poll() is None, proc.communicate()[1]
        assert reached(), f"the run never logged {steps} plan steps{' in ' + mode if mode else ''}"
        proc.send_signal(signum)
        return proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def _check_safe_stop(out: Path, signum: int, code: int, err: str) -> dict:
    name = signal.Signals(signum).name
    assert code == 128 + signum, err
    assert "Traceback" not in err
    assert f"stopped by {name}" in err.strip().splitlines()[-1]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["end_reason"] == f"stopped by {name}" and not metrics["target_reached"]
    assert (out / "report.png").stat().st_size > 0
    records = list(read_run_log(out / LOG_NAME))
    quick_stops = [r.payload for r in records if r.topic == "events" and r.payload["code"] == "QUICK_STOP"]
    metrics_faults = [f["code"] for f in metrics["faults"]]
    # the signal's quick stop, unless a fault had already stopped every axis (then that one is the last)
    assert quick_stops and (name in quick_stops[-1]["message"] or metrics_faults), (quick_stops, metrics_faults)
    (end,) = [r.payload for r in records if r.topic == "run/end"]
    assert end["end_reason"] == f"stopped by {name}"
    return metrics


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_a_signal_stops_a_background_sim_run_safely(tmp_path, signum):
    scenario = tmp_path / "sim.toml"
    scenario.write_text(SIM)
    out = tmp_path / "run"
    _, err = _signal_when(proc := _background_run(scenario, out), out, signum, "INSERT", 5)
    _check_safe_stop(out, signum, proc.returncode, err)


def test_sigterm_stops_a_realtime_run_safely(tmp_path):
    scenario = tmp_path / "realtime.toml"
    scenario.write_text(REALTIME)
    out = tmp_path / "run"
    # early (a loaded machine can make a real-time run fault on its own a few seconds in)
    _, err = _signal_when(proc := _background_run(scenario, out), out, signal.SIGTERM, None, 10, realtime=True)
    metrics = _check_safe_stop(out, signal.SIGTERM, proc.returncode, err)
    assert metrics["clock"] == "realtime"


def test_sigterm_to_the_process_group_of_a_realtime_dry_run(tmp_path, multicast_bus):
    """`kill -- -PGID`: the mock drive process gets the signal too, and outlives it until the master has
    stopped the run: the stop is clean (no heartbeat loss) and the metrics are written."""
    scenario = tmp_path / "hil.toml"
    scenario.write_text(REALTIME.replace('transport = "direct"\n', 'transport = "canopen"\ninterface = "udp_multicast"\n'
                                         f'port = {multicast_bus.port}\nmock_process = true\n')
                        .replace('channel = "rel-signalled"', f'channel = "{multicast_bus.channel}"'))
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "needle.cli", "run", str(scenario), "--out", str(out), "--no-video"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)

    class Group:            # send the signal to the whole process group, as `kill -- -PGID` does
        def __getattr__(self, name):
            return getattr(proc, name)

        def send_signal(self, signum):
            os.killpg(proc.pid, signum)

    _, err = _signal_when(Group(), out, signal.SIGTERM, None, 10, realtime=True)
    metrics = _check_safe_stop(out, signal.SIGTERM, proc.returncode, err)
    assert "HEARTBEAT_LOST" not in [f["code"] for f in metrics["faults"]]


def _two_run_suite(folder: Path) -> Path:
    """A suite of two runs of the held SIM scenario, 'first' and 'second'."""
    (folder / "base.toml").write_text(SIM)
    suite = folder / "two.toml"
    suite.write_text('name = "two"\nbase = "base.toml"\n[[runs]]\nname = "first"\n[[runs]]\nname = "second"\n')
    return suite


def test_sigterm_stops_a_suite_after_its_current_run(tmp_path):
    """`needle run --suite` (the HIL dry run is a suite): the run in progress stops safely and writes its
    metrics; the later runs are not started."""
    suite = _two_run_suite(tmp_path)
    out = tmp_path / "suite"
    proc = subprocess.Popen([sys.executable, "-m", "needle.cli", "run", "--suite", str(suite), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    _, err = _signal_when(proc, out / "first__fused", signal.SIGTERM, "INSERT", 5)
    assert proc.returncode == 128 + signal.SIGTERM and "Traceback" not in err, err
    assert "suite" in err.strip().splitlines()[-1] and "stopped by SIGTERM" in err.strip().splitlines()[-1]
    metrics = json.loads((out / "first__fused" / "metrics.json").read_text())
    assert metrics["end_reason"] == "stopped by SIGTERM"
    assert not (out / "second__fused").exists()


def test_a_signal_in_the_control_loop_waits_for_the_next_drive_cycle():
    """Inside `deferred` the handler only marks the stop: the loop raises it at its next safe point,
    never in the middle of a log record or a CAN exchange."""
    from needle.scenarios.run.stop_signals import StopSignal, deferred, raise_if_stopped, stop_on_signals

    with stop_on_signals():
        with deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            half_done = "the cycle's work goes on"          # not interrupted here
            with pytest.raises(StopSignal) as stop:
                raise_if_stopped()
        assert half_done and str(stop.value) == "stopped by SIGTERM" and stop.value.signum == signal.SIGTERM
        raise_if_stopped()                                   # raised once only


def test_a_signal_while_a_suite_run_writes_its_end_stops_the_suite(tmp_path, monkeypatch):
    """The first signal, landing while a run is closing (its end record, metrics, report), is not lost:
    the suite starts no further run. (It once was: the suite ran on and exited 1.)"""
    import needle.scenarios.run.runner as runner
    from needle.scenarios.run.stop_signals import StopSignal, stop_on_signals, uninterrupted
    from needle.scenarios.run.suite import run_suite

    suite = _two_run_suite(tmp_path)
    started = []

    def closing_run(scenario, out, checkpoint=None, **_):
        started.append(scenario.name)
        with uninterrupted():                   # the run's end is being written when the signal comes
            os.kill(os.getpid(), signal.SIGTERM)
        return runner.RunResult(out, {"end_reason": "duration"}, "duration", [])

    monkeypatch.setattr(runner, "run_scenario", closing_run)
    with stop_on_signals(), pytest.raises(StopSignal):
        run_suite(str(suite), tmp_path / "out", None)
    assert started == ["first__fused"]
