"""KITTI 3D-object files: velodyne scans, label_2, calib, ImageSets, image size; difficulty; FOV mask.

Frames and box conventions are written down in docs/conventions.md.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from .errors import InputError
from .runtime import write_bytes_atomic
from .waymo.frame import WAYMO_CLASSES

# Classes that may appear in a KITTI label file (DontCare included).
KITTI_LABEL_CLASSES = (
    "Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare",
)
OBJECT_CLASSES = tuple(c for c in KITTI_LABEL_CLASSES if c != "DontCare")


# The object classes of each dataset btcdet reads (a gtdb's metadata `dataset` names one; none means KITTI),
# the name each is printed with, and the KITTI class whose per-class settings (shape heuristics, anchors) a
# class of another dataset takes.
DATASET_CLASSES = {"kitti": OBJECT_CLASSES, "waymo": WAYMO_CLASSES}
DATASET_NAMES = {"kitti": "KITTI", "waymo": "Waymo"}
SETTINGS_CLASS = {"Vehicle": "Car", "Pedestrian": "Pedestrian", "Cyclist": "Cyclist"}
# The classes stages work on when none are given (assemble-shapes, bake-labels): the three the benchmarks score.
DETECTION_CLASSES = {"kitti": ("Car", "Pedestrian", "Cyclist"), "waymo": WAYMO_CLASSES}


def settings_class(name: str) -> str:
    """The KITTI class whose per-class settings `name` takes (itself for a KITTI class)."""
    return SETTINGS_CLASS.get(name, name)


def require_object_classes(classes: tuple[str, ...], where: str | Path, dataset: str = "kitti") -> None:
    """InputError naming `where` (the table the classes select from) for a name that is not a class of
    `dataset`."""
    known = DATASET_CLASSES[dataset]
    unknown = [c for c in classes if c not in known]
    if unknown:
        raise InputError(where, f"class {unknown[0]!r} is not a {DATASET_NAMES[dataset]} class ({', '.join(known)})")


# Used when image_2 is absent: the most common KITTI image size (width, height).
DEFAULT_IMAGE_SIZE = (1242, 375)

# KITTI devkit thresholds per difficulty (easy, moderate, hard).
MIN_HEIGHT = (40.0, 25.0, 25.0)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
DIFFICULTY_NAMES = ("easy", "moderate", "hard")
UNKNOWN_DIFFICULTY = -1


def read_text_lines(path: Path) -> list[str]:
    """The lines of a text input; bytes that are not UTF-8 are an InputError naming the line they are on."""
    data = path.read_bytes()
    try:
        return data.decode("utf-8").splitlines()
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        raise InputError(path, f"not UTF-8 text (byte 0x{data[err.start]:02x} at offset {err.start})", line) from None


# ----------------------------------------------------------------------------------------------
# velodyne
def read_velodyne(path: str | Path, allow_empty: bool = False) -> np.ndarray:
    """Read a KITTI velodyne (or velodyne_reduced) scan as float32 (N, 4): x, y, z, reflectance."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "velodyne file not found")
    size = path.stat().st_size
    if size % 16:
        raise InputError(path, f"size {size} bytes is not a multiple of 16 (float32 x 4 per point): corrupt scan")
    points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    if len(points) == 0 and not allow_empty:
        raise InputError(path, "empty point cloud")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise InputError(path, f"{int(bad.sum())} points with NaN/inf values (first at point index {first})")
    return points


def write_velodyne(path: str | Path, points: np.ndarray) -> None:
    points = np.ascontiguousarray(points, dtype="<f4")
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points must be (N, 4), got {points.shape}")
    write_bytes_atomic(path, points.tobytes())


