"""report.png: one page that says how the run went (tip truth vs estimate vs target, errors,
elevation offset, mode timeline, stage positions and velocities against their limits)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from needle.types import AXES

MODE_ORDER = ["IDLE", "HOMING", "APPROACH", "INSERT", "TARGET_REACHED", "RETRACT", "TRACKING_LOST", "SEARCH",
              "STUCK_CHECK", "FAULT", "QUICK_STOP"]


def write_report(recorder, metrics: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s, c = recorder.series, recorder.cycles
    if not s.get("t"):
        return
    control = recorder.control_config
    t = np.asarray(s["t"])
    truth, est, sigma = (np.asarray(s[k]) * 1e3 for k in ("truth", "estimate", "sigma"))
    target = np.asarray(control.supervisor.target) * 1e3
    # the true insertion axis (the report judges against the truth; the controller has its calibration)
    direction = np.asarray(recorder.world.direction) / np.linalg.norm(recorder.world.direction)
    entry = np.asarray(recorder.world.entry) * 1e3
    absent = np.asarray(s["absent"], dtype=bool)

    figure, axes = plt.subplots(3, 2, figsize=(13, 10), dpi=100)
    (a_depth, a_err), (a_elev, a_mode), (a_pos, a_vel) = axes

    along_truth = (truth - entry) @ direction
    along_est = (est - entry) @ direction
    a_depth.plot(t, along_truth, color="C2", label="true tip")
    a_depth.plot(t, along_est, color="C1", ls="--", label="estimate")
    a_depth.fill_between(t, along_est - 3 * np.linalg.norm(sigma, axis=1), along_est + 3 * np.linalg.norm(sigma, axis=1),
                         color="C1", alpha=0.15, label="estimate ±3σ")
    # the target is a point of the tissue: it moves with the tissue
    moving_target = target + np.array([recorder.world.tissue_offset(x) for x in t]) * 1e3
    a_depth.plot(t, (moving_target - entry) @ direction, color="k", lw=0.8, ls=":", label="target")
    _shade(a_depth, t, absent)
    a_depth.set(title="Tip along the insertion path", xlabel="t (s)", ylabel="mm")
    a_depth.legend(fontsize=8, loc="lower right")

    error = np.linalg.norm(est - truth, axis=1)
    a_err.plot(t, error, color="C3", label="estimate error |est − truth|")
    a_err.plot(t, 3 * np.linalg.norm(sigma, axis=1), color="C1", lw=0.8, ls="--", label="3σ (reported)")
    remaining = np.asarray(s["remaining"]) * 1e3
    a_err.plot(t, np.abs(remaining), color="C0", lw=0.8, label="|estimated distance to target|")
    _shade(a_err, t, absent)
    a_err.set(title="Errors", xlabel="t (s)", ylabel="mm", yscale="symlog")
    a_err.legend(fontsize=8)

    half = recorder.scenario.world.beam_half_width * 1e3
    a_elev.plot(t, np.asarray(s["elevation"]) * 1e3, color="C4", label="tip elevation offset (truth)")
    a_elev.axhspan(-half, half, color="C2", alpha=0.12, label="beam (half-width)")
    edge = metrics.get("visibility_edge_mm")
    if edge is not None:
        for sign in (-1, 1):
            a_elev.axhline(sign * edge, color="C2", lw=0.8, ls="--", label="visibility edge" if sign > 0 else None)
    _shade(a_elev, t, absent)
    a_elev.set(title="Tip in the imaging plane", xlabel="t (s)", ylabel="mm")
    a_elev.legend(fontsize=8)

    levels = [MODE_ORDER.index(m) if m in MODE_ORDER else -1 for m in s["mode"]]
    a_mode.step(t, levels, where="post", color="C0")
    a_mode.set_yticks(range(len(MODE_ORDER)), MODE_ORDER, fontsize=8)
    status_level = {"tracking": 0.2, "searching": 0.5, "lost": 0.8}
    a_mode.set(title="Supervisor mode (top) and tracking status", xlabel="t (s)")
    twin = a_mode.twinx()
    twin.plot(t, [status_level.get(x, 0) for x in s["status"]], color="C3", lw=0.8, alpha=0.7)
    twin.set_yticks(list(status_level.values()), list(status_level), fontsize=8)
    twin.set_ylim(0, 3)
    if _shade(a_mode, t, absent, label="tip invisible (truth)"):
        a_mode.legend(fontsize=8, loc="upper left")

    if c.get("t"):
        tc = np.asarray(c["t"])
        pos, vel = np.asarray(c["pos"]) * 1e3, np.asarray(c["vel"]) * 1e3
        for k, axis in enumerate(AXES):
            limit = getattr(control.limits, axis)
            line, = a_pos.plot(tc, pos[:, k], label=axis)
            for bound in (limit.position_min, limit.position_max):
                a_pos.axhline(bound * 1e3, color=line.get_color(), lw=0.6, ls=":")
            a_vel.plot(tc, vel[:, k], color=line.get_color(), label=axis)
            a_vel.axhline(limit.max_velocity * 1e3, color=line.get_color(), lw=0.6, ls=":")
            a_vel.axhline(-limit.max_velocity * 1e3, color=line.get_color(), lw=0.6, ls=":")
    a_pos.set(title="Stage positions (dotted: software limits)", xlabel="t (s)", ylabel="mm")
    a_pos.legend(fontsize=8, ncol=2)
    a_vel.set(title="Stage velocities (dotted: limits)", xlabel="t (s)", ylabel="mm/s")
    a_vel.legend(fontsize=8, ncol=2)

    tgt = metrics.get("targeting", {})
    hold = metrics.get("targeting_hold") or {}
    beam = metrics.get("tip_in_beam_fraction")
    outside = metrics.get("tip_in_beam_outside_search_fraction")
    held = (f", over the hold {hold['along_path_mean_mm']:+.2f} mean / {hold['along_path_abs_max_mm']:.2f} max"
            if hold.get("frames") else "")
    figure.suptitle(
        f"{recorder.scenario.name}: {metrics.get('end_reason')} — along-path error {tgt.get('along_path_mm', float('nan')):+.2f} mm"
        f"{held}, total {tgt.get('total_mm', float('nan')):.2f} mm\ntip in beam {100 * (beam or 0):.1f} % "
        f"({100 * (outside or 0):.1f} % outside searches), overshoot {metrics.get('overshoot_mm') or 0:.2f} mm, "
        f"limit violations {metrics.get('limit_violations')}", fontsize=11)
    for row in axes:
        for ax in row:
            ax.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)


def _shade(ax, t, absent, label=None) -> bool:
    """Grey spans where the tip is invisible; True if there were any."""
    from needle.scenarios.analysis.metrics import _runs
    runs = _runs(absent)
    for i, (start, end) in enumerate(runs):
        ax.axvspan(t[start], t[min(end, len(t) - 1)], color="grey", alpha=0.15, lw=0,
                   label=label if i == 0 else None)
    return bool(runs)
