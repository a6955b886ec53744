"""Scene sampling for `btc-prep synth`: the configuration, object builders and random placement.

Every object is a label box (LiDAR frame, resting on the ground plane) plus a few primitives (oriented
boxes, vertical cylinders) that lie inside it. The ground is a plane n . p = d (GroundPlane); without one, it
is level at z = -sensor_height, the scene the Waymo writer uses. The ray caster in btc_prep.synth only sees primitives.
See docs/synth.md for the model and its parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LABELLED_CLASSES = ("Car", "Pedestrian", "Cyclist")
OCCLUDER_KINDS = ("wall", "pole", "bush")

# Primitive table: one float64 row per primitive.
PRIM_BOX, PRIM_CYLINDER = 0, 1
F_TYPE, F_X, F_Y, F_Z, F_SX, F_SY, F_SZ, F_YAW, F_REFL, F_DROP, F_SIDE_DROP, F_COS, F_SIN = range(13)
PRIM_FIELDS = 13


@dataclass(frozen=True)
class SynthConfig:
    """Parameters of the synthetic LiDAR scenes. Lengths in metres, angles in degrees."""

    frames: int = 20  # frames written by write_dataset
    seed: int = 0  # same seed => identical bytes; scene and ray noise derive from (seed, frame)
    train_fraction: float = 0.5  # first frames * train_fraction ids (half up) -> train.txt, the rest val.txt
    # sensor (HDL-64E-like). KittiRig (btc_prep.synth) takes its ground plane and its 64 rings from the real
    # KITTI sample instead of sensor_height and the beam fields; LevelRig and the Waymo writer use them.
    sensor_height: float = 1.73  # LiDAR origin above the level ground plane z = -sensor_height
    n_beams: int = 64
    elevation_max_deg: float = 2.0
    elevation_min_deg: float = -24.8
    beam_layout: str = "hdl64"  # "hdl64": two blocks (upper half to -8.33 deg, lower from -8.83); "linear"
    azimuth_step_deg: float = 0.167  # real KITTI scans: at most ~2150 returns per ring, one every ~0.167 deg
    fov_deg: float = 90.0  # 90: front quarter (x forward, azimuth in [-45, 45) deg); 360: full turn
    max_range: float = 80.0
    # returns
    range_noise_std: float = 0.01  # Gaussian range noise, clipped at +-range_noise_clip
    range_noise_clip: float = 0.03  # also the gap between an object's surfaces and its label box
    random_dropout: float = 0.01  # any return is lost with this probability
    glass_dropout: float = 0.9  # returns from car windows (cabin side faces)
    # Grazing dropout rises quadratically from 0 at grazing_start_deg to grazing_dropout_max at 90 deg;
    # the defaults keep ~87% of ground returns at 40 m and ~81% at 60 m, near what KITTI's rings show.
    grazing_start_deg: float = 84.0
    grazing_dropout_max: float = 0.35
    ground_reflectance: float = 0.25
    intensity_noise_std: float = 0.02
    # scene content: (min, max) counts, inclusive, drawn uniformly per frame
    cars: tuple[int, int] = (3, 9)  # on the road: lane-aligned or (25%) any heading
    parked_cars: tuple[int, int] = (0, 6)  # one row along a roadside, labelled Car
    pedestrians: tuple[int, int] = (0, 5)
    cyclists: tuple[int, int] = (0, 3)
    walls: tuple[int, int] = (0, 3)
    poles: tuple[int, int] = (0, 6)
    bushes: tuple[int, int] = (0, 4)
    distance_range: tuple[float, float] = (5.0, 60.0)  # BEV distance of labelled object centres
    in_view_fraction: float = 0.85  # share of objects placed inside the camera's horizontal FOV
    camera_half_fov_deg: float = 38.0  # a little inside the KITTI camera's ~40 deg half angle
    min_gap: float = 0.3  # BEV clearance between any two footprints
    placement_attempts: int = 30  # rejection-sampling tries per object before it is skipped
    # camera / labels
    image_size: tuple[int, int] = (1242, 375)  # (width, height) of the virtual image_2
    occlusion_thresholds: tuple[float, float] = (0.8, 0.4)  # visible fraction > [0] -> 0, > [1] -> 1, else 2

    def __post_init__(self) -> None:
        if self.fov_deg not in (90.0, 360.0):
            raise ValueError(f"fov_deg must be 90 or 360, got {self.fov_deg}")
        if self.beam_layout not in ("hdl64", "linear"):
            raise ValueError(f"beam_layout must be 'hdl64' or 'linear', got {self.beam_layout!r}")
        if not 0 < self.azimuth_step_deg <= 5:
            raise ValueError(f"azimuth_step_deg must be in (0, 5], got {self.azimuth_step_deg}")
        if self.frames < 0 or not 0 <= self.train_fraction <= 1:
            raise ValueError("frames must be >= 0 and train_fraction in [0, 1]")

    @property
    def label_margin(self) -> float:
        """Gap between an object's surfaces and its label box: noisy returns still fall inside the box."""
        return self.range_noise_clip + 0.005


