"""Detector configs: paper defaults, shipped TOML files, strict loading, dict round trip, ablation variants."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from btc_model.config import (VARIANTS, BtcDetConfig, ConfigError, anchor_classes, config_from_dict,
                              config_to_dict, load_config, validate, with_variant)
from btc_prep.errors import InputError
from references import PAPER_VARIANTS

REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted((REPO / "btc_model" / "configs").glob("*.toml"))


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "x.toml"
    path.write_text(text)
    return path


def test_defaults_are_the_papers():
    c = BtcDetConfig()
    validate(c)
    assert c.data.point_cloud_range == (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
    assert c.data.voxel_size == (0.05, 0.05, 0.1)
    assert c.data.grid_size == (1408, 1600, 40) and c.data.bev_feature_shape == (200, 176)
    # The released sparse_shape [41, 1600, 1408]: stage 4 keeps 5 height cells (f_geo's 400 x 352 x 5 comes
    # from it) and Psi's output 2, so the BEV map has 2 x 128 = 256 channels.
    shapes = c.data.stage_shapes()
    assert c.data.voxel_grid().spatial_shape == (41, 1600, 1408)
    assert shapes.stages[2] == (11, 400, 352) and shapes.stages[3] == (5, 200, 176) and shapes.out == (2, 200, 176)
    assert dict(c.data.augment.gt_sample_counts) == {"Car": 15, "Pedestrian": 10, "Cyclist": 10}
    assert c.data.augment.rotation_range == (-math.pi / 4, math.pi / 4)
    assert c.data.augment.scale_range == (0.95, 1.05)
    occ = c.model.occupancy
    assert (occ.grid, occ.delta, occ.focal_gamma, occ.loss_weight) == ("kitti", 0.2, 2.0, 0.3)
    assert (occ.source, occ.coords, occ.integration, occ.fusion_layers, occ.fuse_fgeo) == \
        ("learned", "spherical", "soft", (1, 2), True)
    bev = c.model.bev
    assert (bev.layer_nums, bev.layer_strides, bev.num_filters, bev.upsample_strides) == \
        ((5, 5), (1, 2), (128, 128), (1, 2))
    assert sum(bev.num_upsample_filters) == 256
    rpn = c.model.rpn
    car, ped, cyc = rpn.anchors
    assert (car.name, car.size, car.bottom_height, car.matched_threshold, car.unmatched_threshold) == \
        ("Car", (3.9, 1.6, 1.56), -1.78, 0.6, 0.45)
    assert (ped.size, ped.bottom_height, ped.matched_threshold, ped.unmatched_threshold) == \
        ((0.8, 0.6, 1.73), -0.6, 0.5, 0.35)
    assert (cyc.size, cyc.matched_threshold, cyc.unmatched_threshold) == ((1.76, 0.6, 1.73), 0.5, 0.35)
    assert car.rotations == (0.0, math.pi / 2)
    assert (rpn.focal_alpha, rpn.focal_gamma, rpn.cls_weight, rpn.loc_weight, rpn.dir_weight) == \
        (0.25, 2.0, 1.0, 2.0, 0.2)
    assert (rpn.nms_test.pre_max, rpn.nms_test.post_max, rpn.nms_test.iou_threshold) == (1024, 100, 0.7)
    roi = c.model.roi
    assert (roi.grid_size, roi.shift_lambda, roi.size_factor, roi.reg_fg_threshold) == ((12, 4, 2), 0.25, 1.05, 0.55)
    assert (roi.cls_fg_threshold, roi.cls_bg_threshold) == (0.75, 0.25)
    opt = c.optim
    assert (opt.pct_start, opt.div_factor, opt.grad_clip, opt.epochs, opt.weight_decay) == (0.4, 10.0, 10.0, 40, 0.01)


def test_shipped_configs_load():
    names = {p.stem for p in SHIPPED}
    assert {"kitti_car", "kitti_3class", "synth_tiny"} <= names
    for path in SHIPPED:
        c = load_config(path)
        nx, ny, _ = c.data.grid_size
        assert nx % 8 == 0 and ny % 8 == 0
        assert config_from_dict(config_to_dict(c)) == c
    assert load_config(REPO / "btc_model" / "configs" / "kitti_car.toml").model == BtcDetConfig().model
    three = load_config(REPO / "btc_model" / "configs" / "kitti_3class.toml")
    assert [a.name for a in anchor_classes(three)] == ["Car", "Pedestrian", "Cyclist"]
    tiny = load_config(REPO / "btc_model" / "configs" / "synth_tiny.toml")
    assert tiny.data.grid_size == (256, 400, 40) and tiny.data.bev_feature_shape == (50, 32)
    assert tiny.optim.epochs <= 2
    # A partial [model.rpn.nms_train] table keeps the other fields' defaults.
    assert tiny.model.rpn.nms_train.iou_threshold == BtcDetConfig().model.rpn.nms_train.iou_threshold


def test_unknown_key_names_file_and_dotted_key(tmp_path):
    path = write(tmp_path, "[model.rpn]\nfocal_alpa = 0.3\n")
    with pytest.raises(InputError) as err:
        load_config(path)
    assert str(err.value) == f"{path}: unknown key model.rpn.focal_alpa (did you mean focal_alpha?)"
    path = write(tmp_path, "[[model.rpn.anchors]]\nname = 'Car'\nsise = [1, 1, 1]\n")
    with pytest.raises(InputError, match=r"unknown key model\.rpn\.anchors\[0\]\.sise \(did you mean size\?\)"):
        load_config(path)
    path = write(tmp_path, "[trainig]\nepochs = 3\n")
    with pytest.raises(InputError, match=r"x\.toml: unknown key trainig"):
        load_config(path)


@pytest.mark.parametrize("text,pattern", [
    ("[optim]\nlr = 'fast'\n", r"optim\.lr: expected a number, got string 'fast'"),
    ("[optim]\nepochs = 2.5\n", r"optim\.epochs: expected an integer, got float 2\.5"),
    ("[optim]\nepochs = true\n", r"optim\.epochs: expected an integer, got boolean True"),
    ("[data]\nfov_only = 1\n", r"data\.fov_only: expected a boolean, got integer 1"),
    ("[data]\nvoxel_size = [0.1, 0.1]\n", r"data\.voxel_size: expected an array of 3 values, got 2"),
    ("[data]\nclasses = 'Car'\n", r"data\.classes: expected an array, got string"),
    ("[data]\nclasses = ['Car', 3]\n", r"data\.classes\[1\]: expected a string, got integer 3"),
    ("[data.augment]\ngt_sample_counts = [['Car', 'many']]\n", r"gt_sample_counts\[0\]\[1\]: expected an integer"),
    ("[model.occupancy]\ncoords = 'polar'\n", r"model\.occupancy\.coords: 'polar' is not one of"),
    ("data = 3\n", r"data: expected a table, got integer 3"),
    ("[[model.rpn.anchors]]\nname = 'Car'\n", r"model\.rpn\.anchors\[0\]\.size: missing required key"),
    ("[data]\nclasses = ['Truck']\n", r"data\.classes: class 'Truck' has no entry in model\.rpn\.anchors"),
    ("[data]\npoint_cloud_range = [0, -40, -3, 70.0, 40, 1]\n", r"divisible by 16"),
    ("[data]\nvoxel_size = [0.07, 0.05, 0.1]\n", r"not a whole number of 0\.07 m voxels"),
    ("variant = 'BtcDet_9'\n", r"variant: 'BtcDet_9' is not one of"),
    ("[model.roi]\nfgeo_layout = 'stride4'\n", r"model\.roi\.fgeo_layout: 'stride4' is not one of 'paper', 'released'"),
    ("[data]\npoint_cloud_range = [0, -40, -3, 70.4, 40, -2.4]\n", r"'paper' needs at least 3 z cells"),
    ("[model.roi]\naggregation = 'mixed'\n", r"model\.roi\.aggregation: 'mixed' is not one of 'sparse', 'dense'"),
    ("[model.roi]\nraw_point_samples = [16, 16]\n", r"model\.roi\.raw_point_radii: needs one sample count per radius"),
    ("[data]\nmax_voxels_train = 16000\n", r"unknown key data\.max_voxels_train"),
    ("[optim\n", r"invalid TOML"),
])
def test_bad_values_rejected_with_file_and_key(tmp_path, text, pattern):
    path = write(tmp_path, text)
    with pytest.raises(InputError, match=pattern) as err:
        load_config(path)
    assert str(err.value).startswith(f"{path}: ")


def test_negative_learning_rate_is_refused_naming_the_file(tmp_path):
    path = write(tmp_path, "[optim]\nlr = -1\n")
    with pytest.raises(InputError) as err:
        load_config(path)
    assert str(err.value) == f"{path}: optim.lr: must be > 0, got -1.0"


CAR = {"name": "Car", "size": [3.9, 1.6, 1.56], "bottom_height": -1.78, "matched_threshold": 0.6,
       "unmatched_threshold": 0.45}


def nested(dotted: str, value) -> dict:
    """{"a": {"b": value}} for "a.b"."""
    *path, last = dotted.split(".")
    out = node = {}
    for key in path:
        node = node.setdefault(key, {})
    node[last] = value
    return out


# (dotted key set, value, the key the error names, its reason): one or more per section, element keys included.
@pytest.mark.parametrize("dotted,value,key,reason", [
    ("data.voxel_size", [0.1, 0.1, -0.1], "data.voxel_size[2]", "must be > 0, got -0.1"),
    ("data.voxel_size", [0.1, 0.1, float("nan")], "data.voxel_size[2]", "must be finite, got nan"),
    ("data.augment.flip_probability", 1.5, "data.augment.flip_probability", "must be in [0, 1], got 1.5"),
    ("data.augment.gt_sample_counts", [["Car", -1]], "data.augment.gt_sample_counts[0][1]", "must be >= 0, got -1"),
    ("data.augment.gt_min_points", -1, "data.augment.gt_min_points", "must be >= 0, got -1"),
    ("data.augment.rotation_range", [-7, 0], "data.augment.rotation_range[0]",
     "must be in [-6.28319, 6.28319], got -7.0"),
    ("data.augment.scale_range", [0, 1.05], "data.augment.scale_range[0]", "must be > 0, got 0.0"),
    ("data.augment.scale_range", [1.05, 0.95], "data.augment.scale_range", "min must not exceed max"),
    ("model.occupancy.hard_threshold", 1, "model.occupancy.hard_threshold", "must be in (0, 1), got 1.0"),
    ("model.occupancy.fusion_layers", [1, 5], "model.occupancy.fusion_layers[1]", "must be in [1, 4], got 5"),
    ("model.occupancy.fusion_layers", [2, 1], "model.occupancy.fusion_layers",
     "layers must be distinct and increasing"),
    ("model.occupancy.channels", [16, 0, 64, 32, 32], "model.occupancy.channels[1]", "must be >= 1, got 0"),
    ("model.occupancy.max_fused_voxels", 0, "model.occupancy.max_fused_voxels", "must be >= 1, got 0"),
    ("model.occupancy.focal_gamma", -0.5, "model.occupancy.focal_gamma", "must be >= 0, got -0.5"),
    ("model.occupancy.delta", 2, "model.occupancy.delta", "must be in [0, 1], got 2.0"),
    ("model.backbone.channels", [16, 32, 64, 64, 0], "model.backbone.channels[4]", "must be >= 1, got 0"),
    ("model.bev.layer_strides", [0, 2], "model.bev.layer_strides[0]", "must be >= 1, got 0"),
    ("model.bev.layer_nums", [-1, 5], "model.bev.layer_nums[0]", "must be >= 0, got -1"),
    ("model.bn_momentum", 0, "model.bn_momentum", "must be in (0, 1], got 0.0"),
    ("model.rpn.focal_alpha", -0.1, "model.rpn.focal_alpha", "must be in [0, 1], got -0.1"),
    ("model.rpn.num_dir_bins", 1, "model.rpn.num_dir_bins", "must be >= 2, got 1"),
    ("model.rpn.prior_probability", 0, "model.rpn.prior_probability", "must be in (0, 1), got 0.0"),
    ("model.rpn.smooth_l1_beta", 0, "model.rpn.smooth_l1_beta", "must be > 0, got 0.0"),
    ("model.rpn.code_weights", [1, 1, 1, 1, 1, 1, -1], "model.rpn.code_weights[6]", "must be >= 0, got -1.0"),
    ("model.rpn.nms_test.iou_threshold", 0, "model.rpn.nms_test.iou_threshold", "must be in (0, 1], got 0.0"),
    ("model.rpn.nms_train.post_max", 0, "model.rpn.nms_train.post_max", "must be >= 1, got 0"),
    ("model.rpn.anchors", [{**CAR, "size": [3.9, 0, 1.56]}], "model.rpn.anchors[0].size[1]", "must be > 0, got 0.0"),
    ("model.rpn.anchors", [{**CAR, "matched_threshold": 1.2}], "model.rpn.anchors[0].matched_threshold",
     "must be in [0, 1], got 1.2"),
    ("model.rpn.anchors", [{**CAR, "unmatched_threshold": 0.7}], "model.rpn.anchors[0]",
     "need unmatched_threshold <= matched_threshold"),
    ("model.rpn.anchors", [{**CAR, "rotations": [0, 7]}], "model.rpn.anchors[0].rotations[1]",
     "must be in [-6.28319, 6.28319], got 7.0"),
    ("model.roi.dropout", 1, "model.roi.dropout", "must be in [0, 1), got 1.0"),
    ("model.roi.fg_ratio", 0, "model.roi.fg_ratio", "must be in (0, 1], got 0.0"),
    ("model.roi.grid_size", [12, 0, 2], "model.roi.grid_size[1]", "must be >= 1, got 0"),
    ("model.roi.raw_point_radii", [0.4, -1, 1.2, 2.4], "model.roi.raw_point_radii[1]", "must be > 0, got -1.0"),
    ("model.roi.bg_low_threshold", 0.6, "model.roi.bg_low_threshold",
     "must not exceed reg_fg_threshold or cls_fg_threshold"),
    ("model.roi.cls_bg_threshold", 0.75, "model.roi", "need cls_bg_threshold < cls_fg_threshold"),
    ("optim.lr", -1, "optim.lr", "must be > 0, got -1.0"),
    ("optim.lr", float("inf"), "optim.lr", "must be finite, got inf"),
    ("optim.betas", [0.9, 1], "optim.betas[1]", "must be in [0, 1), got 1.0"),
    ("optim.div_factor", 0.5, "optim.div_factor", "must be >= 1, got 0.5"),
    ("optim.grad_clip", 0, "optim.grad_clip", "must be > 0, got 0.0"),
    ("optim.epochs", 0, "optim.epochs", "must be >= 1, got 0"),
    ("optim.pct_start", 1, "optim.pct_start", "must be in (0, 1), got 1.0"),
    ("seed", -1, "seed", "must be in [0, 4294967296), got -1"),
    ("seed", 2**32, "seed", "must be in [0, 4294967296), got 4294967296"),
])
def test_out_of_range_values_name_the_dotted_key(dotted, value, key, reason):
    with pytest.raises(ConfigError) as err:
        config_from_dict(nested(dotted, value))
    assert err.value.key == key
    assert str(err.value) == f"{key}: {reason}"


def test_range_boundaries_are_accepted():
    c = config_from_dict({"seed": 2**32 - 1, "data": {"augment": {"flip_probability": 1, "gt_min_points": 0,
                                                                  "rotation_range": [-2 * math.pi, 2 * math.pi]}},
                          "model": {"roi": {"dropout": 0}, "occupancy": {"fusion_layers": [1, 2, 3, 4]}}})
    assert c.seed == 2**32 - 1 and c.data.augment.flip_probability == 1.0 and c.model.roi.dropout == 0.0


def test_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="nope.toml: no such config file"):
        load_config(tmp_path / "nope.toml")
    (tmp_path / "dir.toml").mkdir()
    with pytest.raises(InputError, match="no such config file"):
        load_config(tmp_path / "dir.toml")


def test_dict_round_trip_is_exact():
    c = BtcDetConfig()
    d = config_to_dict(c)
    assert json.loads(json.dumps(d)) == d  # plain types only
    assert config_from_dict(json.loads(json.dumps(d))) == c
    assert config_to_dict(config_from_dict(d)) == d
    assert isinstance(d["model"]["rpn"]["anchors"], list) and isinstance(d["model"]["rpn"]["anchors"][0], dict)
    assert d["data"]["augment"]["rotation_range"][1] == math.pi / 4  # floats bit-exact


def test_from_dict_errors_are_config_errors():
    with pytest.raises(ConfigError) as err:
        config_from_dict({"model": {"bev": {"num_filters": [128]}}})
    assert err.value.key == "model.bev"


@pytest.mark.parametrize("name", sorted(PAPER_VARIANTS))
def test_every_variant_resolves(tmp_path, name):
    assert set(VARIANTS) == set(PAPER_VARIANTS)
    c = load_config(write(tmp_path, f'variant = "{name}"\n[optim]\nepochs = 3\n'))
    occ = c.model.occupancy
    assert (occ.source, occ.coords, occ.integration, occ.fusion_layers, occ.fuse_fgeo) == PAPER_VARIANTS[name]
    assert c.variant == name and c.optim.epochs == 3
    assert config_from_dict(config_to_dict(c)) == c


@pytest.mark.parametrize("name", sorted(PAPER_VARIANTS))
def test_with_variant_keeps_every_other_field(name):
    """A config made a variant (the demo's BtcDet_1 beside its BtcDet): the variant's occupancy fields as the paper's
    row, everything else as it was, and the same config as one loaded with that variant named."""
    base = load_config("synth_tiny")
    c = with_variant(base, name)
    occ = c.model.occupancy
    assert (occ.source, occ.coords, occ.integration, occ.fusion_layers, occ.fuse_fgeo) == PAPER_VARIANTS[name]
    assert dataclasses.replace(c, variant="", model=dataclasses.replace(c.model, occupancy=base.model.occupancy)) \
        == base
    raw = config_to_dict(base)
    raw["variant"] = name
    for field in VARIANTS[name]:
        del raw["model"]["occupancy"][field]
    assert config_from_dict(raw) == c
    with pytest.raises(ConfigError, match="'BtcDet_9' is not one of BtcDet, BtcDet_1"):
        with_variant(base, "BtcDet_9")


def test_variant_conflicts_are_rejected(tmp_path):
    path = write(tmp_path, 'variant = "BtcDet_1"\n[model.occupancy]\nfusion_layers = [1, 2]\n')
    with pytest.raises(InputError, match=r"model\.occupancy\.fusion_layers = \[1, 2\] conflicts with variant "
                                         r"BtcDet_1, which sets \[\]"):
        load_config(path)
    # Restating the variant's own value is fine; other occupancy fields stay free.
    ok = load_config(write(tmp_path, 'variant = "BtcDet_7"\n[model.occupancy]\nfusion_layers = [1]\ndelta = 0.5\n'))
    assert ok.model.occupancy.fusion_layers == (1,) and ok.model.occupancy.delta == 0.5
    # Without a variant the occupancy fields are free, but 'none' cannot fuse anything.
    with pytest.raises(InputError, match=r"'none' fuses nothing"):
        load_config(write(tmp_path, '[model.occupancy]\nsource = "none"\n'))


def test_configs_load_by_name_or_path(tmp_path):
    from btc_model.config import PACKAGED_CONFIGS, packaged_configs

    assert packaged_configs() == ["kitti_3class", "kitti_car", "synth_tiny", "waymo_tiny", "waymo_vehicle"]
    by_name = load_config("kitti_car")
    assert by_name == load_config("kitti_car.toml") == load_config(PACKAGED_CONFIGS / "kitti_car.toml")
    mine = tmp_path / "kitti_car.toml"  # a file of that name in the working directory wins over the packaged one
    mine.write_text("seed = 7\n")
    assert load_config(mine).seed == 7
    with pytest.raises(InputError, match=r"kitti_cars: no such config file, nor a packaged config of that name "
                                         r"\(kitti_3class, kitti_car, synth_tiny, waymo_tiny, waymo_vehicle\)"):
        load_config("kitti_cars")

