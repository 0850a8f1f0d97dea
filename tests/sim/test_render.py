"""The renderer and the camera: fresh arrays, distinct binary codes, things where they should be."""

import json

import numpy as np
import pytest

from backend.sim import camera, limits, render, robot
from backend.sim.config import PlacedObject, SceneConfig
from backend.sim.scenes import load_test_set
from backend.sim.world import World


def _binary(img: np.ndarray) -> np.ndarray:
    """Per-pixel code 0..7 after binarising each channel, as the policy sees the frame."""
    b = (img > limits.BINARY_THRESHOLD).astype(np.int64)
    return b[..., 0] * 4 + b[..., 1] * 2 + b[..., 2]


def _code(colour) -> int:
    r, g, b = render.binary_code(colour)
    return r * 4 + g * 2 + b


def _world() -> World:
    cfg = SceneConfig(
        goal_x=0.05,
        goal_y=0.12,
        goal_radius=0.03,
        clutter=(
            PlacedObject("square", 1.0, -0.12, 0.0, 0.3),
            PlacedObject("l_shape", 0.9, 0.1, -0.1, 1.0),
        ),
    )
    w = World(cfg)
    for _ in range(15):
        w.step(np.array([0.0, 0.01, 0.0, 0.0]))  # the gripper well inside the table
    return w


def test_a_frame_is_a_fresh_250x250_rgb_array_each_time():
    w = _world()
    a, b = render.render(w), render.render(w)
    assert a.shape == (limits.IMAGE_SIZE, limits.IMAGE_SIZE, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert not np.shares_memory(a, b)
    a[:] = 0  # scribbling on one frame must not touch the next
    assert np.array_equal(render.render(w), b)


def test_every_kind_of_thing_has_its_own_binary_code():
    codes = {name: _code(c) for name, c in render.COLOURS.items()}
    assert len(set(codes.values())) == len(codes), codes
    # and every colour is well clear of the threshold, so mild noise does not flip it
    for c in render.COLOURS.values():
        assert min(abs(v - limits.BINARY_THRESHOLD) for v in c) >= 40


def test_goal_clutter_and_gripper_stay_visible_after_binarising():
    w = _world()
    codes = _binary(render.render(w))
    counts = {name: int((codes == _code(c)).sum()) for name, c in render.COLOURS.items()}
    r_px = w.goal_radius / camera.METRES_PER_PIXEL
    assert counts["goal"] > 0.8 * np.pi * r_px**2
    assert counts["clutter"] > 400  # two objects of about 10 cm at 3 mm per pixel
    assert counts["gripper"] > 60
    assert counts["table"] > 0 and counts["wall"] > 0 and counts["shaft"] > 0
    assert counts["table_mark"] > 100


def test_things_are_drawn_where_the_camera_puts_them():
    w = _world()
    codes = _binary(render.render(w))

    def code_at(xy):
        u, v = np.rint(camera.world_to_pixel(np.asarray(xy))).astype(int)
        return codes[v, u]

    assert code_at(w.goal_position()) == _code(render.GOAL)
    _, square_xy, _ = w.clutter_poses()[0]
    assert code_at(square_xy) == _code(render.CLUTTER)
    g = robot.arm_geometry(w.state)
    assert code_at(g["fingers"][0].mean(axis=0)) == _code(render.GRIPPER)
    assert code_at(g["fingers"][1].mean(axis=0)) == _code(render.GRIPPER)
    assert code_at(g["base"]) == _code(render.SHAFT)
    assert code_at([0.0, robot.WALL_INNER_RADIUS + 0.007]) == _code(render.WALL)
    assert code_at([-0.15, -0.15]) == _code(render.TABLE)
    assert code_at([0.36, 0.28]) == _code(render.BACKGROUND)


def test_the_turntable_mark_turns_with_the_table_and_shows_after_binarising():
    mark = _code(render.TABLE_MARK)
    for phi in (-2.5, 0.0, 0.7, 3.0):
        state = np.array([0.0, 0.10, 0.12, phi])
        codes = _binary(render.render_state(state, np.array([0.0, 0.0]), 0.03))
        rows, cols = np.nonzero(codes == mark)
        assert len(rows) > 100  # a bar of about 11 x 1.2 cm at 3 mm per pixel
        # where it is says the table's angle
        centre = camera.pixel_to_world(np.array([cols.mean(), rows.mean()]))
        assert abs(np.angle(np.exp(1j * (np.arctan2(centre[1], centre[0]) - phi)))) < 0.05
    # the analytical tier's goal mask does not see it
    from backend.supervisors.analytical import goal_mask

    frame = render.render_state(np.array([0.0, 0.10, 0.12, 1.0]), np.array([0.5, 0.5]), 0.03)
    assert not goal_mask(frame).any()


def test_the_view_shows_the_whole_table_and_the_arms_base_near_the_bottom():
    edge = limits.TABLE_RADIUS * np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])
    px = camera.world_to_pixel(edge)
    assert np.all(px >= 0) and np.all(px <= limits.IMAGE_SIZE - 1)
    u, v = camera.world_to_pixel(np.asarray(limits.ARM_BASE))
    assert abs(u - (limits.IMAGE_SIZE - 1) / 2) < 1
    assert limits.IMAGE_SIZE - 20 < v < limits.IMAGE_SIZE - 1  # near the bottom edge, inside
    assert camera.world_to_pixel(np.array([0.0, 0.1]))[1] < camera.world_to_pixel(np.zeros(2))[1]


