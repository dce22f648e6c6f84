"""PinBall layout parser: shipped layouts load, malformed files raise LayoutError with file:line."""

import pytest

from envs.pinball.layout import LAYOUT_DIR, LayoutError, layout_names, load_layout

GOOD = "ball 0.02\ntarget 0.9 0.2 0.04\nstart 0.2 0.9 0.3 0.8\n\npolygon 0.1 0.1 0.2 0.1 0.2 0.2\n"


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


def test_custom_layout_file(tmp_path):
    path = tmp_path / "mine.cfg"
    path.write_text(GOOD)
    lay = load_layout(path)
    assert lay.name == "mine" and lay.starts == ((0.2, 0.9), (0.3, 0.8))
    assert lay.polygons == (((0.1, 0.1), (0.2, 0.1), (0.2, 0.2)),)


@pytest.mark.parametrize(
    "text, line, words",
    [
        (GOOD + "wall 0 0 1 1\n", 6, "unknown directive"),
        (GOOD + "polygon 0.1 0.1 0.2 0.1 0.2\n", 6, "even number"),
        (GOOD + "polygon 0.1 0.1 0.2 0.1\n", 6, "at least 3 vertices"),
        (GOOD.replace("ball 0.02", "ball 0.0x2"), 1, "not a number"),
        (GOOD.replace("start 0.2 0.9 0.3 0.8", "start 0.2 0.9 0.3"), 3, "even number"),
        (GOOD.replace("ball 0.02\n", ""), 4, "missing a 'ball'"),
        (GOOD.replace("target 0.9 0.2 0.04\n", ""), 4, "missing a 'target'"),
        (GOOD.replace("start 0.2 0.9 0.3 0.8\n", ""), 4, "missing a 'start'"),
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
