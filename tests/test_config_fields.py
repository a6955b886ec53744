"""Every config field is read by some code, and every numeric field declares its valid range.

A field that no code reads is a setting that silently does nothing (data.fov_only once was one). The first
test records which fields a tiny pipeline reads: one training step through `train`, then train- and eval-mode
forwards of the options that read fields of their own (hard integration, the region map, Cartesian Omega,
the point branches, both f_geo layouts and both aggregations, no ROI head).
"""

from __future__ import annotations

import dataclasses
import sys
import typing
from pathlib import Path

import numpy as np
import pytest
import torch

import btc_model.config as config_module
from btc_model.config import config_from_dict
from btc_model.data.collate import collate
from btc_model.data.dataset import DataSources
from btc_model.detector import BtcDet
from btc_model.train import dataset_from_config, train
from btc_prep.kitti import fov_mask
from conftest import synth_sources, tiny_config_tables

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.usefixtures("torch_one_thread")

CONFIG_CLASSES = [c for c in vars(config_module).values()
                  if isinstance(c, type) and dataclasses.is_dataclass(c) and c.__module__ == config_module.__name__]
ALL_FIELDS = {(c.__name__, f.name) for c in CONFIG_CLASSES for f in dataclasses.fields(c)}

# Reads made while these run only check or copy a config (types, ranges, cross-field checks, to-dict): they do
# not make a field do anything. Other reads inside config.py count: anchor_classes and the grid_size
# properties work for their callers, and config_from_dict applies `variant`.
CHECKING = {"validate", "_build", "_convert", "_plain"}
# dataclasses.replace copies every field, and the generated __eq__ / __hash__ / __repr__ (compiled from
# "<string>") touch all of them.
COPYING_FILES = {dataclasses.__file__, "<string>"}


def _counts(frame) -> bool:
    if frame.f_code.co_filename in COPYING_FILES:
        return False
    while frame is not None:
        if frame.f_code.co_filename == config_module.__file__ and frame.f_code.co_name in CHECKING:
            return False
        frame = frame.f_back
    return True


@pytest.fixture
def field_reads(monkeypatch):
    """The (class name, field name) pairs read while the test runs."""
    reads: set[tuple[str, str]] = set()
    for cls in CONFIG_CLASSES:
        names = frozenset(f.name for f in dataclasses.fields(cls))

        def getattribute(self, name, _cls=cls.__name__, _names=names):
            if name in _names and _counts(sys._getframe(1)):
                reads.add((_cls, name))
            return object.__getattribute__(self, name)

        monkeypatch.setattr(cls, "__getattribute__", getattribute, raising=False)
    return reads


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> DataSources:
    """Two small synthetic frames: half the beams, a coarser azimuth step and a 40 m range keep them cheap."""
    return synth_sources(tmp_path_factory.mktemp("synth"), distance_range=(6.0, 22.0), n_beams=32,
                         azimuth_step_deg=0.4, max_range=40.0)


def tiny(**overrides) -> dict:
    """btc_model/configs/synth_tiny.toml on a 25.6 m x 25.6 m range (a 20 x 20 BEV map), with dotted-key overrides."""
    return tiny_config_tables({"data": {"point_cloud_range": [0.0, -12.8, -3.0, 25.6, 12.8, 1.0]},
                               "optim": {"batch_size": 1}}, **overrides)


# Options whose code paths read fields that the tiny config's own path does not.
OPTIONS = [
    {"model.roi.point_branches": True, "model.roi.aggregation": "sparse", "model.roi.fgeo_layout": "paper"},
    {"model.occupancy.integration": "hard"},
    {"variant": "BtcDet_2"},  # region map
    {"variant": "BtcDet_3", "model.roi.fgeo_layout": "released"},  # Cartesian Omega
    {"model.roi.enabled": False},  # final boxes straight from the proposals
]


def test_every_config_field_is_read(scenes, tmp_path, field_reads):
    config = config_from_dict(tiny())
    train(config, scenes, tmp_path / "run", max_steps=1, progress=False)
    for overrides in OPTIONS:
        config = config_from_dict(tiny(**overrides))
        batch = collate([dataset_from_config(config, scenes, training=True)[0]])
        torch.manual_seed(0)
        model = BtcDet(config)
        model.loss(model.train()(batch), batch)
        with torch.no_grad():
            model.detect(model.eval()(batch))
    unread = sorted(f"{cls}.{name}" for cls, name in ALL_FIELDS - field_reads)
    assert not unread, f"config fields no code reads: {unread}"


def _numeric(tp) -> bool:
    return tp in (int, float) or any(_numeric(a) for a in typing.get_args(tp) if a is not Ellipsis)


def test_every_numeric_field_declares_its_range():
    missing = []
    for cls in CONFIG_CLASSES:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if not _numeric(hints[f.name]):
                continue
            if "range" not in f.metadata and not f.metadata.get("unbounded"):
                missing.append(f"{cls.__name__}.{f.name}")
    assert not missing, f"numeric fields without a declared range (_range, or _unbounded with a reason): {missing}"


def test_range_helper_needs_a_bound():
    with pytest.raises(TypeError):
        config_module._range()
    with pytest.raises(TypeError):
        config_module._range(ge=0, gt=0)


def test_fov_only_false_keeps_points_outside_the_image(scenes):
    inside, everything = (dataset_from_config(config_from_dict(tiny(**{"data.fov_only": fov})), scenes, training=False)
                          for fov in (True, False))
    points = everything.scene(0).points
    frame = everything.frames[0]
    in_image = fov_mask(points, everything.calib(0), (frame["image_width"], frame["image_height"]))
    assert not in_image.all()
    assert np.array_equal(inside.scene(0).points, points[in_image])
