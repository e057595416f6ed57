"""Re-detection: the image cues (valid-image mask, tip-end cue, walking to the line's distal end,
template search) and the shipped tracker returning from the shaft to the tip of a rendered insertion."""
import math
import warnings

import numpy as np
import pytest

from needle.perception import redetect
from needle.types import NeedleAxis

# The shaft test: the tracker is moved this far back along the shaft (to ~30 px from the image's left
# edge; its search region is 80 px wide) and must be on the tip again (within 1 mm) by this many
# frames. Re-detection first runs on the 5th low frame (TrackerConfig.redetect_after); measured: back on
# the 5th frame, and 9 frames without re-detection (the bare model creeps down the shaft).
SHAFT_OFFSET_PX = 180.0
RETURN_WITHIN_FRAMES = 6


def speckle_with_line(seed=0, shape=(160, 220), start=(20.0, 80.0), tip=(150.0, 80.0), brightness=200):
    rng = np.random.default_rng(seed)
    image = rng.normal(50, 15, shape).clip(0, 255)
    image = np.asarray(image, np.uint8)
    import cv2
    cv2.line(image, tuple(int(v) for v in start), tuple(int(v) for v in tip), int(brightness), thickness=3)
    return image


def test_valid_image_mask_is_the_fan_of_a_sector_image():
    import cv2
    rng = np.random.default_rng(1)
    image = np.zeros((200, 260), np.uint8)
    fan = np.zeros_like(image)
    cv2.ellipse(fan, (130, -40), (230, 230), 0, 50, 130, 1, thickness=-1)     # a convex probe's sector
    cv2.circle(fan, (130, -40), 60, 0, thickness=-1)                           # its near-field arc
    image[fan > 0] = rng.integers(0, 120, int(fan.sum()), dtype=np.uint8)      # speckle, with dark holes
    mask = redetect.valid_image_mask(image)
    inside_fraction = mask[fan > 0].mean()
    outside_fraction = mask[fan == 0].mean()
    assert inside_fraction > 0.98 and outside_fraction < 0.02
    assert redetect.valid_image_mask(np.full((50, 60), 80, np.uint8)).all()    # a linear image: all valid


def test_the_tip_is_the_distal_end_of_the_line():
    image = speckle_with_line()
    smoothed = redetect.smooth(image, 1.0)
    direction = redetect.distal_direction(smoothed, (150.0, 80.5), 1.0)
    assert direction is not None and direction @ np.array([1.0, 0.0]) > 0.98   # pointing away from the shaft
    at_tip = redetect.endness(smoothed, (150.0, 80.5), direction, 1.0)
    on_shaft = redetect.endness(smoothed, (90.0, 80.5), direction, 1.0)
    beyond = redetect.endness(smoothed, (190.0, 80.5), direction, 1.0)
    assert at_tip > 0.7 and on_shaft < 0.3 and beyond < 0.3
    mask = np.ones(image.shape, bool)
    end = redetect.distal_end(smoothed, (60.0, 82.0), direction, 1.0, mask)   # from the shaft, 2 px beside it
    assert math.dist(end, (150.0, 80.5)) < 4.0
    assert redetect.distal_end(smoothed, (100.0, 30.0), direction, 1.0, mask) == (100.0, 30.0)   # no line there
    axis = NeedleAxis(start=(0.0, 82.0), end=(219.0, 82.0))                   # a few px off the true line
    assert math.dist(redetect.axis_line_end(smoothed, axis, 1.0, mask), (150.0, 80.5)) < 4.0


def test_template_search_finds_the_tip_anywhere_in_the_frame():
    image = speckle_with_line(seed=2)
    matcher = redetect.TemplateMatcher.from_frame(image, (150.0, 80.5), 40.0, 0.5)
    moved = speckle_with_line(seed=3, start=(40.0, 120.0), tip=(170.0, 120.0))
    peaks = matcher.peaks(matcher.response(moved), count=3, separation_px=20.0)
    assert math.dist(peaks[0][:2], (170.0, 120.5)) < 4.0 and peaks[0][2] > 0.5
    away = NeedleAxis(start=(0.0, 20.0), end=(219.0, 20.0))                    # a band far from the line
    assert all(abs(v - 20.0) <= 20.0 for _, v, _ in matcher.peaks(matcher.response(moved), 3, 20.0,
                                                                  axis=away, band_px=20.0))


@pytest.fixture(scope="module")
def horizontal_insertion(tmp_path_factory):
    """A rendered in-plane insertion at 0 deg (phantom, 1 mm/s) from the paper grid: the shaft runs
    horizontally from the left edge to the tip."""
    from needle.drivers.sim.dataset_export import export_sequence, paper_preset
    from needle.drivers.sim.sequences import plan
    from needle.perception.datasets.got10k import load_sequence

    setup = next(s for s in paper_preset(seed=0).setups if s.name == "phantom_in_plane_static_00deg_1mms_r1")
    folder = tmp_path_factory.mktemp("insertion") / setup.name
    export_sequence(plan(setup), folder, frame_step=1, count=45)
    return load_sequence(folder)


