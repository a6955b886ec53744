"""Synthetic Waymo v2 roots (`btc-prep synth --format waymo`): ray-cast segments in the real v2 layout.

Each segment is one static scene (btc_prep.synth_scene, placed all around the vehicle) that a moving vehicle
scans with the five lidars of a Waymo car: TOP with the 64 measured beam inclinations of a released frame, and
the four short-range lidars. The rays are cast by btc_prep.synth's numba kernel, from the sensor's position
at each pixel's time for TOP (the per-pixel pose the reader undoes), and encoded with
range_image.points_to_range_image. docs/waymo.md, "Synthetic v2 roots", lists the sources of every number.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numba
import numpy as np
import pyarrow as pa

from ..errors import InputError
from ..geometry import points_in_boxes, wrap_angle
from ..parquet_io import write_table
from ..runtime import OutputStage, map_frames
from ..synth import OWNER_NONE, SYNTH_MARKER, _cast_kernel, frame_key
from ..synth_scene import F_COS, F_SIN, F_SX, F_SY, F_TYPE, F_X, F_Y, F_YAW, F_Z, PRIM_BOX, SceneObject, \
    SynthConfig, sample_scene
from . import v2
from .range_image import beam_inclinations, column_azimuths, points_to_range_image

# TOP's calibration in segment 1024360143612057520_3580_000_3600_000, the frame of waymo-open-dataset
# `src/waymo_open_dataset/utils/testdata/pvps_data_one_frame.tfrecord` (context.laser_calibrations, name 1):
# beam_inclinations in radians, lowest beam first, and the extrinsic's translation (m) and yaw (rad).
TOP_INCLINATIONS = np.array([
    -0.3062496301683044, -0.29516893681303036, -0.28449344065521887, -0.2738296176840642,
    -0.26313358188635294, -0.25372659188569746, -0.2440640640990024, -0.2345344897853754,
    -0.225296834730498, -0.21580022272035237, -0.20634880274115197, -0.19778418616273097,
    -0.18901440446153273, -0.18097437867597632, -0.17253043625263098, -0.1644357579306479,
    -0.15633346596078224, -0.1487457268120973, -0.14105385093618628, -0.13343975875184566,
    -0.12650199856453948, -0.11947037211004607, -0.11270063862125146, -0.1063099263181444,
    -0.09975420854649997, -0.09356426735422207, -0.08768368105944369, -0.08170518141526317,
    -0.07619334777022346, -0.07100080722501634, -0.06581034306492084, -0.0604799188917613,
    -0.05600400918923287, -0.05105926130557581, -0.046572362230800524, -0.04254147875366732,
    -0.03821293431478101, -0.034294609174740254, -0.03066653441035938, -0.02689425708927229,
    -0.023857607169294193, -0.020745472812761845, -0.01779799770194912, -0.014747666226994971,
    -0.011916447844428468, -0.0088217165929656, -0.00596922589343496, -0.0033035380142032444,
    -0.00020284092259315045, 0.0028732110061144844, 0.0055878271187523865, 0.008436397490958703,
    0.01131329618399568, 0.014139782550373736, 0.017302758221248382, 0.020302563899257553,
    0.023075982893805413, 0.02607291412428836, 0.02880215294252597, 0.031781309964403315,
    0.03471180364289794, 0.03770246734582772, 0.04051627836095428, 0.04368278080575827,
])
TOP_INCLINATION_RANGE = (-0.31178997684594145, 0.045266032028160264)


@dataclass(frozen=True)
class Lidar:
    """One lidar of the rig: its extrinsic (a yaw and a translation in the vehicle frame), range image size."""

    name: int
    yaw: float
    translation: tuple[float, float, float]
    height: int
    width: int
    max_range: float
    inclination_range: tuple[float, float]
    inclinations: np.ndarray | None = field(default=None, compare=False)
    half_fov: float = math.pi  # horizontal: columns beyond it are blocked by the vehicle body

    def extrinsic(self) -> np.ndarray:
        ext = np.eye(4)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        ext[:2, :2] = [[c, -s], [s, c]]
        ext[:3, 3] = self.translation
        return ext

    def row_inclinations(self) -> np.ndarray:
        return beam_inclinations(self.height, self.inclinations, *self.inclination_range)


# Translations and yaws (atan2(R10, R00)) of the same frame's five extrinsics; the sub-degree roll and pitch
# are left out because the caster's ground plane is level in every sensor frame. Range image sizes:
# v2/perception/compat_v1/lidar_test.py; ranges 75 m and 20 m, short-range inclinations -90..30 deg: the
# dataset paper (Sun et al., CVPR 2020, Table 2) and the same calibrations' min / max.
_SHORT = (-math.pi / 2, math.pi / 6)
LIDARS = (
    Lidar(1, math.atan2(0.5309246555731615, -0.8474174306637593), (1.43, 0.0, 2.184), 64, 2650, 75.0,
          TOP_INCLINATION_RANGE, TOP_INCLINATIONS),
    Lidar(2, math.atan2(-0.004932529814268788, 0.9997523663719984), (4.07, 0.0, 0.689), 200, 600, 20.0, _SHORT,
          half_fov=math.pi / 2),
    Lidar(3, math.atan2(0.9995050096640437, 0.021488981694881004), (3.245, 1.025, 0.979), 200, 600, 20.0, _SHORT,
          half_fov=math.pi / 2),
    Lidar(4, math.atan2(-0.9989653676493501, -0.03861769555452071), (3.245, -1.025, 0.979), 200, 600, 20.0,
          _SHORT, half_fov=math.pi / 2),
    Lidar(5, math.atan2(0.028461949883804866, -0.9992289517496568), (-1.155, 0.0, 0.464), 200, 600, 20.0,
          _SHORT, half_fov=math.pi / 2),
)
TOP = LIDARS[0]

# synth class -> [LiDARBoxComponent].type (v2/perception/box.py BoxType); poles are labelled as signs (3), a
# type the reader drops.
BOX_TYPES = {"Car": 1, "Pedestrian": 2, "Cyclist": 4, "pole": 3}
SWEEP_SECONDS = 0.1  # one TOP revolution; frames are 10 Hz
_SHORT_BLOCKS = 12  # azimuth blocks of a short-range lidar's seen columns, for culling only


def _scene_config() -> SynthConfig:
    # Objects all around (in_view_fraction 0: uniform over the 360 deg view) on the ground below TOP.
    return SynthConfig(fov_deg=360.0, in_view_fraction=0.0, sensor_height=TOP.translation[2], max_range=TOP.max_range)


@dataclass(frozen=True)
class WaymoSynthConfig:
    """Parameters of a synthetic v2 root. The scene model (objects, noise, dropout) is `scene`'s."""

    seed: int = 0
    training_segments: int = 2
    validation_segments: int = 1
    frames: int = 4  # per segment, 10 Hz
    speed: float = 8.0  # m/s, along the heading
    yaw_rate: float = 0.2  # rad/s
    pose_blocks: int = 50  # TOP's columns are cast in this many blocks, each at its own pixel pose
    second_return_fraction: float = 0.05  # of object returns, a second one 0.3-3 m behind the first
    hard_fraction: float = 0.15  # of boxes with more than 5 points, stated difficulty_level.detection 2
    scene: SynthConfig = field(default_factory=_scene_config)

    def __post_init__(self) -> None:
        if self.training_segments < 0 or self.validation_segments < 0 or self.frames < 1:
            raise InputError("synth", "segment counts must be >= 0 and frames per segment >= 1")
        if not 1 <= self.pose_blocks <= TOP.width:
            raise InputError("synth", f"pose_blocks must be in [1, {TOP.width}], got {self.pose_blocks}")

    def segment_tasks(self) -> list[tuple[str, int]]:
        return ([("training", i) for i in range(self.training_segments)]
                + [("validation", i) for i in range(self.validation_segments)])


