"""B-mode renderer: elevation beam, tissue-fixed speckle, needle appearance, determinism."""
import dataclasses

import numpy as np
import pytest

from needle.drivers.sim.media import preset
from needle.drivers.sim.render import Renderer
from needle.drivers.sim.world import World, WorldConfig
from needle.geometry import ProbePose


@pytest.fixture(scope="module")
def phantom_renderer():
    world = World(WorldConfig(medium="phantom"))
    return Renderer(world.geometry, preset("phantom"), seed=11)


def in_plane_world(angle=0.0, depth=0.06, **overrides):
    config = dict(case="in_plane_static", insertion_angle_deg=angle, curvature=0.0, lag_time=0.0, slip_step=0.0,
                  initial_depth=depth, entry=(-0.05, 0.0, 0.05))
    config.update(overrides)
    return World(WorldConfig(**config), seed=0)


def without_needle(scene):
    return dataclasses.replace(scene, shaft=np.empty((0, 3)), tip=np.array([0.0, 0.0, -1.0]))


def linear(image):
    return image.astype(np.float64)


def needle_signal(renderer, scene, u, v, half=(6, 3)):
    """Mean grey the needle adds in a window at (u, v) over the same scene without the needle."""
    with_needle = linear(renderer.render(scene))
    reference = linear(renderer.render(without_needle(scene)))
    c0, c1 = int(u) - half[0], int(u) + half[0]
    r0, r1 = int(v) - half[1], int(v) + half[1]
    return (with_needle[r0:r1, c0:c1] - reference[r0:r1, c0:c1]).mean()


def correlation(a, b):
    a, b = linear(a).ravel(), linear(b).ravel()
    a, b = a - a.mean(), b - b.mean()
    return float(a @ b / np.sqrt((a @ a) * (b @ b)))


def test_tip_brightness_falls_with_elevation_offset_and_vanishes_beyond_the_beam(phantom_renderer):
    world = in_plane_world()
    half_width = world.config.beam_half_width
    signals = []
    for fraction in (0.0, 0.3, 0.6, 1.1, 1.6):
        world.axes["probe_y"].reset(fraction * half_width)
        scene = world.snapshot()
        u, v = world.ground_truth().tip_px
        signals.append(needle_signal(phantom_renderer, scene, u - 4, v))
    assert signals[0] > 40                                     # clearly visible in the plane
    assert signals[0] > signals[1] > signals[2] > signals[3]
    assert abs(signals[3]) < 0.05 * signals[0]                 # ~0 beyond the half-width
    assert abs(signals[4]) < 0.05 * signals[0]


def needle_end(renderer, world):
    scene = world.snapshot()
    difference = linear(renderer.render(scene)) - linear(renderer.render(without_needle(scene)))
    u, v = world.ground_truth().tip_px
    band = difference[int(v) - 2:int(v) + 3].max(axis=0)
    bright = np.flatnonzero(band > 0.7 * band.max())
    return bright, u, v, difference


def test_rendered_needle_ends_at_the_ground_truth_tip(phantom_renderer):
    world = in_plane_world(angle=0.0)
    bright, u, v, difference = needle_end(phantom_renderer, world)
    assert bright.size > 50                                     # a long shaft line
    assert 0 <= (bright.max() + 1) - u <= 6                     # ends at the tip (plus the PSF's bloom)
    assert abs(np.argmax(difference[:, int(u) - 20]) + 0.5 - v) <= 2  # on the shaft's row
    # advancing the needle 3 mm moves the rendered end with the ground-truth tip
    world.axes["needle"].reset(world.encoder_depth + 3e-3)
    world.step(0.001)
    bright2, u2, _, _ = needle_end(phantom_renderer, world)
    assert u2 - u == pytest.approx(3e-3 / world.geometry.spacing_x, abs=0.1)
    assert abs((bright2.max() - bright.max()) - (u2 - u)) <= 1.5


def test_shaft_brightness_falls_with_steeper_angles(phantom_renderer):
    means = []
    for angle in (0.0, 30.0, 60.0):
        world = in_plane_world(angle=angle, depth=0.05)
        scene = world.snapshot()
        mid = world.path_point(0.025) - world.probe_pose().position
        u = mid[0] / world.geometry.spacing_x + world.geometry.width_px / 2
        v = mid[2] / world.geometry.spacing_z
        means.append(needle_signal(phantom_renderer, scene, u, v, half=(2, 2)))
    assert means[0] > means[1] > means[2] > 0


