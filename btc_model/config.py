"""Detector configuration: frozen dataclasses with the paper's defaults, TOML loading, named ablation variants.

Sources of the defaults, marked at each field: "paper" = the AAAI-22 paper (Sec. 3-4, App. C-D);
"released" = the authors' released code (Xharlie/BtcDet, `btcdet_kitti_car.yaml`, OpenPCDet 0.3.0), used
where the paper is silent. `load_config(path)` reads a TOML file whose tables mirror the dataclasses
(`[data]`, `[data.augment]`, `[model.rpn]`, `[[model.rpn.anchors]]`, ...); missing keys keep their defaults,
unknown keys, wrongly typed values and numbers outside their field's range (declared at the field, `_range`)
are rejected with the file and the full dotted key. A top-level
`variant = "BtcDet_3"` applies one of the ablation variants of the paper's Tables 4 and 5 (`VARIANTS`).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from btc_prep.errors import InputError
from btc_prep.kitti import DATASET_CLASSES

from .data.voxelize import VoxelGrid
from .grid import BACKBONE_STRIDE, PsiShapes


class ConfigError(ValueError):
    """A bad value in a configuration mapping; `key` is the full dotted key (e.g. model.rpn.focal_alpha)."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(message)


def _bad(key: str, reason: str) -> ConfigError:
    return ConfigError(key, f"{key}: {reason}")


class _Range(typing.NamedTuple):
    """Bounds of a number, or of every number in a tuple field; None leaves that side open."""

    ge: float | None
    gt: float | None
    le: float | None
    lt: float | None

    def describe(self) -> str:
        """'> 0', '>= 1', 'in [0, 1)', ..."""
        def num(b: float) -> str:
            return f"{b:g}" if isinstance(b, float) else str(b)

        lo = ("[", ">=", self.ge) if self.ge is not None else ("(", ">", self.gt) if self.gt is not None else None
        hi = ("]", "<=", self.le) if self.le is not None else (")", "<", self.lt) if self.lt is not None else None
        if lo and hi:
            return f"in {lo[0]}{num(lo[2])}, {num(hi[2])}{hi[0]}"
        _, op, bound = lo or hi
        return f"{op} {num(bound)}"

    def contains(self, x: float) -> bool:
        return ((self.ge is None or x >= self.ge) and (self.gt is None or x > self.gt)
                and (self.le is None or x <= self.le) and (self.lt is None or x < self.lt))


def _range(ge: float | None = None, gt: float | None = None, le: float | None = None,
           lt: float | None = None) -> dict[str, _Range]:
    """Field metadata: the valid range of a number (or of each number of a tuple), checked when loading."""
    if (ge is not None and gt is not None) or (le is not None and lt is not None) or \
            (ge is None and gt is None and le is None and lt is None):
        raise TypeError("give at most one lower and one upper bound, and at least one of them (else _unbounded)")
    return {"range": _Range(ge, gt, le, lt)}


def _unbounded(why: str) -> dict[str, str]:
    """Field metadata for a number with no range; `why` is required so that every open field says so."""
    return {"unbounded": why}


# One full turn either way: larger angles only repeat these.
_ANGLE = _range(ge=-2 * math.pi, le=2 * math.pi)