def _digest(*parts) -> bytes:
    return hashlib.blake2b("/".join(str(p) for p in parts).encode(), digest_size=16).digest()


def segment_name(seed: int, split: str, index: int) -> str:
    """A context name shaped like the released ones (NUMBER_START_000_END_000)."""
    number = int.from_bytes(_digest("segment", seed, split, index)[:8], "big") % 10**19
    return f"{number:019d}_{1000 + 20 * index}_000_{1020 + 20 * index}_000"


# ------------------------------------------------------------------------------------------------ motion
@dataclass(frozen=True)
class _Motion:
    """The vehicle's world pose over time: constant speed and yaw rate on a level world plane z = z0."""

    x0: float
    y0: float
    z0: float
    yaw0: float
    speed: float
    yaw_rate: float

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, yaw) at times t (s)."""
        t = np.asarray(t, dtype=np.float64)
        mid = self.yaw0 + self.yaw_rate * t / 2
        return self.x0 + self.speed * t * np.cos(mid), self.y0 + self.speed * t * np.sin(mid), \
            self.yaw0 + self.yaw_rate * t

    def matrix(self, t: float) -> np.ndarray:
        x, y, yaw = (float(v) for v in self.at(np.array(t)))
        m = np.eye(4)
        m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        m[:3, 3] = (x, y, self.z0)
        return m


def _move(prims: np.ndarray, yaw: float, shift: np.ndarray) -> np.ndarray:
    """Primitives rotated by `yaw` about +z, then shifted (boxes stay upright, cylinders vertical)."""
    out = prims.copy()
    c, s = math.cos(yaw), math.sin(yaw)
    out[:, F_X] = c * prims[:, F_X] - s * prims[:, F_Y] + shift[0]
    out[:, F_Y] = s * prims[:, F_X] + c * prims[:, F_Y] + shift[1]
    out[:, F_Z] = prims[:, F_Z] + shift[2]
    out[:, F_YAW] = prims[:, F_YAW] + yaw
    out[:, F_COS] = np.cos(out[:, F_YAW])
    out[:, F_SIN] = np.sin(out[:, F_YAW])
    return out


def _move_boxes(boxes: np.ndarray, yaw: float, shift: np.ndarray) -> np.ndarray:
    out = boxes.copy()
    c, s = math.cos(yaw), math.sin(yaw)
    out[:, 0] = c * boxes[:, 0] - s * boxes[:, 1] + shift[0]
    out[:, 1] = s * boxes[:, 0] + c * boxes[:, 1] + shift[1]
    out[:, 2] = boxes[:, 2] + shift[2]
    out[:, 6] = wrap_angle(boxes[:, 6] + yaw)
    return out


# ------------------------------------------------------------------------------------------------ casting
@dataclass
class _Scene:
    prims: np.ndarray  # world frame
    owner: np.ndarray  # entity index per primitive: labelled objects, then occluders
    n_labelled: int
    nlz_owner: int  # the entity whose returns are flagged as in a no-label zone, -1 for none


def _cull(prims: np.ndarray, az: np.ndarray, max_range: float) -> np.ndarray:
    """Indices of primitives (sensor frame) whose BEV bounding circle may meet a ray of azimuth `az` (a block
    of neighbouring azimuths) within max_range."""
    x, y = prims[:, F_X], prims[:, F_Y]
    radius = np.where(prims[:, F_TYPE] == PRIM_BOX, np.hypot(prims[:, F_SX], prims[:, F_SY]) / 2, prims[:, F_SX] / 2)
    d = np.hypot(x, y)
    half = np.arcsin(np.clip(radius / np.maximum(d, 1e-9), 0.0, 1.0))
    centre = math.atan2(np.sin(az).sum(), np.cos(az).sum())
    span = np.abs((az - centre + np.pi) % (2 * np.pi) - np.pi).max()
    gap = np.abs((np.arctan2(y, x) - centre + np.pi) % (2 * np.pi) - np.pi)
    # A little slack for the rays' spread between column centres.
    return np.flatnonzero((d - radius <= max_range) & ((d <= radius) | (gap <= half + span + 1e-2)))


def _cast(scene: _Scene, config: SynthConfig, lidar: Lidar, sensor_from_world_yaw: float,
          sensor_from_world_shift: np.ndarray, elev: np.ndarray, az: np.ndarray, key: int
          ) -> tuple[np.ndarray, np.ndarray]:
    """Cast rows x columns rays from the sensor: ((H, C, 4) sensor-frame points + intensity, (H, C) owners)."""
    prims = _move(scene.prims, sensor_from_world_yaw, sensor_from_world_shift)
    keep = _cull(prims, az, lidar.max_range)
    prims = np.ascontiguousarray(prims[keep])
    owner = np.ascontiguousarray(scene.owner[keep])
    n_cols = len(az)
    # Every column tests every kept primitive: culling by azimuth already happened above, per block.
    col_ptr = np.arange(n_cols + 1, dtype=np.int64) * len(prims)
    col_idx = np.tile(np.arange(len(prims), dtype=np.int32), n_cols)
    params = np.array([
        -lidar.translation[2], lidar.max_range, config.range_noise_std, config.range_noise_clip,
        config.random_dropout, math.radians(config.grazing_start_deg), config.grazing_dropout_max,
        config.ground_reflectance, config.intensity_noise_std,
    ])
    out_points = np.zeros((len(elev), n_cols, 4), dtype=np.float32)
    out_owner = np.empty((len(elev), n_cols), dtype=np.int32)
    alone = np.zeros((len(elev), max(scene.n_labelled, 1)), dtype=np.int64)
    _cast_kernel(np.ascontiguousarray(elev), np.ascontiguousarray(az), prims, owner, scene.n_labelled, col_ptr,
                 col_idx, params, np.uint64(key), out_points, out_owner, alone)
    return out_points, out_owner


@dataclass
class _LaserScan:
    image1: np.ndarray  # (H, W, 4) float32
    image2: np.ndarray
    pixel_pose: np.ndarray | None  # (H, W, 6) float32, TOP only
    truth: list[np.ndarray]  # per return, (N, 4) float64: the cast points in the vehicle frame at the frame's
    # time (exact poses, no float32 storage), with the caster's intensity, in the reader's pixel order


def _scan(scene: _Scene, config: WaymoSynthConfig, lidar: Lidar, motion: _Motion, t_frame: float, key: int,
          rng: np.random.Generator, vehicle_from_world: np.ndarray) -> _LaserScan:
    elev = lidar.row_inclinations()
    azimuths = column_azimuths(lidar.width, lidar.extrinsic())
    # Only the columns the sensor sees (the vehicle body blocks the rest), in blocks small enough that culling
    # by azimuth leaves few primitives per block; each TOP block is cast at its own time and pose.
    sensor_az = (azimuths + np.pi) % (2 * np.pi) - np.pi
    seen = np.flatnonzero(np.abs(sensor_az) <= lidar.half_fov)
    if lidar.name == TOP.name:
        blocks = np.array_split(seen, config.pose_blocks)  # consecutive columns: consecutive times
    else:
        blocks = np.array_split(seen[np.argsort(sensor_az[seen], kind="stable")], _SHORT_BLOCKS)
    sensor = np.zeros((lidar.height, lidar.width, 4), dtype=np.float32)
    owner = np.full((lidar.height, lidar.width), OWNER_NONE, dtype=np.int32)
    pixel_pose = np.zeros((lidar.width, 6))
    for b, block in enumerate(blocks):
        # TOP's columns are scanned over one revolution centred on the frame time; the others at the frame time.
        t = t_frame + ((block.mean() + 0.5) / lidar.width - 0.5) * SWEEP_SECONDS if lidar.name == TOP.name else t_frame
        x, y, yaw = (float(v) for v in motion.at(np.array(t)))
        pixel_pose[block] = (0.0, 0.0, yaw, x, y, motion.z0)
        sensor_yaw = yaw + lidar.yaw
        c, s = math.cos(yaw), math.sin(yaw)
        tx, ty, tz = lidar.translation
        position = np.array([x + c * tx - s * ty, y + s * tx + c * ty, motion.z0 + tz])
        cs, ss = math.cos(-sensor_yaw), math.sin(-sensor_yaw)
        shift = -np.array([cs * position[0] - ss * position[1], ss * position[0] + cs * position[1], position[2]])
        sensor[:, block], owner[:, block] = _cast(scene, config.scene, lidar, -sensor_yaw, shift, elev,
                                                  sensor_az[block], frame_key(key, b))
    hit = owner != OWNER_NONE
    rows, cols = np.nonzero(hit)
    xyz = sensor[rows, cols, :3].astype(np.float64)
    # Raw intensities are unbounded in the dataset; atanh makes the reader's tanh give back the caster's value.
    raw = np.arctanh(np.clip(sensor[rows, cols, 3].astype(np.float64), 0.0, 0.995))
    nlz = np.where(owner[rows, cols] == scene.nlz_owner, 1.0, -1.0) if scene.nlz_owner >= 0 else -np.ones(len(rows))
    features = np.stack([raw, np.zeros(len(rows)), nlz], axis=1)
    extrinsic = lidar.extrinsic()
    vehicle = xyz @ extrinsic[:3, :3].T + extrinsic[:3, 3]  # the vehicle frame at each pixel's time
    image1, _, _ = points_to_range_image(vehicle, extrinsic, elev, lidar.width, features)
    # Second returns: behind a fraction of the object returns, farther along the same ray, weaker.
    second = (owner[rows, cols] >= 0) & (rng.random(len(rows)) < config.second_return_fraction)
    factor = 1.0 + rng.uniform(0.3, 3.0, size=int(second.sum())) / np.linalg.norm(xyz[second], axis=1)
    vehicle2 = (xyz[second] * factor[:, None]) @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    features2 = features[second] * np.array([0.5, 1.0, 1.0])
    image2, _, _ = points_to_range_image(vehicle2, extrinsic, elev, lidar.width, features2)
    pose = np.broadcast_to(pixel_pose[None], (lidar.height, lidar.width, 6)) if lidar.name == TOP.name else None
    # The truth: vehicle at pixel time -> world (the pose each block was cast from) -> vehicle at frame time.
    frame_from_pixel = vehicle_from_world @ _pose_matrices(pixel_pose)  # per column
    truth1 = _transform_points(frame_from_pixel, cols, vehicle)
    truth2 = _transform_points(frame_from_pixel, cols[second], vehicle2)
    intensity = np.tanh(raw)
    truth = [np.column_stack([truth1, intensity]), np.column_stack([truth2, np.tanh(features2[:, 0])])]
    return _LaserScan(image1.astype(np.float32), image2.astype(np.float32),
                      None if pose is None else pose.astype(np.float32), truth)


def _transform_points(matrices: np.ndarray, index: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) matrices[index[n]] applied to points[n]."""
    m = matrices[index]
    return np.stack([m[:, i, 0] * points[:, 0] + m[:, i, 1] * points[:, 1] + m[:, i, 2] * points[:, 2] + m[:, i, 3]
                     for i in range(3)], axis=1)