def test_speckle_is_stable_for_a_static_probe_and_decorrelates_in_elevation(phantom_renderer):
    world = in_plane_world()
    scene = without_needle(world.snapshot())
    region = (slice(250, 450), slice(450, 800))
    first = phantom_renderer.render(scene)[region]
    later = phantom_renderer.render(dataclasses.replace(scene, t=scene.t + 1 / 30))[region]
    static = correlation(first, later)
    assert static > 0.9
    moved = dataclasses.replace(scene, t=scene.t + 1 / 30, probe=ProbePose(0.0, 0.4e-3, 0.0))
    far = dataclasses.replace(scene, t=scene.t + 1 / 30, probe=ProbePose(0.0, 2.0e-3, 0.0))
    small = correlation(first, phantom_renderer.render(moved)[region])
    large = correlation(first, phantom_renderer.render(far)[region])
    assert static > small > large
    assert large < 0.3


def test_speckle_moves_with_the_tissue_when_the_probe_moves_laterally(phantom_renderer):
    world = in_plane_world()
    scene = without_needle(world.snapshot())
    spacing = phantom_renderer.geometry.spacing_x
    shift_px = 7
    moved = dataclasses.replace(scene, probe=ProbePose(shift_px * spacing, 0.0, 0.0))
    a = phantom_renderer.render(scene)[200:450, 100:700]
    b = phantom_renderer.render(moved)
    # the tissue seen at column c + shift before is at column c after a move of +shift to the right
    assert correlation(a[:, shift_px:], b[200:450, 100:700 - shift_px]) > 0.85
    assert correlation(a, b[200:450, 100:700]) < 0.5


def test_occluder_hides_the_tip(phantom_renderer):
    world = in_plane_world()
    scene = world.snapshot()
    u, v = world.ground_truth().tip_px
    window = (slice(int(v) - 3, int(v) + 3), slice(int(u) - 8, int(u) + 2))
    visible = linear(phantom_renderer.render(scene))[window].mean()
    hidden = linear(phantom_renderer.render(dataclasses.replace(scene, occluded=True)))[window].mean()
    tissue = linear(phantom_renderer.render(without_needle(scene)))[window].mean()
    assert visible > tissue + 60
    assert hidden < 0.5 * tissue     # darker than plain tissue: the tip is lost in the shadow


def test_same_seed_same_frames_different_seed_differs():
    def frames(render_seed):
        world = in_plane_world(angle=30.0, lag_time=0.3, slip_step=0.3e-3)
        renderer = Renderer(world.geometry, preset("tissue"), seed=render_seed)
        images = []
        for _ in range(3):
            world.axes["needle"].command(world.encoder_depth + 1e-3, 1e-3)
            world.step(1 / 30)
            images.append(renderer.render(world.snapshot()))
        return np.stack(images)

    first = frames(4)
    np.testing.assert_array_equal(first, frames(4))
    assert (first != frames(5)).mean() > 0.5
    assert first.dtype == np.uint8 and first.shape == (3, 492, 856)


def test_tissue_preset_is_layered_and_attenuates_more_than_the_phantom():
    geometry = World().geometry
    tissue = Renderer(geometry, preset("tissue"), seed=2)
    phantom = Renderer(geometry, preset("phantom"), seed=2)
    scene = without_needle(in_plane_world().snapshot())
    t_img, p_img = linear(tissue.render(scene)), linear(phantom.render(scene))
    # heterogeneity: the row means (layers, fascia) vary more in tissue than in the phantom
    assert t_img[20:450].mean(axis=1).std() > 1.5 * p_img[20:450].mean(axis=1).std()
    assert preset("tissue").attenuation_db_cm > preset("phantom").attenuation_db_cm


def test_tissue_motion_moves_the_speckle_like_the_opposite_probe_motion(phantom_renderer):
    scene = without_needle(in_plane_world().snapshot())
    shift = 5 * phantom_renderer.geometry.spacing_x
    tissue_moved = dataclasses.replace(scene, tissue_offset=(-shift, 0.0, 0.0))
    probe_moved = dataclasses.replace(scene, probe=ProbePose(shift, 0.0, 0.0))
    np.testing.assert_array_equal(phantom_renderer.render(tissue_moved), phantom_renderer.render(probe_moved))


def test_shadow_smoothing_keeps_the_column_count_for_a_needle_two_columns_wide():
    # a needle entering at the frame's edge crosses 1-2 columns; the shadow must not break the export
    from needle.drivers.sim.render import smooth_columns

    for n in (1, 2, 3, 7):
        block = np.arange(1, n + 1, dtype=float)
        smoothed = smooth_columns(block)
        assert smoothed.shape == (n,)
        if n >= 3:
            assert np.allclose(smoothed, np.convolve(block, [0.25, 0.5, 0.25], mode="same"))