# ----------------------------------------------------------------------------------------------- data


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentations (paper Sec. 4: GT sampling, flip, scaling, rotation; values from released)."""

    gt_sampling: bool = True
    # (class, count) pairs, TOML [["Car", 15], ...]; only the classes in data.classes are sampled.
    # Released: Car 15; Pedestrian / Cyclist 10 follow OpenPCDet's 3-class KITTI configs.
    gt_sample_counts: tuple[tuple[str, int], ...] = field(
        default=(("Car", 15), ("Pedestrian", 10), ("Cyclist", 10)), metadata=_range(ge=0))
    # released: database objects with fewer points are never pasted
    gt_min_points: int = field(default=5, metadata=_range(ge=0))
    # released: random flip about the x axis (y -> -y) with p = 0.5
    flip_probability: float = field(default=0.5, metadata=_range(ge=0, le=1))
    # released: about the sensor's z axis
    rotation_range: tuple[float, float] = field(default=(-math.pi / 4, math.pi / 4), metadata=_ANGLE)
    # released: uniform global scaling
    scale_range: tuple[float, float] = field(default=(0.95, 1.05), metadata=_range(gt=0))


@dataclass(frozen=True)
class DataConfig:
    """Point-cloud range, detection voxels and classes (released kitti_dataset.yaml / btcdet_kitti_car.yaml)."""

    # The dataset the gtdb holds (its metadata `dataset`; the training data refuses another): its class names,
    # and whether a camera bounds the labels (KITTI) or the scene is labelled all around (Waymo).
    dataset: Literal["kitti", "waymo"] = "kitti"
    classes: tuple[str, ...] = ("Car",)  # released: the only published model config is Car-only
    point_cloud_range: tuple[float, float, float, float, float, float] = field(
        default=(0.0, -40.0, -3.0, 70.4, 40.0, 1.0),
        metadata=_unbounded("metres in the sensor frame, any sign; validate() orders each min / max pair"))
    voxel_size: tuple[float, float, float] = field(default=(0.05, 0.05, 0.1), metadata=_range(gt=0))
    # released: only points that project into the camera image (KITTI; Waymo has no camera calib here)
    fov_only: bool = True
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def voxel_grid(self) -> VoxelGrid:
        """The detection voxels: Psi's input grid."""
        return VoxelGrid(tuple(self.point_cloud_range), tuple(self.voxel_size))

    def stage_shapes(self) -> PsiShapes:
        """Spatial shapes of Psi's stages on the detection voxels."""
        return PsiShapes.of(self.voxel_grid().spatial_shape)

    @property
    def grid_size(self) -> tuple[int, int, int]:
        """Detection voxels along (x, y, z)."""
        return self.voxel_grid().shape_xyz

    @property
    def bev_feature_shape(self) -> tuple[int, int]:
        """(H, W) = (y, x) cells of the BEV feature map the RPN sees."""
        nx, ny, _ = self.grid_size
        return ny // BACKBONE_STRIDE, nx // BACKBONE_STRIDE


# ---------------------------------------------------------------------------------------------- model


@dataclass(frozen=True)
class OccupancyConfig:
    """Shape occupancy network Omega, its loss L_shape (paper Sec. 3.1) and its fusion into Psi (Sec. 3.2)."""

    grid: str = "kitti"  # spherical grid preset (paper Sec. 4: 0.32 m x 0.52 deg x 0.42 deg)
    # paper App. D: output dims of Omega's five layers
    channels: tuple[int, ...] = field(default=(16, 32, 64, 32, 32), metadata=_range(ge=1))
    # What is fused: "learned" P(O_S) from Omega; "region_map" = the binary R_OC u R_SM map (BtcDet_2,
    # no Omega); "none" = no occupancy at all (BtcDet_1, the base detector).
    source: Literal["learned", "region_map", "none"] = "learned"
    # Coordinates Omega predicts in: "spherical" (paper main) or "cartesian" (BtcDet_3).
    coords: Literal["spherical", "cartesian"] = "spherical"
    # "soft" fuses the probability (paper main); "hard" fuses 1(P >= hard_threshold) (BtcDet_4).
    integration: Literal["soft", "hard"] = "soft"
    hard_threshold: float = field(default=0.5, metadata=_range(gt=0, lt=1))  # paper Table 4
    # paper Table 5: Psi layers whose inputs get P(O_S) (Psi has four)
    fusion_layers: tuple[int, ...] = field(default=(1, 2), metadata=_range(ge=1, le=4))
    fuse_fgeo: bool = True  # paper Table 5: P(O_S) also forms f_geo for the proposal refinement
    # The paper says only "end-to-end optimized" and never whether the detection loss reaches Omega;
    # the released code detaches P(O_S) (PASS_GRAD False), so Omega learns from L_shape alone.
    detach: bool = True
    # Omega's up-sampling layers: "transpose" convs create sites around the observed voxels, so empty occluded
    # voxels get predictions (paper Fig. 4, released SparseConvTranspose3d); "inverse" restores the
    # down-sampling layers' sites (cheaper, predicts only near the first conv's dilated sites).
    up_mode: Literal["transpose", "inverse"] = "transpose"
    # Spherical voxels fused into Psi: P >= fusion_min_probability (released OCC_THRESH 0.3; lower values add
    # mostly near-zero voxels that cost sites), at most max_fused_voxels per sample, most probable first
    # (released keeps 40000 at test time).
    fusion_min_probability: float = field(default=0.3, metadata=_range(ge=0, le=1))
    max_fused_voxels: int = field(default=40000, metadata=_range(ge=1))
    # paper Sec. 4: weight w_v of shape-miss voxels in L_shape (the other region voxels weigh 1)
    delta: float = field(default=0.2, metadata=_range(ge=0, le=1))
    focal_gamma: float = field(default=2.0, metadata=_range(ge=0))  # paper Sec. 4: gamma of the shape focal loss
    # paper Sec. 3.4: L_total = 0.3 L_shape + L_rpn + L_pr
    loss_weight: float = field(default=0.3, metadata=_range(ge=0))


