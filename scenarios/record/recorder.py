"""What a run leaves behind: the append-only log, metrics.json, report.png and the overlay video.

The recorder is the runner's only writer. Series for the metrics are kept in memory as plain lists
(one entry per frame and per drive cycle); the log gets every record as it happens and is flushed
at the frame rate, so a crash loses at most the frames since the last flush. When the storage
refuses a write (disk full, read-only: LogStorageError), the log is left as it was at its last
flush, `on_storage_error` tells the runner (which stops the stages), and the run goes on in memory
only: metrics.json records the error (if that file can still be written).
"""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from needle.types import AXES
from needle.events import Event, Fault
from needle.scenarios.record.run_folder import claim
from needle.scenarios.record.runlog import LOG_NAME, LogStorageError, RunLog, to_plain

METRICS = "metrics.json"
REPORT = "report.png"
VIDEO = "overlay.mp4"
SCENARIO = "scenario.json"


class RunRecorder:
    def __init__(self, out: Path, scenario, control_config, world):
        self.out = Path(out)
        self.scenario = scenario
        self.control_config = control_config
        self.world = world
        settings = json.dumps({"scenario": scenario.model_dump(mode="json"),
                               "control": control_config.model_dump(mode="json")}, indent=2)
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            # the claim: scenario.json created exclusively, before anything else is written here
            with claim(self.out / SCENARIO) as handle:
                handle.write(settings)
        except OSError as exc:
            raise LogStorageError(f"{self.out}: cannot write the run folder ({exc.strerror or exc})") from None
        self.log = RunLog(self.out / LOG_NAME, metadata={"scenario": scenario.model_dump(mode="json"),
                                                          "control": control_config.model_dump(mode="json"),
                                                          "seed": scenario.seed})
        self.events: list[Event] = []
        self.frames = 0
        self.series: dict[str, list] = {}
        self.cycles: dict[str, list] = {}
        self.timings: dict[str, list[float]] = {"tracker": [], "plan": [], "mpc": [], "cycle": []}
        self.deadline_misses: dict[str, int] = {"drive_cycle": 0, "frame": 0}
        self.lateness: dict[str, list[float]] = {}      # real time: s each deadline was missed by (0: met)
        self.missed_at: dict[str, list[float]] = {}     # real time: run time of each missed deadline
        self.observations: list[dict] = []
        self._video = None
        self._storage_error: Exception | None = None
        self.on_storage_error = None        # callback(error), once, when the log storage fails

    # ------------------------------------------------------------------------- log
    def _write(self, topic: str, t: float, payload) -> None:
        self._guarded(self.log.write, topic, t, payload)

    def _guarded(self, action, *args) -> None:
        if self._storage_error is not None:
            return
        try:
            action(*args)
        except (LogStorageError, OSError) as error:     # the log, or the video beside it
            self._storage_error = error if isinstance(error, LogStorageError) else \
                LogStorageError(f"{self.out / VIDEO}: writing failed ({error.strerror or error})")
            error = self._storage_error
            if self.on_storage_error is not None:
                self.on_storage_error(error)

    @property
    def storage_error(self) -> Exception | None:
        return self._storage_error

    def journal(self, kind: str, t: float, payload, sent: bool = True) -> None:
        """Inputs and decisions of the control layer, in call order (what `needle replay` re-feeds).
        `at` keeps the exact call time (the log's own timestamps are whole nanoseconds). `sent`
        (cycles): whether the commands reached the drives; the metrics judge only those that did."""
        self._write(f"control/{kind}", t, {"at": t, "value": payload})
        if kind == "cycle":
            self._cycle(t, payload["commands"] if sent else ())

    def event(self, event: Event) -> None:
        self.events.append(event)
        payload = to_plain(event) | {"kind": type(event).__name__}
        self._write("events", event.t, payload)

    def observation(self, observation, result) -> None:
        self.observations.append({"t": observation.t_acquired, "confidence": observation.confidence,
                                  "outcome": getattr(getattr(result, "outcome", None), "value", str(result))})

    def timing(self, name: str, seconds: float) -> None:
        self.timings.setdefault(name, []).append(float(seconds))

    def cycle_time(self, seconds: float) -> None:
        self.timings["cycle"].append(float(seconds))

    def deadline(self, what: str, slack: float, t: float) -> None:
        """One real-time deadline at run time `t`: `slack` s to spare (negative: missed by that much)."""
        self.lateness.setdefault(what, []).append(max(0.0, -float(slack)))
        if slack < 0:
            self.deadline_misses[what] = self.deadline_misses.get(what, 0) + 1
            self.missed_at.setdefault(what, []).append(float(t))

    def flush(self) -> None:
        self._guarded(self.log.flush)

    # ---------------------------------------------------------------- series
    def _append(self, table: dict, **values) -> None:
        for key, value in values.items():
            table.setdefault(key, []).append(value)

    def _cycle(self, t: float, commands) -> None:
        axes = self.world.axes
        self._append(self.cycles, t=t,
                     cmd_pos=[c.position for c in commands] if len(commands) == len(AXES) else [np.nan] * 4,
                     cmd_vel=[c.velocity for c in commands] if len(commands) == len(AXES) else [np.nan] * 4,
                     cmd_acc=[c.acceleration for c in commands] if len(commands) == len(AXES) else [np.nan] * 4,
                     pos=[axes[a].position for a in AXES], vel=[axes[a].velocity for a in AXES])

    def frame(self, t: float, frame, observation, step, truth, world) -> None:
        self.frames += 1
        estimate = step.estimate
        est = estimate.tip_position if estimate is not None else np.full(3, np.nan)
        sigma = estimate.sigma if estimate is not None else np.full(3, np.nan)
        pose = world.probe_pose()
        est_px = world.geometry.probe_to_pixel(pose.world_to_probe(est)) if estimate is not None else (np.nan, np.nan)
        self._append(self.series, t=t, mode=step.mode.value,
                     status=estimate.status.value if estimate is not None else "none", located=step.located,
                     truth=list(truth.tip_world), heading=list(truth.tip_heading), estimate=[float(v) for v in est], sigma=[float(v) for v in sigma],
                     elevation=truth.elevation_offset, visibility=truth.visibility, absent=truth.absent,
                     in_view=truth.in_view, tip_px=list(truth.tip_px), est_px=[float(v) for v in est_px],
                     box=list(observation.box) if observation is not None else [np.nan] * 4,
                     confidence=observation.confidence if observation is not None else np.nan,
                     frame=frame is not None, remaining=step.remaining, lateral_miss=step.lateral_miss,
                     mpc_ok=bool(step.mpc.success))
        self._write("truth/frame", t, {"tip": truth.tip_world, "tip_px": truth.tip_px, "box": truth.box,
                                       "elevation": truth.elevation_offset, "visibility": truth.visibility,
                                       "absent": truth.absent, "probe": [pose.x, pose.y, pose.z],
                                       "depth": truth.encoder_depth})
        self._write("loop/estimate", t, {"mode": step.mode.value, "estimate": estimate, "located": step.located,
                                            "remaining": step.remaining, "lateral_miss": step.lateral_miss,
                                            "mpc": {"success": step.mpc.success, "status": step.mpc.status,
                                                    "solve_time": step.mpc.solve_time}})
        if observation is not None:
            self._write("tracker/observation", observation.t_acquired, observation)
        if self.scenario.output.video and frame is not None and self.frames % self.scenario.output.video_every == 0:
            self._guarded(self._overlay, frame, observation, step, truth, est_px, sigma)

    def _overlay(self, frame, observation, step, truth, est_px, sigma) -> None:
        from needle.scenarios.record.overlay import OverlayVideo
        if self._video is None:
            self._video = OverlayVideo(self.out / VIDEO, frame.image.shape, fps=1.0 / self.scenario.frame_period
                                       / self.scenario.output.video_every)
        self._video.add(frame, observation, step, truth, est_px, sigma)

    # ---------------------------------------------------------------- close
    def close(self, end_reason: str) -> dict:
        """End record, log, metrics.json, report.png: each written if the storage still takes it. When
        something could not be written, a LogStorageError (one line) says what, after the rest is done."""
        from needle.scenarios.analysis.metrics import run_metrics
        from needle.scenarios.analysis.report import write_report

        lost: list[str] = []
        if self._video is not None:
            try:
                self._video.close()
            except OSError as error:
                lost.append(f"{VIDEO} ({error.strerror or error})")
        metrics = run_metrics(self, end_reason)
        self._write("run/end", self.series["t"][-1] if self.series.get("t") else 0.0,
                    {"end_reason": end_reason})
        try:
            self.log.close()
        except LogStorageError as error:
            # the tail could not be written: the file ends at its last good flush (read_run_log reads it)
            self._storage_error = self._storage_error or error
        if self._storage_error is not None:
            metrics["log_storage_error"] = str(self._storage_error)
            lost.insert(0, f"{LOG_NAME} after its last flush ({self._storage_error})")
        writing = METRICS
        try:
            (self.out / METRICS).write_text(json.dumps(to_plain(metrics), indent=2, allow_nan=False) + "\n")
            writing = REPORT
            write_report(self, metrics, self.out / REPORT)
        except OSError as error:
            try:
                (self.out / writing).unlink(missing_ok=True)   # no half-written file that looks complete
            except OSError:
                pass
            lost.append(f"{METRICS} and {REPORT}" if writing == METRICS else REPORT)
            lost[-1] += f" ({error.strerror or error})"
        # a log that failed during the run is already its LOG_STORAGE fault (in metrics.json); anything
        # else that could not be written is said here, in one line
        if lost and (self._storage_error is None or len(lost) > 1):
            raise LogStorageError(f"{self.out}: the run ended ({end_reason}), but the storage refused: {'; '.join(lost)}")
        return metrics
