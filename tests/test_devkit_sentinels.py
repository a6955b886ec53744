"""2D-only detections: the devkit's sentinels (dimensions -1, location -1000, rotation_y -10) on a result
line. Hand-worked APs: such a line counts in bbox and AOS as a full line with the same 2D box does; a class
whose lines are all 2D-only is not evaluated in BEV / 3D; mixed with full lines, it is scored there as the
devkit scores it (a false positive at (-1000, -1000), or absorbed in BEV by a DontCare region, whose
sentinels make the same square)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from btc_model.evaluation import evaluate, load_frames
from btc_model.evaluation.iou import bev_overlap, box3d_overlap
from btc_prep.errors import InputError
from btc_prep.kitti import read_label

GT_ALPHA = 0.3
NO_BOX = "-1 -1 -1 -1000 -1000 -1000 -10"


def _bbox(k: int) -> str:
    """Car k's 2D box: 80 x 60 px side by side (touching boxes have no overlap), 60 px high (easy)."""
    return f"{100 + 80 * k} 100 {180 + 80 * k} 160"


def _box(k: int) -> str:
    """Car k's 3D box (h w l x y z ry), 8 m apart."""
    return f"1.5 1.6 3.9 {8 * k} 1.6 20 0.1"


def _gt(cars: int, dontcare: bool = False) -> str:
    lines = [f"Car 0.00 0 {GT_ALPHA} {_bbox(k)} {_box(k)}" for k in range(cars)]
    if dontcare:  # far from every detection's 2D box
        lines.append("DontCare -1 -1 -10 700 100 760 150 -1 -1 -1 -1000 -1000 -1000 -10")
    return "".join(line + "\n" for line in lines)


def _det(k: int, score: float, alpha: float = GT_ALPHA, box: str | None = None) -> str:
    return f"Car -1 -1 {alpha!r} {_bbox(k)} {box if box is not None else _box(k)} {score}\n"


def _evaluate(tmp_path: Path, gt: str, det: str):
    gt_dir, det_dir = tmp_path / "gt", tmp_path / "det"
    gt_dir.mkdir(exist_ok=True)
    det_dir.mkdir(exist_ok=True)
    (gt_dir / "000000.txt").write_text(gt)
    (det_dir / "000000.txt").write_text(det)
    frames = load_frames(gt_dir, det_dir)
    return evaluate(frames.gt, frames.pred, classes=("Car",))


def _aps(result, kind: str) -> list[tuple[float | None, float | None]]:
    return [(result.ap("Car", kind, d, recall_points=11), result.ap("Car", kind, d, recall_points=40))
            for d in ("easy", "moderate", "hard")]


def _lines_of_four_cars(two_d_only: bool) -> str:
    """Cars 0, 1, 2 found (scores 0.9, 0.8, 0.6; car 0 turned by pi/2 in alpha), a false positive at 0.7
    (car 5's place, where no car is); 3D boxes or the sentinels."""
    box = (lambda k: NO_BOX) if two_d_only else _box
    return (_det(0, 0.9, GT_ALPHA + math.pi / 2, box(0)) + _det(1, 0.8, box=box(1)) + _det(5, 0.7, box=box(5))
            + _det(2, 0.6, box=box(2)))


def test_a_2d_only_line_counts_in_bbox_and_aos_as_a_full_line(tmp_path):
    # n_gt = 4; TP scores 0.9, 0.8, 0.6 give the thresholds 0.9, 0.8, 0.6 (getThresholds keeps each: the
    # next recall step is never nearer). Precision there: 1/1, 2/2, 3/4 (the FP at 0.7 passes 0.6), the
    # samples beyond are 0: R11 = 100 * 1 / 11, R40 = 100 * (1 + 0.75) / 40 = 4.375.
    # AOS: similarity 0.5 for car 0, 1 for cars 1, 2: 0.5/1, 1.5/2, 2.5/4 -> max to the right 0.75, 0.75, 0.625:
    # R11 = 100 * 0.75 / 11, R40 = 100 * (0.75 + 0.625) / 40 = 3.4375.
    bbox = (100 / 11, 4.375)
    aos = (75 / 11, 3.4375)
    for two_d_only in (True, False):
        result = _evaluate(tmp_path, _gt(4), _lines_of_four_cars(two_d_only))
        for r11, r40 in _aps(result, "bbox"):
            assert r11 == pytest.approx(bbox[0], abs=1e-12) and r40 == pytest.approx(bbox[1], abs=1e-12)
        for r11, r40 in _aps(result, "aos"):
            assert r11 == pytest.approx(aos[0], abs=1e-9) and r40 == pytest.approx(aos[1], abs=1e-9)
        if two_d_only:  # no Car line has a 3D box: the devkit does not evaluate BEV and 3D
            assert _aps(result, "bev") == _aps(result, "3d") == [(None, None)] * 3
            assert result.evaluated[0].tolist() == [True, False, False, True]
        else:  # the same boxes in 3D: the same curve
            assert _aps(result, "3d") == _aps(result, "bbox")


