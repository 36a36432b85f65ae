"""Small PNG plots drawn with OpenCV (a required dependency), so ``bevad demo`` reports need no
plotting extra: a line chart for loss curves and a top-down view of planned vs expert paths."""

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
    log_y: bool = False,
    size: tuple[int, int] = (640, 360),
) -> Path:
    """Write a PNG line chart of ``{name: (x, y)}`` series; returns the path.

    Examples:
        >>> import tempfile, os
        >>> out = line_chart({"loss": ([1, 2, 3], [3.0, 2.0, 1.0])}, tempfile.mktemp(suffix=".png"))
        >>> os.path.getsize(out) > 0
        True
    """
    w, h = size
    left, right, top, bottom = 70, 20, 40, 40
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
    for i, (name, x, y) in enumerate(zip(series, xs, ys, strict=True)):
        color = _bgr(_COLORS[i % len(_COLORS)])
        ok = np.isfinite(y)
        cv2.polylines(img, [px(x[ok], y[ok])], False, color, 2, cv2.LINE_AA)
        cv2.putText(
            img, name, (left + 8, top + 16 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1
        )
    cv2.putText(img, title, (left, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    path = Path(path)
    cv2.imwrite(str(path), img)
    return path


def bev_plan_view(
    panels: Sequence[Mapping[str, np.ndarray]],
    path: str | Path,
    *,
    extent: float = 32.0,
    panel_px: int = 240,
) -> Path:
    """Top-down views, one panel per sample: ``{"expert": [N, 2], "plan": [M, 2], ...}`` ego-frame
    polylines (x forward drawn up, y left drawn left), with the ego box at the origin."""
    if not panels:
        raise ValueError("bev_plan_view: no panels to draw")
    scale = panel_px / (2 * extent)
    c = panel_px // 2

    def to_px(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, float)[:, :2]
        return np.stack([c - xy[:, 1] * scale, c - xy[:, 0] * scale], -1).round().astype(np.int32)

    tiles = []
    for panel in panels:
        tile = np.full((panel_px, panel_px, 3), 245, np.uint8)
        for r in range(0, int(extent) + 1, 10):
            cv2.circle(tile, (c, c), int(r * scale), (220, 220, 220), 1)

        car = np.array([[4.0, 1.15], [4.0, -1.15], [-1.1, -1.15], [-1.1, 1.15]])
        cv2.fillPoly(tile, [to_px(car)], (90, 90, 90))
        for i, (name, line) in enumerate(panel.items()):
            color = _bgr(_COLORS[i % len(_COLORS)])
            pts = to_px(np.concatenate([np.zeros((1, 2)), np.asarray(line)[:, :2]]))
            cv2.polylines(tile, [pts], False, color, 2, cv2.LINE_AA)
            cv2.putText(tile, name, (6, 16 + 14 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.4, color, 1)
        tiles.append(tile)
    cols = min(4, len(tiles))
    rows = -(-len(tiles) // cols)
    blank = np.full_like(tiles[0], 255)
    grid = [
        np.hstack(
            tiles[r * cols : (r + 1) * cols]
            + [blank] * (cols - len(tiles[r * cols : (r + 1) * cols]))
        )
        for r in range(rows)
    ]
    path = Path(path)
    cv2.imwrite(str(path), np.vstack(grid))
    return path
