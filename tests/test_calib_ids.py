"""The one calib parser (btc_prep.kitti.read_calib / calib_from_values) and the one ids reader
(read_image_set_lines): what they refuse, with which line, and that every command reading calibs or ids goes
through them."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from btc_prep import kitti
from btc_prep.errors import InputError
from btc_prep.kitti_calib_pool import KITTI_CALIB_POOL

# A calib file laid out as KITTI's (P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo on lines 1..7) with the
# sample's 2011_09_26 values.
P2 = "721.5377 0 609.5593 44.85728 0 721.5377 172.854 0.2163791 0 0 1 0.002745884"
R0 = "0.9999239 0.00983776 -0.007445048 -0.009869795 0.9999421 -0.004278459 0.007402527 0.004351614 0.9999631"
TR = ("0.007533745 -0.9999714 -0.000616602 -0.004069766 0.01480249 0.0007280733 -0.9998902 -0.07631618 "
      "0.9998621 0.00752379 0.01480755 -0.2717806")
IMU = "1 0 0 0 0 1 0 0 0 0 1 0"


def _lines(**override: str | None) -> list[str]:
    values = {"P0": P2, "P1": P2, "P2": P2, "P3": P2, "R0_rect": R0, "Tr_velo_to_cam": TR, "Tr_imu_to_velo": IMU}
    values.update(override)
    return [f"{k}: {v}" for k, v in values.items() if v is not None]


def _refused(tmp_path: Path, lines: list[str]) -> InputError:
    path = tmp_path / "calib.txt"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as err:
        kitti.read_calib(path)
    assert err.value.path == str(path)
    return err.value


def test_every_calib_of_the_sample_passes_and_equals_the_pool(kitti_root):
    files = sorted((kitti_root / "training" / "calib").glob("*.txt"))
    assert len(files) == 13
    for entry in KITTI_CALIB_POOL:
        pooled = entry.calib()
        for fid in entry.frames:
            calib = kitti.read_calib(kitti_root / "training" / "calib" / f"{fid}.txt")
            for key in kitti.CALIB_KEYS:
                np.testing.assert_array_equal(getattr(calib, key), getattr(pooled, key))
    assert sorted(f for e in KITTI_CALIB_POOL for f in e.frames) == [f.stem for f in files]


def test_a_calib_printed_with_four_decimals_passes(tmp_path):
    # Rounding to 4 decimals moves R R^T off the identity by up to about 1e-4, below the 1e-3 tolerance.
    def four(values: str) -> str:
        return " ".join(f"{float(v):.4f}" for v in values.split())
    path = tmp_path / "calib.txt"
    path.write_text("\n".join(_lines(P2=four(P2), R0_rect=four(R0), Tr_velo_to_cam=four(TR))) + "\n")
    calib = kitti.read_calib(path)
    assert calib.Tr_velo_to_cam[0, 1] == -1.0 and calib.R0_rect[1, 1] == 0.9999


def test_a_key_given_twice_is_refused_at_its_second_line(tmp_path):
    lines = _lines()
    err = _refused(tmp_path, [*lines[:5], "P2: " + P2.replace("721.5377", "700", 1), *lines[5:]])
    assert (err.line, err.reason) == (6, "P2 given twice (first on line 3)")
    # also a key no reader uses: which of the two a reader would take is just as unclear
    err = _refused(tmp_path, [*lines, "P0: " + P2])
    assert (err.line, err.reason) == (8, "P0 given twice (first on line 1)")


@pytest.mark.parametrize(("override", "line", "reason"), [
    ({"P2": None}, None, "missing calib key(s): P2"),
    ({"R0_rect": None, "Tr_velo_to_cam": None}, None, "missing calib key(s): R0_rect, Tr_velo_to_cam"),
    ({"Tr_velo_to_cam": " ".join(TR.split()[:11])}, 6, "Tr_velo_to_cam has 11 values, expected 12"),
    ({"R0_rect": R0 + " 0"}, 5, "R0_rect has 10 values, expected 9"),
    ({"P2": P2.replace("609.5593", "nan")}, 3, "P2 contains NaN/inf"),
    ({"R0_rect": R0.replace("0.9999421", "inf")}, 5, "R0_rect contains NaN/inf"),
    ({"R0_rect": R0.replace("0.9999421", "0.99x")}, 5, "non-numeric value in R0_rect"),
])
def test_missing_keys_counts_and_values(tmp_path, override, line, reason):
    err = _refused(tmp_path, _lines(**override))
    assert (err.line, err.reason) == (line, reason)


@pytest.mark.parametrize(("override", "line", "reason"), [
    # a rotation part of zeros: inverting velo_to_rect raised numpy's LinAlgError
    ({"Tr_velo_to_cam": "0 0 0 1 0 0 0 2 0 0 0 3"}, 6,
     "Tr_velo_to_cam rotation part is singular (determinant 0) and cannot be inverted: not a rigid motion"),
    # the identity scaled by 1.01: R R^T - I = (1.01^2 - 1) I = 0.0201 I
    ({"Tr_velo_to_cam": "1.01 0 0 0 0 1.01 0 0 0 0 1.01 0"}, 6,
     ("Tr_velo_to_cam rotation part is not orthonormal (R R^T differs from the identity by 0.0201, more than "
      "0.001): not a rigid motion")),
    # a mirror (x -> -x): orthonormal, determinant -1
    ({"Tr_velo_to_cam": "-1 0 0 0 0 1 0 0 0 0 1 0"}, 6,
     "Tr_velo_to_cam rotation part is a reflection (determinant -1), not a rotation: not a rigid motion"),
    # two equal rows: determinant 0
    ({"R0_rect": "1 0 0 1 0 0 0 0 1"}, 5, "R0_rect is singular (determinant 0) and cannot be inverted"),
    # a shear of 0.01: R R^T has 0.01 off the diagonal (and 1.0001 on it)
    ({"R0_rect": "1 0.01 0 0 1 0 0 0 1"}, 5,
     "R0_rect is not orthonormal (R R^T differs from the identity by 0.01, more than 0.001)"),
])
def test_transforms_that_are_not_rigid_motions(tmp_path, override, line, reason):
    err = _refused(tmp_path, _lines(**override))
    assert (err.line, err.reason) == (line, reason)


@pytest.mark.parametrize("p2", [
    "0 0 609.5593 44.85728 0 721.5377 172.854 0.2163791 0 0 1 0.002745884",  # fx = 0
    "721.5377 0 609.5593 44.85728 0 -721.5377 172.854 0.2163791 0 0 1 0.002745884",  # fy < 0
    "721.5377 0 609.5593 44.85728 0 721.5377 172.854 0.2163791 0 0 0 0.002745884",  # no depth row
    "721.5377 0 609.5593 44.85728 5 721.5377 172.854 0.2163791 0 0 1 0.002745884",  # not upper triangular
    "0 0 0 0 0 0 0 0 0 0 0 0",
])
def test_p2_without_a_camera_matrix(tmp_path, p2):
    err = _refused(tmp_path, _lines(P2=p2))
    assert err.line == 3 and err.reason.startswith("P2 left 3x3 part [")
    assert err.reason.endswith("is not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")


def test_a_skewed_camera_passes(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text("\n".join(_lines(P2=P2.replace(" 0 609.5593", " 0.5 609.5593", 1))) + "\n")
    assert kitti.read_calib(path).P2[0, 1] == 0.5


def test_table_values_go_through_the_same_check():
    values = {"P2": np.zeros(12), "R0_rect": np.eye(3).ravel(), "Tr_velo_to_cam": np.eye(4)[:3].ravel()}
    with pytest.raises(InputError) as err:
        kitti.calib_from_values("frames_train.parquet", values, frame="000042")
    assert err.value.line is None and str(err.value).startswith("frames_train.parquet: frame 000042: P2 left 3x3")
    with pytest.raises(InputError, match=r"^t: frame 7: missing calib key\(s\): Tr_velo_to_cam$"):
        kitti.calib_from_values("t", {"P2": values["P2"], "R0_rect": values["R0_rect"]}, frame="7")


# ------------------------------------------------------------------------------------------------- ids
def test_a_frame_listed_twice_is_refused_at_its_second_line(tmp_path):
    path = tmp_path / "ids.txt"
    path.write_text("000001\n\n000003\n 000001 \n000003\n")
    with pytest.raises(InputError) as err:
        kitti.read_image_set(path)
    assert (err.value.path, err.value.line) == (str(path), 4)
    assert err.value.reason == "frame 000001 listed twice (first on line 1)"
    path.write_text("000001\n\n000003\n")
    assert kitti.read_image_set_lines(path) == {"000001": 1, "000003": 3}


def test_btc_eval_ids_file_with_a_frame_twice(tmp_path):
    from cli.eval import main as eval_cli

    gt, pred = tmp_path / "gt", tmp_path / "pred"
    gt.mkdir()
    pred.mkdir()
    line = "Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59"
    for fid in ("000001", "000002"):
        (gt / f"{fid}.txt").write_text(line + "\n")
        (pred / f"{fid}.txt").write_text(line + " 0.9\n")
    ids = tmp_path / "val.txt"
    ids.write_text("000001\n000002\n000001\n")
    out = tmp_path / "eval.json"
    result = CliRunner().invoke(eval_cli, ["--gt", str(gt), "--pred", str(pred), "--ids", str(ids),
                                           "--out-json", str(out)])
    assert result.exit_code == 1 and not out.exists()
    assert result.output.splitlines()[-1] == f"error: {ids}:3: frame 000001 listed twice (first on line 1)"


def test_detect_frames_from_an_image_set_with_a_frame_twice(kitti_root, tmp_path):
    from btc_model.detect import kitti_frames

    (tmp_path / "ImageSets").mkdir()
    (tmp_path / "ImageSets" / "val.txt").write_text("000001\n000001\n")
    with pytest.raises(InputError, match=r"val\.txt:2: frame 000001 listed twice \(first on line 1\)$"):
        kitti_frames(tmp_path, "val", "training")


# ------------------------------------------------------------------------ every command reading calibs
SINGULAR_TR = "Tr_velo_to_cam: 0 0 0 1 0 0 0 2 0 0 0 3"


@pytest.fixture
def two_frames(kitti_root, tmp_path) -> Path:
    """A copy of the sample's frames 000001 and 000003 (train split) whose 000003 calib is rewritten by the
    test."""
    data = tmp_path / "data"
    for sub in ("velodyne", "label_2", "calib", "image_2"):
        (data / "training" / sub).mkdir(parents=True)
        for fid in ("000001", "000003"):
            src = next((kitti_root / "training" / sub).glob(f"{fid}.*"))
            shutil.copy(src, data / "training" / sub / src.name)
    (data / "ImageSets").mkdir()
    (data / "ImageSets" / "train.txt").write_text("000001\n000003\n")
    return data


def _replace_line(path: Path, key: str, new: str) -> int:
    lines = path.read_text().splitlines()
    i = next(i for i, ln in enumerate(lines) if ln.startswith(key + ":"))
    lines[i] = new
    path.write_text("\n".join(lines) + "\n")
    return i + 1


@pytest.mark.parametrize("bad", ["duplicate", "singular"])
def test_build_gtdb_refuses_a_bad_calib(two_frames, tmp_path, bad):
    from cli.prep import main as prep_cli

    calib = two_frames / "training" / "calib" / "000003.txt"
    if bad == "duplicate":
        text = calib.read_text()
        calib.write_text(text + "P2: " + P2 + "\n")
        line, says = len(text.splitlines()) + 1, "P2 given twice (first on line 3)"
    else:
        line = _replace_line(calib, "Tr_velo_to_cam", SINGULAR_TR)
        says = "Tr_velo_to_cam rotation part is singular"
    out = tmp_path / "gtdb"
    result = CliRunner().invoke(prep_cli, ["build-gtdb", "--data-root", str(two_frames), "--split", "train",
                                           "--out", str(out)])
    assert result.exit_code == 1 and "Traceback" not in result.output and not out.exists()
    last = result.output.splitlines()[-1]
    assert last.startswith(f"error: {calib}:{line}: {says}")


def test_btc_detect_and_btc_viz_refuse_a_bad_calib(two_frames, tmp_path):
    # The calib is read before the checkpoint, so a checkpoint path that does not exist never gets read.
    from cli.detect import main as detect_cli
    from cli.viz import main as viz_cli

    calib = two_frames / "training" / "calib" / "000003.txt"
    line = _replace_line(calib, "R0_rect", "R0_rect: 1 0 0 1 0 0 0 0 1")
    scans = two_frames / "training" / "velodyne"
    for cli, name in ((detect_cli, "btc-detect"), (viz_cli, "btc-viz")):
        out = tmp_path / name
        result = CliRunner().invoke(cli, ["--checkpoint", str(tmp_path / "absent.pt"), "--scans", str(scans),
                                          "--calib", str(calib), "--out", str(out)])
        assert result.exit_code == 1 and not out.exists(), name
        assert result.output.splitlines()[-1] == (f"error: {calib}:{line}: R0_rect is singular (determinant 0) "
                                                  "and cannot be inverted"), name


def test_recover_shapes_refuses_a_calib_changed_since_build_gtdb(two_frames, tmp_path):
    from cli.prep import main as prep_cli

    gtdb = tmp_path / "gtdb"
    runner = CliRunner()
    assert runner.invoke(prep_cli, ["build-gtdb", "--data-root", str(two_frames), "--split", "train",
                                    "--out", str(gtdb)]).exit_code == 0
    calib = two_frames / "training" / "calib" / "000003.txt"
    line = _replace_line(calib, "Tr_velo_to_cam", SINGULAR_TR)
    out = tmp_path / "recovered"
    result = runner.invoke(prep_cli, ["recover-shapes", "--data-root", str(two_frames), "--gtdb", str(gtdb),
                                      "--split", "train", "--out", str(out), "--mode", "eo", "--quiet"])
    assert result.exit_code == 1 and not out.exists()
    assert result.output.splitlines()[-1].startswith(f"error: {calib}:{line}: Tr_velo_to_cam rotation part is "
                                                     "singular")


def test_the_training_dataset_refuses_a_bad_calib_in_the_frames_table(two_frames, tmp_path):
    # btc-train and btc-eval --checkpoint read calibs from the gtdb's frames table (BtcDataset).
    from btc_model.data.dataset import BtcDataset, DataSources
    from btc_model.data.voxelize import VoxelGrid
    from btc_prep.gtdb import build_gtdb

    gtdb = tmp_path / "gtdb"
    build_gtdb(two_frames, "train", gtdb)
    frames = gtdb / "frames_train.parquet"
    table = pq.read_table(frames)
    tr = table.column("Tr_velo_to_cam").to_pylist()
    tr[1] = [0.0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0, 3]
    table = table.set_column(table.column_names.index("Tr_velo_to_cam"), "Tr_velo_to_cam", [tr])
    pq.write_table(table, frames, write_page_checksum=True)
    with pytest.raises(InputError) as err:
        BtcDataset(DataSources(two_frames, gtdb, "train"), ("Car",), VoxelGrid(), sampler=None)
    assert str(err.value) == (f"{frames}: frame 000003: Tr_velo_to_cam rotation part is singular (determinant 0) "
                              "and cannot be inverted: not a rigid motion")