@dataclass(frozen=True)
class BackboneConfig:
    """Sparse 3-D backbone Psi (paper App. D gives no widths; released VoxelBackBone8xOcc)."""

    # conv1..conv4, conv_out
    channels: tuple[int, int, int, int, int] = field(default=(16, 32, 64, 64, 128), metadata=_range(ge=1))


@dataclass(frozen=True)
class BevConfig:
    """2-D BEV network (OpenPCDet BaseBEVBackbone; paper App. D: 128-channel intermediate maps)."""

    # extra 3x3 convs per block after its (strided) first conv
    layer_nums: tuple[int, ...] = field(default=(5, 5), metadata=_range(ge=0))
    layer_strides: tuple[int, ...] = field(default=(1, 2), metadata=_range(ge=1))
    num_filters: tuple[int, ...] = field(default=(128, 128), metadata=_range(ge=1))
    upsample_strides: tuple[int, ...] = field(default=(1, 2), metadata=_range(ge=1))
    # concatenated: 256 channels into the RPN
    num_upsample_filters: tuple[int, ...] = field(default=(128, 128), metadata=_range(ge=1))


@dataclass(frozen=True)
class AnchorClassConfig:
    """Anchors of one class (paper App. C: average object size, yaws 0 and 90 deg; matching thresholds)."""

    name: str
    size: tuple[float, float, float] = field(metadata=_range(gt=0))  # (l, w, h), metres
    # z of the anchor's bottom face; its centre is at bottom_height + h / 2
    bottom_height: float = field(metadata=_unbounded("a height in the sensor frame, above or below it"))
    matched_threshold: float = field(metadata=_range(ge=0, le=1))  # BEV IoU >= this -> positive
    # BEV IoU < this -> negative; in between -> ignored
    unmatched_threshold: float = field(metadata=_range(ge=0, le=1))
    rotations: tuple[float, ...] = field(default=(0.0, math.pi / 2), metadata=_ANGLE)


@dataclass(frozen=True)
class NmsConfig:
    """Proposal selection: top `pre_max` by score, rotated BEV NMS at `iou_threshold`, keep `post_max`."""

    pre_max: int = field(metadata=_range(ge=1))
    post_max: int = field(metadata=_range(ge=1))
    iou_threshold: float = field(metadata=_range(gt=0, le=1))


@dataclass(frozen=True)
class RpnConfig:
    """Anchor head, target assignment, box encoding and losses (paper App. C, Eq. 13)."""

    # Sizes and bottoms: OpenPCDet's KITTI averages (released config for Car); thresholds: paper App. C.
    anchors: tuple[AnchorClassConfig, ...] = (
        AnchorClassConfig("Car", (3.9, 1.6, 1.56), -1.78, 0.6, 0.45),
        AnchorClassConfig("Pedestrian", (0.8, 0.6, 1.73), -0.6, 0.5, 0.35),
        AnchorClassConfig("Cyclist", (1.76, 0.6, 1.73), -0.6, 0.5, 0.35),
    )
    # Overlap used for matching: "rotated" = exact rotated BEV IoU (the paper says "IoU"); "nearest_bev" =
    # OpenPCDet's axis-aligned approximation (each box snapped to the nearer of 0 / 90 deg).
    assign_iou: Literal["rotated", "nearest_bev"] = "rotated"
    focal_alpha: float = field(default=0.25, metadata=_range(ge=0, le=1))  # paper App. C
    focal_gamma: float = field(default=2.0, metadata=_range(ge=0))  # paper App. C
    cls_weight: float = field(default=1.0, metadata=_range(ge=0))  # paper Eq. 13
    loc_weight: float = field(default=2.0, metadata=_range(ge=0))  # paper Eq. 13: 2 (L_theta + L_reg)
    dir_weight: float = field(default=0.2, metadata=_range(ge=0))  # paper Eq. 13
    code_weights: tuple[float, float, float, float, float, float, float] = field(
        default=(1.0,) * 7, metadata=_range(ge=0))  # released
    smooth_l1_beta: float = field(default=1.0 / 9.0, metadata=_range(gt=0))  # released; the loss divides by it
    num_dir_bins: int = field(default=2, metadata=_range(ge=2))  # released
    # released (0.78539): bin 0 holds yaws in [pi/4, 5pi/4)
    dir_offset: float = field(default=math.pi / 4, metadata=_ANGLE)
    # released: cls bias -log((1 - pi) / pi)
    prior_probability: float = field(default=0.01, metadata=_range(gt=0, lt=1))
    # Released ROI-head proposal layer; OpenPCDet's PV-RCNN keeps 512 after training NMS.
    nms_train: NmsConfig = NmsConfig(pre_max=9000, post_max=256, iou_threshold=0.8)
    nms_test: NmsConfig = NmsConfig(pre_max=1024, post_max=100, iou_threshold=0.7)


