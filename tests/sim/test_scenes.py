"""Scene sampling and the test set, checked against pymunk's own collision tests."""

import math

import numpy as np
import pymunk
import pytest

from backend.sim import limits, robot
from backend.sim.config import PlacedObject, SceneConfig
from backend.sim.scenes import (
    GOAL_RADIUS_RANGE,
    TEST_SET,
    blocking_objects,
    closer_than,
    convex_distance,
    corridor,
    get_test_config,
    is_blocked,
    load_test_set,
    sample_scene,
    validate_scene,
)
from backend.sim.shapes import TEST_SHAPES, TRAIN_SHAPES, get_shape, placed_parts


def _pymunk_overlaps(config: SceneConfig) -> list[tuple[str, str]]:
    """Pairs of things that touch at the start, found by pymunk: an independent oracle."""
    space = pymunk.Space()
    goal_body = pymunk.Body(body_type=pymunk.Body.STATIC)
    goal_body.position = (config.goal_x, config.goal_y)
    goal = pymunk.Circle(goal_body, config.goal_radius)
    space.add(goal_body, goal)
    names = {goal_body: "goal"}
    for i, o in enumerate(config.clutter):
        body = pymunk.Body(body_type=pymunk.Body.STATIC)
        body.position, body.angle = (o.x, o.y), o.angle
        polys = [
            pymunk.Poly(body, [tuple(p * o.scale) for p in q]) for q in get_shape(o.shape).parts
        ]
        space.add(body, *polys)
        names[body] = f"object {i}"
    space.reindex_static()
    pairs = set()
    for shape in space.shapes:
        for hit in space.shape_query(shape):
            if hit.shape.body is not shape.body:
                pairs.add(tuple(sorted((names[shape.body], names[hit.shape.body]))))
    return sorted(pairs)


def _assert_valid_start(config: SceneConfig) -> None:
    lo, hi = GOAL_RADIUS_RANGE
    assert lo <= config.goal_radius <= hi
    assert math.hypot(config.goal_x, config.goal_y) + config.goal_radius < robot.WALL_INNER_RADIUS
    for o in config.clutter:
        for part in placed_parts(o.shape, o.scale, o.x, o.y, o.angle):
            assert np.linalg.norm(part, axis=1).max() < robot.WALL_INNER_RADIUS
    assert _pymunk_overlaps(config) == []


def test_the_overlap_oracle_sees_an_overlap():
    touching = PlacedObject(shape="square", scale=1.0, x=0.0, y=0.12, angle=0.0)
    config = SceneConfig(goal_x=0.0, goal_y=0.1, goal_radius=0.03, clutter=(touching, touching))
    assert _pymunk_overlaps(config) == [
        ("goal", "object 0"),
        ("goal", "object 1"),
        ("object 0", "object 1"),
    ]


def test_same_seed_same_scene_and_different_seeds_differ():
    a = sample_scene(np.random.default_rng(7))
    b = sample_scene(np.random.default_rng(7))
    c = sample_scene(np.random.default_rng(8))
    assert a == b
    assert a != c


def test_sampled_scenes_are_valid_starts_with_counts_in_range():
    counts = []
    for seed in range(60):
        config = sample_scene(np.random.default_rng(seed), clutter=(2, 6))
        counts.append(len(config.clutter))
        _assert_valid_start(config)
        validate_scene(config)
        assert all(o.shape in TRAIN_SHAPES for o in config.clutter)
    assert min(counts) == 2 and max(counts) == 6
    assert set(counts) == {2, 3, 4, 5, 6}


def test_crowded_scenes_still_fit_and_exact_counts_are_honoured():
    for seed in range(5):
        config = sample_scene(np.random.default_rng(seed), clutter=(16, 16), shapes="test")
        assert len(config.clutter) == 16
        assert all(o.shape in TEST_SHAPES for o in config.clutter)
        _assert_valid_start(config)
    assert sample_scene(np.random.default_rng(0), clutter=(0, 0)).clutter == ()


def test_sizes_poses_and_goals_vary():
    configs = [sample_scene(np.random.default_rng(s), clutter=(4, 4)) for s in range(30)]
    scales = [o.scale for c in configs for o in c.clutter]
    angles = [o.angle for c in configs for o in c.clutter]
    assert np.std(scales) > 0.08 and np.std(angles) > 1.0
    goals = np.array([(c.goal_x, c.goal_y) for c in configs])
    assert goals.std(axis=0).min() > 0.05
    assert len({round(c.goal_radius, 4) for c in configs}) > 20


def test_clutter_often_stands_between_the_arm_and_the_goal():
    blocked = sum(
        is_blocked(sample_scene(np.random.default_rng(s), clutter=(1, 8))) for s in range(100)
    )
    assert blocked >= 60


