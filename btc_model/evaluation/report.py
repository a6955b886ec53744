"""Text table in the layout of OpenPCDet's KITTI log, and a JSON document with every number of an EvalResult."""

from __future__ import annotations

import json
import math
from pathlib import Path

from btc_prep.runtime import write_bytes_atomic

from .kitti import (DIFFICULTIES, KINDS, MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT, N_SAMPLE_PTS, EvalResult,
                    list_ids)

_ROW_LABEL = {"bbox": "bbox AP:", "bev": "bev  AP:", "3d": "3d   AP:", "aos": "aos  AP:"}


def _fmt(value: float, digits: int) -> str:
    return "n/a" if math.isnan(value) else f"{value:.{digits}f}"  # 0 / 0, e.g. precision with nothing predicted


def format_table(result: EvalResult) -> str:
    """Blocks 'Car AP@0.70, 0.70, 0.70:' (R11) and 'Car AP_R40@...' with bbox / bev / 3d / aos rows."""
    lines = [f"frames: {result.n_frames}"]
    if result.missing_predictions:
        lines.append(f"missing prediction files (counted as no detections): {len(result.missing_predictions)}"
                     f" [{list_ids(result.missing_predictions)}]")
    if not result.compute_aos:
        lines.append("aos: not evaluated (no detections, or a detection with alpha = -10)")
    for ci, cls in enumerate(result.classes):
        counts = ", ".join(f"{d} {int(n)}" for d, n in zip(DIFFICULTIES, result.n_gt[ci]))
        lines.append(f"{cls}: {result.n_detections.get(cls, 0)} detections; valid ground truth {counts}")
        for si in range(len(result.overlap_sets)):
            overlaps = ", ".join(f"{v:.2f}" for v in result.min_overlaps[si, :, ci])
            for tag, table in (("AP", result.ap_r11), ("AP_R40", result.ap_r40)):
                lines.append(f"{cls} {tag}@{overlaps}:")
                for ki, kind in enumerate(KINDS):
                    if not result.evaluated[ci, ki]:
                        if kind != "aos":
                            lines.append(f"{_ROW_LABEL[kind]}not evaluated (no {cls} detection with a {kind} box)")
                        continue
                    digits = 2 if kind == "aos" else 4
                    lines.append(_ROW_LABEL[kind] + ", ".join(_fmt(v, digits) for v in table[ci, si, ki]))
    for group, metrics in result.extra.items():
        lines.append(f"{group}: " + ", ".join(f"{k} {_fmt(v, 4)}" for k, v in metrics.items()))
    return "\n".join(lines) + "\n"


def _num(value: float) -> float | None:
    return None if math.isnan(value) else float(value)


def to_json_dict(result: EvalResult) -> dict:
    """Every number: protocol constants, per class / overlap set / kind / difficulty AP, curves, counts."""
    classes = {}
    for ci, cls in enumerate(result.classes):
        sets = {}
        for si, set_name in enumerate(result.overlap_sets):
            kinds = {}
            for ki, kind in enumerate(KINDS):
                if not result.evaluated[ci, ki]:
                    kinds[kind] = None
                    continue
                per_diff = {}
                for di, diff in enumerate(DIFFICULTIES):
                    n_t = int(result.n_thresholds[ci, si, min(ki, 2), di])
                    per_diff[diff] = {
                        "ap_r11": _num(result.ap_r11[ci, si, ki, di]),
                        "ap_r40": _num(result.ap_r40[ci, si, ki, di]),
                        "n_thresholds": n_t,
                        "precision": [_num(v) for v in result.precision[ci, si, ki, di]],
                        "recall": [_num(v) for v in result.recall[ci, si, ki, di]],
                    }
                kinds[kind] = per_diff
            sets[set_name] = {
                "min_overlap": dict(zip(("bbox", "bev", "3d"), (float(v) for v in result.min_overlaps[si, :, ci]))),
                "results": kinds,
            }
        classes[cls] = {
            "n_detections": int(result.n_detections.get(cls, 0)),
            "n_valid_gt": dict(zip(DIFFICULTIES, (int(v) for v in result.n_gt[ci]))),
            "overlap_sets": sets,
        }
    return {
        "protocol": {
            "reference": "KITTI devkit_object evaluate_object.cpp (see docs/evaluation.md)",
            "n_sample_points": N_SAMPLE_PTS,
            "recall_samples": [i / (N_SAMPLE_PTS - 1) for i in range(N_SAMPLE_PTS)],
            "ap_r11": "mean precision at samples 0, 4, ..., 40, x100",
            "ap_r40": "mean precision at samples 1..40, x100",
            "min_height": list(MIN_HEIGHT),
            "max_occlusion": list(MAX_OCCLUSION),
            "max_truncation": list(MAX_TRUNCATION),
            "difficulties": list(DIFFICULTIES),
        },
        "n_frames": result.n_frames,
        "frame_ids": list(result.frame_ids),
        "missing_predictions": list(result.missing_predictions),
        "n_missing_predictions": len(result.missing_predictions),
        "compute_aos": result.compute_aos,
        "classes": classes,
        "summary": result.summary(),
        "extra": {g: {k: _num(v) for k, v in m.items()} for g, m in result.extra.items()},
    }


def write_json(path: str | Path, result: EvalResult) -> None:
    """Atomic write (temp file + rename); NaN never appears (undefined values are null)."""
    text = json.dumps(to_json_dict(result), indent=1, allow_nan=False)
    write_bytes_atomic(path, (text + "\n").encode())

