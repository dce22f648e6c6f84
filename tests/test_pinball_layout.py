"""PinBall layout parser: shipped layouts load, malformed or impossible layouts raise LayoutError with file:line."""

import math

import numpy as np
import pytest

from envs.pinball.layout import (
    LAYOUT_DIR,
    LayoutError,
    edge_distance,
    inside_polygons,
    layout_names,
    load_layout,
    parse_layout,
)

RIGHT_WALL = "polygon 1.0 1.0 0.99 1.0 0.99 0.0 1.0 0.0\n"
WALLS = (  # the four walls of pinball_empty.cfg
    "polygon 0.0 0.0 0.0 0.01 1.0 0.01 1.0 0.0\n"
    "polygon 0.0 0.0 0.01 0.0 0.01 1.0 0.0 1.0\n"
    "polygon 0.0 1.0 0.0 0.99 1.0 0.99 1.0 1.0\n" + RIGHT_WALL
)
TRIANGLE = "polygon 0.1 0.1 0.2 0.1 0.2 0.2\n"  # line 9 of GOOD
GOOD = "ball 0.02\ntarget 0.9 0.2 0.04\nstart 0.2 0.9 0.3 0.8\n\n" + WALLS + TRIANGLE


def bad(text):
    return parse_layout(text, source="bad.cfg")


def test_shipped_layouts_load_by_name_and_path():
    assert "pinball_hard_multi" in layout_names() and len(layout_names()) == 7
    lay = load_layout("pinball_hard_multi")
    assert lay.ball_radius == 0.015 and lay.target == (0.5, 0.06) and lay.target_radius == 0.04
    assert lay.starts == ((0.055, 0.95), (0.945, 0.95))
    assert len(lay.polygons) == 18 and lay.polygons[0] == ((0.0, 0.0), (0.0, 0.01), (1.0, 0.01), (1.0, 0.0))
    assert load_layout(LAYOUT_DIR / "pinball_hard_multi.cfg") == lay
    assert load_layout(str(LAYOUT_DIR / "pinball_hard_multi.cfg")) == lay
    medium = load_layout("pinball_medium")
    assert medium.polygons[5] == medium.polygons[8]  # listed twice, as in its source


@pytest.mark.parametrize("name", layout_names())
def test_every_shipped_layout_passes_the_checks(name):
    lay = load_layout(name)
    assert lay.name == name and lay.starts


def test_custom_layout_file(tmp_path):
    path = tmp_path / "mine.cfg"
    path.write_text(GOOD)
    lay = load_layout(path)
    assert lay.name == "mine" and lay.starts == ((0.2, 0.9), (0.3, 0.8))
    assert len(lay.polygons) == 5 and lay.polygons[-1] == ((0.1, 0.1), (0.2, 0.1), (0.2, 0.2))


@pytest.mark.parametrize(
    "text, line, words",
    [
        (GOOD + "wall 0 0 1 1\n", 10, "unknown directive"),
        (GOOD + "polygon 0.1 0.1 0.2 0.1 0.2\n", 10, "even number"),
        (GOOD + "polygon 0.1 0.1 0.2 0.1\n", 10, "at least 3 vertices"),
        (GOOD.replace("ball 0.02", "ball 0.0x2"), 1, "not a number"),
        (GOOD.replace("start 0.2 0.9 0.3 0.8", "start 0.2 0.9 0.3"), 3, "even number"),
        (GOOD.replace("ball 0.02\n", ""), 8, "missing a 'ball'"),
        (GOOD.replace("target 0.9 0.2 0.04\n", ""), 8, "missing a 'target'"),
        (GOOD.replace("start 0.2 0.9 0.3 0.8\n", ""), 8, "missing a 'start'"),
        (GOOD.replace("target 0.9 0.2 0.04", "target 0.9 0.2"), 2, "X Y R"),
    ],
)
def test_malformed_files_name_file_and_line(tmp_path, text, line, words):
    path = tmp_path / "bad.cfg"
    path.write_text(text)
    with pytest.raises(LayoutError, match=rf"bad\.cfg:{line}: .*{words}"):
        load_layout(path)
    assert issubclass(LayoutError, ValueError)


def test_unknown_layout_name():
    with pytest.raises(LayoutError, match="unknown layout"):
        load_layout("pinball_nowhere")