@dataclass(frozen=True)
class RoiConfig:
    """Proposal refinement (paper Sec. 3.3, App. C "Proposal Refinement", App. D; sampling from released)."""

    # paper App. D: cells along the proposal's local x, y, z
    grid_size: tuple[int, int, int] = field(default=(12, 4, 2), metadata=_range(ge=1))
    # paper App. D: 3x3x3 local grids shifted by {-lambda, 0, +lambda} x size
    shift_lambda: float = field(default=0.25, metadata=_range(ge=0))
    # paper Sec. 3.3 (mu): local grid = mu x proposal size
    size_factor: float = field(default=1.05, metadata=_range(gt=0))
    rois_per_image: int = field(default=128, metadata=_range(ge=1))  # released
    fg_ratio: float = field(default=0.5, metadata=_range(gt=0, le=1))  # released
    # paper App. C: regression only on proposals with 3-D IoU >= 0.55
    reg_fg_threshold: float = field(default=0.55, metadata=_range(ge=0, le=1))
    # paper App. C: IoU-based confidence target is 1 above
    cls_fg_threshold: float = field(default=0.75, metadata=_range(ge=0, le=1))
    # paper App. C: ... and 0 at or below (2 IoU - 0.5 between)
    cls_bg_threshold: float = field(default=0.25, metadata=_range(ge=0, le=1))
    hard_bg_ratio: float = field(default=0.8, metadata=_range(ge=0, le=1))  # released
    # released: "easy" backgrounds have IoU below this
    bg_low_threshold: float = field(default=0.1, metadata=_range(ge=0, le=1))
    # Final detections. Released uses 0.60 (0.78 before a late commit); R11 AP is very sensitive to a
    # hard cut (reference notes sec. 5), so keep a low threshold and let the AP curve rank the boxes.
    score_threshold: float = field(default=0.1, metadata=_range(ge=0, le=1))
    nms_iou_threshold: float = field(default=0.1, metadata=_range(gt=0, le=1))  # released: class-agnostic final NMS
    nms_pre_max: int = field(default=4096, metadata=_range(ge=1))  # released
    nms_post_max: int = field(default=500, metadata=_range(ge=1))  # released
    # The refinement network (App. D gives the structure, not the widths; these follow the released ConvHead).
    enabled: bool = True  # false: a one-stage detector whose final boxes are the RPN's proposals
    channels: int = field(default=128, metadata=_range(ge=1))  # f_geo and local-grid feature channels
    # f_geo's grid: "paper" (App. D: 400 x 352 x 5 on KITTI, 0.2 x 0.2 x 0.8 m cells) or "released" (the
    # authors' x_combine on Psi's stride-8 grid, 200 x 176 x 5, 0.4 x 0.4 x 0.8 m).
    fgeo_layout: Literal["paper", "released"] = "paper"
    # Point branches (paper App. D: "we also aggregate the nearby points of the proposal"; released notes
    # sec. 4.3): ball-query pooling of the raw points and of the P(O_S)_perp voxel centres at the 27 grid
    # centres, concatenated with the pooled f_geo. On CPU they add about a third to the refinement's time
    # (docs/detector.md), so the tiny CPU config turns them off.
    point_branches: bool = True
    raw_point_radii: tuple[float, ...] = field(default=(0.4, 0.8, 1.2, 2.4), metadata=_range(gt=0))  # released
    raw_point_samples: tuple[int, ...] = field(default=(16, 16, 32, 64), metadata=_range(ge=1))  # released
    occupancy_point_radii: tuple[float, ...] = field(default=(0.8, 1.2, 2.4), metadata=_range(gt=0))  # released
    occupancy_point_samples: tuple[int, ...] = field(default=(16, 16, 32), metadata=_range(ge=1))  # released
    # released: 4 -> 16 -> 16 per radius
    point_mlp: tuple[int, ...] = field(default=(16, 16), metadata=_range(ge=1))
    # The local-grid aggregation convs: "sparse" over the non-empty cells (paper Sec. 3.3 and the released
    # head) or "dense" over all cells (empty cells then take BatchNorm's shift). Dense is faster on CPU, where
    # it runs as a few large oneDNN calls (docs/detector.md), so the tiny CPU config uses it.
    aggregation: Literal["sparse", "dense"] = "sparse"
    shared_fc: tuple[int, ...] = field(default=(256, 128), metadata=_range(ge=1))
    branch_fc: tuple[int, ...] = field(default=(64,), metadata=_range(ge=1))
    dropout: float = field(default=0.3, metadata=_range(ge=0, lt=1))
    add_gt_boxes: bool = True  # training: GT boxes join the proposals, so every frame has foreground RoIs
    smooth_l1_beta: float = field(default=1.0 / 9.0, metadata=_range(gt=0))


