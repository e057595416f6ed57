"""Domain-randomised imaging: convex scan conversion, drawn speckle grain, ground truth in both probe
geometries, determinism, meta.json, the hard test set's composition, the renderer option."""
import dataclasses
import json

import cv2
import numpy as np
import pytest

from needle.cli import main
from needle.drivers.sim.dataset_export import export_sequence, hard_test_preset
from needle.drivers.sim.imaging import ImagingRanges, draw_imaging
from needle.drivers.sim.media import preset
from needle.drivers.sim.render import Renderer
from needle.drivers.sim.scan import ProbeGeometry
from needle.drivers.sim.sequences import SequenceSetup, frames, plan
from needle.drivers.sim.structures import PointReflector, Sheet, Shadower, Structures
from needle.drivers.sim.world import ImageConfig, World, WorldConfig
from needle.perception.datasets.got10k import load_sequence

CONVEX = ProbeGeometry(kind="convex", radius_m=0.04, sector_deg=70.0)


def image_config(probe: ProbeGeometry, width=640, height=480, spacing=0.25e-3) -> ImageConfig:
    return ImageConfig(width_px=width, height_px=height, width_m=width * spacing, depth_m=height * spacing,
                       probe=probe)


def world_for(probe: ProbeGeometry, depth=0.03, **overrides) -> World:
    config = dict(case="in_plane_static", insertion_angle_deg=25.0, curvature=0.0, lag_time=0.0, slip_step=0.0,
                  initial_depth=depth, entry=(-0.045, 0.0, 0.01), image=image_config(probe))
    config.update(overrides)
    return World(WorldConfig(**config), seed=0)


def test_convex_image_is_black_outside_the_fan_and_lit_inside():
    structures = Structures(reflectors=(PointReflector(position=(0.03, 0.0, 0.05), level_db=35.0),),
                            sheets=(Sheet(start=(-0.08, 0.04), end=(0.08, 0.06), level_db=20.0),))
    world = world_for(CONVEX, structures=structures)
    bright = preset("tissue").model_copy(update={"gain_db": 12.0, "noise_db": -10.0})
    renderer = Renderer.for_world(world, medium=bright)
    image = renderer.render(world.snapshot())
    fan = renderer.scan.fan_mask()
    outside = cv2.erode((~fan).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)  # 1 px of edge blending
    assert outside.sum() > 0.2 * fan.size            # a real fan: much of the frame is outside it
    assert image[outside].max() == 0                 # black outside the fan, as a scanner shows it
    assert (image[fan] > 0).mean() > 0.95 and image[fan].mean() > 20
    # the corners lie outside; the centre line inside
    assert not fan[0, 0] and not fan[0, -1] and fan[240, 320]
    linear = Renderer.for_world(world_for(ProbeGeometry()), medium=bright).render(world.snapshot())
    assert (linear > 0).mean() > 0.95                # a linear image has no fan


def autocorrelation_width(image: np.ndarray, axis: int) -> float:
    """Lag (px) at which the normalised autocorrelation of the image falls to 0.5 along an axis."""
    x = image.astype(np.float64)
    x = x - x.mean()
    spectrum = np.abs(np.fft.fft2(x)) ** 2
    acf = np.real(np.fft.ifft2(spectrum))
    acf /= acf[0, 0]
    line = acf[:, 0] if axis == 0 else acf[0, :]
    below = np.flatnonzero(line[:40] < 0.5)[0]
    return float(below - 1 + (line[below - 1] - 0.5) / (line[below - 1] - line[below]))