@pytest.mark.parametrize(
    "clutter, message",
    [
        ((5, 2), "hi < lo"),
        ((-1, 3), "non-negative"),
        ((0, -2), "non-negative"),
        ("ab", "pair"),
        ((1.5, 3), "integers"),
        ((1, 2, 3), "pair"),
        (4, "pair"),
    ],
)
def test_bad_clutter_ranges_are_refused(clutter, message):
    with pytest.raises(ValueError, match=message):
        sample_scene(np.random.default_rng(0), clutter=clutter)


def test_unknown_shape_set_is_refused():
    with pytest.raises(ValueError, match="unknown shape set 'holdout'"):
        sample_scene(np.random.default_rng(0), shapes="holdout")


def test_an_impossible_crowd_is_refused_instead_of_looping():
    with pytest.raises(ValueError, match="could not place"):
        sample_scene(np.random.default_rng(0), clutter=(200, 200))


def test_corridor_check_on_constructed_scenes():
    base = dict(goal_x=0.0, goal_y=0.15, goal_radius=0.03)
    in_the_way = PlacedObject(shape="square", scale=0.6, x=0.01, y=-0.05, angle=0.3)
    beside = PlacedObject(shape="square", scale=0.6, x=0.2, y=-0.05, angle=0.3)
    behind = PlacedObject(shape="square", scale=0.6, x=0.0, y=0.25, angle=0.0)
    assert is_blocked(SceneConfig(**base, clutter=(in_the_way,)))
    assert not is_blocked(SceneConfig(**base, clutter=(beside, behind)))
    assert blocking_objects(SceneConfig(**base, clutter=(beside, in_the_way, behind))) == [1]
    # the corridor runs from the retracted palm along the base->goal ray and ends at the goal
    lane = corridor(SceneConfig(**base))
    ends = [0.5 * (lane[0] + lane[3]), 0.5 * (lane[1] + lane[2])]
    start = robot.arm_geometry(limits.INITIAL_STATE)["palm_centre"]
    np.testing.assert_allclose(ends[0], start, atol=1e-12)
    np.testing.assert_allclose(ends[1], (0.0, 0.15), atol=1e-12)


def test_polygon_distance_and_gap_checks_on_constructed_squares():
    square = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], dtype=float) * 0.05
    apart = square + (0.06, 0.0)  # 1 cm right of it
    diagonal = square + (0.06, 0.06)  # corner to corner: sqrt(2) cm
    overlapping = square + (0.02, 0.02)
    assert convex_distance(square, apart) == pytest.approx(0.01)
    assert convex_distance(square, diagonal) == pytest.approx(0.01 * math.sqrt(2))
    assert convex_distance(square, overlapping) == 0.0
    assert closer_than(square, apart, 0.011) and not closer_than(square, apart, 0.009)
    assert closer_than(square, diagonal, 0.015) and not closer_than(square, diagonal, 0.013)
    assert closer_than(square, overlapping, 0.0001)


def test_validate_scene_refuses_overlaps_and_objects_off_the_table():
    goal = dict(goal_x=0.0, goal_y=0.1, goal_radius=0.03)
    on_goal = PlacedObject(shape="square", scale=1.0, x=0.0, y=0.12, angle=0.0)
    with pytest.raises(ValueError, match="object 0"):
        validate_scene(SceneConfig(**goal, clutter=(on_goal,)))
    off_table = PlacedObject(shape="bar", scale=1.0, x=0.27, y=0.0, angle=0.0)
    with pytest.raises(ValueError, match="object 0"):
        validate_scene(SceneConfig(**goal, clutter=(off_table,)))
    with pytest.raises(ValueError, match="unknown shape"):
        validate_scene(SceneConfig(**goal, clutter=(PlacedObject("teapot", 1.0, 0, -0.1, 0),)))


def test_test_set_has_twenty_named_configurations_of_held_out_shapes():
    assert len(TEST_SET) == 20
    assert len({c.name for c in TEST_SET}) == 20 and all(c.name for c in TEST_SET)
    assert all(o.shape in TEST_SHAPES for c in TEST_SET for o in c.clutter)
    counts = [len(c.clutter) for c in TEST_SET]
    assert set(counts) == set(range(1, 9))
    scales = [o.scale for c in TEST_SET for o in c.clutter]
    assert max(scales) - min(scales) > 0.3
    for config in TEST_SET:
        _assert_valid_start(config)
        validate_scene(config)


def test_clutter_blocks_the_way_in_most_test_configurations():
    blocked = [is_blocked(c) for c in TEST_SET]
    assert sum(blocked) >= 14
    assert all(("blocked" in c.name) == b for c, b in zip(TEST_SET, blocked, strict=True))


def test_test_set_is_frozen_data_and_indexed_access_checks_bounds():
    assert load_test_set() == TEST_SET
    assert get_test_config(3) == TEST_SET[3]
    assert SceneConfig.from_dict(get_test_config(5).to_dict()) == TEST_SET[5]
    for bad in (-1, 20, "2"):
        with pytest.raises(ValueError, match="0..19"):
            get_test_config(bad)
