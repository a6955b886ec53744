"""The Waymo Open Dataset v2 layout and column names, written once (docs/waymo.md, "Layout and columns").

A v2 root holds one Parquet file per (split, component, segment): `ROOT/SPLIT/TAG/CONTEXT_NAME.parquet`, where
TAG is the component's tag (waymo-open-dataset `src/waymo_open_dataset/v2/__init__.py`, TAG_BY_COMPONENT) and
the column names are the flattened dataclass fields of `v2/component.py`: `key.*` for keys,
`[ComponentClass].field.subfield` for the rest.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import InputError

# Component tags (v2/__init__.py).
LIDAR = "lidar"
LIDAR_BOX = "lidar_box"
LIDAR_CALIBRATION = "lidar_calibration"
LIDAR_POSE = "lidar_pose"
VEHICLE_POSE = "vehicle_pose"
COMPONENTS = (LIDAR, LIDAR_BOX, LIDAR_CALIBRATION, LIDAR_POSE, VEHICLE_POSE)

# Keys (v2/perception/base.py).
SEGMENT = "key.segment_context_name"
TIMESTAMP = "key.frame_timestamp_micros"
LASER = "key.laser_name"
OBJECT_ID = "key.laser_object_id"


def range_image_columns(component: str, ret: int) -> tuple[str, str]:
    """(values, shape) columns of a RangeImage field (v2/perception/lidar.py): `ret` is 1 or 2."""
    prefix = f"[{component}].range_image_return{ret}"
    return f"{prefix}.values", f"{prefix}.shape"


RANGE_IMAGE = {ret: range_image_columns("LiDARComponent", ret) for ret in (1, 2)}
PIXEL_POSE = range_image_columns("LiDARPoseComponent", 1)  # only the first return has one (lidar.py)

# [LiDARBoxComponent] (v2/perception/box.py, column_types.Box3d): size x, y, z = length, width, height.
_BOX = "[LiDARBoxComponent]"
BOX_CENTER = tuple(f"{_BOX}.box.center.{a}" for a in "xyz")
BOX_SIZE = tuple(f"{_BOX}.box.size.{a}" for a in "xyz")
BOX_HEADING = f"{_BOX}.box.heading"
BOX_TYPE = f"{_BOX}.type"
BOX_NUM_POINTS = f"{_BOX}.num_lidar_points_in_box"
BOX_NUM_TOP_POINTS = f"{_BOX}.num_top_lidar_points_in_box"
BOX_DIFFICULTY = f"{_BOX}.difficulty_level.detection"
BOX_TRACKING_DIFFICULTY = f"{_BOX}.difficulty_level.tracking"

# [LiDARCalibrationComponent] (v2/perception/context.py): keyed by segment and laser, not by frame.
_CAL = "[LiDARCalibrationComponent]"
EXTRINSIC = f"{_CAL}.extrinsic.transform"  # 16 values, row-major (dataset.proto, message Transform)
INCLINATION_MIN = f"{_CAL}.beam_inclination.min"
INCLINATION_MAX = f"{_CAL}.beam_inclination.max"
INCLINATION_VALUES = f"{_CAL}.beam_inclination.values"  # null or empty: uniform between min and max

WORLD_FROM_VEHICLE = "[VehiclePoseComponent].world_from_vehicle.transform"  # v2/perception/pose.py


class WaymoLayout:
    """Paths of a v2 root: `ROOT/SPLIT/TAG/CONTEXT_NAME.parquet`."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def component_dir(self, split: str, component: str) -> Path:
        return self.root / split / component

    def path(self, split: str, component: str, segment: str) -> Path:
        return self.component_dir(split, component) / f"{segment}.parquet"

    def segments(self, split: str, components: tuple[str, ...] = COMPONENTS) -> list[str]:
        """Context names of a split, sorted; each must have a file in every component of `components`.

        The lidar component defines the list. A missing component folder, or a segment missing from one
        component, is an InputError naming the missing path.
        """
        if not (self.root / split).is_dir():
            raise InputError(self.root / split, f"no split folder {split!r} in the Waymo v2 root")
        for component in components:
            if not self.component_dir(split, component).is_dir():
                kitti = (self.root / "ImageSets").is_dir()  # a KITTI root has a `training` folder too
                raise InputError(self.component_dir(split, component),
                                 f"missing component folder (a v2 root needs {', '.join(components)})"
                                 + ("; the data root has ImageSets/, as a KITTI root: build it without "
                                    "--dataset waymo" if kitti else ""))
        names = sorted(p.stem for p in self.component_dir(split, components[0]).glob("*.parquet"))
        if not names:
            raise InputError(self.component_dir(split, components[0]), "holds no segment (no .parquet file)")
        for name in names:
            self.check_segment(split, name, components)
        return names

    def check_segment(self, split: str, segment: str, components: tuple[str, ...] = COMPONENTS) -> None:
        for component in components:
            path = self.path(split, component, segment)
            if not path.is_file():
                raise InputError(path, f"missing: segment {segment} has no {component} file")


def is_v2_root(root: str | Path) -> bool:
    """Whether `root` has a split folder with a lidar component: what the KITTI reader checks to tell that it
    was given a v2 root."""
    return any(p.is_dir() for p in Path(root).glob(f"*/{LIDAR}"))


def read_component(path: Path, columns: list[str], filters: list | None = None) -> pa.Table:
    """Read `columns` of one component file; a missing column or a damaged file is an InputError naming it.

    Page checksums are verified where the writer stored them (our synthetic files; the released files have
    none, for which pyarrow skips the check).
    """
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowInvalid, OSError) as err:
        raise InputError(path, f"not a readable Parquet file ({err})") from None
    missing = [c for c in columns if c not in schema.names]
    if missing:
        raise InputError(path, f"missing column {missing[0]!r}" + (f" (and {len(missing) - 1} more)"
                                                                    if len(missing) > 1 else ""))
    try:
        return pq.read_table(path, columns=columns, filters=filters, page_checksum_verification=True)
    except (pa.ArrowInvalid, OSError) as err:
        raise InputError(path, f"corrupt Parquet file ({err})") from None
