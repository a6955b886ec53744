"""App. E occupancy metrics on hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from btc_prep.occupancy_metrics import OccupancyEvaluator, dense_probability, format_table, occupancy_metrics
from btc_prep.spherical import SphericalGrid, voxel_centres_cartesian

GRID = SphericalGrid(voxel_size=(1.0, 10.0, 10.0), r_range=(2.0, 12.0), phi_range=(-40.0, 40.0),
                     theta_range=(-20.0, 10.0), name="tiny")  # 10 x 8 x 3


def case():
    region = np.zeros(GRID.shape, dtype=bool)
    region[5:, :, :] = True                       # 5 * 8 * 3 = 120 region voxels
    target = np.zeros(GRID.shape, dtype=np.uint8)
    target[6, 4, 1] = target[7, 4, 1] = target[8, 4, 1] = 1   # 3 positives
    target[1, 4, 1] = 1                          # outside the region: ignored
    prob = np.zeros(GRID.shape, dtype=np.float32)
    prob[6, 4, 1] = 0.9   # TP at all thresholds
    prob[7, 4, 1] = 0.6   # TP at 0.3 and 0.5, FN at 0.7
    prob[8, 4, 1] = 0.2   # FN everywhere
    prob[9, 0, 0] = 0.4   # FP at 0.3 only
    prob[9, 7, 2] = 0.5   # FP at 0.3; 0.5 is not > 0.5
    prob[2, 4, 1] = 0.99  # outside the region: ignored
    return prob, region, target


def test_hand_made_counts():
    prob, region, target = case()
    # one box around voxel (6, 4, 1), one around the FP (9, 0, 0) and one far from any prediction
    c1, c2, c3 = voxel_centres_cartesian(np.array([[6, 4, 1], [9, 0, 0], [5, 2, 2]]), GRID)
    boxes = np.array([[*c1, 0.3, 0.3, 0.3, 0.0], [*c2, 0.3, 0.3, 0.3, 0.0], [*c3, 0.3, 0.3, 0.3, 0.0]])
    m3, m5, m7 = occupancy_metrics(prob, region, target, boxes, GRID)
    assert (m3.tp, m3.fp, m3.fn, m3.tn) == (2, 2, 1, 115)
    assert (m5.tp, m5.fp, m5.fn, m5.tn) == (2, 0, 1, 117)
    assert (m7.tp, m7.fp, m7.fn, m7.tn) == (1, 0, 2, 117)
    assert m3.precision == pytest.approx(0.5) and m3.recall == pytest.approx(2 / 3)
    assert m3.f1 == pytest.approx(2 * 0.5 * (2 / 3) / (0.5 + 2 / 3))
    assert m5.precision == 1.0 and m5.accuracy == pytest.approx(119 / 120)
    assert m7.recall == pytest.approx(1 / 3)
    assert (m3.covered_boxes, m5.covered_boxes, m7.covered_boxes) == (2, 1, 1)
    assert m3.object_coverage == pytest.approx(2 / 3) and m3.num_boxes == 3
    assert "precision" in format_table([m3, m5, m7])
    nothing = occupancy_metrics(np.zeros_like(prob), region, target, boxes, GRID)[0]  # no voxel predicted
    assert nothing.tp + nothing.fp == 0 and math.isnan(nothing.precision)
    assert "n/a" in format_table([nothing]) and "nan" not in format_table([nothing])


def test_accumulates_over_frames_and_nan_when_undefined():
    prob, region, target = case()
    ev = OccupancyEvaluator(GRID, thresholds=(0.5,))
    ev.add(prob, region, target, np.zeros((0, 7)))
    ev.add(np.zeros_like(prob), region, np.zeros_like(target), np.zeros((0, 7)))
    (m,) = ev.result()
    assert (m.tp, m.fp, m.fn, m.tn) == (2, 0, 1, 117 + 120)
    assert math.isnan(m.object_coverage)
    (empty,) = occupancy_metrics(np.zeros_like(prob), region, np.zeros_like(target), np.zeros((0, 7)), GRID, (0.5,))
    assert math.isnan(empty.precision) and math.isnan(empty.recall) and math.isnan(empty.f1)
    assert empty.accuracy == 1.0
    with pytest.raises(ValueError):
        ev.add(prob[:-1], region, target, np.zeros((0, 7)))


def test_dense_probability_scatter():
    d = dense_probability(np.array([[1, 2, 0], [9, 7, 2]]), np.array([0.25, 0.75]), GRID)
    assert d.shape == GRID.shape and d[1, 2, 0] == 0.25 and d[9, 7, 2] == 0.75 and d.sum() == pytest.approx(1.0)