@dataclass(frozen=True)
class ModelConfig:
    occupancy: OccupancyConfig = field(default_factory=OccupancyConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    bev: BevConfig = field(default_factory=BevConfig)
    rpn: RpnConfig = field(default_factory=RpnConfig)
    roi: RoiConfig = field(default_factory=RoiConfig)
    # Momentum of every BatchNorm's running statistics (released: 0.01). Short runs need more (tiny config
    # 0.1): after n steps the running averages hold only 1 - (1 - momentum)^n of the recent statistics.
    bn_momentum: float = field(default=0.01, metadata=_range(gt=0, le=1))


# ------------------------------------------------------------------------------------------ optimiser


@dataclass(frozen=True)
class OptimConfig:
    """Adam with a one-cycle schedule (paper Sec. 4: Adam from scratch, 40 epochs, batch 8; rest released)."""

    lr: float = field(default=0.01, metadata=_range(gt=0))  # released OPTIMIZATION (detector modules)
    # released, decoupled ("true") weight decay
    weight_decay: float = field(default=0.01, metadata=_range(ge=0))
    # released OCC_OPTIMIZATION (Omega has its own optimiser)
    occ_lr: float = field(default=0.003, metadata=_range(gt=0))
    occ_weight_decay: float = field(default=0.001, metadata=_range(ge=0))  # released
    betas: tuple[float, float] = field(default=(0.9, 0.99), metadata=_range(ge=0, lt=1))  # released
    # released: beta1 follows the cycle from moms[0] to moms[1]
    moms: tuple[float, float] = field(default=(0.95, 0.85), metadata=_range(ge=0, lt=1))
    pct_start: float = field(default=0.4, metadata=_range(gt=0, lt=1))  # released
    # released: the cycle starts at lr / div_factor (below the peak, hence >= 1)
    div_factor: float = field(default=10.0, metadata=_range(ge=1))
    # released (fastai one-cycle): it ends at lr / div_factor / 1e4 (not above its start)
    final_div_factor: float = field(default=1e4, metadata=_range(ge=1))
    # released: gradient-norm clip, per optimiser
    grad_clip: float = field(default=10.0, metadata=_range(gt=0))
    epochs: int = field(default=40, metadata=_range(ge=1))  # paper Sec. 4
    # paper Sec. 4: total over all processes (4 GPUs x 2)
    batch_size: int = field(default=8, metadata=_range(ge=1))


@dataclass(frozen=True)
class BtcDetConfig:
    # "" = no named variant: model.occupancy is as written (its defaults are the paper's main model).
    # A name from VARIANTS fixes the occupancy/fusion fields of that ablation; the file may not contradict it.
    variant: str = ""
    # numpy's global seed (np.random.seed) takes 0 .. 2**32 - 1
    seed: int = field(default=0, metadata=_range(ge=0, lt=2**32))
    # Mixed precision (torch.autocast) for the training and inference forwards: "fp32" is the paper's setting;
    # "bf16" / "fp16" trade accuracy for GPU speed and memory, fp16 with a GradScaler against gradient
    # underflow. Applies on CUDA devices only: on CPU it is ignored, so CPU results equal fp32's exactly.
    precision: Literal["fp32", "bf16", "fp16"] = "fp32"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)


# ------------------------------------------------------------------------------------------- variants

