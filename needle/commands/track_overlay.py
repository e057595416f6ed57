"""The overlay video of `needle track`: the closed-loop run's overlay writer (scenarios/record/overlay.py),
drawing one tracker's view of a sequence instead of the loop's."""
from __future__ import annotations

import math

import cv2

from needle.scenarios.record.overlay import GREEN, MAGENTA, RED, WHITE, YELLOW, OverlayVideo

STATUS_COLOURS = {"init": GREEN, "tracking": YELLOW, "redetected": (255, 255, 0), "low": (0, 140, 255),
                  "coasting": MAGENTA, "lost": RED}   # BGR


class TrackOverlay(OverlayVideo):
    """The closed-loop overlay's video writer, drawing what `needle track` saw: ground-truth box (green),
    the tracker's box coloured by status, confidence and status in the top bar."""

    def add_track(self, image, index: int, truth_box, row: dict) -> None:
        picture = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
        if truth_box is not None:
            _rectangle(picture, truth_box, GREEN)
        status = row["status"]
        if all(math.isfinite(v) for v in row["box"]):
            _rectangle(picture, row["box"], STATUS_COLOURS.get(status, WHITE))
            if status in ("coasting", "lost"):
                x, y, w, h = row["box"]
                mark = cv2.MARKER_TILTED_CROSS if status == "lost" else cv2.MARKER_DIAMOND
                cv2.drawMarker(picture, (int(round(x + w / 2)), int(round(y + h / 2))), STATUS_COLOURS[status], mark, 10, 1)
        cv2.rectangle(picture, (0, 0), (picture.shape[1], 18), (20, 20, 20), -1)
        raw = row["raw_confidence"]
        text = f"frame {index + 1}  conf {row['confidence']:.2f}" + ("" if math.isnan(raw) else f" (raw {raw:.2f})") \
            + f"  {status}"
        cv2.putText(picture, text, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, STATUS_COLOURS.get(status, WHITE), 1, cv2.LINE_AA)
        legend = "green: truth  yellow: tracking  orange: low  magenta: coasting  red: lost"
        cv2.putText(picture, legend, (4, picture.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.33, WHITE, 1, cv2.LINE_AA)
        self.writer.write(picture)


def _rectangle(picture, box, colour) -> None:
    x, y, w, h = (float(v) for v in box)
    cv2.rectangle(picture, (int(round(x)), int(round(y))), (int(round(x + w)), int(round(y + h))), colour, 1)