@dataclass(frozen=True)
class GroundPlane:
    """The ground n . p = offset in the sensor frame; normal is a unit vector with a positive z component."""

    normal: tuple[float, float, float]
    offset: float

    @classmethod
    def level(cls, height: float) -> GroundPlane:
        """z = -height. z_at gives exactly -height, and the caster's intersection is exactly the old z = -h one."""
        return cls((0.0, 0.0, 1.0), -height)

    def z_at(self, x: float, y: float) -> float:
        nx, ny, nz = self.normal
        return (self.offset - nx * x - ny * y) / nz


@dataclass
class SceneObject:
    """A labelled object (Car, Pedestrian, Cyclist) or an occluder (wall, pole, bush).

    box: (7,) LiDAR box (x, y, z centre, l, w, h, yaw) enclosing all primitives; for occluders the box is
    only used for collision avoidance. primitives: (K, PRIM_FIELDS) rows in the LiDAR frame.
    """

    kind: str
    box: np.ndarray
    primitives: np.ndarray

    @property
    def labelled(self) -> bool:
        return self.kind in LABELLED_CLASSES


# ----------------------------------------------------------------------------------------------
# primitives
def _prim(kind: int, centre: tuple[float, float, float], size: tuple[float, float, float], yaw: float,
          reflectance: float, drop: float = 0.0, side_drop: float = 0.0) -> np.ndarray:
    row = np.zeros(PRIM_FIELDS)
    row[F_TYPE] = kind
    row[F_X:F_Z + 1] = centre
    row[F_SX:F_SZ + 1] = size
    row[F_YAW] = yaw
    row[F_REFL] = reflectance
    row[F_DROP] = drop
    row[F_SIDE_DROP] = side_drop
    row[F_COS] = math.cos(yaw)
    row[F_SIN] = math.sin(yaw)
    return row


class _Frame:
    """Places parts given in an object's local frame (x forward, z up from the ground) into the LiDAR frame."""

    def __init__(self, x: float, y: float, yaw: float, ground_z: float):
        self.x, self.y, self.yaw, self.ground_z = x, y, yaw, ground_z
        self.c, self.s = math.cos(yaw), math.sin(yaw)
        self.rows: list[np.ndarray] = []

    def box(self, lx: float, ly: float, z0: float, z1: float, l: float, w: float, reflectance: float,
            drop: float = 0.0, side_drop: float = 0.0) -> None:
        cx = self.x + lx * self.c - ly * self.s
        cy = self.y + lx * self.s + ly * self.c
        self.rows.append(_prim(PRIM_BOX, (cx, cy, self.ground_z + (z0 + z1) / 2), (l, w, z1 - z0), self.yaw,
                               reflectance, drop, side_drop))

    def cylinder(self, lx: float, ly: float, z0: float, z1: float, radius: float, reflectance: float,
                 drop: float = 0.0) -> None:
        cx = self.x + lx * self.c - ly * self.s
        cy = self.y + lx * self.s + ly * self.c
        self.rows.append(_prim(PRIM_CYLINDER, (cx, cy, self.ground_z + (z0 + z1) / 2),
                               (2 * radius, 2 * radius, z1 - z0), 0.0, reflectance, drop))

    def table(self) -> np.ndarray:
        return np.stack(self.rows)