def test_speckle_grain_follows_the_drawn_psf_width():
    (axial_a, lateral_a), (axial_b, lateral_b) = (0.9, 1.4), (1.8, 2.8)   # fine and coarse grain
    widths = []
    for axial, lateral in ((axial_a, lateral_a), (axial_b, lateral_b)):
        ranges = ImagingRanges(convex_fraction=0.0, psf_axial_px=(axial, axial), psf_lateral_px=(lateral, lateral),
                               blur_px=(0.0, 0.0), gain_db=(0.0, 0.0), dynamic_range_db=(55.0, 55.0))
        imaging = draw_imaging(np.random.default_rng(1), ranges)
        assert (imaging.psf_axial_px, imaging.psf_lateral_px) == (axial, lateral)
        medium = preset("phantom").model_copy(update=imaging.medium_update() | {"heterogeneity_db": 0.0,
                                                                              "inclusion_count": 0})
        world = World(WorldConfig(medium="phantom", image=ImageConfig(**imaging.image_update())))
        renderer = Renderer(world.geometry, medium, seed=3, probe=imaging.probe)
        scene = dataclasses.replace(world.snapshot(), shaft=np.empty((0, 3)), tip=np.array([0.0, 0.0, -1.0]))
        image = renderer.render(scene)
        h, w = image.shape
        patch = image[h // 4:3 * h // 4, w // 4:3 * w // 4]
        widths.append((autocorrelation_width(patch, 0), autocorrelation_width(patch, 1)))
    (ax_a, lat_a), (ax_b, lat_b) = widths
    assert ax_b / ax_a == pytest.approx(axial_b / axial_a, rel=0.25)
    assert lat_b / lat_a == pytest.approx(lateral_b / lateral_a, rel=0.25)
    assert lat_a > ax_a and lat_b > ax_b            # laterally coarser, as drawn


def tip_peak(renderer: Renderer, scene) -> tuple[float, float]:
    """Where the rendered tip echo is: the intensity-weighted centre of the tip-only difference image
    (tip present vs. tip far away, shaft removed) around its peak."""
    alone = dataclasses.replace(scene, shaft=np.empty((0, 3)))
    without = dataclasses.replace(alone, tip=np.array([0.0, 0.0, -1.0]))
    difference = renderer.render(alone).astype(np.float64) - renderer.render(without).astype(np.float64)
    difference = cv2.GaussianBlur(np.clip(difference, 0, None), (0, 0), 1.5)
    v, u = np.unravel_index(np.argmax(difference), difference.shape)
    window = difference[v - 4:v + 5, u - 4:u + 5]
    window = np.clip(window - 0.5 * window.max(), 0, None)
    rows, cols = np.mgrid[v - 4:v + 5, u - 4:u + 5]
    return float((window * cols).sum() / window.sum() + 0.5), float((window * rows).sum() / window.sum() + 0.5)


@pytest.mark.parametrize("probe", [ProbeGeometry(), CONVEX], ids=["linear", "convex"])
def test_ground_truth_box_follows_the_rendered_tip_within_a_pixel(probe):
    medium = preset("phantom").model_copy(update={"comet_db": -60.0, "reverb_count": 0, "tip_db": 40.0,
                                                   "speckle_sigma_lateral_px": 1.2, "speckle_sigma_axial_px": 0.8})
    world = world_for(probe)
    renderer = Renderer.for_world(world, medium=medium)
    errors = []
    for step in range(5):
        world.axes["needle"].reset(0.03 + 0.012 * step)
        world.step(0.0)
        truth = world.ground_truth()
        assert not truth.absent and truth.in_view
        u, v = tip_peak(renderer, world.snapshot())
        centre = (truth.box[0] + truth.box[2] / 2.0, truth.box[1] + truth.box[3] / 2.0)
        errors.append(np.hypot(u - centre[0], v - centre[1]))
    assert max(errors) <= 1.0, errors


def test_convex_ground_truth_goes_through_the_scan_conversion():
    world = world_for(CONVEX)
    truth = world.ground_truth()
    scan = world.scan
    tip_probe = np.asarray(truth.tip_world) - world.probe_pose().position
    assert scan.z_top < 0                                     # the fan's top corners are above the face centre
    assert truth.tip_px[1] == pytest.approx((tip_probe[2] - scan.z_top) / scan.spacing_z)
    # a tip outside the fan (beyond the sector's edge) is not in view, though inside the frame
    config = world.config.model_copy(update={"entry": (-0.075, 0.0, 0.006), "initial_depth": 0.0})
    edge = World(config).ground_truth()
    assert 0 <= edge.tip_px[0] <= scan.width_px and not edge.in_view and edge.absent


def test_a_shadowing_body_above_the_tip_makes_it_absent():
    world = world_for(ProbeGeometry())
    tip = world.needle_tip()
    over = Shadower(centre=(float(tip[0]), 0.0, float(tip[2]) / 2.0), half_width=3e-3, attenuation_db=30.0)
    beside = Shadower(centre=(float(tip[0]) + 0.01, 0.0, float(tip[2]) / 2.0), half_width=3e-3, attenuation_db=30.0)
    assert world_for(ProbeGeometry(), structures=Structures(shadowers=(over,))).ground_truth().absent
    assert not world_for(ProbeGeometry(), structures=Structures(shadowers=(beside,))).ground_truth().absent


def hard_setup(seed=5, case="in_plane_static"):
    return SequenceSetup(medium="tissue", case=case, angle_deg=30.0, speed=2e-3, stroke=0.03, seed=seed,
                         imaging="randomised", conditions="hard")


def render_frames(sequence, count=4):
    world = World(sequence.world)
    renderer = Renderer.for_world(world, seed=sequence.render_seed, medium=sequence.medium)
    return np.stack([renderer.render(w.snapshot()) for w, _ in frames(sequence, count)])


def test_same_seed_same_randomised_frames_different_seed_differs():
    first = plan(hard_setup(5))
    again = plan(hard_setup(5))
    assert first.imaging == again.imaging and first.world == again.world and first.probe_motion == again.probe_motion
    np.testing.assert_array_equal(render_frames(first), render_frames(again))
    other = plan(hard_setup(6))
    assert other.imaging != first.imaging


def test_meta_json_carries_the_drawn_imaging_and_the_loader_reads_the_export(tmp_path):
    sequence = plan(hard_setup(7, case="out_of_plane"))
    folder = tmp_path / sequence.setup.name
    export_sequence(sequence, folder, count=12, preset_name="hard-test")
    loaded = load_sequence(folder)
    meta = json.loads((folder / "meta.json").read_text())
    imaging = sequence.imaging
    assert meta["imaging"] == imaging.record() and loaded.meta["imaging"]["gauge"] == imaging.gauge
    assert meta["probe"] == imaging.probe.kind and meta["distractors"] == sequence.world.structures.counts()
    assert loaded.mm_per_px == pytest.approx((imaging.spacing_mm, imaging.spacing_mm), rel=1e-6)
    assert loaded.load_image(0).shape == (imaging.height_px, imaging.width_px)
    assert meta["simulation"]["world"]["needle_od"] == pytest.approx(imaging.needle_od)
    boxes = np.array([w.ground_truth().box for w, _ in frames(sequence, 12)])
    np.testing.assert_array_equal(loaded.boxes, boxes)
    assert len(loaded) == 12


def test_drawn_imaging_stays_in_the_documented_ranges():
    ranges = ImagingRanges()
    rng = np.random.default_rng(0)
    drawn = [draw_imaging(rng, ranges) for _ in range(200)]
    kinds = {d.probe.kind for d in drawn}
    assert kinds == {"linear", "convex"}
    for d in drawn:
        assert ranges.size_px[0] <= d.width_px <= ranges.size_px[1]
        assert ranges.size_px[0] <= d.height_px <= ranges.size_px[1]
        assert ranges.spacing_mm[0] - 1e-9 <= d.spacing_mm <= ranges.spacing_mm[1] + 1e-9
        assert ranges.dynamic_range_db[0] <= d.dynamic_range_db <= ranges.dynamic_range_db[1]
        assert 18 <= d.gauge <= 22 and ranges.jpeg_quality[0] <= d.jpeg_quality <= ranges.jpeg_quality[1]
    assert any(d.tip_db < d.shaft_db - 8 for d in drawn)            # faint tips are drawn
    assert any(d.specular_width_deg > 45 for d in drawn)            # shafts that stay bright when steep
    with pytest.raises(ValueError):
        ImagingRanges(spacing_mm=(0.4, 0.1))


def test_hard_test_set_has_invisible_stretches_distractors_and_whole_insertions():
    preset_ = hard_test_preset(0)
    assert len(preset_.setups) == 18 and preset_.frame_step == 1 and preset_.only_split == "test"
    kinds = [plan(setup).imaging.probe.kind for setup in preset_.setups]
    assert kinds.count("convex") == kinds.count("linear") == 9
    absent = total = 0
    runs = []
    for setup in preset_.setups[::3]:
        sequence = plan(setup)
        counts = sequence.world.structures.counts()
        assert counts["reflectors"] >= 3 and counts["sheets"] >= 1 and counts["shadowers"] <= 1
        assert counts["needle_tracks"] + counts["retraction_traces"] >= 1
        flags = np.array([w.ground_truth().absent for w, _ in frames(sequence)])
        assert len(flags) == sequence.frame_count and 300 <= len(flags) <= 1500   # the whole insertion
        absent += flags.sum()
        total += len(flags)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], flags.astype(int), [0]])))
        runs += list((edges[1::2] - edges[::2]) / 30.0)
    assert absent / total >= 0.10
    assert any(1.0 <= r <= 5.5 for r in runs)                        # stretches of 1-5 s


def test_synth_refuses_the_physics_renderer_for_training_presets(tmp_path, capsys):
    code = main(["synth", "--preset", "randomised", "--renderer", "physics", "--out", str(tmp_path / "x"),
                 "--no-progress"])
    assert code != 0
    assert "evaluation only" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