# Paper Tables 4 and 5, as settings of model.occupancy. Every variant fixes all five fields, so a variant
# name alone says what is fused where. BtcDet (main): learned spherical P(O_S), soft, layers 1 and 2, f_geo.
_MAIN = {"source": "learned", "coords": "spherical", "integration": "soft", "fusion_layers": (1, 2),
         "fuse_fgeo": True}
VARIANTS: dict[str, dict[str, Any]] = {
    "BtcDet": dict(_MAIN),
    "BtcDet_1": {**_MAIN, "source": "none", "fusion_layers": (), "fuse_fgeo": False},  # base detector
    "BtcDet_2": {**_MAIN, "source": "region_map"},  # binary R_OC u R_SM map fused instead of P(O_S)
    "BtcDet_3": {**_MAIN, "coords": "cartesian"},  # Omega learns P(O_S) on Cartesian voxels
    "BtcDet_4": {**_MAIN, "integration": "hard"},  # fuse 1(P(O_S) >= 0.5)
    "BtcDet_5": {**_MAIN, "fusion_layers": ()},  # P(O_S) only in f_geo
    "BtcDet_6": {**_MAIN, "fuse_fgeo": False},  # P(O_S) only in Psi layers 1, 2
    "BtcDet_7": {**_MAIN, "fusion_layers": (1,)},
    "BtcDet_8": {**_MAIN, "fusion_layers": (1, 2, 3)},
}


# ------------------------------------------------------------------------------------ dict conversion


def _type_name(value: Any) -> str:
    return {bool: "boolean", int: "integer", float: "float", str: "string", list: "array",
            tuple: "array", dict: "table"}.get(type(value), type(value).__name__)


def _convert(tp: Any, value: Any, key: str, meta: typing.Mapping[str, Any], base: Any = None) -> Any:
    """Check `value` (from TOML or a plain dict) against the annotation `tp`; tuples come back as tuples.

    A table for a dataclass field starts from `base` (the value it replaces), so it may set only some keys.
    A range in `meta` applies to the number, or to every number of a tuple.
    """
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise _bad(key, f"expected a table, got {_type_name(value)} {value!r}")
        return _build(tp, value, key, base)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise _bad(key, f"expected an array, got {_type_name(value)} {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            elem_types = [args[0]] * len(value)
        else:
            if len(value) != len(args):
                raise _bad(key, f"expected an array of {len(args)} values, got {len(value)}")
            elem_types = list(args)
        return tuple(_convert(t, v, f"{key}[{i}]", meta) for i, (t, v) in enumerate(zip(elem_types, value)))
    if tp is bool:
        if not isinstance(value, bool):
            raise _bad(key, f"expected a boolean, got {_type_name(value)} {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _bad(key, f"expected an integer, got {_type_name(value)} {value!r}")
        return _in_range(value, key, meta)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _bad(key, f"expected a number, got {_type_name(value)} {value!r}")
        if not math.isfinite(value):  # TOML has inf and nan; no field means either
            raise _bad(key, f"must be finite, got {value!r}")
        return _in_range(float(value), key, meta)
    if tp is str or origin is Literal:
        if not isinstance(value, str):
            raise _bad(key, f"expected a string, got {_type_name(value)} {value!r}")
        choices = typing.get_args(tp)
        if choices and value not in choices:
            raise _bad(key, f"{value!r} is not one of {', '.join(repr(c) for c in choices)}")
        return value
    raise TypeError(f"{key}: unsupported annotation {tp!r}")  # a bug in this module, not in the input


def _in_range(value: float, key: str, meta: typing.Mapping[str, Any]) -> Any:
    bounds = meta.get("range")
    if bounds is not None and not bounds.contains(value):
        raise _bad(key, f"must be {bounds.describe()}, got {value!r}")
    return value


def _build(cls: type, data: dict[str, Any], prefix: str, base: Any = None) -> Any:
    hints = typing.get_type_hints(cls)
    flds = {f.name: f for f in dataclasses.fields(cls)}
    for name in data:
        if name not in flds:
            key = f"{prefix}.{name}" if prefix else name
            close = difflib.get_close_matches(name, list(flds), n=1)
            hint = f" (did you mean {close[0]}?)" if close else f" (known keys: {', '.join(flds)})"
            raise ConfigError(key, f"unknown key {key}{hint}")
    kwargs = {}
    for name, f in flds.items():
        key = f"{prefix}.{name}" if prefix else name
        current = getattr(base, name) if base is not None else None
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], key, f.metadata, current)
        elif base is not None:
            kwargs[name] = current
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise _bad(key, "missing required key")
    return cls(**kwargs)


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def config_to_dict(config: BtcDetConfig) -> dict[str, Any]:
    """Plain nested dict (lists, numbers, strings, booleans): JSON/TOML-able, safe inside a checkpoint."""
    return _plain(config)