def _label_box(x: float, y: float, yaw: float, l: float, w: float, h: float, ground_z: float) -> np.ndarray:
    return np.array([x, y, ground_z + h / 2, l, w, h, (yaw + math.pi) % (2 * math.pi) - math.pi])


def _ground_z(x: float, y: float, config: SynthConfig, ground: GroundPlane | None) -> float:
    """Height of the ground below (x, y): an object stands upright (about the sensor's z) on the plane there."""
    return (ground or GroundPlane.level(config.sensor_height)).z_at(x, y)


def _object_parts(x: float, y: float, yaw: float, l: float, w: float, h: float, config: SynthConfig,
                  rng: np.random.Generator | None, ground_z: float):
    """What every object builder starts from: a proportion sampler u(lo, hi) (mid value when rng is None),
    the part extent inside the label box's margin, and the object's frame on the ground."""
    def u(lo: float, hi: float) -> float:
        return (lo + hi) / 2 if rng is None else float(rng.uniform(lo, hi))

    m = config.label_margin
    return u, (l - 2 * m, w - 2 * m, h - 2 * m), _Frame(x, y, yaw, ground_z + m)


def make_car(x: float, y: float, yaw: float, l: float = 3.9, w: float = 1.6, h: float = 1.56,
             config: SynthConfig = SynthConfig(), rng: np.random.Generator | None = None,
             ground: GroundPlane | None = None) -> SceneObject:
    """A car: body box on four wheel boxes, a cabin box on top whose side faces are glass.

    The label box (l, w, h) encloses every part with config.label_margin to spare on each side.
    Shape proportions are drawn from rng (fixed mid values when rng is None).
    """
    gz = _ground_z(x, y, config, ground)
    u, (L, W, H), f = _object_parts(x, y, yaw, l, w, h, config, rng, gz)
    paint = u(0.1, 0.5)
    wheel_r = min(u(0.28, 0.34), 0.25 * H)
    clearance = u(0.15, 0.22) * H / 1.5
    belt = H * u(0.5, 0.6)  # body top, where the windows start
    f.box(0.0, 0.0, clearance, belt, L, W, paint)
    axle = L / 2 - wheel_r - u(0.35, 0.6)
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            f.box(sx * axle, sy * (W / 2 - 0.11), 0.0, 2 * wheel_r, 2 * wheel_r, 0.22, 0.05)
    cabin_l = L * u(0.45, 0.6)
    cabin_x = min(L * u(-0.12, 0.02), L / 2 - cabin_l / 2)
    f.box(cabin_x, 0.0, belt, H, cabin_l, W * u(0.84, 0.92), paint, side_drop=config.glass_dropout)
    return SceneObject("Car", _label_box(x, y, yaw, l, w, h, gz), f.table())