def _pose_matrices(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) world_from_vehicle of (N, 6) level poses (roll = pitch = 0, yaw, x, y, z)."""
    out = np.zeros((len(poses), 4, 4))
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    out[:, 2, 2] = out[:, 3, 3] = 1.0
    out[:, :3, 3] = poses[:, 3:6]
    return out


# ------------------------------------------------------------------------------------------------ tables
def _list_column(images: list[np.ndarray], dtype) -> tuple[pa.Array, pa.Array]:
    """(values, shape) columns of range images; rows with no image are null."""
    present = [im for im in images if im is not None]
    lengths = np.array([0 if im is None else im.size for im in images], dtype=np.int64)
    offsets = np.zeros(len(images) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    flat = np.concatenate([im.ravel() for im in present]).astype(dtype) if present else np.zeros(0, dtype)
    mask = pa.array([im is None for im in images])
    values = pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat), mask=mask)
    shapes = np.array([(0, 0, 0) if im is None else im.shape for im in images], dtype=np.int32).ravel()
    shape = pa.FixedSizeListArray.from_arrays(pa.array(shapes), 3, mask=mask)
    return values, shape


def _transform_column(matrices: list[np.ndarray]) -> pa.Array:
    flat = np.concatenate([np.asarray(m, dtype=np.float64).ravel() for m in matrices]) if matrices else np.zeros(0)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), 16)


def _ids(seed: int, split: str, segment: int, count: int) -> list[str]:
    """laser_object_id strings shaped like the released ones (22 URL-safe base64 characters)."""
    return [base64.urlsafe_b64encode(_digest("object", seed, split, segment, j)).decode()[:22] for j in range(count)]


@dataclass
class SegmentStats:
    frames: int = 0
    points: int = 0
    boxes: dict[str, int] = field(default_factory=dict)


def _build_scene(config: WaymoSynthConfig, rng: np.random.Generator, motion: _Motion
                 ) -> tuple[_Scene, list[SceneObject]]:
    """The segment's scene in the world frame, and its labelled objects (with world boxes)."""
    objects, occluders = sample_scene(config.scene, rng)
    entities = list(objects) + list(occluders)
    tables = [e.primitives for e in entities]
    prims = np.concatenate(tables) if tables else np.zeros((0, 13))
    owner = np.repeat(np.arange(len(entities), dtype=np.int32), [len(t) for t in tables]).astype(np.int32)
    # The sampled frame has its origin at TOP above the vehicle frame's origin, its ground at -TOP height.
    top = np.array(TOP.translation)
    world0 = motion.matrix(0.0)
    yaw0 = math.atan2(world0[1, 0], world0[0, 0])
    shift = world0[:3, :3] @ top + world0[:3, 3]
    prims = _move(prims, yaw0, shift)
    labelled = [SceneObject(o.kind, _move_boxes(o.box[None], yaw0, shift)[0], o.primitives) for o in objects]
    poles = [SceneObject(o.kind, _move_boxes(o.box[None], yaw0, shift)[0], o.primitives)
             for o in occluders if o.kind == "pole"]
    # One non-pole occluder (a wall or a bush) stands in a no-label zone, when there is one.
    nlz = next((len(objects) + i for i, o in enumerate(occluders) if o.kind != "pole"), -1)
    return _Scene(np.ascontiguousarray(prims), owner, len(objects), nlz), labelled + poles


