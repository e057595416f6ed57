"""Evaluation outputs: metrics.json, the paper-style tables (percent) and success/precision plots."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from needle.perception.evaluation.metrics import IOU_THRESHOLDS, PRECISION_THRESHOLDS_PX, Scores
from needle.perception.evaluation.predictions import save_figure_atomic, write_text_atomic
from needle.perception.evaluation.runner import REACQUISITION_FRAMES, TrackerResult

CASES = ("in_plane_static", "in_plane_moving", "out_of_plane")
CASE_TITLES = {"in_plane_static": "In-plane (static)", "in_plane_moving": "In-plane (moving)",
               "out_of_plane": "Out-of-plane", "all": "All"}


def to_json(results: dict[str, TrackerResult], info: dict, settings: dict[str, dict] | None = None) -> dict:
    """Fractions (0..1) and mm (printed tables show percent); per-frame arrays left out. `settings`: per tracker,
    how it was run (coasting, re-detection, calibration, checkpoint)."""
    payload = {"info": info, "trackers": {}}
    for name, result in results.items():
        payload["trackers"][name] = {
            "settings": (settings or {}).get(name, {}),
            "fps": result.fps,
            "overall": result.overall.summary(),
            "overall_pooled": result.overall_pooled.summary(),
            "tip_error_mm_sequence_mean": _sequence_mean_mm(result),
            "invisible": result.invisible.summary(),
            "reacquisition": result.reacquisition.summary() if result.reacquisition else None,
            "per_medium": {k: v.summary() for k, v in result.per_medium.items()},
            "per_category": {k: v.summary() for k, v in result.per_category.items()},
            "per_sequence": {k: v.summary() for k, v in result.per_sequence.items()},
            "confidence": result.reliability.to_json() if result.reliability else None,
            "statuses": _status_fractions(result) if (settings or {}).get(name, {}).get("reports_status", True) else None,
            "curves": {"success": list(result.overall.success_curve),
                       "precision": list(result.overall.precision_curve),
                       "norm_precision": list(result.overall.norm_precision_curve)},
        }
    return payload


def write_json(path: Path, payload: dict) -> None:
    """Strict JSON: undefined values (e.g. no invisible frames) are written as null, not NaN. Written
    through a temporary file and a rename, so a reader never sees half a file."""
    write_text_atomic(path, json.dumps(_finite(payload), indent=2, allow_nan=False) + "\n")


def _status_fractions(result: TrackerResult) -> dict | None:
    """Per status (tracking, low, coasting, lost, redetected): frames and fraction of scored frames."""
    total = sum(result.statuses.values())
    if not total:
        return None
    return {status: {"frames": n, "fraction": n / total} for status, n in sorted(result.statuses.items())}


def _sequence_mean_mm(result: TrackerResult) -> float | None:
    """Mean over sequences of each sequence's mean tip error (beside the frame-pooled figure)."""
    means = [s.tip_error_mm_mean for s in result.per_sequence.values() if s.tip_error_mm_mean is not None]
    return float(np.mean(means)) if means else None


def _finite(value):
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _pct(value) -> str:
    return "  -  " if value is None or not np.isfinite(value) else f"{100 * value:5.1f}"