# ----------------------------------------------------------------------------------------------
# calib
@dataclass(frozen=True)
class Calib:
    """Camera-2 projection P2 (3x4), rectification R0_rect (3x3), LiDAR-to-camera Tr_velo_to_cam (3x4)."""

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray

    @property
    def velo_to_rect(self) -> np.ndarray:
        """4x4 homogeneous transform LiDAR -> rectified camera."""
        m = np.eye(4)
        m[:3, :4] = self.R0_rect @ self.Tr_velo_to_cam
        return m

    def lidar_to_rect(self, points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64)[:, :3]
        m = self.velo_to_rect
        return pts @ m[:3, :3].T + m[:3, 3]

    def rect_to_lidar(self, points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64)[:, :3]
        m = np.linalg.inv(self.velo_to_rect)
        return pts @ m[:3, :3].T + m[:3, 3]

    def rect_to_image(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project rectified-camera points; returns pixel (u, v) (N, 2) and depth (N,)."""
        pts = np.asarray(points, dtype=np.float64)[:, :3]
        proj = pts @ self.P2[:, :3].T + self.P2[:, 3]
        depth = proj[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = proj[:, :2] / depth[:, None]
        return uv, depth

    def lidar_to_image(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.rect_to_image(self.lidar_to_rect(points))


CALIB_KEYS = {"P2": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4)}
# KITTI's calib files (7 significant digits) are orthonormal to within 1e-7 (the sample's 13 files: at most
# 9e-8), a file printed with 4 decimals to within about 1e-4. A deviation of 1e-3 is a 0.1 % scale or shear:
# a wrong matrix, not rounding.
ROTATION_TOLERANCE = 1e-3


def _rotation_problem(rotation: np.ndarray) -> str | None:
    """Why a 3x3 matrix is not a rotation (orthonormal, determinant +1 within ROTATION_TOLERANCE), or None."""
    det = float(np.linalg.det(rotation))
    if abs(det) < ROTATION_TOLERANCE:
        return f"is singular (determinant {det:.3g}) and cannot be inverted"
    deviation = float(np.abs(rotation @ rotation.T - np.eye(3)).max())
    if deviation > ROTATION_TOLERANCE:
        return f"is not orthonormal (R R^T differs from the identity by {deviation:.3g}, more than {ROTATION_TOLERANCE:g})"
    if det < 0:
        return f"is a reflection (determinant {det:.6g}), not a rotation"
    return None


def _intrinsics_problem(p2: np.ndarray) -> str | None:
    """Why P2's left 3x3 part is not a rectified camera's [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0
    (the depth rect_to_image divides by is then the point's z plus P2's z offset), or None."""
    k = p2[:, :3]
    lower = np.array([k[1, 0], k[2, 0], k[2, 1], k[2, 2] - 1.0])
    if not (k[0, 0] > 0 and k[1, 1] > 0) or np.abs(lower).max() > ROTATION_TOLERANCE:
        rows = "; ".join(" ".join(f"{v:.6g}" for v in row) for row in k)
        return f"left 3x3 part [{rows}] is not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
    return None


def calib_from_values(path: str | Path, values: Mapping[str, ArrayLike],
                      lines: Mapping[str, int] | None = None, frame: str | None = None) -> Calib:
    """The one check of a calibration: every key of CALIB_KEYS present with its number of finite values,
    R0_rect a rotation, Tr_velo_to_cam a rigid motion, P2 a projection of the rectified camera. An InputError
    names `path`, the key's line in `lines` (a calib file) or else `frame` (a table of calibrations)."""
    where = f"frame {frame}: " if frame is not None else ""
    missing = [k for k in CALIB_KEYS if k not in values]
    if missing:
        raise InputError(path, f"{where}missing calib key(s): {', '.join(missing)}")
    out: dict[str, np.ndarray] = {}
    for key, shape in CALIB_KEYS.items():
        line = None if lines is None else lines.get(key)
        nums = np.asarray(values[key], dtype=np.float64).ravel()
        if nums.size != shape[0] * shape[1]:
            raise InputError(path, f"{where}{key} has {nums.size} values, expected {shape[0] * shape[1]}", line)
        if not np.isfinite(nums).all():
            raise InputError(path, f"{where}{key} contains NaN/inf", line)
        matrix = nums.reshape(shape)
        if key == "P2":
            problem = _intrinsics_problem(matrix)
        else:
            problem = _rotation_problem(matrix[:, :3])
            if problem is not None and key == "Tr_velo_to_cam":
                problem = f"rotation part {problem}: not a rigid motion"
        if problem is not None:
            raise InputError(path, f"{where}{key} {problem}", line)
        out[key] = matrix
    return Calib(out["P2"], out["R0_rect"], out["Tr_velo_to_cam"])


def read_calib(path: str | Path) -> Calib:
    """A KITTI calib file: `KEY: values` lines, each key at most once; P2, R0_rect and Tr_velo_to_cam are
    checked by calib_from_values, other keys (P0, Tr_imu_to_velo, ...) are not read."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "calib file not found")
    values: dict[str, np.ndarray] = {}
    lines: dict[str, int] = {}
    seen: dict[str, int] = {}
    for lineno, line in enumerate(read_text_lines(path), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise InputError(path, f"expected 'KEY: values', got {line[:40]!r}", lineno)
        key = key.strip()
        # Readers disagree on which of two lines wins (the last in a dict, the first in a line search).
        if key in seen:
            raise InputError(path, f"{key} given twice (first on line {seen[key]})", lineno)
        seen[key] = lineno
        if key not in CALIB_KEYS:
            continue
        try:
            values[key] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise InputError(path, f"non-numeric value in {key}", lineno) from None
        lines[key] = lineno
    return calib_from_values(path, values, lines)


def write_calib(path: str | Path, calib: Calib) -> None:
    """Write a calib file with P0..P3 (P0, P1, P3 copied from P2), R0_rect, Tr_velo_to_cam, Tr_imu_to_velo."""
    def fmt(m: np.ndarray) -> str:
        return " ".join(f"{v:.12e}" for v in np.asarray(m, dtype=np.float64).ravel())

    lines = [f"P{i}: {fmt(calib.P2)}" for i in range(4)]
    lines.append(f"R0_rect: {fmt(calib.R0_rect)}")
    lines.append(f"Tr_velo_to_cam: {fmt(calib.Tr_velo_to_cam)}")
    lines.append(f"Tr_imu_to_velo: {fmt(np.eye(4)[:3])}")
    write_bytes_atomic(path, ("\n".join(lines) + "\n").encode())


# ----------------------------------------------------------------------------------------------
# labels
@dataclass
class Labels:
    """The objects of one label_2 file, as columns. `score` is None for ground truth (15 fields)."""

    names: list[str]
    truncated: np.ndarray  # (N,) float
    occluded: np.ndarray  # (N,) int: 0 visible, 1 partly, 2 largely occluded, 3 unknown
    alpha: np.ndarray  # (N,) observation angle, radians
    bbox: np.ndarray  # (N, 4) left, top, right, bottom in pixels
    dimensions: np.ndarray  # (N, 3) h, w, l in metres (file order)
    location: np.ndarray  # (N, 3) bottom centre x, y, z in the rectified camera frame
    rotation_y: np.ndarray  # (N,) radians, around camera y
    score: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.names)

    @classmethod
    def empty(cls, with_score: bool = False) -> Labels:
        return cls([], np.zeros(0), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 4)), np.zeros((0, 3)),
                   np.zeros((0, 3)), np.zeros(0), np.zeros(0) if with_score else None)

    def select(self, index: np.ndarray) -> Labels:
        index = np.asarray(index)
        if index.dtype == bool:
            index = np.flatnonzero(index)
        return Labels(
            [self.names[i] for i in index], self.truncated[index], self.occluded[index], self.alpha[index],
            self.bbox[index], self.dimensions[index], self.location[index], self.rotation_y[index],
            None if self.score is None else self.score[index],
        )


# The devkit's "no 3D box" values (dimensions, location): DontCare rows carry them, and a result line may, for
# a detection that has only its 2D box (evaluated in bbox and AOS; docs/evaluation.md).
NO_BOX_DIMENSION = -1.0
NO_BOX_LOCATION = -1000.0


def _check_box(path: Path, lineno: int, name: str, dims: list[float], location: list[float],
               detection: bool) -> None:
    """A labelled object needs a 3D box: with a zero or negative size it would get no points and silently
    vanish from training. A detection may instead carry the devkit's no-box values in full; a part of them
    with a box is refused, since the devkit would score such a line by the box's remaining numbers."""
    h, w, l = dims
    if detection:
        if all(d == NO_BOX_DIMENSION for d in dims) and all(v == NO_BOX_LOCATION for v in location):
            return
        if NO_BOX_DIMENSION in dims or NO_BOX_LOCATION in location:
            x, y, z = location
            raise InputError(path, f"{name} mixes the devkit's no-3D-box values with a 3D box: h {h:g}, w {w:g}, "
                                   f"l {l:g}, x {x:g}, y {y:g}, z {z:g} (a 2D-only detection has dimensions -1 -1 "
                                   "-1 and location -1000 -1000 -1000)", lineno)
    if min(dims) <= 0:
        raise InputError(path, f"{name} with non-positive dimensions h {h:g}, w {w:g}, l {l:g}", lineno)


def read_label(path: str | Path, classes: tuple[str, ...] = KITTI_LABEL_CLASSES,
               with_score: bool | None = None) -> Labels:
    """Parse a label_2 file strictly: 15 fields (ground truth) or 16 (with score).

    with_score: True requires 16 fields, False requires 15, None accepts either (consistently per file).
    An unknown class name is an error naming the file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "label file not found")
    rows: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(read_text_lines(path), start=1):
        fields = line.split()
        if not fields:
            continue
        expected = {True: (16,), False: (15,), None: (15, 16)}[with_score]
        if len(fields) not in expected:
            want = " or ".join(str(e) for e in expected)
            raise InputError(path, f"{len(fields)} fields, expected {want}", lineno)
        if rows and len(fields) != len(rows[0][1]):
            raise InputError(path, f"{len(fields)} fields, but earlier lines have {len(rows[0][1])}", lineno)
        if fields[0] not in classes:
            raise InputError(path, f"unknown class {fields[0]!r} (known: {', '.join(classes)})", lineno)
        try:
            nums = [float(v) for v in fields[1:]]
        except ValueError:
            raise InputError(path, "non-numeric field", lineno) from None
        if not all(math.isfinite(v) for v in nums):
            raise InputError(path, "NaN/inf field", lineno)
        if fields[0] != "DontCare":
            _check_box(path, lineno, fields[0], nums[7:10], nums[10:13], detection=len(fields) == 16)
        rows.append((lineno, fields))
    if not rows:
        return Labels.empty(with_score=bool(with_score))
    names = [r[1][0] for r in rows]
    table = np.array([[float(v) for v in r[1][1:]] for r in rows], dtype=np.float64)
    return Labels(
        names=names,
        truncated=table[:, 0],
        occluded=table[:, 1].astype(np.int64),
        alpha=table[:, 2],
        bbox=table[:, 3:7],
        dimensions=table[:, 7:10],
        location=table[:, 10:13],
        rotation_y=table[:, 13],
        score=table[:, 14] if table.shape[1] == 15 else None,
    )


def format_label(labels: Labels) -> str:
    """KITTI text: 2 decimals like the official files; scores with 6 so rankings survive."""
    out = []
    for i, name in enumerate(labels.names):
        head = f"{name} {labels.truncated[i]:.2f} {int(labels.occluded[i])} {labels.alpha[i]:.2f}"
        body = " ".join(f"{v:.2f}" for v in np.concatenate(
            [labels.bbox[i], labels.dimensions[i], labels.location[i], [labels.rotation_y[i]]]))
        line = f"{head} {body}"
        if labels.score is not None:
            line += f" {labels.score[i]:.6f}"
        out.append(line)
    return "".join(line + "\n" for line in out)


def write_label(path: str | Path, labels: Labels) -> None:
    write_bytes_atomic(path, format_label(labels).encode())


# ----------------------------------------------------------------------------------------------
# ImageSets, images
def read_image_set_lines(path: str | Path) -> dict[str, int]:
    """The frame ids of an ImageSets (or --ids) file, in file order, each with its line number. A frame listed
    twice would be read, evaluated and counted twice: refused at its second line."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "ImageSets file not found")
    ids: dict[str, int] = {}
    for lineno, line in enumerate(read_text_lines(path), start=1):
        token = line.strip()
        if not token:
            continue
        if not token.isdigit():
            raise InputError(path, f"frame id {token!r} is not a number", lineno)
        if token in ids:
            raise InputError(path, f"frame {token} listed twice (first on line {ids[token]})", lineno)
        ids[token] = lineno
    return ids


def read_image_set(path: str | Path) -> list[str]:
    """The frame ids of an ImageSets (or --ids) file, in file order (read_image_set_lines)."""
    return list(read_image_set_lines(path))


def png_size(path: str | Path) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk, without an image library."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise InputError(path, "not a PNG file")
    width, height = struct.unpack(">II", head[16:24])
    return int(width), int(height)


# ----------------------------------------------------------------------------------------------
# difficulty, FOV
def difficulty(bbox: np.ndarray, occluded: np.ndarray, truncated: np.ndarray) -> np.ndarray:
    """Per-object KITTI difficulty: 0 easy, 1 moderate, 2 hard, -1 unknown (hardest level it satisfies).

    An object belongs to difficulty d when its 2D height > MIN_HEIGHT[d], occlusion <= MAX_OCCLUSION[d]
    and truncation <= MAX_TRUNCATION[d]: the current devkit ignores a ground truth with
    height <= MIN_HEIGHT (docs/evaluation.md), and btc-eval does the same, so the two always agree.
    """
    height = np.asarray(bbox, dtype=np.float64).reshape(-1, 4)
    height = height[:, 3] - height[:, 1]
    occluded = np.asarray(occluded)
    truncated = np.asarray(truncated, dtype=np.float64)
    level = np.full(len(height), UNKNOWN_DIFFICULTY, dtype=np.int8)
    for d in (2, 1, 0):
        ok = (height > MIN_HEIGHT[d]) & (occluded <= MAX_OCCLUSION[d]) & (truncated <= MAX_TRUNCATION[d])
        level[ok] = d
    return level


def fov_mask(points: np.ndarray, calib: Calib, image_size: tuple[int, int]) -> np.ndarray:
    """Points in front of the camera (depth > 0) whose projection falls inside image_2 (width, height)."""
    # One 3x4 projection written out per row: this runs on every scan, and a (N, 3) @ (3, 3) matmul goes
    # through multi-threaded BLAS, which is slow when the cores are shared.
    m = (calib.P2 @ calib.velo_to_rect).astype(np.float32)
    x, y, z = (np.asarray(points, dtype=np.float32)[:, i] for i in range(3))
    u, v, depth = (m[i, 0] * x + m[i, 1] * y + m[i, 2] * z + m[i, 3] for i in range(3))
    width, height = image_size
    # u / depth in [0, width) and v / depth in [0, height), tested without dividing: depth > 0 keeps the signs.
    return (depth > 0) & (u >= 0) & (u < width * depth) & (v >= 0) & (v < height * depth)


# ----------------------------------------------------------------------------------------------
# dataset layout
@dataclass(frozen=True)
class KittiLayout:
    """Paths of a KITTI object dataset: ROOT/ImageSets/{split}.txt and ROOT/{training|testing}/..."""

    root: Path
    subset: str = "training"
    velodyne_dir: str = "velodyne"  # or "velodyne_reduced"

    def image_set(self, split: str) -> Path:
        return self.root / "ImageSets" / f"{split}.txt"

    def velodyne(self, frame_id: str) -> Path:
        return self.root / self.subset / self.velodyne_dir / f"{frame_id}.bin"

    def label(self, frame_id: str) -> Path:
        return self.root / self.subset / "label_2" / f"{frame_id}.txt"

    def calib(self, frame_id: str) -> Path:
        return self.root / self.subset / "calib" / f"{frame_id}.txt"

    def image(self, frame_id: str) -> Path:
        return self.root / self.subset / "image_2" / f"{frame_id}.png"

    def image_size(self, frame_id: str) -> tuple[int, int]:
        path = self.image(frame_id)
        return png_size(path) if path.is_file() else DEFAULT_IMAGE_SIZE