@dataclass
class SynthSegment:
    """One generated segment: its tables by component tag, and per frame the exact points (for tests)."""

    split: str
    name: str
    tables: dict[str, pa.Table]
    truth: dict[int, np.ndarray]  # timestamp -> (N, 4): lasers 1..5, return 1 then 2, the reader's order
    truth_nlz: dict[int, np.ndarray]  # timestamp -> (N,) bool: the point is flagged in a no-label zone
    stats: SegmentStats


def generate_segment(config: WaymoSynthConfig, split: str, index: int) -> SynthSegment:
    """Segment `index` of `split` (a pure function of the arguments)."""
    name = segment_name(config.seed, split, index)
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 0 if split == "training" else 1, index]))
    motion = _Motion(float(rng.uniform(-3000, 3000)), float(rng.uniform(-3000, 3000)), float(rng.uniform(-50, 50)),
                     float(rng.uniform(-math.pi, math.pi)), config.speed, config.yaw_rate)
    scene, labelled = _build_scene(config, rng, motion)
    world_boxes = np.array([o.box for o in labelled]).reshape(-1, 7)
    types = np.array([BOX_TYPES[o.kind] for o in labelled], dtype=np.int8)
    ids = _ids(config.seed, split, index, len(labelled))
    hard = rng.random(len(labelled)) < config.hard_fraction
    t0 = 1_500_000_000_000_000 + int.from_bytes(_digest("time", config.seed, split, index)[:6], "big") % 10**14
    timestamps = [t0 + 100_000 * f for f in range(config.frames)]
    key0 = frame_key(config.seed, int.from_bytes(_digest("rays", split, index)[:4], "big"))

    lidar_rows: dict[str, list] = {"ts": [], "laser": [], "r1": [], "r2": []}
    pose_rows: list[np.ndarray] = []
    frame_poses = []
    box_rows: list[tuple] = []
    truth, truth_nlz = {}, {}
    stats = SegmentStats()
    for f, ts in enumerate(timestamps):
        t = f * 0.1
        frame_pose = motion.matrix(t)
        frame_poses.append(frame_pose)
        vehicle_from_world = np.linalg.inv(frame_pose)
        yaw = math.atan2(vehicle_from_world[1, 0], vehicle_from_world[0, 0])
        boxes = _move_boxes(world_boxes, yaw, vehicle_from_world[:3, 3])
        all_points, top_points, nlz_flags = [], [], []
        for lidar in LIDARS:
            scan = _scan(scene, config, lidar, motion, t, frame_key(key0, f * 8 + lidar.name),
                         np.random.default_rng(np.random.SeedSequence([config.seed, index, f, lidar.name])),
                         vehicle_from_world)
            lidar_rows["ts"].append(ts)
            lidar_rows["laser"].append(lidar.name)
            lidar_rows["r1"].append(scan.image1)
            lidar_rows["r2"].append(scan.image2)
            if scan.pixel_pose is not None:
                pose_rows.append(scan.pixel_pose)
            for image, points in zip((scan.image1, scan.image2), scan.truth):
                all_points.append(points)
                nlz_flags.append(image[..., 3][image[..., 0] > 0] > 0)
                if lidar.name == TOP.name:
                    top_points.append(points)
        points = np.concatenate(all_points)
        truth[ts], truth_nlz[ts] = points, np.concatenate(nlz_flags)
        inside = points_in_boxes(points, boxes).sum(axis=0)
        inside_top = points_in_boxes(np.concatenate(top_points), boxes).sum(axis=0)
        stats.frames += 1
        stats.points += len(points)
        for j in range(len(labelled)):
            difficulty = 2 if hard[j] and inside[j] > 5 else 0
            box_rows.append((ts, ids[j], boxes[j], int(types[j]), int(inside[j]), int(inside_top[j]), difficulty))
            kind = labelled[j].kind
            stats.boxes[kind] = stats.boxes.get(kind, 0) + 1

    n = len(lidar_rows["ts"])
    r1_values, r1_shape = _list_column(lidar_rows["r1"], np.float32)
    r2_values, r2_shape = _list_column(lidar_rows["r2"], np.float32)
    tables = {}
    tables[v2.LIDAR] = pa.table({
        v2.SEGMENT: pa.array([name] * n), v2.TIMESTAMP: pa.array(lidar_rows["ts"], pa.int64()),
        v2.LASER: pa.array(lidar_rows["laser"], pa.int8()),
        v2.RANGE_IMAGE[1][0]: r1_values, v2.RANGE_IMAGE[1][1]: r1_shape,
        v2.RANGE_IMAGE[2][0]: r2_values, v2.RANGE_IMAGE[2][1]: r2_shape,
    })
    pose_values, pose_shape = _list_column(pose_rows, np.float32)
    tables[v2.LIDAR_POSE] = pa.table({
        v2.SEGMENT: pa.array([name] * len(pose_rows)), v2.TIMESTAMP: pa.array(timestamps, pa.int64()),
        v2.LASER: pa.array([TOP.name] * len(pose_rows), pa.int8()),
        v2.PIXEL_POSE[0]: pose_values, v2.PIXEL_POSE[1]: pose_shape,
    })
    tables[v2.VEHICLE_POSE] = pa.table({
        v2.SEGMENT: pa.array([name] * len(timestamps)), v2.TIMESTAMP: pa.array(timestamps, pa.int64()),
        v2.WORLD_FROM_VEHICLE: _transform_column(frame_poses),
    })
    incl_values = [None if lidar.inclinations is None else [float(v) for v in lidar.inclinations] for lidar in LIDARS]
    tables[v2.LIDAR_CALIBRATION] = pa.table({
        v2.SEGMENT: pa.array([name] * len(LIDARS)), v2.LASER: pa.array([lidar.name for lidar in LIDARS], pa.int8()),
        v2.EXTRINSIC: _transform_column([lidar.extrinsic() for lidar in LIDARS]),
        v2.INCLINATION_MIN: pa.array([lidar.inclination_range[0] for lidar in LIDARS], pa.float64()),
        v2.INCLINATION_MAX: pa.array([lidar.inclination_range[1] for lidar in LIDARS], pa.float64()),
        v2.INCLINATION_VALUES: pa.array(incl_values, pa.list_(pa.float64())),
    })
    boxes_arr = np.array([row[2] for row in box_rows]).reshape(-1, 7)
    tables[v2.LIDAR_BOX] = pa.table({
        v2.SEGMENT: pa.array([name] * len(box_rows)), v2.TIMESTAMP: pa.array([r[0] for r in box_rows], pa.int64()),
        v2.OBJECT_ID: pa.array([r[1] for r in box_rows], pa.string()),
        **{col: pa.array(boxes_arr[:, k], pa.float64()) for k, col in enumerate((*v2.BOX_CENTER, *v2.BOX_SIZE,
                                                                               v2.BOX_HEADING))},
        v2.BOX_TYPE: pa.array([r[3] for r in box_rows], pa.int8()),
        v2.BOX_NUM_POINTS: pa.array([r[4] for r in box_rows], pa.int64()),
        v2.BOX_NUM_TOP_POINTS: pa.array([r[5] for r in box_rows], pa.int64()),
        v2.BOX_DIFFICULTY: pa.array([r[6] for r in box_rows], pa.int8()),
        v2.BOX_TRACKING_DIFFICULTY: pa.array([r[6] for r in box_rows], pa.int8()),
    })
    return SynthSegment(split, name, tables, truth, truth_nlz, stats)