def config_from_dict(data: dict[str, Any]) -> BtcDetConfig:
    """Inverse of config_to_dict; also accepts partial dicts (missing keys keep their defaults).

    Raises ConfigError naming the dotted key.
    """
    config = _build(BtcDetConfig, data, "", BtcDetConfig())
    variant = config.variant
    if variant and variant not in VARIANTS:
        raise _bad("variant", f"{variant!r} is not one of {', '.join(VARIANTS)} (or \"\" for none)")
    occ_raw = data.get("model", {}).get("occupancy", {})
    overrides = VARIANTS.get(variant, {})
    for name, want in overrides.items():
        if name in occ_raw and getattr(config.model.occupancy, name) != want:
            key = f"model.occupancy.{name}"
            raise ConfigError(key, f"{key} = {occ_raw[name]!r} conflicts with variant {variant}, "
                                   f"which sets {_plain(want)!r}")
    if variant:
        return with_variant(config, variant)
    validate(config)
    return config


def with_variant(config: BtcDetConfig, variant: str) -> BtcDetConfig:
    """`config` as the ablation variant `variant` (paper Tables 4 and 5): every other field kept, the occupancy
    fields the variant fixes replaced (BtcDet_1: the same detector without shape occupancy)."""
    if variant not in VARIANTS:
        raise _bad("variant", f"{variant!r} is not one of {', '.join(VARIANTS)}")
    occ = dataclasses.replace(config.model.occupancy, **VARIANTS[variant])
    config = dataclasses.replace(config, variant=variant, model=dataclasses.replace(config.model, occupancy=occ))
    validate(config)
    return config


PACKAGED_CONFIGS = Path(__file__).resolve().parent / "configs"


def packaged_configs() -> list[str]:
    """Names of the configs shipped with the package (btc_model/configs/NAME.toml)."""
    return sorted(p.stem for p in PACKAGED_CONFIGS.glob("*.toml"))


def config_path(name_or_path: str | Path) -> Path:
    """A config file: an existing path as given, else a packaged config by name (`kitti_car`), so commands
    work the same from a source tree and from a plain `pip install`."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    packaged = PACKAGED_CONFIGS / f"{path.stem}.toml"
    if path.parent == Path(".") and packaged.is_file():
        return packaged
    raise InputError(path, f"no such config file, nor a packaged config of that name ({', '.join(packaged_configs())})")


def load_config(name_or_path: str | Path) -> BtcDetConfig:
    """Read a TOML config, by path or by packaged name; every problem raises InputError naming the file (and
    the dotted key)."""
    path = config_path(name_or_path)
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise InputError(path, f"cannot read config: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, f"invalid TOML: {exc}") from exc
    try:
        return config_from_dict(data)
    except ConfigError as exc:
        raise InputError(path, str(exc)) from exc


# --------------------------------------------------------------------------------------------- checks


def _check(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise _bad(key, message)


def anchor_classes(config: BtcDetConfig) -> tuple[AnchorClassConfig, ...]:
    """The anchor settings of data.classes, in that order (class index c <-> anchors[c])."""
    by_name = {a.name: a for a in config.model.rpn.anchors}
    return tuple(by_name[name] for name in config.data.classes)


def validate(config: BtcDetConfig) -> None:
    """Cross-field checks that the types and the fields' ranges alone cannot express, one function per section."""
    _validate_data(config.data, config.model.bev)
    _validate_anchors(config.data, config.model.rpn)
    _validate_occupancy(config.model.occupancy)
    _validate_bev(config.model.bev)
    _validate_roi(config.model.roi, config.data)