def make_pedestrian(x: float, y: float, yaw: float, l: float = 0.8, w: float = 0.6, h: float = 1.75,
                    config: SynthConfig = SynthConfig(), rng: np.random.Generator | None = None,
                    ground: GroundPlane | None = None) -> SceneObject:
    """A pedestrian: two leg cylinders (in stride along the heading), a torso box and a head cylinder."""
    gz = _ground_z(x, y, config, ground)
    u, (L, W, H), f = _object_parts(x, y, yaw, l, w, h, config, rng, gz)
    cloth = u(0.1, 0.5)
    leg_r = min(0.085, L / 4, W / 4)
    hip, shoulder = 0.47 * H, 0.82 * H
    stride = (L / 2 - leg_r) * u(0.3, 1.0)
    for sx, sy in ((1.0, 1.0), (-1.0, -1.0)):
        f.cylinder(sx * stride, sy * (W / 2 - leg_r) * 0.45, 0.0, hip, leg_r, cloth)
    f.box(0.0, 0.0, hip, shoulder, min(L, u(0.22, 0.3)), W * u(0.75, 0.95), cloth)
    f.cylinder(0.0, 0.0, shoulder, H, min(0.1, W / 2, L / 2), 0.3)
    return SceneObject("Pedestrian", _label_box(x, y, yaw, l, w, h, gz), f.table())


def make_cyclist(x: float, y: float, yaw: float, l: float = 1.76, w: float = 0.6, h: float = 1.73,
                 config: SynthConfig = SynthConfig(), rng: np.random.Generator | None = None,
                 ground: GroundPlane | None = None) -> SceneObject:
    """A cyclist: two thin wheel boxes, a frame bar and handlebar, and a rider (legs, torso, head)."""
    gz = _ground_z(x, y, config, ground)
    u, (L, W, H), f = _object_parts(x, y, yaw, l, w, h, config, rng, gz)
    metal, cloth = u(0.3, 0.6), u(0.1, 0.5)
    wheel = min(0.68, 0.4 * H, L / 2.2)
    for sx in (-1.0, 1.0):
        f.box(sx * (L - wheel) / 2, 0.0, 0.0, wheel, wheel, 0.05, 0.05)
    f.box(0.0, 0.0, 0.55 * wheel, 0.55 * wheel + 0.08, L - 2 * wheel, 0.05, metal)
    f.box((L - wheel) / 2 - 0.05, 0.0, 0.58 * H - 0.04, 0.58 * H, 0.06, W, metal)
    rider_w = min(0.4, W)
    f.box(-0.08 * L, 0.0, 0.3 * H, 0.55 * H, 0.3, min(0.3, W), cloth)
    f.box(-0.04 * L, 0.0, 0.55 * H, 0.87 * H, 0.4, rider_w, cloth)
    f.cylinder(0.02 * L, 0.0, 0.87 * H, H, 0.1, 0.3)
    return SceneObject("Cyclist", _label_box(x, y, yaw, l, w, h, gz), f.table())


def make_wall(x: float, y: float, yaw: float, length: float, thickness: float = 0.3, height: float = 2.0,
              config: SynthConfig = SynthConfig(), reflectance: float = 0.4,
              ground: GroundPlane | None = None) -> SceneObject:
    gz = _ground_z(x, y, config, ground)
    f = _Frame(x, y, yaw, gz)
    f.box(0.0, 0.0, 0.0, height, length, thickness, reflectance)
    return SceneObject("wall", _label_box(x, y, yaw, length, thickness, height, gz), f.table())


def make_pole(x: float, y: float, radius: float = 0.1, height: float = 5.0,
              config: SynthConfig = SynthConfig(), reflectance: float = 0.5,
              ground: GroundPlane | None = None) -> SceneObject:
    gz = _ground_z(x, y, config, ground)
    f = _Frame(x, y, 0.0, gz)
    f.cylinder(0.0, 0.0, 0.0, height, radius, reflectance)
    d = 2 * radius
    return SceneObject("pole", _label_box(x, y, 0.0, d, d, height, gz), f.table())


def make_bush(x: float, y: float, radius: float = 0.8, height: float = 1.0,
              config: SynthConfig = SynthConfig(), reflectance: float = 0.15, porosity: float = 0.35,
              ground: GroundPlane | None = None) -> SceneObject:
    """A bush: a vertical cylinder whose returns drop with `porosity` (gaps in the foliage)."""
    gz = _ground_z(x, y, config, ground)
    f = _Frame(x, y, 0.0, gz)
    f.cylinder(0.0, 0.0, 0.0, height, radius, reflectance, drop=porosity)
    d = 2 * radius
    return SceneObject("bush", _label_box(x, y, 0.0, d, d, height, gz), f.table())


