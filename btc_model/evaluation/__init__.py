"""KITTI object evaluation (AP R11 / R40 for 2D, BEV, 3D and AOS) with the official devkit's semantics.

numpy + numba only: importing this package never imports torch. Protocol: docs/evaluation.md.
"""

from .iou import bev_overlap, box3d_overlap, camera_boxes, image_overlap
from .kitti import (CLASSES, DIFFICULTIES, KINDS, OVERLAP_SETS, EvalResult, Frames, ap_from_precision, evaluate,
                    load_frames)
from .report import format_table, to_json_dict, write_json

__all__ = [
                    "CLASSES",
                    "DIFFICULTIES",
                    "KINDS",
                    "OVERLAP_SETS",
                    "EvalResult",
                    "Frames",
                    "ap_from_precision",
                    "bev_overlap",
                    "box3d_overlap",
                    "camera_boxes",
                    "evaluate",
                    "format_table",
                    "image_overlap",
                    "load_frames",
                    "to_json_dict",
                    "write_json",
]