def _validate_data(data: DataConfig, bev: BevConfig) -> None:
    r, v = data.point_cloud_range, data.voxel_size
    for i, axis in enumerate("xyz"):
        _check(r[i + 3] > r[i], "data.point_cloud_range", f"{axis} max must exceed {axis} min")
        cells = (r[i + 3] - r[i]) / v[i]
        _check(abs(cells - round(cells)) < 1e-4, "data.voxel_size",
               f"the {axis} extent {r[i + 3] - r[i]:g} m is not a whole number of {v[i]:g} m voxels")
    bev_stride = BACKBONE_STRIDE * math.prod(bev.layer_strides)
    nx, ny, _ = data.grid_size
    _check(nx % bev_stride == 0 and ny % bev_stride == 0, "data.point_cloud_range",
           f"the grid is {nx} x {ny} voxels (x, y); both must be divisible by {bev_stride} "
           f"(Psi's stride {BACKBONE_STRIDE} times the BEV strides {list(bev.layer_strides)})")
    _check(len(data.classes) > 0, "data.classes", "at least one class is needed")
    known = DATASET_CLASSES[data.dataset]
    for c in data.classes:
        _check(c in known, "data.classes", f"{c!r} is not a {data.dataset} class ({', '.join(known)})")
    _check(not (data.fov_only and data.dataset == "waymo"), "data.fov_only",
           "must be false for waymo: its scenes are labelled all around and have no camera calib")
    _check(len(set(data.classes)) == len(data.classes), "data.classes", "classes must be unique")
    aug = data.augment
    for name in ("rotation_range", "scale_range"):
        lo, hi = getattr(aug, name)
        _check(lo <= hi, f"data.augment.{name}", "min must not exceed max")


def _validate_anchors(data: DataConfig, rpn: RpnConfig) -> None:
    names = [a.name for a in rpn.anchors]
    _check(len(set(names)) == len(names), "model.rpn.anchors", "anchor class names must be unique")
    for c in data.classes:
        _check(c in names, "data.classes", f"class {c!r} has no entry in model.rpn.anchors ({', '.join(names)})")
    for i, a in enumerate(rpn.anchors):
        key = f"model.rpn.anchors[{i}]"
        _check(a.unmatched_threshold <= a.matched_threshold, key, "need unmatched_threshold <= matched_threshold")
        _check(len(a.rotations) > 0, f"{key}.rotations", "at least one rotation is needed")


def _validate_occupancy(occ: OccupancyConfig) -> None:
    _check(list(occ.fusion_layers) == sorted(set(occ.fusion_layers)), "model.occupancy.fusion_layers",
           "layers must be distinct and increasing")
    if occ.source == "none":
        _check(not occ.fusion_layers and not occ.fuse_fgeo, "model.occupancy.source",
               "'none' fuses nothing: fusion_layers must be empty and fuse_fgeo false")
    _check(len(occ.channels) == 5, "model.occupancy.channels", "Omega has five layers (App. D)")


def _validate_bev(bev: BevConfig) -> None:
    n = len(bev.layer_nums)
    _check(n > 0 and all(len(getattr(bev, k)) == n for k in ("layer_strides", "num_filters", "upsample_strides",
                                                               "num_upsample_filters")),
           "model.bev", "layer_nums, layer_strides, num_filters, upsample_strides and num_upsample_filters "
           "need the same non-zero length")
    down = 1
    for i in range(n):
        down *= bev.layer_strides[i]
        _check(bev.upsample_strides[i] == down, f"model.bev.upsample_strides[{i}]",
               f"must equal the cumulative layer stride {down} so every block returns to the input resolution")


def _validate_roi(roi: RoiConfig, data: DataConfig) -> None:
    _check(roi.cls_bg_threshold < roi.cls_fg_threshold, "model.roi", "need cls_bg_threshold < cls_fg_threshold")
    # Hard backgrounds are the RoIs with IoU in [bg_low_threshold, the lower foreground threshold).
    _check(roi.bg_low_threshold <= min(roi.reg_fg_threshold, roi.cls_fg_threshold), "model.roi.bg_low_threshold",
           "must not exceed reg_fg_threshold or cls_fg_threshold")
    if roi.fgeo_layout == "paper":  # its z-only window (kernel 3, no padding) needs 3 z cells at stage 3
        z_stage3 = data.stage_shapes().stages[2][0]
        _check(z_stage3 >= 3, "model.roi.fgeo_layout",
               f"'paper' needs at least 3 z cells at Psi's stage 3, the grid's {data.grid_size[2]} z voxels give "
               f"{z_stage3}; use 'released' or more z voxels")
    for kind in ("raw_point", "occupancy_point"):
        radii, samples = getattr(roi, f"{kind}_radii"), getattr(roi, f"{kind}_samples")
        _check(len(radii) == len(samples) > 0, f"model.roi.{kind}_radii",
               f"needs one sample count per radius, got {list(radii)} and {list(samples)}")
    _check(len(roi.point_mlp) > 0, "model.roi.point_mlp", "needs at least one layer")