def test_a_2d_only_line_beside_full_lines_is_scored_as_the_devkit_scores_it(tmp_path):
    # Car 1 found by a 2D-only line (0.9), car 0 by a full line (0.8).
    det = _det(1, 0.9, box=NO_BOX) + _det(0, 0.8)
    # bbox: both TPs, thresholds 0.9, 0.8, precision 1, 1: R11 = 100 / 11, R40 = 100 * 1 / 40.
    both = (100 / 11, 2.5)
    # BEV / 3D: one TP (car 0, threshold 0.8), at which the 2D-only line (0.9, at -1000) is a FP: precision
    # 1/2: R11 = 50 / 11, R40 = 0. Were the line left out, precision would be 1 and R11 100 / 11.
    half = (50 / 11, 0.0)
    result = _evaluate(tmp_path, _gt(2), det)
    for kind, want in (("bbox", both), ("bev", half), ("3d", half)):
        for r11, r40 in _aps(result, kind):
            assert (r11, r40) == pytest.approx(want, abs=1e-12), kind
    # A DontCare region carries the same sentinels: in BEV the devkit's polygons of both are the same 1 x 1
    # square (both rotation_y -10), so the line's criterion-0 overlap with it is 1 and it is no FP; in 3D
    # their vertical extents are empty and it stays one. BEV: precision 1 at the one threshold, R11 = 100 / 11.
    result = _evaluate(tmp_path, _gt(2, dontcare=True), det)
    for kind, want in (("bbox", both), ("bev", (100 / 11, 0.0)), ("3d", half)):
        for r11, r40 in _aps(result, kind):
            assert (r11, r40) == pytest.approx(want, abs=1e-12), kind


def test_sentinel_footprints_overlap_as_the_devkit_polygons():
    def sentinel(ry: float) -> np.ndarray:
        return np.array([[-1000.0, -1000.0, -1000.0, -1.0, -1.0, -1.0, ry]])
    # the same unit square: overlap 1; turned by pi/4 against each other: a regular octagon of area
    # 2 (sqrt 2 - 1), so criterion 0 gives that and the IoU that / (2 - that). At (-1000, -1000) the shoelace
    # sums products near 1e6, so about 1e-10 of the area is rounding.
    octagon = 2 * (math.sqrt(2) - 1)
    assert bev_overlap(sentinel(-10.0), sentinel(-10.0), 0)[0, 0] == 1.0
    assert bev_overlap(sentinel(-10.0), sentinel(-10.0 + math.pi / 4), 0)[0, 0] == pytest.approx(octagon, abs=1e-9)
    centred = np.array([[0.0, 0.0, 0.0, -1.0, -1.0, -1.0, 0.0]])
    turned = np.array([[0.0, 0.0, 0.0, -1.0, -1.0, -1.0, math.pi / 4]])
    assert bev_overlap(centred, turned)[0, 0] == pytest.approx(octagon / (2 - octagon), abs=1e-14)
    assert box3d_overlap(sentinel(-10.0), sentinel(-10.0), 0)[0, 0] == 0.0
    # a polygon with one negative side is mirrored (boost's area would be negative): no overlap
    mirrored = np.array([[-1000.0, -1000.0, -1000.0, 1.0, -1.0, 1.0, -10.0]])
    assert bev_overlap(mirrored, sentinel(-10.0), 0)[0, 0] == 0.0


@pytest.mark.parametrize("box", [
    "-1 1.6 3.9 0 1.6 20 0.1",  # one dimension the sentinel
    "1.5 1.6 3.9 -1000 -1000 -1000 -10",  # a box without a location
    "-1 -1 -1 0 1.6 20 -10",  # no dimensions, but a location
    "-1 -1 -1 -1000 1.6 -1000 -10",  # a part of the location
])
def test_a_line_mixing_sentinels_with_a_box_is_refused(tmp_path, box):
    path = tmp_path / "000000.txt"
    path.write_text(_det(0, 0.9) + _det(1, 0.8, box=box))
    with pytest.raises(InputError) as err:
        read_label(path, with_score=True)
    assert err.value.line == 2 and err.value.reason.startswith("Car mixes the devkit's no-3D-box values with a "
                                                               "3D box: h ")
    assert err.value.reason.endswith("(a 2D-only detection has dimensions -1 -1 -1 and location -1000 -1000 -1000)")


def test_ground_truth_keeps_needing_a_box(tmp_path):
    # The sentinels are for result lines; a labelled Car without a box would vanish from training.
    path = tmp_path / "000000.txt"
    path.write_text(f"Car 0.00 0 0.3 {_bbox(0)} {NO_BOX}\n")
    with pytest.raises(InputError, match=r"^.*:1: Car with non-positive dimensions h -1, w -1, l -1$"):
        read_label(path, with_score=False)
    path.write_text(_det(0, 0.9, box="0 1.6 3.9 0 1.6 20 0.1"))
    with pytest.raises(InputError, match=r":1: Car with non-positive dimensions h 0, w 1.6, l 3.9$"):
        read_label(path, with_score=True)


def test_btc_eval_accepts_2d_only_lines_and_refuses_a_mix(tmp_path):
    from cli.eval import main as eval_cli

    gt, det = tmp_path / "gt", tmp_path / "det"
    gt.mkdir()
    det.mkdir()
    (gt / "000000.txt").write_text(_gt(4))
    (det / "000000.txt").write_text(_lines_of_four_cars(True))
    result = CliRunner().invoke(eval_cli, ["--gt", str(gt), "--pred", str(det)])
    assert result.exit_code == 0, result.output
    (det / "000000.txt").write_text(_det(0, 0.9, box="1.5 1.6 3.9 -1000 -1000 -1000 -10"))
    out = tmp_path / "eval.json"
    result = CliRunner().invoke(eval_cli, ["--gt", str(gt), "--pred", str(det), "--out-json", str(out)])
    assert result.exit_code == 1 and not out.exists()
    assert result.output.splitlines()[-1].startswith(f"error: {det / '000000.txt'}:1: Car mixes the devkit's")
