"""Precision-recall curves of an EvalResult as one PNG: a row per class, a column per kind (bbox, bev, 3d, aos).

Like the devkit's plots, sample i of the 41-point curve is drawn at recall i / 40 (the filtered precision,
or orientation similarity for aos); easy green, moderate blue, hard red. First overlap set only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from btc_prep.png import GLYPH_HEIGHT, draw_line, draw_polyline, draw_text, fill_rect, new_image, write_png

from .kitti import KINDS, N_SAMPLE_PTS, EvalResult

DIFFICULTY_COLORS = ((0, 150, 0), (0, 70, 220), (210, 0, 0))
_PANEL_W, _PANEL_H = 220, 170
_MARGIN_L, _MARGIN_T, _MARGIN_B, _GAP = 34, 22, 22, 16
_GREY, _LIGHT, _BLACK = (110, 110, 110), (225, 225, 225), (0, 0, 0)


def render_pr_curves(result: EvalResult, overlap_set: int = 0) -> np.ndarray:
    """The figure as a uint8 (H, W, 3) image."""
    n_rows, n_cols = len(result.classes), len(KINDS)
    cell_w = _MARGIN_L + _PANEL_W + _GAP
    cell_h = _MARGIN_T + _PANEL_H + _MARGIN_B
    legend_h = 20
    image = new_image(legend_h + n_rows * cell_h, n_cols * cell_w + _GAP)
    x = _GAP
    for name, color in zip(("easy", "moderate", "hard"), DIFFICULTY_COLORS):
        fill_rect(image, x, 6, x + 14, 8 + GLYPH_HEIGHT - 4, color)
        draw_text(image, x + 18, 5, name, _BLACK)
        x += 18 + 6 * len(name) + 20
    overlaps = result.min_overlaps[overlap_set]
    samples = np.arange(N_SAMPLE_PTS) / (N_SAMPLE_PTS - 1)
    for ci, cls in enumerate(result.classes):
        for ki, kind in enumerate(KINDS):
            left = ki * cell_w + _MARGIN_L
            top = legend_h + ci * cell_h + _MARGIN_T
            bottom, right = top + _PANEL_H, left + _PANEL_W
            overlap = overlaps[min(ki, 2), ci]
            draw_text(image, left, top - 12, f"{cls} {kind} @{overlap:.2f}", _BLACK)
            for tick in range(11):
                gx = left + tick * _PANEL_W / 10
                gy = bottom - tick * _PANEL_H / 10
                draw_line(image, gx, top, gx, bottom, _LIGHT)
                draw_line(image, left, gy, right, gy, _LIGHT)
            for a, b, c, d in ((left, top, right, top), (left, bottom, right, bottom),
                               (left, top, left, bottom), (right, top, right, bottom)):
                draw_line(image, a, b, c, d, _GREY)
            draw_text(image, left - 8, bottom + 4, "0", _GREY)
            draw_text(image, right - 4, bottom + 4, "1", _GREY)
            draw_text(image, left - 10, top - 3, "1", _GREY)
            draw_text(image, left + _PANEL_W // 2 - 18, bottom + 6, "recall", _GREY)
            if not result.evaluated[ci, ki]:
                draw_text(image, left + 50, top + _PANEL_H // 2 - 3, "not evaluated", _GREY)
                continue
            for di, color in enumerate(DIFFICULTY_COLORS):
                curve = np.nan_to_num(result.precision[ci, overlap_set, ki, di], nan=0.0)
                draw_polyline(image, left + samples * _PANEL_W, bottom - curve * _PANEL_H, color, thickness=2)
    return image


def write_pr_png(path: str | Path, result: EvalResult, overlap_set: int = 0) -> None:
    write_png(path, render_pr_curves(result, overlap_set))