# ----------------------------------------------------------------------------------------------
# placement
def _footprint(box: np.ndarray, pad: float) -> np.ndarray:
    """(4, 2) BEV corners of a box grown by pad on each side."""
    hl, hw = box[3] / 2 + pad, box[4] / 2 + pad
    c, s = math.cos(box[6]), math.sin(box[6])
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return local @ np.array([[c, s], [-s, c]]) + box[:2]


def footprints_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex (4, 2) BEV quadrilaterals (touching counts as overlap)."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _distance_to_origin(box: np.ndarray) -> float:
    """BEV distance from the sensor to the nearest point of a box footprint."""
    c, s = math.cos(box[6]), math.sin(box[6])
    lx = -box[0] * c - box[1] * s
    ly = box[0] * s - box[1] * c
    dx = max(abs(lx) - box[3] / 2, 0.0)
    dy = max(abs(ly) - box[4] / 2, 0.0)
    return math.hypot(dx, dy)


class _Placer:
    """Rejection sampling of BEV positions with collision avoidance against everything placed so far."""

    def __init__(self, config: SynthConfig, rng: np.random.Generator):
        self.config, self.rng = config, rng
        self.footprints: list[tuple[np.ndarray, float, float, float]] = []  # corners, centre x, y, radius

    def _entry(self, box: np.ndarray) -> tuple[np.ndarray, float, float, float]:
        pad = self.config.min_gap / 2
        return _footprint(box, pad), box[0], box[1], math.hypot(box[3] / 2 + pad, box[4] / 2 + pad)

    def free(self, box: np.ndarray) -> bool:
        if _distance_to_origin(box) < 3.0:  # keep clear of the ego vehicle
            return False
        fp, x, y, r = self._entry(box)
        for other, ox, oy, orad in self.footprints:
            # Bounding circles first: most pairs are far apart.
            if math.hypot(x - ox, y - oy) <= r + orad and footprints_overlap(fp, other):
                return False
        return True

    def add(self, obj: SceneObject) -> SceneObject:
        self.footprints.append(self._entry(obj.box))
        return obj

    def position(self, lo: float, hi: float) -> tuple[float, float]:
        """A point at BEV distance U(lo, hi), inside the camera FOV with probability in_view_fraction."""
        cfg = self.config
        if self.rng.random() < cfg.in_view_fraction:
            half = math.radians(cfg.camera_half_fov_deg)
        else:
            half = math.radians(cfg.fov_deg / 2)
        r = self.rng.uniform(lo, hi)
        a = self.rng.uniform(-half, half)
        return r * math.cos(a), r * math.sin(a)

    def road_yaw(self, aligned_prob: float) -> float:
        """Heading along the road (+x or -x, a few degrees off) with aligned_prob, else uniform."""
        if self.rng.random() < aligned_prob:
            return float(math.pi * self.rng.integers(0, 2) + self.rng.normal(0.0, math.radians(4.0)))
        return float(self.rng.uniform(-math.pi, math.pi))


def _truncated_normal(rng: np.random.Generator, mean: tuple[float, float, float], std: tuple[float, float, float]
                      ) -> tuple[float, float, float]:
    """A size (l, w, h) around mean, at most 2.5 std away on each axis."""
    l, w, h = np.asarray(mean) + np.asarray(std) * np.clip(rng.standard_normal(len(mean)), -2.5, 2.5)
    return l, w, h


