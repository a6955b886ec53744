"""Read a Waymo v2 segment into WaymoFrames: range images -> vehicle-frame points, boxes, poses.

pyarrow and numpy only. One segment is read at a time, and only the columns and frames needed, so memory is
bounded by the kept frames of one segment. docs/waymo.md says which official file each rule comes from.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..errors import InputError
from ..geometry import wrap_angle
from . import v2
from .frame import LASER_NAMES, WAYMO_TYPE_NAMES, WaymoFrame
from .range_image import beam_inclinations, range_image_to_points

TOP = 1


@dataclass(frozen=True)
class ReaderConfig:
    """What read_segment keeps.

    lasers: key.laser_name values to read (1 TOP ... 5 REAR). second_return: also the second return of each
    lidar (OpenPCDet's converter uses both: waymo_utils.save_lidar_points, use_two_returns=True).
    nlz_filter: drop points flagged in a no-label zone (range-image channel 3 > 0; OpenPCDet keeps the points
    whose flag is -1). every: keep every k-th frame of a segment by timestamp, starting with the first
    (OpenPCDet's training subset takes every 5th).
    """

    lasers: tuple[int, ...] = (1, 2, 3, 4, 5)
    second_return: bool = True
    nlz_filter: bool = True
    every: int = 1

    def __post_init__(self) -> None:
        if not self.lasers:
            raise InputError("lasers", "at least one lidar is needed")
        unknown = [n for n in self.lasers if n not in LASER_NAMES]
        if unknown:
            raise InputError("lasers", f"unknown laser name {unknown[0]!r} (known: "
                                       f"{', '.join(f'{k} {v}' for k, v in LASER_NAMES.items())})")
        if len(set(self.lasers)) != len(self.lasers):
            raise InputError("lasers", f"a laser is listed twice: {list(self.lasers)}")
        if not isinstance(self.every, int) or isinstance(self.every, bool) or self.every < 1:
            raise InputError("every", f"must be an integer >= 1, got {self.every!r}")


def segment_files(layout: v2.WaymoLayout, split: str, segment: str) -> list[Path]:
    """The files a segment's frames are read from (all five components), for provenance hashing."""
    return [layout.path(split, component, segment) for component in v2.COMPONENTS]


# -------------------------------------------------------------------------------------------- columns
def _list_rows(table: pa.Table, column: str) -> tuple[np.ndarray, np.ndarray]:
    """(flat values, row offsets) of a list or fixed-size-list column; a null row has no values."""
    col = table.column(column).combine_chunks()
    lengths = np.asarray(pc.list_value_length(col).fill_null(0), dtype=np.int64)
    offsets = np.zeros(len(lengths) + 1, dtype=np.int64)
    np.cumsum(lengths, out=offsets[1:])
    return np.asarray(pc.list_flatten(col)), offsets


def _finite_rows(values: np.ndarray, path: Path, what: str) -> np.ndarray:
    """values (rows first), or InputError naming the file and the first row with a NaN or infinite value."""
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if bad.any():
        raise InputError(path, f"{what} of row {int(np.flatnonzero(bad)[0])} holds a NaN or infinite value")
    return values


def _transforms(table: pa.Table, column: str, path: Path) -> np.ndarray:
    values, offsets = _list_rows(table, column)
    if np.any(np.diff(offsets) != 16):
        row = int(np.flatnonzero(np.diff(offsets) != 16)[0])
        raise InputError(path, f"{column} of row {row} has {int(np.diff(offsets)[row])} values, expected 16 "
                               "(a row-major 4 x 4 transform)")
    return _finite_rows(np.asarray(values, dtype=np.float64).reshape(-1, 4, 4), path, column)


def _image(values: np.ndarray, offsets: np.ndarray, shapes: np.ndarray, row: int, channels: int, what: str,
           path: Path) -> np.ndarray:
    shape = tuple(int(s) for s in shapes[row])
    flat = values[offsets[row]:offsets[row + 1]]
    if len(shape) != 3 or shape[2] != channels:
        raise InputError(path, f"{what} has shape {list(shape)}, expected [H, W, {channels}]")
    if flat.size != shape[0] * shape[1] * shape[2]:
        raise InputError(path, f"{what} has {flat.size} values, but its shape {list(shape)} needs "
                               f"{shape[0] * shape[1] * shape[2]}")
    if not np.isfinite(flat).all():
        raise InputError(path, f"{what} holds a NaN or infinite value")
    return flat.reshape(shape)


def _shapes(table: pa.Table, column: str, path: Path) -> np.ndarray:
    """(rows, 3) range-image shapes; a null row (no such return stored) is (0, 0, 0)."""
    values, offsets = _list_rows(table, column)
    lengths = np.diff(offsets)
    bad = np.flatnonzero((lengths != 3) & (lengths != 0))
    if len(bad):
        raise InputError(path, f"{column} of row {int(bad[0])} has {int(lengths[bad[0]])} dimensions, expected 3")
    out = np.zeros((len(lengths), 3), dtype=np.int64)
    out[lengths == 3] = np.asarray(values, dtype=np.int64).reshape(-1, 3)
    return out


# -------------------------------------------------------------------------------------------- segment
@dataclass(frozen=True)
class _Calibration:
    extrinsic: np.ndarray
    values: np.ndarray | None
    minimum: float
    maximum: float


def _calibrations(path: Path, segment: str, lasers: tuple[int, ...]) -> dict[int, _Calibration]:
    table = v2.read_component(path, [v2.SEGMENT, v2.LASER, v2.EXTRINSIC, v2.INCLINATION_MIN,
                                     v2.INCLINATION_MAX, v2.INCLINATION_VALUES])
    names = np.asarray(table.column(v2.LASER).to_numpy(zero_copy_only=False), dtype=np.int64)
    extrinsics = _transforms(table, v2.EXTRINSIC, path)
    incl, incl_offsets = _list_rows(table, v2.INCLINATION_VALUES)
    lo = table.column(v2.INCLINATION_MIN).to_numpy(zero_copy_only=False)
    hi = table.column(v2.INCLINATION_MAX).to_numpy(zero_copy_only=False)
    out = {}
    for laser in lasers:
        rows = np.flatnonzero(names == laser)
        if len(rows) == 0:
            raise InputError(path, f"no calibration for laser {laser} ({LASER_NAMES[laser]}) of segment {segment}")
        i = int(rows[0])
        values = np.asarray(incl[incl_offsets[i]:incl_offsets[i + 1]], dtype=np.float64)
        if not np.isfinite([*values, lo[i], hi[i]]).all():
            raise InputError(path, f"the beam inclinations of laser {laser} ({LASER_NAMES[laser]}) hold a NaN or "
                                   "infinite value")
        out[laser] = _Calibration(extrinsics[i], values if len(values) else None, float(lo[i]), float(hi[i]))
    return out


def _timestamps(path: Path) -> np.ndarray:
    table = v2.read_component(path, [v2.TIMESTAMP])
    return np.unique(table.column(v2.TIMESTAMP).to_numpy(zero_copy_only=False))


def _frame_filter(timestamps: np.ndarray, every: int) -> list:
    """Row filter keeping the chosen frames; none when every frame is kept (filtering costs ~40 % more time
    than a plain read of the lidar component, and saves memory only when it drops rows)."""
    return [(v2.TIMESTAMP, "in", [int(t) for t in timestamps])] if every > 1 else []


def read_segment(layout: v2.WaymoLayout, split: str, segment: str,
                 config: ReaderConfig = ReaderConfig()) -> Iterator[WaymoFrame]:
    """The frames of one segment in timestamp order (every config.every-th), as WaymoFrames.

    Points: the configured lidars in laser-name order, for each the first return then the second, pixels in
    row-major order; x, y, z in the vehicle frame at the frame's time, intensity tanh-mapped. Boxes: types
    Vehicle, Pedestrian and Cyclist only, heading wrapped to [-pi, pi).
    """
    layout.check_segment(split, segment)
    paths = {component: layout.path(split, component, segment) for component in v2.COMPONENTS}
    lidar_path, calib_path = paths[v2.LIDAR], paths[v2.LIDAR_CALIBRATION]
    calibrations = _calibrations(calib_path, segment, tuple(sorted({TOP, *config.lasers})))
    timestamps = _timestamps(lidar_path)[::config.every]
    if len(timestamps) == 0:
        return
    frame_filter = _frame_filter(timestamps, config.every)
    poses = _vehicle_poses(paths[v2.VEHICLE_POSE], timestamps, frame_filter)
    pixel_poses = _pixel_poses(paths[v2.LIDAR_POSE], timestamps, frame_filter) if TOP in config.lasers else {}
    boxes = _boxes(paths[v2.LIDAR_BOX], frame_filter)

    returns = (1, 2) if config.second_return else (1,)
    columns = [v2.TIMESTAMP, v2.LASER] + [c for ret in returns for c in v2.RANGE_IMAGE[ret]]
    lasers = [] if set(config.lasers) == set(LASER_NAMES) else [(v2.LASER, "in", list(config.lasers))]
    lidar = v2.read_component(lidar_path, columns, frame_filter + lasers or None)
    frame_ts = lidar.column(v2.TIMESTAMP).to_numpy(zero_copy_only=False)
    laser_names = np.asarray(lidar.column(v2.LASER).to_numpy(zero_copy_only=False), dtype=np.int64)
    images = {}
    for ret in returns:
        values_col, shape_col = v2.RANGE_IMAGE[ret]
        values, offsets = _list_rows(lidar, values_col)
        images[ret] = (values, offsets, _shapes(lidar, shape_col, lidar_path))
    row_of = {(int(t), int(n)): i for i, (t, n) in enumerate(zip(frame_ts, laser_names))}

    for ts in timestamps:
        ts = int(ts)
        chunks = []
        for laser in sorted(config.lasers):
            row = row_of.get((ts, laser))
            if row is None:
                raise InputError(lidar_path, f"frame {ts} has no range image of laser {laser} ({LASER_NAMES[laser]})")
            cal = calibrations[laser]
            for ret in returns:
                values, offsets, shapes = images[ret]
                what = f"range image return {ret} of laser {laser} ({LASER_NAMES[laser]}) at frame {ts}"
                if ret == 2 and offsets[row + 1] == offsets[row]:
                    continue  # no second return stored for this laser
                image = _image(values, offsets, shapes, row, 4, what, lidar_path)
                chunks.append(_image_points(image, cal, laser, pixel_poses[ts] if laser == TOP else None, poses[ts],
                                            config, what, paths))
        points = np.concatenate(chunks) if chunks else np.zeros((0, 4), dtype=np.float32)
        frame_boxes = boxes.get(ts, _NO_BOXES)
        yield WaymoFrame(segment=segment, timestamp=ts, points=points,
                         sensor_origin=calibrations[TOP].extrinsic[:3, 3].copy(),
                         world_from_vehicle=poses[ts], boxes=frame_boxes.boxes, names=frame_boxes.names,
                         object_ids=frame_boxes.object_ids, num_lidar_points=frame_boxes.num_points,
                         stated_difficulty=frame_boxes.difficulty)


def _image_points(image: np.ndarray, cal: _Calibration, laser: int, pixel_pose: np.ndarray | None,
                  frame_pose: np.ndarray, config: ReaderConfig, what: str, paths: dict[str, Path]) -> np.ndarray:
    height, width = image.shape[:2]
    if cal.values is not None and len(cal.values) != height:
        raise InputError(paths[v2.LIDAR], f"{what} has {height} rows, but laser {laser} has {len(cal.values)} "
                                          f"beam inclinations in {v2.LIDAR_CALIBRATION}/{paths[v2.LIDAR_CALIBRATION].name}")
    incl = beam_inclinations(height, cal.values, cal.minimum, cal.maximum)
    keep = image[..., 3] <= 0 if config.nlz_filter else None
    if pixel_pose is not None and pixel_pose.shape[:2] != (height, width):
        raise InputError(paths[v2.LIDAR_POSE], f"the pixel pose has shape {list(pixel_pose.shape)}, but the {what} "
                                               f"is {height} x {width}")
    xyz, mask = range_image_to_points(image[..., 0], cal.extrinsic, incl, pixel_pose, frame_pose, keep)
    out = np.empty((len(xyz), 4), dtype=np.float32)
    out[:, :3] = xyz
    out[:, 3] = np.tanh(image[..., 1][mask])
    return out


def _vehicle_poses(path: Path, timestamps: np.ndarray, frame_filter: list) -> dict[int, np.ndarray]:
    table = v2.read_component(path, [v2.TIMESTAMP, v2.WORLD_FROM_VEHICLE], frame_filter or None)
    ts = table.column(v2.TIMESTAMP).to_numpy(zero_copy_only=False)
    poses = dict(zip((int(t) for t in ts), _transforms(table, v2.WORLD_FROM_VEHICLE, path)))
    for t in timestamps:
        if int(t) not in poses:
            raise InputError(path, f"no vehicle pose for frame {int(t)}")
    return poses


def _pixel_poses(path: Path, timestamps: np.ndarray, frame_filter: list) -> dict[int, np.ndarray]:
    values_col, shape_col = v2.PIXEL_POSE
    table = v2.read_component(path, [v2.TIMESTAMP, v2.LASER, values_col, shape_col], frame_filter or None)
    table = table.filter(pc.equal(table.column(v2.LASER), TOP))  # the released files hold TOP rows only
    ts = table.column(v2.TIMESTAMP).to_numpy(zero_copy_only=False)
    values, offsets = _list_rows(table, values_col)
    shapes = _shapes(table, shape_col, path)
    out = {}
    for row, t in enumerate(ts):
        out[int(t)] = _image(values, offsets, shapes, row, 6, f"TOP pixel pose at frame {int(t)}", path)
    for t in timestamps:
        if int(t) not in out:
            raise InputError(path, f"no TOP pixel pose for frame {int(t)}")
    return out


@dataclass(frozen=True)
class _FrameBoxes:
    boxes: np.ndarray
    names: tuple[str, ...]
    object_ids: tuple[str, ...]
    num_points: np.ndarray
    difficulty: np.ndarray


_NO_BOXES = _FrameBoxes(np.zeros((0, 7)), (), (), np.zeros(0, np.int64), np.zeros(0, np.int8))


def _boxes(path: Path, frame_filter: list) -> dict[int, _FrameBoxes]:
    columns = [v2.TIMESTAMP, v2.OBJECT_ID, *v2.BOX_CENTER, *v2.BOX_SIZE, v2.BOX_HEADING, v2.BOX_TYPE,
               v2.BOX_NUM_POINTS, v2.BOX_DIFFICULTY]
    table = v2.read_component(path, columns, frame_filter + [(v2.BOX_TYPE, "in", sorted(WAYMO_TYPE_NAMES))])

    def num(column: str, dtype) -> np.ndarray:
        return np.asarray(table.column(column).fill_null(0).to_numpy(zero_copy_only=False), dtype=dtype)

    ts = num(v2.TIMESTAMP, np.int64)
    boxes = _finite_rows(np.stack([num(c, np.float64) for c in (*v2.BOX_CENTER, *v2.BOX_SIZE, v2.BOX_HEADING)],
                                  axis=1), path, "the box")
    flat = np.flatnonzero((boxes[:, 3:6] <= 0).any(axis=1))
    if len(flat):
        raise InputError(path, f"the box of row {int(flat[0])} has a size <= 0: {boxes[flat[0], 3:6].tolist()}")
    boxes[:, 6] = wrap_angle(boxes[:, 6])
    types = num(v2.BOX_TYPE, np.int64)
    ids = table.column(v2.OBJECT_ID).to_pylist()
    npts = num(v2.BOX_NUM_POINTS, np.int64)
    difficulty = num(v2.BOX_DIFFICULTY, np.int8)
    out = {}
    for t in np.unique(ts):
        rows = np.flatnonzero(ts == t)
        rows = rows[np.argsort(np.asarray([ids[i] for i in rows]), kind="stable")]
        out[int(t)] = _FrameBoxes(boxes[rows], tuple(WAYMO_TYPE_NAMES[int(types[i])] for i in rows),
                                  tuple(ids[i] for i in rows), npts[rows], difficulty[rows])
    return out