@pytest.mark.parametrize("start", ["1.2 0.5", "0.5 -0.1", "0.2 0.9 0.5 1.01", "nan 0.5", "0.5 inf"])
def test_start_outside_the_unit_box(start):
    with pytest.raises(LayoutError, match=r"bad\.cfg:3: the start .* is outside the unit square"):
        bad(GOOD.replace("start 0.2 0.9 0.3 0.8", f"start {start}"))


@pytest.mark.parametrize("radius", ["-0.02", "0", "nan", "inf"])
def test_ball_radius_positive_and_finite(radius):
    with pytest.raises(LayoutError, match=r"bad\.cfg:1: the ball radius must be positive and finite"):
        bad(GOOD.replace("ball 0.02", f"ball {radius}"))


@pytest.mark.parametrize("radius", ["nan", "0", "-0.04", "inf"])
def test_target_radius_positive_and_finite(radius):
    with pytest.raises(LayoutError, match=r"bad\.cfg:2: the target radius must be positive and finite"):
        bad(GOOD.replace("target 0.9 0.2 0.04", f"target 0.9 0.2 {radius}"))


@pytest.mark.parametrize("centre", ["1.5 0.2", "0.9 nan", "-inf 0.2"])
def test_target_centre_in_the_unit_box(centre):
    with pytest.raises(LayoutError, match=r"bad\.cfg:2: the target centre .* is outside the unit square"):
        bad(GOOD.replace("target 0.9 0.2 0.04", f"target {centre} 0.04"))


def test_non_finite_polygon_vertex():
    with pytest.raises(LayoutError, match=r"bad\.cfg:10: a polygon vertex is not a finite number"):
        bad(GOOD + "polygon 0.5 0.5 nan 0.5 0.6 0.6\n")


def test_start_inside_an_obstacle():
    with pytest.raises(LayoutError, match=r"bad\.cfg:3: the start \(0\.18, 0\.12\) is inside an obstacle"):
        bad(GOOD.replace("start 0.2 0.9 0.3 0.8", "start 0.2 0.9 0.18 0.12"))


@pytest.mark.parametrize("walls", ["", WALLS.replace(RIGHT_WALL, "")])
def test_no_enclosing_walls(walls):
    text = "ball 0.02\ntarget 0.9 0.2 0.04\n" + walls + TRIANGLE + "start 0.2 0.9\n"
    line = text.count("\n")
    leaves = r"the ball can leave the unit square from the start \(0\.2, 0\.9\) \(no enclosing walls\)"
    with pytest.raises(LayoutError, match=rf"bad\.cfg:{line}: {leaves}"):
        bad(text)


@pytest.mark.parametrize("gap, ok", [(1 / 128, True), (0.03, True), (0.06, False)])
def test_gap_in_a_wall_leaks_only_when_wider_than_the_ball(gap, ok):
    top = 0.5 + gap  # the right wall split into y in [0, 0.5] and [top, 1]; the ball's diameter is 0.04
    split = f"polygon 1.0 0.5 0.99 0.5 0.99 0.0 1.0 0.0\npolygon 1.0 1.0 0.99 1.0 0.99 {top} 1.0 {top}\n"
    text = GOOD.replace(RIGHT_WALL, split)
    if ok:
        assert len(bad(text).polygons) == 6
    else:
        with pytest.raises(LayoutError, match=r"bad\.cfg:3: .*no enclosing walls"):
            bad(text)


def test_edge_distance_and_inside_polygons_on_the_unit_square():
    square = ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0))
    px = np.array([0.5, 0.25, 2.0, 2.0, -1.0, 0.9])
    py = np.array([0.5, 0.5, 0.5, 2.0, -1.0, 0.2])
    expected = [0.5, 0.25, 1.0, math.sqrt(2), math.sqrt(2), 0.1]
    np.testing.assert_allclose(edge_distance(px, py, [square]), expected)
    assert inside_polygons(px, py, [square]).tolist() == [True, True, False, False, False, True]
    repeated = square + ((0.0, 1.0),)  # a zero-length closing edge changes nothing
    np.testing.assert_allclose(edge_distance(px, py, [repeated]), expected)
    inner = ((0.4, 0.4), (0.6, 0.4), (0.6, 0.6), (0.4, 0.6))  # inside any polygon: nesting does not cancel
    expected[:2] = [0.1, 0.15]
    np.testing.assert_allclose(edge_distance(px, py, [square, inner]), expected)
    assert inside_polygons(px, py, [square, inner]).tolist() == [True, True, False, False, False, True]
    assert np.isinf(edge_distance(px, py, [])).all() and not inside_polygons(px, py, []).any()