def _write_segment(stage_root: Path, config: WaymoSynthConfig, split: str, index: int) -> SegmentStats:
    segment = generate_segment(config, split, index)
    layout = v2.WaymoLayout(stage_root)
    for component, table in segment.tables.items():
        _write(layout.path(split, component, segment.name), table)
    return segment.stats


def _write(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_table(table, path)


def _worker_task(args: tuple[Path, WaymoSynthConfig, str, int]) -> SegmentStats:
    return _write_segment(*args)


@dataclass
class WaymoSynthSummary:
    root: Path
    segments: dict[str, int]
    frames: int
    points: int
    boxes: dict[str, int]
    seconds: float

    def format(self) -> str:
        per_class = ", ".join(f"{k} {v}" for k, v in sorted(self.boxes.items())) or "none"
        splits = ", ".join(f"{v} {k}" for k, v in self.segments.items())
        return (f"{sum(self.segments.values())} segments ({splits}), {self.frames} frames in {self.root}\n"
                f"points: {self.points} ({self.points / max(self.frames, 1):.0f} per frame, all lidars, both returns)\n"
                f"boxes: {per_class}\n{self.seconds:.1f} s")


MARKER_FORMAT = "waymo-v2"


def write_waymo_root(root: str | Path, config: WaymoSynthConfig = WaymoSynthConfig(), workers: int = 1,
                     progress: bool = False) -> WaymoSynthSummary:
    """Write a synthetic v2 root: ROOT/{training,validation}/{lidar,lidar_box,lidar_calibration,lidar_pose,
    vehicle_pose}/CONTEXT.parquet and ROOT/synth.json.

    Same config -> same bytes, whatever `workers`. The files appear together (OutputStage). A non-empty ROOT
    that this command did not write (no synth.json of a Waymo root) is refused; segment files an earlier run
    wrote and this one does not are removed after the commit, so the root holds exactly this config's segments.
    """
    root = Path(root)
    marker = root / SYNTH_MARKER
    previous: list[str] = []
    if root.is_dir() and any(root.iterdir()):
        meta = _read_marker(marker)
        if meta is None:
            raise InputError(root, f"holds files that btc-prep synth --format waymo did not write (no Waymo "
                                   f"{SYNTH_MARKER}); refusing to write over them, choose a new or empty --out")
        previous = list(meta.get("files", []))
    t0 = time.perf_counter()
    tasks = config.segment_tasks()
    files = sorted(str(Path(split) / component / f"{segment_name(config.seed, split, i)}.parquet")
                   for split, i in tasks for component in v2.COMPONENTS)
    # The caster's kernel is threaded; on cores shared with other work its threads spin (docs/architecture.md),
    # so it runs on one thread here as in map_frames' workers. The output does not depend on it.
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        with OutputStage(root) as stage:
            stats = list(map_frames(_worker_task, [(stage.stage_dir, config, split, i) for split, i in tasks],
                                    workers, desc="synth waymo", progress=progress))
            for rel in files:
                stage.file(root / rel)  # written by the worker at this staged path already
            doc = {"format": MARKER_FORMAT, "config": asdict(config), "files": files}
            stage.file(marker).write_text(json.dumps(doc, sort_keys=True) + "\n")
    finally:
        numba.set_num_threads(threads)
    for rel in sorted(set(previous) - set(files)):
        (root / rel).unlink(missing_ok=True)
    boxes: dict[str, int] = {}
    for s in stats:
        for k, v in s.boxes.items():
            boxes[k] = boxes.get(k, 0) + v
    return WaymoSynthSummary(root, {"training": config.training_segments, "validation": config.validation_segments},
                             sum(s.frames for s in stats), sum(s.points for s in stats), boxes,
                             time.perf_counter() - t0)


def _read_marker(marker: Path) -> dict | None:
    try:
        meta = json.loads(marker.read_text())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) and meta.get("format") == MARKER_FORMAT else None