# KITTI-like size statistics (l, w, h): mean and spread.
CAR_SIZE = ((3.9, 1.6, 1.56), (0.4, 0.1, 0.13))
PEDESTRIAN_SIZE = ((0.8, 0.6, 1.75), (0.15, 0.08, 0.1))
CYCLIST_SIZE = ((1.76, 0.6, 1.73), (0.15, 0.08, 0.09))


def sample_scene(config: SynthConfig, rng: np.random.Generator, ground: GroundPlane | None = None
                 ) -> tuple[list[SceneObject], list[SceneObject]]:
    """Random scene: (labelled objects, occluders) standing on `ground` (None: level at -sensor_height).
    Objects that find no free spot are skipped. The ground moves objects up or down only: the random draws,
    and so the BEV layout, do not depend on it."""
    placer = _Placer(config, rng)
    objects: list[SceneObject] = []
    occluders: list[SceneObject] = []
    lo, hi = config.distance_range

    def count(r: tuple[int, int]) -> int:
        return int(rng.integers(r[0], r[1] + 1))

    def try_place(build, lo: float = lo, hi: float = hi) -> SceneObject | None:
        for _ in range(config.placement_attempts):
            obj = build(*placer.position(lo, hi))
            if placer.free(obj.box):
                return placer.add(obj)
        return None

    # Parked cars first: a tight row at one roadside, so cars occlude each other as on real streets.
    n_parked = count(config.parked_cars)
    if n_parked:
        side = 1.0 if rng.random() < 0.5 else -1.0
        lateral = side * rng.uniform(4.0, 9.0)
        heading = math.pi * int(rng.integers(0, 2))
        along = rng.uniform(lo, lo + 15.0)
        for _ in range(n_parked):
            l, w, h = _truncated_normal(rng, *CAR_SIZE)
            along += l / 2
            car = make_car(along, lateral + rng.normal(0, 0.15), heading + rng.normal(0, math.radians(2)),
                           l, w, h, config, rng, ground=ground)
            along += l / 2 + rng.uniform(0.6, 2.5)
            if along > hi:
                break
            if placer.free(car.box):
                objects.append(placer.add(car))
    builders = (
        (config.cars, lambda x, y: make_car(x, y, placer.road_yaw(0.75), *_truncated_normal(rng, *CAR_SIZE),
                                            config, rng, ground=ground)),
        (config.pedestrians, lambda x, y: make_pedestrian(
            x, y, float(rng.uniform(-math.pi, math.pi)), *_truncated_normal(rng, *PEDESTRIAN_SIZE), config, rng,
            ground=ground)),
        (config.cyclists, lambda x, y: make_cyclist(x, y, placer.road_yaw(0.8),
                                                    *_truncated_normal(rng, *CYCLIST_SIZE), config, rng,
                                                    ground=ground)),
    )
    for counts, build in builders:
        for _ in range(count(counts)):
            obj = try_place(build)
            if obj is not None:
                objects.append(obj)
    occluder_builders = (
        (config.walls, lambda x, y: make_wall(x, y, placer.road_yaw(0.6), float(rng.uniform(3.0, 15.0)),
                                              float(rng.uniform(0.15, 0.4)), float(rng.uniform(1.0, 3.0)),
                                              config, float(rng.uniform(0.2, 0.6)), ground=ground)),
        (config.poles, lambda x, y: make_pole(x, y, float(rng.uniform(0.05, 0.15)), float(rng.uniform(3.0, 8.0)),
                                              config, float(rng.uniform(0.3, 0.7)), ground=ground)),
        (config.bushes, lambda x, y: make_bush(x, y, float(rng.uniform(0.4, 1.2)), float(rng.uniform(0.5, 1.5)),
                                               config, float(rng.uniform(0.1, 0.25)), ground=ground)),
    )
    for (counts, build), near in zip(occluder_builders, (8.0, 4.0, 4.0)):
        for _ in range(count(counts)):
            obj = try_place(build, near, hi)
            if obj is not None:
                occluders.append(obj)
    return objects, occluders
