"""The NCC baseline follows a translating textured target and reports low confidence on noise."""
from types import SimpleNamespace

import cv2
import numpy as np

from needle.perception.baselines.ncc import NCCTracker


def frame(image, t):
    return SimpleNamespace(image=image, t_acquired=t, index=int(t * 30))


def scene(shift_x, shift_y, seed=0):
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.integers(0, 255, (200, 300), dtype=np.uint8), (5, 5), 0)
    matrix = np.float32([[1, 0, shift_x], [0, 1, shift_y]])
    return cv2.warpAffine(base, matrix, (300, 200), borderMode=cv2.BORDER_REFLECT)


def test_follows_subpixel_translation():
    tracker = NCCTracker()
    tracker.init(frame(scene(0, 0), 0.0), (140, 90, 10, 10))
    for step in range(1, 16):
        observation = tracker.track(frame(scene(1.5 * step, 0.7 * step), step / 30))
    u, v = observation.tip
    assert abs(u - (145 + 1.5 * 15)) < 0.5 and abs(v - (95 + 0.7 * 15)) < 0.5
    assert observation.confidence > 0.9 and observation.t_acquired == 15 / 30


def test_confidence_drops_on_unrelated_image():
    tracker = NCCTracker()
    tracker.init(frame(scene(0, 0), 0.0), (140, 90, 10, 10))
    observation = tracker.track(frame(scene(0, 0, seed=5), 1 / 30))
    assert observation.confidence < 0.6