def _run_from_the_shaft(sequence, config, axis=None):
    from needle.perception.evaluation.runner import frames_of
    from needle.perception.shipped import default_checkpoint
    from needle.perception.tracker import Tracker

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")            # an uncalibrated checkpoint warns; not the point here
        tracker = Tracker.from_checkpoint(default_checkpoint(), config)
    tracker.set_axis(axis)
    frames = list(frames_of(sequence))
    tracker.init(frames[0], tuple(sequence.boxes[0]))
    for frame in frames[1:20]:
        tracker.track(frame)
    x, y, w, h = sequence.boxes[19]
    tracker.recentre((x - SHAFT_OFFSET_PX, y, w, h))           # onto the shaft, behind the tip
    errors_mm, statuses = [], []
    for index in range(20, 20 + RETURN_WITHIN_FRAMES + 4):
        observation = tracker.track(frames[index])
        delta = np.subtract(observation.tip, sequence.centres[index]) * np.asarray(sequence.mm_per_px)
        errors_mm.append(float(np.hypot(*delta)))
        statuses.append(observation.status)
    return errors_mm, statuses


def test_tracker_put_on_the_shaft_returns_to_the_tip(horizontal_insertion):
    from needle.perception.tracker import TrackerConfig

    assert horizontal_insertion.boxes[19][0] - SHAFT_OFFSET_PX > 10      # the point is on the drawn shaft
    errors, statuses = _run_from_the_shaft(horizontal_insertion, TrackerConfig())
    back = next(i for i, e in enumerate(errors, start=1) if e <= 1.0)
    assert back <= RETURN_WITHIN_FRAMES, (errors, statuses)
    assert "redetected" in statuses[:back]
    assert all(e <= 1.0 for e in errors[back - 1:])                     # and it stays there
    # without re-detection the same tracker is still off the tip at that frame
    bare, _ = _run_from_the_shaft(horizontal_insertion, TrackerConfig(redetect=False))
    assert bare[RETURN_WITHIN_FRAMES - 1] > 3.0, bare


def test_axis_guided_redetection_returns_to_the_tip(horizontal_insertion):
    from needle.perception.tracker import TrackerConfig

    x, y, w, h = horizontal_insertion.boxes[19]
    axis = NeedleAxis(start=(0.0, y + h / 2 + 2.0), end=(float(x + 200.0), y + h / 2 + 2.0))
    errors, statuses = _run_from_the_shaft(horizontal_insertion, TrackerConfig(), axis=axis)
    back = next(i for i, e in enumerate(errors, start=1) if e <= 1.0)
    assert back <= RETURN_WITHIN_FRAMES, (errors, statuses)




FAR_TIP = (200.0, 130.0)


def _search_for_a_far_tip(checkpoint, config, frames=12):
    """The tip seen at (60, 40) at init; from then on its line is gone from there and a like line ends
    ~165 px away. The model is replaced by an oracle (confident within 4 px of that far end, not
    elsewhere), so what is tested is where the wide search looks. Distances of the reported tips from
    the far end, and the statuses."""
    from needle.perception.tracker import Tracker

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tracker = Tracker.from_checkpoint(checkpoint, config)

    def oracle(image, centre):
        near = math.dist(centre, FAR_TIP) <= 4.0
        x, y = (FAR_TIP if near else centre)
        return (x - 10.0, y - 10.0, 20.0, 20.0), (0.9 if near else 0.1)

    tracker.init(speckle_with_line(seed=0, start=(0.0, 40.0), tip=(60.0, 40.0)), (50.0, 30.0, 20.0, 20.0))
    tracker.locate = oracle
    distances, statuses = [], []
    for k in range(frames):
        observation = tracker.track(speckle_with_line(seed=k + 1, start=(110.0, 130.0), tip=FAR_TIP))
        distances.append(math.dist(observation.tip, FAR_TIP))
        statuses.append(observation.status)
    return distances, statuses


def test_a_whole_frame_search_keeps_within_reach_of_the_last_trusted_tip(tiny_checkpoint):
    """Without a reach the search takes a confident place anywhere in the frame; with one it keeps to
    where the tip can have moved since it was last trusted (the init box here), and the reach grows with
    the time since."""
    from needle.perception.tracker import TrackerConfig

    unbounded, statuses = _search_for_a_far_tip(tiny_checkpoint, TrackerConfig(redetect_reach_boxes=None))
    assert statuses[4] == "redetected" and unbounded[4] < 1.0, (unbounded, statuses)   # the 5th low frame
    still = TrackerConfig(redetect_reach_boxes=2.0, redetect_reach_boxes_per_s=0.0)     # 40 px, never more
    bounded, statuses = _search_for_a_far_tip(tiny_checkpoint, still)
    assert "redetected" not in statuses and min(bounded) > 100.0, (bounded, statuses)
    # 2 sides + 30 sides/s: 165 px is within reach from the 7th frame since, so the search at the 10th finds it
    growing = TrackerConfig(redetect_reach_boxes=2.0, redetect_reach_boxes_per_s=30.0)
    grown, statuses = _search_for_a_far_tip(tiny_checkpoint, growing)
    assert statuses.index("redetected") == 9 and grown[9] < 1.0, (grown, statuses)