def _mm(scores: Scores) -> str:
    if scores.tip_error_mm_mean is None:
        return "     -     "
    return f"{scores.tip_error_mm_mean:4.2f}±{scores.tip_error_mm_sd:4.2f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(str(r[i])) for r in [header] + rows) for i in range(len(header))]
    line = lambda cells: "  ".join(str(c).rjust(w) if i else str(c).ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def table_one(results: dict[str, TrackerResult]) -> str:
    """Paper Table I layout: medium x case, each AUC / P_norm / P (percent), then the mean."""
    groups = sorted({key for r in results.values() for key in r.per_category})
    header = ["Method"]
    for key in groups:
        medium, case = key.split("/")
        short = CASE_TITLES.get(case, case)
        header += [f"{medium} {short} AUC", "Pn", "P"]
    header += ["Mean AUC", "Pn", "P"]
    rows = []
    for name, result in results.items():
        row = [name]
        for key in groups:
            s = result.per_category.get(key)
            row += [_pct(s.auc), _pct(s.norm_precision), _pct(s.precision)] if s else ["-", "-", "-"]
        o = result.overall
        row += [_pct(o.auc), _pct(o.norm_precision), _pct(o.precision)]
        rows.append(row)
    return ("Table I: success AUC / normalised precision P_norm / precision P (%), each the mean over "
            "sequences (every sequence weighs the same)\n" + _table(header, rows))


def table_two(results: dict[str, TrackerResult]) -> str:
    """Paper Table II layout: tip error mm (mean ± SD) per medium and overall, and frames/s."""
    media = sorted({m for r in results.values() for m in r.per_medium})
    header = ["Method"] + [f"{m} (mm)" for m in media] + ["Mean (mm)", "FPS"]
    rows = []
    for name, result in results.items():
        rows.append([name] + [_mm(result.per_medium[m]) if m in result.per_medium else "-" for m in media]
                    + [_mm(result.overall), f"{result.fps:.1f}"])
    return ("Table II: tip error (mm, mean ± SD pooled over all scored frames) and speed (frames/s over all "
            "tracked frames)\n" + _table(header, rows))


def table_invisible(results: dict[str, TrackerResult]) -> str:
    header = ["Method", "frames", "AUC", "Pn", "P", "tip error (mm)"]
    rows = [[name, str(r.invisible.frames), _pct(r.invisible.auc), _pct(r.invisible.norm_precision),
             _pct(r.invisible.precision), _mm(r.invisible)] for name, r in results.items()]
    text = "Tip-invisible frames (absence.label = 1), every figure pooled over those frames\n" + _table(header, rows)
    if any(r.reacquisition is not None for r in results.values()):
        rows = [[name, str(r.reacquisition.frames), _pct(r.reacquisition.auc), _pct(r.reacquisition.norm_precision),
                 _pct(r.reacquisition.precision), _mm(r.reacquisition)]
                for name, r in results.items() if r.reacquisition is not None]
        text += (f"\n\nRe-acquisition frames (the first {REACQUISITION_FRAMES} visible frames after each invisible "
                 "stretch), pooled over those frames\n" + _table(header, rows))
    return text


def table_aggregation(results: dict[str, TrackerResult]) -> str:
    """The overall figures both ways: the mean over sequences (pysot) and pooled over frames, which
    differ when sequences differ in length or a few long ones fail."""
    header = ["Method", "sequences", "frames", "AUC seq-mean", "AUC pooled", "P seq-mean", "P pooled",
              "mm seq-mean", "mm pooled"]
    rows = []
    for name, r in results.items():
        seq_mm = _sequence_mean_mm(r)
        rows.append([name, str(r.overall.sequences), str(r.overall.frames), _pct(r.overall.auc),
                     _pct(r.overall_pooled.auc), _pct(r.overall.precision), _pct(r.overall_pooled.precision),
                     "-" if seq_mm is None else f"{seq_mm:.2f}",
                     "-" if r.overall.tip_error_mm_mean is None else f"{r.overall.tip_error_mm_mean:.2f}"])
    return ("Overall, two ways: mean over sequences (every sequence weighs the same) and pooled over frames "
            "(every frame weighs the same); AUC, P in %, tip error mean in mm\n" + _table(header, rows))


VARIANT_TITLES = {"baseline": "Baseline: MambaXCTrack", "v1": "v1: w/ CIS [z, m, x_i]",
                  "v2": "v2: w/o CIS, simply cat [m, z, x]", "v3": "v3: w/o SSMX-Corr, w/ ConvX-Corr",
                  "v4": "v4: w/o m", "v5": "v5: w/ m, but raw motion", "v6": "v6: w/ m, T=120",
                  "v7": "v7: w/ m, T=30"}


def table_three(results: dict[str, TrackerResult]) -> str:
    """Paper Table III layout: per medium and mean, AUC / P_norm / P, each with its change against the
    'baseline' row (trackers named baseline, v1 .. v7, e.g. by `needle eval --ablation`)."""
    media = sorted({m for r in results.values() for m in r.per_medium})
    header = ["Method"] + [f"{m} {k}" if k == "AUC" else k for m in media + ["Mean"] for k in ("AUC", "Pn", "P")]
    base = results.get("baseline")

    def cells(scores, reference):
        out = []
        for key in ("auc", "norm_precision", "precision"):
            value = getattr(scores, key) if scores else None
            text = _pct(value)
            ref = getattr(reference, key) if reference else None
            if value is not None and ref is not None and np.isfinite(value) and np.isfinite(ref) and scores is not reference:
                text += f" ({100 * (value - ref):+.1f})"
            out.append(text)
        return out

    rows = []
    for name in sorted(results, key=lambda n: (n != "baseline", n)):
        result = results[name]
        row = [VARIANT_TITLES.get(name, name)]
        for medium in media:
            row += cells(result.per_medium.get(medium), base.per_medium.get(medium) if base else None)
        row += cells(result.overall, base.overall if base else None)
        rows.append(row)
    return ("Table III: ablation, AUC / P_norm / P (%) per medium and overall, means over sequences "
            "(change against the baseline)\n"
            + _table(header, rows))


STATUS_COLUMNS = ("low", "coasting", "lost", "redetected")


def table_confidence(results: dict[str, TrackerResult], settings: dict[str, dict] | None = None) -> str:
    """ECE of the (calibrated) confidence and of the raw score, the fraction of frames that are correct
    by the calibration's definition, and how often the tracker reported each non-tracking status."""
    header = ["Method", "frames", "correct", "ECE", "ECE raw"] + list(STATUS_COLUMNS)
    rows, definition = [], None
    for name, r in results.items():
        rel = r.reliability
        definition = definition or (rel.definition() if rel else None)
        reports = (settings or {}).get(name, {}).get("reports_status", True)
        fractions = (_status_fractions(r) or {}) if reports else {}
        statuses = [(_pct(fractions[s]["fraction"]) if s in fractions else "  0.0") if fractions else "-"
                    for s in STATUS_COLUMNS]
        rows.append([name, str(rel.frames), _pct(rel.fraction_correct), f"{rel.ece:.3f}",
                     "-" if rel.ece_raw is None else f"{rel.ece_raw:.3f}"] + statuses)
    return ("Confidence: expected calibration error (0 = calibrated) and status of scored frames (%); "
            f"{definition}\n" + _table(header, rows))


def settings_line(settings: dict[str, dict]) -> str:
    """How each tracker was run, in words: the first thing a reader of the tables needs."""
    parts = []
    for name, s in settings.items():
        if s.get("kind") == "ncc":
            parts.append(f"{name}: template matching, no coasting, no re-detection")
            continue
        coast = "coasting ON (--coast)" if s.get("coast") else "coasting off (--coast turns it on)"
        redetect = "re-detection on" if s.get("redetect") else "re-detection off"
        if s.get("redetect") and s.get("redetect_reach_boxes") is not None:
            redetect += (f" (whole-frame search within {s['redetect_reach_boxes']:g} box sides of the last trusted "
                         f"tip + {s['redetect_reach_boxes_per_s']:g} per second)")
        calibration = s.get("calibration", "identity")
        confidence = ("raw confidence (checkpoint has no calibration)" if calibration == "identity"
                      else f"{calibration}-calibrated confidence")
        parts.append(f"{name}: {coast}, {redetect}, {confidence}, low below {s.get('low_confidence', '-')}")
    return "Settings: " + "; ".join(parts)


def all_tables(results: dict[str, TrackerResult], ablation: bool = False, settings: dict[str, dict] | None = None) -> str:
    tables = [table_one(results), table_two(results), table_invisible(results), table_aggregation(results),
              table_confidence(results, settings)]
    if ablation:
        tables.insert(0, table_three(results))
    if settings:
        tables.insert(0, settings_line(settings))
    return "\n\n".join(tables)


def plot_reliability_diagram(results: dict[str, TrackerResult], out_dir: Path) -> Path:
    """reliability.png: fraction correct against confidence per bin, per tracker (and its raw score)."""
    from needle.perception.calibration import plot_reliability

    tables = {}
    for name, result in results.items():
        rel = result.reliability
        if rel is None or rel.frames == 0:
            continue
        if rel.uncalibrated:
            tables[f"{name} (uncalibrated)"] = rel.table
        elif rel.table_raw is not None:
            tables[f"{name} raw"] = rel.table_raw
            tables[f"{name} calibrated"] = rel.table
        else:
            tables[name] = rel.table
    path = out_dir / "reliability.png"
    if tables:
        within = next(iter(results.values())).reliability.correct_within_mm
        plot_reliability(tables, path, title=f"Reliability (correct: tip within {within:g} mm)")
    return path


def plot_curves(results: dict[str, TrackerResult], out_dir: Path) -> list[Path]:
    """success.png (IoU threshold vs success rate, AUC in the legend) and precision.png (0..50 px)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for kind in ("success", "precision"):
        figure, axes = plt.subplots(figsize=(5, 4), dpi=120)
        for name, result in results.items():
            o = result.overall
            if kind == "success":
                axes.plot(IOU_THRESHOLDS, o.success_curve, label=f"{name} [{100 * o.auc:.1f}]")
            else:
                axes.plot(PRECISION_THRESHOLDS_PX, o.precision_curve, label=f"{name} [{100 * o.precision:.1f}]")
        if kind == "success":
            axes.set(xlabel="IoU threshold", ylabel="success rate", title="Success plot (AUC)")
        else:
            axes.axvline(20, color="grey", lw=0.8, ls=":")
            axes.set(xlabel="centre error threshold (px)", ylabel="precision", title="Precision plot (P at 20 px)")
        axes.set_ylim(0, 1.02)
        axes.grid(alpha=0.3)
        axes.legend(loc="lower right" if kind == "precision" else "upper right", fontsize=8)
        figure.tight_layout()
        path = out_dir / f"{kind}.png"
        save_figure_atomic(figure, path)
        plt.close(figure)
        paths.append(path)
    return paths