def test_pixel_to_world_inverts_world_to_pixel():
    pts = np.random.default_rng(0).uniform(-0.4, 0.4, size=(3, 5, 2))
    assert camera.world_to_pixel(pts).shape == (3, 5, 2)
    assert np.allclose(camera.pixel_to_world(camera.world_to_pixel(pts)), pts)


def test_noise_and_lighting_are_reproducible_with_a_seeded_generator():
    w = World(load_test_set()[3])
    clean = render.render(w)
    a = render.render(w, noise=0.05, lighting_jitter=0.2, rng=np.random.default_rng(1))
    b = render.render(w, noise=0.05, lighting_jitter=0.2, rng=np.random.default_rng(1))
    c = render.render(w, noise=0.05, lighting_jitter=0.2, rng=np.random.default_rng(2))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert not np.array_equal(a, clean)
    # mild noise keeps almost every pixel's binary code
    assert (_binary(a) == _binary(clean)).mean() > 0.97


def test_negative_noise_is_refused():
    with pytest.raises(ValueError, match="noise"):
        render.render(_world(), noise=-0.1)


def test_the_geometry_description_is_json_and_matches_the_camera():
    d = json.loads(json.dumps(camera.geometry_description()))
    assert d["image_size"] == limits.IMAGE_SIZE
    assert d["camera"]["metres_per_pixel"] == camera.METRES_PER_PIXEL
    assert d["arm_base"] == list(limits.ARM_BASE)
    # re-implement world_to_pixel from the description alone, as the labelling page does
    cx, cy = d["camera"]["view_centre"]
    mpp, half = d["camera"]["metres_per_pixel"], (d["image_size"] - 1) / 2
    xy = np.array([0.1, -0.2])
    assert np.allclose(
        [half + (xy[0] - cx) / mpp, half - (xy[1] - cy) / mpp], camera.world_to_pixel(xy)
    )
    # and the fingers from the documented frame
    state = np.array([0.3, 0.5, 0.1, 0.0])
    g = robot.arm_geometry(state)
    d_axis = np.array([-np.sin(0.3), np.cos(0.3)])
    assert np.allclose(g["palm_centre"], np.array(d["arm_base"]) + 0.5 * d_axis)
    lateral = np.array([-np.cos(0.3), -np.sin(0.3)])  # to the arm's left
    left, right = g["fingers"] @ lateral - g["palm_centre"] @ lateral
    assert np.isclose(left.min() - right.max(), 0.1)  # the opening is the gripper state
    assert np.isclose(left.max() - left.min(), d["finger_width"])
    # and the turntable's mark
    phi, mark = 0.4, d["table_mark"]
    poly = robot.table_mark_polygon(phi)
    along = poly @ np.array([np.cos(phi), np.sin(phi)])
    across = poly @ np.array([-np.sin(phi), np.cos(phi)])
    assert np.allclose(sorted(set(np.round(along, 9))), [mark["inner"], mark["outer"]])
    assert np.isclose(across.max() - across.min(), mark["width"])
