"""Small PNG plots drawn with OpenCV (a required dependency), so ``bevad demo`` reports need no
plotting extra: a line chart for loss curves and a top-down view of planned vs expert paths.

Both label what they show: the chart has axis labels and its legend above the plot area (never
over a curve); the top-down view labels its range rings in metres, names each panel's scene, and
lays panels out in full rows (no blank tiles).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

__all__ = ["bev_plan_view", "line_chart"]

_COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189)]  # RGB


def _bgr(rgb: tuple[int, int, int]) -> tuple[int, int, int]:
    return rgb[2], rgb[1], rgb[0]


def line_chart(
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    path: str | Path,
    *,
    title: str = "",
    x_label: str = "step",
    y_label: str = "",
    log_y: bool = False,
    size: tuple[int, int] = (640, 360),
) -> Path:
    """Write a PNG line chart of ``{name: (x, y)}`` series; returns the path.

    The legend is a row above the plot area, right-aligned, so it never covers a curve; the x axis
    is labelled under its tick values and the y axis above its tick values.

    Examples:
        >>> import tempfile, os
        >>> out = line_chart({"loss": ([1, 2, 3], [3.0, 2.0, 1.0])}, tempfile.mktemp(suffix=".png"))
        >>> os.path.getsize(out) > 0
        True
    """
    w, h = size
    left, right, top, bottom = 70, 20, 56, 52
    img = np.full((h, w, 3), 255, np.uint8)
    xs = [np.asarray(x, float) for x, _ in series.values()]
    ys = [np.asarray(y, float) for _, y in series.values()]
    if log_y:
        ys = [np.log10(np.maximum(y, 1e-12)) for y in ys]
    finite = [v for y in ys for v in y[np.isfinite(y)]]
    if not finite:
        raise ValueError(f"line_chart {title!r}: no finite values to plot")
    x_lo, x_hi = min(x.min() for x in xs), max(x.max() for x in xs)
    y_lo, y_hi = min(finite), max(finite)
    x_hi, y_hi = (x_hi if x_hi > x_lo else x_lo + 1), (y_hi if y_hi > y_lo else y_lo + 1)

    def px(x, y):
        u = left + (x - x_lo) / (x_hi - x_lo) * (w - left - right)
        v = h - bottom - (y - y_lo) / (y_hi - y_lo) * (h - top - bottom)
        return np.stack([u, v], -1).round().astype(np.int32)

    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for k in range(5):
        yv = y_lo + k / 4 * (y_hi - y_lo)
        _, v = px(np.array([x_lo]), np.array([yv]))[0]
        label = f"{10**yv:.3g}" if log_y else f"{yv:.3g}"
        cv2.putText(img, label, (4, int(v) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1)
        cv2.line(img, (left, int(v)), (w - right, int(v)), (225, 225, 225), 1)
    for k in range(5):
        xv = x_lo + k / 4 * (x_hi - x_lo)
        u, _ = px(np.array([xv]), np.array([y_lo]))[0]
        cv2.putText(
            img,
            f"{xv:.0f}",
            (int(u) - 10, h - bottom + 16),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (60, 60, 60),
            1,
        )
    font, grey = cv2.FONT_HERSHEY_SIMPLEX, (60, 60, 60)
    (xw, _), _ = cv2.getTextSize(x_label, font, 0.45, 1)
    cv2.putText(img, x_label, ((left + w - right - xw) // 2, h - 10), font, 0.45, grey, 1)
    if y_label:
        cv2.putText(img, y_label + (" (log scale)" if log_y else ""), (4, top - 8), font, 0.45,
                    grey, 1)  # fmt: skip
    legend_x = w - right
    for i, (name, x, y) in reversed(list(enumerate(zip(series, xs, ys, strict=True)))):
        color = _bgr(_COLORS[i % len(_COLORS)])
        ok = np.isfinite(y)
        cv2.polylines(img, [px(x[ok], y[ok])], False, color, 2, cv2.LINE_AA)
        (tw, _), _ = cv2.getTextSize(name, font, 0.45, 1)
        legend_x -= tw
        cv2.putText(img, name, (legend_x, 24), font, 0.45, color, 1)
        cv2.line(img, (legend_x - 24, 20), (legend_x - 6, 20), color, 2, cv2.LINE_AA)
        legend_x -= 40
    cv2.putText(img, title, (left, 24), font, 0.55, (0, 0, 0), 1)
    path = Path(path)
    cv2.imwrite(str(path), img)
    return path


def _columns(n: int, most: int = 4) -> int:
    """Panels per row so that every row is full (4, 3, 2 ... dividing ``n``; one row if none)."""
    for cols in range(min(most, n), 1, -1):
        if n % cols == 0:
            return cols
    return n if n <= 2 * most else most


def bev_plan_view(
    panels: Sequence[Mapping[str, np.ndarray]],
    path: str | Path,
    *,
    titles: Sequence[str] | None = None,
    extent: float = 32.0,
    panel_px: int = 240,
) -> Path:
    """Top-down views, one panel per sample: ``{"expert": [N, 2], "plan": [M, 2], ...}`` ego-frame
    polylines (x forward drawn up, y left drawn left), with the ego box at the origin, range rings
    every 10 m (labelled) and ``titles`` (the scene names) under each panel.

    Panels are laid out in full rows; where no row length up to 4 divides their number (and
    there are more than 8), the last ones are left out rather than leaving blank tiles.
    """
    if not panels:
        raise ValueError("bev_plan_view: no panels to draw")
    if titles is not None and len(titles) != len(panels):
        raise ValueError(f"bev_plan_view: {len(titles)} titles for {len(panels)} panels")
    cols = _columns(len(panels))
    keep = len(panels) // cols * cols
    panels, titles = panels[:keep], (list(titles)[:keep] if titles is not None else None)
    scale = panel_px / (2 * extent)
    c = panel_px // 2

    def to_px(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, float)[:, :2]
        return np.stack([c - xy[:, 1] * scale, c - xy[:, 0] * scale], -1).round().astype(np.int32)

    font = cv2.FONT_HERSHEY_SIMPLEX
    tiles = []
    for k, panel in enumerate(panels):
        tile = np.full((panel_px, panel_px, 3), 245, np.uint8)
        for r in range(10, int(extent) + 1, 10):
            cv2.circle(tile, (c, c), int(r * scale), (215, 215, 215), 1)
            # The ring's radius at 45 degrees front-right, clear of the legend and the title.
            d = int(r * scale * 0.7071)
            cv2.putText(tile, f"{r} m", (c + d + 2, c - d - 2), font, 0.33, (150, 150, 150), 1)

        car = np.array([[4.0, 1.15], [4.0, -1.15], [-1.1, -1.15], [-1.1, 1.15]])
        cv2.fillPoly(tile, [to_px(car)], (90, 90, 90))
        for i, (name, line) in enumerate(panel.items()):
            color = _bgr(_COLORS[i % len(_COLORS)])
            pts = to_px(np.concatenate([np.zeros((1, 2)), np.asarray(line)[:, :2]]))
            cv2.polylines(tile, [pts], False, color, 2, cv2.LINE_AA)
            cv2.putText(tile, name, (6, 16 + 14 * i), font, 0.4, color, 1)
        if titles is not None:
            cv2.putText(tile, str(titles[k])[:34], (6, panel_px - 8), font, 0.38, (40, 40, 40), 1)
        cv2.rectangle(tile, (0, 0), (panel_px - 1, panel_px - 1), (255, 255, 255), 2)
        tiles.append(tile)
    grid = [np.hstack(tiles[r * cols : (r + 1) * cols]) for r in range(len(tiles) // cols)]
    path = Path(path)
    cv2.imwrite(str(path), np.vstack(grid))
    return path
