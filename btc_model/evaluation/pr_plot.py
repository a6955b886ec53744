"""Precision-recall curves as one PNG: a row per class, a column per kind (bbox, bev, 3d, aos), from an
EvalResult or from the JSON btc-eval --out-json wrote.

Like the devkit's plots, sample i of the 41-point curve is drawn at recall i / 40 (the filtered precision,
or orientation similarity for aos); easy green, moderate blue, hard red, AP_R40 in the legend. One overlap
set per figure. Drawn with matplotlib through btc_model/viz.py (the `viz` extra).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from btc_prep.errors import InputError

from ..viz import pyplot, save_png
from .kitti import DIFFICULTIES, KINDS, N_SAMPLE_PTS, EvalResult

DIFFICULTY_COLORS = ("#009600", "#0046dc", "#d20000")


@dataclass
class PrCurves:
    """What the figure shows, whichever source it came from."""

    classes: tuple[str, ...]
    overlap_set: str
    min_overlaps: np.ndarray  # (n_classes, 3) bbox, bev, 3d
    precision: np.ndarray  # (n_classes, 4 kinds, 3 difficulties, 41), NaN where undefined
    ap_r40: np.ndarray  # (n_classes, 4, 3), percent
    evaluated: np.ndarray  # (n_classes, 4) bool


def curves_from_result(result: EvalResult, overlap_set: int = 0) -> PrCurves:
    return PrCurves(tuple(result.classes), result.overlap_sets[overlap_set],
                    result.min_overlaps[overlap_set].T.copy(), result.precision[:, overlap_set],
                    result.ap_r40[:, overlap_set], result.evaluated.copy())


def curves_from_json(path: str | Path, overlap_set: str = "strict") -> PrCurves:
    """The curves of a btc-eval --out-json file; InputError naming it when it is not one."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "evaluation JSON not found")
    try:
        doc = json.loads(path.read_text())
        classes = tuple(doc["classes"])
        n = len(classes)
        min_overlaps, precision = np.zeros((n, 3)), np.full((n, 4, 3, N_SAMPLE_PTS), np.nan)
        ap, evaluated = np.full((n, 4, 3), np.nan), np.zeros((n, 4), bool)
        for ci, cls in enumerate(classes):
            sets = doc["classes"][cls]["overlap_sets"]
            if overlap_set not in sets:
                raise InputError(path, f"has no overlap set {overlap_set!r} (it has {', '.join(sets)})")
            entry = sets[overlap_set]
            min_overlaps[ci] = [entry["min_overlap"][k] for k in ("bbox", "bev", "3d")]
            for ki, kind in enumerate(KINDS):
                per_diff = entry["results"][kind]
                if per_diff is None:
                    continue
                evaluated[ci, ki] = True
                for di, diff in enumerate(DIFFICULTIES):
                    precision[ci, ki, di] = [np.nan if v is None else v for v in per_diff[diff]["precision"]]
                    ap[ci, ki, di] = np.nan if per_diff[diff]["ap_r40"] is None else per_diff[diff]["ap_r40"]
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise InputError(path, f"not an evaluation JSON written by btc-eval --out-json ({err!r})") from None
    return PrCurves(classes, overlap_set, min_overlaps, precision, ap, evaluated)


def pr_figure(curves: PrCurves, path: str | Path = "pr.png"):
    """The figure (matplotlib Figure, axes array [class, kind]); `path` only names it in errors."""
    plt = pyplot(path)
    n_rows = len(curves.classes)
    fig, axes = plt.subplots(n_rows, len(KINDS), figsize=(3.2 * len(KINDS), 3.0 * n_rows + 0.4), dpi=100,
                             squeeze=False, layout="constrained")
    recall = np.arange(N_SAMPLE_PTS) / (N_SAMPLE_PTS - 1)
    for ci, cls in enumerate(curves.classes):
        for ki, kind in enumerate(KINDS):
            ax = axes[ci, ki]
            ax.set_title(f"{cls} {kind} @ IoU {curves.min_overlaps[ci, min(ki, 2)]:.2f}", fontsize=10)
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1.02)
            ax.set_xticks(np.linspace(0, 1, 6))
            ax.set_yticks(np.linspace(0, 1, 6))
            ax.grid(True, color="#dddddd", lw=0.5)
            ax.set_xlabel("recall")
            ax.set_ylabel("orientation similarity" if kind == "aos" else "precision")
            if not curves.evaluated[ci, ki]:
                ax.text(0.5, 0.5, "not evaluated", ha="center", va="center", color="#707070")
                continue
            for di, (diff, color) in enumerate(zip(DIFFICULTIES, DIFFICULTY_COLORS)):
                ap = curves.ap_r40[ci, ki, di]
                ax.plot(recall, np.nan_to_num(curves.precision[ci, ki, di], nan=0.0), color=color, lw=2,
                        label=f"{diff} (AP_R40 {'n/a' if np.isnan(ap) else f'{ap:.1f}'})")
            ax.legend(loc="lower left", fontsize=7, framealpha=0.9)
    fig.suptitle(f"precision-recall, overlap set '{curves.overlap_set}'")
    return fig, axes


def write_curves_png(path: str | Path, curves: PrCurves) -> None:
    fig, _ = pr_figure(curves, path)
    save_png(fig, path)


def write_pr_png(path: str | Path, result: EvalResult, overlap_set: int = 0) -> None:
    write_curves_png(path, curves_from_result(result, overlap_set))
