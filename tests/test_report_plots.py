"""The demo's report plots: labelled axes, a legend that never covers a curve, labelled range
rings, scene names, and full rows of panels."""

import cv2
import numpy as np
import pytest

from bevad.report_plots import _columns, bev_plan_view, line_chart

BLUE_BGR = (180, 119, 31)  # the first series colour


def test_the_legend_sits_above_the_plot_and_leaves_the_curve_whole(tmp_path):
    # A flat curve at the top of its range runs along the top of the plot area, where an
    # in-plot legend would sit.
    out = line_chart(
        {"a long series name": ([0, 100], [1.0, 1.0]), "b": ([0, 100], [0.0, 0.0])},
        tmp_path / "c.png",
        title="t",
        y_label="loss",
    )
    img = cv2.imread(str(out))
    is_blue = np.all(np.abs(img.astype(int) - BLUE_BGR) < 40, axis=-1)
    top_row = int(np.argmax(is_blue[40:].any(axis=1))) + 40  # the curve (below the legend)
    assert is_blue[:40].any()  # the legend entry, above the plot area (top margin 56 px)
    assert is_blue[top_row - 1 : top_row + 2, 72:618].any(axis=0).all()  # unbroken curve


def test_axis_labels_are_drawn(tmp_path):
    plain = cv2.imread(str(line_chart({"s": ([0, 1], [0, 1])}, tmp_path / "a.png", x_label="")))
    labelled = cv2.imread(
        str(line_chart({"s": ([0, 1], [0, 1])}, tmp_path / "b.png", x_label="step", y_label="m"))
    )
    differs = np.any(plain != labelled, axis=-1)
    assert differs[-20:].any()  # x label under the ticks
    assert differs[:56, :70].any()  # y label above the y ticks


@pytest.mark.parametrize(
    "n, cols", [(1, 1), (2, 2), (3, 3), (4, 4), (5, 5), (6, 3), (7, 7), (8, 4), (9, 3), (11, 4)]
)
def test_panels_fill_whole_rows(n, cols):
    assert _columns(n) == cols


def test_plan_view_has_no_blank_tiles_and_names_each_scene(tmp_path):
    line = np.stack([np.linspace(0, 20, 8), np.zeros(8)], -1)
    panels = [{"expert": line, "bevad": line * 0.9} for _ in range(6)]
    titles = [f"episode_{i:04d}_00100" for i in range(6)]
    img = cv2.imread(str(bev_plan_view(panels, tmp_path / "p.png", titles=titles, panel_px=200)))
    assert img.shape == (400, 600, 3)  # 2 x 3, not 2 x 4 with two blank tiles
    untitled = cv2.imread(str(bev_plan_view(panels, tmp_path / "q.png", panel_px=200)))
    assert np.any(img[180:200] != untitled[180:200])  # the title strip of the first panel
    with pytest.raises(ValueError, match="5 titles for 6 panels"):
        bev_plan_view(panels, tmp_path / "r.png", titles=titles[:5])
