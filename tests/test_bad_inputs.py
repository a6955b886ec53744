"""The bad-input catalogue (docs/reliability.md): every command, given a bad, mismatched or dangerous input,
exits 1 with one line `error: PATH[:LINE]: reason` naming the file, prints no traceback and leaves its
output directory as it was (or absent) and its inputs untouched.

Each case builds its inputs from the real KITTI sample, or (WAYMO_CASES) from a small synthetic Waymo v2 root
and the stages' outputs made of it (a private copy where it damages them), and returns the command to run, the
path (and line) the error must name, a part of the reason it must give, and the directories that must not
change.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from btc_model.config import load_config
from btc_model.detector import BtcDet
from btc_model.train import TrainState, build_optimizer, save_checkpoint
from btc_prep.gtdb import GtdbConfig, build_gtdb
from btc_prep.parquet_io import list_column, read_table, table_writer, with_metadata, write_table, write_table_atomic
from btc_prep.runtime import OutputStage
from btc_prep.shapes import PaperHeuristic, ShapeConfig, assemble_shapes
from btc_prep.waymo import v2 as waymo_v2
from btc_prep.waymo.synth import WaymoSynthConfig, write_waymo_root
from cli.demo import main as demo_cli
from cli.eval import main as eval_cli
from cli.prep import main as prep_cli
from cli.train import main as train_cli

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "btc_model" / "configs" / "synth_tiny.toml"


@dataclass
class Env:
    """Inputs every case starts from, built once: never modified by a case (cases copy what they damage)."""

    data: Path
    gtdb: Path
    shapes: Path
    other_gtdb: Path  # the same frames built with other settings: another fingerprint
    checkpoint: Path
    root: Path


@pytest.fixture(scope="module")
def env(kitti_root, tmp_path_factory) -> Env:
    root = tmp_path_factory.mktemp("catalogue")
    data = root / "data"
    shutil.copytree(kitti_root, data)
    gtdb, other = root / "gtdb", root / "other_gtdb"
    for split in ("train", "val"):
        build_gtdb(data, split, gtdb)
        build_gtdb(data, split, other, GtdbConfig(mirror_tolerance=0.1))
    assemble_shapes(gtdb, root / "shapes", PaperHeuristic(ShapeConfig(topk=20)), classes=("Car",))
    config = load_config(TINY)
    model = BtcDet(config)
    optimizer, scheduler = build_optimizer(model, config, 1)
    save_checkpoint(root / "ckpt" / "latest.pt", model, optimizer, scheduler, TrainState(), config)
    return Env(data, gtdb, root / "shapes", other, root / "ckpt" / "latest.pt", root)


@dataclass
class Case:
    cli: Callable
    args: list[str]
    names: Path  # the file the error line must name
    line: int | None = None
    watch: list[Path] = field(default_factory=list)  # must be byte-identical afterwards (or stay absent)
    code: int = 1
    hold_lock: Path | None = None  # a directory another writer holds
    says: str | None = None  # a part of the reason the error line must give (every case sets it)


CASES: dict[str, Callable[[Env, Path], Case]] = {}


def case(fn: Callable[[Env, Path], Case]) -> Callable[[Env, Path], Case]:
    CASES[fn.__name__] = fn
    return fn


def _copy_data(env: Env, tmp: Path) -> Path:
    data = tmp / "data"
    shutil.copytree(env.data, data)
    return data


def _gtdb(data: Path, out: Path, split: str = "train") -> list[str]:
    return ["build-gtdb", "--data-root", str(data), "--split", split, "--out", str(out)]


def _label_case(env: Env, tmp: Path, line_no: int, make_line: Callable[[str], str], says: str) -> Case:
    """build-gtdb where line `line_no` of frame 000000's label file is replaced by make_line(old line)."""
    data = _copy_data(env, tmp)
    path = data / "training" / "label_2" / "000000.txt"
    lines = path.read_text().splitlines()
    lines[line_no - 1] = make_line(lines[line_no - 1])
    path.write_text("\n".join(lines) + "\n")
    out = tmp / "out"
    return Case(prep_cli, _gtdb(data, out), path, line_no, [out, data], says=says)


def _set_field(index: int, value: str) -> Callable[[str], str]:
    def edit(line: str) -> str:
        fields = line.split()
        fields[index] = value
        return " ".join(fields)
    return edit


# ---------------------------------------------------------------------------------------- label_2 files
@case
def label_zero_dimension(env, tmp):
    return _label_case(env, tmp, 1, _set_field(9, "0.00"),  # w of the Pedestrian line
                       "Pedestrian with non-positive dimensions h 1.89, w 0, l 1.2")


@case
def label_negative_dimension(env, tmp):
    return _label_case(env, tmp, 1, _set_field(10, "-1.5"),
                       "Pedestrian with non-positive dimensions h 1.89, w 0.48, l -1.5")


@case
def label_too_few_fields(env, tmp):
    return _label_case(env, tmp, 1, lambda line: " ".join(line.split()[:14]),
                       "14 fields, expected 15")


@case
def label_non_numeric(env, tmp):
    return _label_case(env, tmp, 1, _set_field(3, "abc"), "non-numeric field")


@case
def label_unknown_class(env, tmp):
    return _label_case(env, tmp, 1, _set_field(0, "Bus"), "unknown class 'Bus'")


@case
def label_nan(env, tmp):
    return _label_case(env, tmp, 1, _set_field(11, "nan"), "NaN/inf field")


@case
def label_not_utf8(env, tmp):
    data = _copy_data(env, tmp)
    path = data / "training" / "label_2" / "000003.txt"
    path.write_bytes(path.read_bytes() + b"Car 0.00 0 1.9 \xff\xfe\n")
    line = path.read_bytes().count(b"\n")
    return Case(prep_cli, _gtdb(data, tmp / "out"), path, line, [tmp / "out", data],
                says="not UTF-8 text (byte 0xff at offset 249)")


# ------------------------------------------------------------------------------------------ calib files
def _calib_case(env: Env, tmp: Path, edit: Callable[[list[str]], list[str]], line: int | None, says: str) -> Case:
    data = _copy_data(env, tmp)
    path = data / "training" / "calib" / "000003.txt"
    path.write_text("\n".join(edit(path.read_text().splitlines())) + "\n")
    return Case(prep_cli, _gtdb(data, tmp / "out"), path, line, [tmp / "out", data], says=says)


def _calib_line(lines: list[str], key: str) -> int:
    return next(i for i, line in enumerate(lines) if line.startswith(key + ":"))


@case
def calib_missing_key(env, tmp):
    return _calib_case(env, tmp, lambda lines: [ln for ln in lines if not ln.startswith("P2:")], None,
                       "missing calib key(s): P2")


@case
def calib_non_numeric(env, tmp):
    lines = (env.data / "training" / "calib" / "000003.txt").read_text().splitlines()
    i = _calib_line(lines, "R0_rect")

    def edit(ls):
        ls[i] = "R0_rect: 1 0 0 0 x 0 0 0 1"
        return ls
    return _calib_case(env, tmp, edit, i + 1, "non-numeric value in R0_rect")


@case
def calib_wrong_count(env, tmp):
    lines = (env.data / "training" / "calib" / "000003.txt").read_text().splitlines()
    i = _calib_line(lines, "Tr_velo_to_cam")

    def edit(ls):
        ls[i] = " ".join(ls[i].split()[:-1])
        return ls
    return _calib_case(env, tmp, edit, i + 1, "Tr_velo_to_cam has 11 values, expected 12")


@case
def calib_not_utf8(env, tmp):
    data = _copy_data(env, tmp)
    path = data / "training" / "calib" / "000003.txt"
    path.write_bytes(b"\xc3\x28" + path.read_bytes())
    return Case(prep_cli, _gtdb(data, tmp / "out"), path, 1, [tmp / "out", data],
                says="not UTF-8 text (byte 0xc3 at offset 0)")


# ------------------------------------------------------------------------------------------- velodyne
def _scan_case(env: Env, tmp: Path, damage: Callable[[bytes], bytes], says: str) -> Case:
    data = _copy_data(env, tmp)
    path = data / "training" / "velodyne" / "000007.bin"
    path.write_bytes(damage(path.read_bytes()))
    return Case(prep_cli, _gtdb(data, tmp / "out"), path, None, [tmp / "out", data], says=says)


@case
def scan_truncated(env, tmp):
    return _scan_case(env, tmp, lambda b: b[:-7],
                      "bytes is not a multiple of 16 (float32 x 4 per point): corrupt scan")


@case
def scan_empty(env, tmp):
    return _scan_case(env, tmp, lambda b: b"", "empty point cloud")


@case
def scan_nan(env, tmp):
    return _scan_case(env, tmp, lambda b: np.full(8, np.nan, "<f4").tobytes() + b[32:],
                      "2 points with NaN/inf values (first at point index 0)")


# ----------------------------------------------------------------------------------- ImageSets, images
def _image_set_case(env: Env, tmp: Path, text: bytes, line: int | None, says: str, remove: str | None = None
                    ) -> Case:
    data = _copy_data(env, tmp)
    path = data / "ImageSets" / "train.txt"
    path.write_bytes(text)
    if remove:
        (data / "training" / "velodyne" / f"{remove}.bin").unlink()
    return Case(prep_cli, _gtdb(data, tmp / "out"), path, line, [tmp / "out", data], says=says)


@case
def image_set_missing_scan(env, tmp):
    return _image_set_case(env, tmp, b"000000\n000003\n", 2, f"frame 000003: missing {tmp / 'data' / 'training' / 'velodyne' / '000003.bin'}",
                           remove="000003")


@case
def image_set_duplicate(env, tmp):
    return _image_set_case(env, tmp, b"000000\n000003\n000000\n", 3, "frame 000000 listed twice (first on line 1)")


@case
def image_set_not_a_number(env, tmp):
    return _image_set_case(env, tmp, b"000000\nframe7\n", 2, "frame id 'frame7' is not a number")


@case
def image_set_not_utf8(env, tmp):
    return _image_set_case(env, tmp, b"000000\n\x80\x81\n", 2, "not UTF-8 text (byte 0x80 at offset 7)")


@case
def image_set_empty(env, tmp):
    return _image_set_case(env, tmp, b"\n", None, "lists no frames: an empty split would give empty tables")


@case
def image_set_absent(env, tmp):
    out = tmp / "out"
    return Case(prep_cli, _gtdb(env.data, out, "test"), env.data / "ImageSets" / "test.txt", None, [out, env.data],
                says="ImageSets file not found")


@case
def image_not_png(env, tmp):
    data = _copy_data(env, tmp)
    path = data / "training" / "image_2" / "000000.png"
    path.write_bytes(b"GIF89a not a png at all")
    return Case(prep_cli, _gtdb(data, tmp / "out"), path, None, [tmp / "out", data], says="not a PNG file")


# ----------------------------------------------------------------------------------- output locations
@case
def gtdb_out_under_a_file(env, tmp):
    blocker = tmp / "file"
    blocker.write_text("x")
    out = blocker / "gtdb"
    return Case(prep_cli, _gtdb(env.data, out), out, None, [tmp, env.data],
                says=f"cannot create the output directory: {blocker} is a file")


@case
def gtdb_out_inside_scans(env, tmp):
    data = _copy_data(env, tmp)
    out = data / "training" / "velodyne" / "gtdb"
    return Case(prep_cli, _gtdb(data, out), out / "frames_train.parquet", None, [data],
                says=f"output lies inside the input {data / 'training' / 'velodyne'}; choose another output path")


@case
def gtdb_second_writer(env, tmp):
    out = tmp / "out"
    out.mkdir()
    return Case(prep_cli, _gtdb(env.data, out), out, None, [out, env.data], hold_lock=out,
                says="is writing here; wait for it to finish or choose another output directory")


@case
def gtdb_unknown_class(env, tmp):
    out = tmp / "out"
    return Case(prep_cli, _gtdb(env.data, out) + ["--classes", "Car,Bus"], Path("classes"), None, [out],
                says="class 'Bus' is not a KITTI class")


@case
def gtdb_mirror_tolerance_out_of_range(env, tmp):
    out = tmp / "out"
    return Case(prep_cli, _gtdb(env.data, out) + ["--mirror-tolerance", "2"], Path("mirror-tolerance"), None, [out],
                says="must be in [0, 1) m, got 2.0")


@case
def synth_over_real_data(env, tmp):
    data = _copy_data(env, tmp)
    return Case(prep_cli, ["synth", "--out", str(data), "--frames", "2", "--quiet"], data, None, [data],
                says="holds a dataset that btc-prep synth did not write (no synth.json); refusing to write over it")


@case
def synth_out_under_a_file(env, tmp):
    blocker = tmp / "file"
    blocker.write_text("x")
    return Case(prep_cli, ["synth", "--out", str(blocker / "d"), "--frames", "2", "--quiet"], blocker / "d", None,
                [tmp], says=f"cannot create the output directory: {blocker} is a file")


# ------------------------------------------------------------------------------------- assemble-shapes
def _shapes_args(gtdb: Path, out: Path, *extra: str) -> list[str]:
    return ["assemble-shapes", "--gtdb", str(gtdb), "--out", str(out), "--topk", "20", "--quiet", *extra]


def _gtdb_copy(env: Env, tmp: Path) -> Path:
    gtdb = tmp / "gtdb"
    shutil.copytree(env.gtdb, gtdb)
    return gtdb


@case
def shapes_unknown_class(env, tmp):
    out = tmp / "shapes"
    return Case(prep_cli, _shapes_args(env.gtdb, out, "--classes", "Bus"), env.gtdb / "objects_train.parquet",
                None, [out, env.gtdb], says="class 'Bus' is not a KITTI class")


@case
def shapes_class_absent_from_gtdb(env, tmp):
    out = tmp / "shapes"
    shutil.copytree(env.shapes, out)  # an earlier table must survive
    return Case(prep_cli, _shapes_args(env.gtdb, out, "--classes", "Tram"), env.gtdb / "objects_train.parquet",
                None, [out, env.gtdb], says="holds no Tram objects (it holds Car, Cyclist, Pedestrian, Van)")


@case
def shapes_missing_objects_table(env, tmp):
    gtdb = _gtdb_copy(env, tmp)
    (gtdb / "objects_train.parquet").unlink()
    return Case(prep_cli, _shapes_args(gtdb, tmp / "shapes"), gtdb / "objects_train.parquet", None,
                [tmp / "shapes", gtdb], says="Parquet file not found")


def _damage_parquet(path: Path, damage: Callable[[bytearray], bytearray]) -> None:
    path.write_bytes(bytes(damage(bytearray(path.read_bytes()))))


def _flip_data_page(data: bytearray) -> bytearray:
    # The middle of the file is column data: the footer (schema, metadata) stays readable.
    for i in range(len(data) // 3, len(data) // 3 + 64):
        data[i] ^= 0x5A
    return data


@case
def shapes_corrupt_data_page(env, tmp):
    gtdb = _gtdb_copy(env, tmp)
    _damage_parquet(gtdb / "objects_train.parquet", _flip_data_page)
    return Case(prep_cli, _shapes_args(gtdb, tmp / "shapes"), gtdb / "objects_train.parquet", None,
                [tmp / "shapes", gtdb], says="corrupt Parquet file")


@case
def shapes_truncated_table(env, tmp):
    gtdb = _gtdb_copy(env, tmp)
    _damage_parquet(gtdb / "objects_val.parquet", lambda d: d[: len(d) // 2])
    return Case(prep_cli, _shapes_args(gtdb, tmp / "shapes"), gtdb / "objects_val.parquet", None,
                [tmp / "shapes", gtdb], says="not a readable Parquet file")


@case
def shapes_table_of_other_split(env, tmp):
    gtdb = _gtdb_copy(env, tmp)
    shutil.copy(gtdb / "objects_val.parquet", gtdb / "objects_train.parquet")
    return Case(prep_cli, _shapes_args(gtdb, tmp / "shapes"), gtdb / "objects_train.parquet", None,
                [tmp / "shapes", gtdb], says="expected the gtdb objects table of split 'train', found "
                                             "'btcdet.gtdb/1' table 'objects' of split 'val'")


@case
def shapes_text_file_as_table(env, tmp):
    gtdb = _gtdb_copy(env, tmp)
    (gtdb / "objects_train.parquet").write_text("frame_id,class\n000000,Car\n")
    return Case(prep_cli, _shapes_args(gtdb, tmp / "shapes"), gtdb / "objects_train.parquet", None,
                [tmp / "shapes", gtdb], says="not a readable Parquet file")


@case
def shapes_second_writer(env, tmp):
    out = tmp / "shapes"
    shutil.copytree(env.shapes, out)
    return Case(prep_cli, _shapes_args(env.gtdb, out, "--classes", "Car"), out, None, [out], hold_lock=out,
                says="is writing here; wait for it to finish or choose another output directory")


# ----------------------------------------------------------------------------------------- bake-labels
def _bake_args(data: Path, gtdb: Path, out: Path, *extra: str, split: str = "val") -> list[str]:
    return ["bake-labels", "--data-root", str(data), "--gtdb", str(gtdb), "--split", split, "--out", str(out),
            "--quiet", *extra]


@case
def bake_scan_changed_since_gtdb(env, tmp):
    data = _copy_data(env, tmp)
    scan = data / "training" / "velodyne" / "000001.bin"
    points = np.fromfile(scan, "<f4")
    points[0] += 0.25  # same size, other content
    points.tofile(scan)
    return Case(prep_cli, _bake_args(data, env.gtdb, tmp / "labels"), scan, None, [tmp / "labels", data],
                says=f"differs in content from the scan {env.gtdb / 'frames_val.parquet'} was built from")


@case
def bake_scan_of_other_size(env, tmp):
    data = _copy_data(env, tmp)
    scan = data / "training" / "velodyne" / "000001.bin"
    scan.write_bytes(scan.read_bytes()[:-16])
    return Case(prep_cli, _bake_args(data, env.gtdb, tmp / "labels"), scan, None, [tmp / "labels", data],
                says=f"differs in size from the scan {env.gtdb / 'frames_val.parquet'} was built from")


@case
def bake_wrong_data_root(env, tmp):
    data = tmp / "elsewhere"
    (data / "training" / "velodyne").mkdir(parents=True)
    scan = data / "training" / "velodyne" / "000001.bin"
    return Case(prep_cli, _bake_args(data, env.gtdb, tmp / "labels"), scan, None, [tmp / "labels"],
                says=f"missing: {env.gtdb / 'frames_val.parquet'} lists frame 000001")


@case
def bake_shapes_from_other_gtdb(env, tmp):
    return Case(prep_cli, _bake_args(env.data, env.other_gtdb, tmp / "labels", "--shapes", str(env.shapes)),
                env.shapes / "shapes_val.parquet", None, [tmp / "labels", env.shapes],
                says=f"was assembled from another gtdb than {env.other_gtdb / 'objects_val.parquet'}")


@case
def bake_frames_and_objects_from_two_builds(env, tmp):
    gtdb = _gtdb_copy(env, tmp)
    shutil.copy(env.other_gtdb / "objects_val.parquet", gtdb / "objects_val.parquet")
    return Case(prep_cli, _bake_args(env.data, gtdb, tmp / "labels"), gtdb / "objects_val.parquet", None,
                [tmp / "labels", gtdb],
                says=f"comes from another build-gtdb run than {gtdb / 'frames_val.parquet'}; rebuild the split")


@case
def bake_gtdb_without_fingerprint(env, tmp):
    gtdb = _gtdb_copy(env, tmp)
    for name in ("frames_val.parquet", "objects_val.parquet"):
        table = read_table(gtdb / name)
        meta = json.loads(table.schema.metadata[b"btcdet"])
        del meta["fingerprint"]
        write_table_atomic(with_metadata(table, meta), gtdb / name)
    return Case(prep_cli, _bake_args(env.data, gtdb, tmp / "labels"), gtdb / "frames_val.parquet", None,
                [tmp / "labels", gtdb], says="has no provenance fingerprint")


@case
def bake_out_inside_scans(env, tmp):
    data = _copy_data(env, tmp)
    out = data / "training" / "velodyne"
    return Case(prep_cli, _bake_args(data, env.gtdb, out), out / "labels_val.parquet", None, [data],
                says=f"output lies inside the input {out}; choose another output path")


@case
def bake_classes_unknown(env, tmp):
    return Case(prep_cli, _bake_args(env.data, env.gtdb, tmp / "labels", "--classes", "Bus"),
                env.gtdb / "objects_val.parquet", None, [tmp / "labels"], says="class 'Bus' is not a KITTI class")


# -------------------------------------------------------------------------------------- recover-shapes
@case
def recover_out_is_data_root(env, tmp):
    data = _copy_data(env, tmp)
    args = ["recover-shapes", "--data-root", str(data), "--gtdb", str(env.gtdb), "--split", "val", "--out", str(data),
            "--mode", "eo", "--quiet"]
    return Case(prep_cli, args, data / "ImageSets", None, [data],
                says=f"output would hold the input {data / 'ImageSets' / 'val.txt'}")


@case
def recover_scan_changed_since_gtdb(env, tmp):
    data = _copy_data(env, tmp)
    scan = data / "training" / "velodyne" / "000008.bin"
    scan.write_bytes(scan.read_bytes()[16:] + scan.read_bytes()[:16])
    out = tmp / "recovered"
    args = ["recover-shapes", "--data-root", str(data), "--gtdb", str(env.gtdb), "--split", "val", "--out", str(out),
            "--mode", "eo", "--quiet"]
    return Case(prep_cli, args, scan, None, [data, out],
                says=f"differs in content from the scan {env.gtdb / 'frames_val.parquet'} was built from")


# -------------------------------------------------------------------------------------------- btc-train
def _train_args(env: Env, config: Path, out: Path, *extra: str, data: Path | None = None) -> list[str]:
    return ["--config", str(config), "--data-root", str(data or env.data), "--gtdb", str(env.gtdb), "--out",
            str(out), "--max-steps", "1", *extra]


def _config(tmp: Path, text: str) -> Path:
    path = tmp / "bad.toml"
    path.write_text(TINY.read_text() + text)
    return path


@case
def train_negative_lr(env, tmp):
    path = tmp / "bad.toml"
    text, n = re.subn(r"(?m)^lr = .*$", "lr = -1.0", TINY.read_text())
    assert n == 1, "synth_tiny.toml has no single top-level lr line to make negative"
    path.write_text(text)
    return Case(train_cli, _train_args(env, path, tmp / "run"), path, None, [tmp / "run"],
                says="optim.lr: must be > 0, got -1.0")


@case
def train_config_key_no_code_reads(env, tmp):
    path = _config(tmp, "\n[extra]\nmax_voxels_train = 16000\n")
    return Case(train_cli, _train_args(env, path, tmp / "run"), path, None, [tmp / "run"], says="unknown key extra")


@case
def train_config_not_toml(env, tmp):
    path = _config(tmp, "\nthis is = = not toml\n")
    return Case(train_cli, _train_args(env, path, tmp / "run"), path, None, [tmp / "run"],
                says="invalid TOML: Expected '=' after a key")


@case
def train_resume_random_bytes(env, tmp):
    out = tmp / "run"
    out.mkdir()
    (out / "latest.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    return Case(train_cli, _train_args(env, TINY, out, "--resume"), out / "latest.pt", None, [out],
                says="not a readable torch checkpoint (UnpicklingError)")


@case
def train_resume_truncated_checkpoint(env, tmp):
    out = tmp / "run"
    out.mkdir()
    (out / "latest.pt").write_bytes(env.checkpoint.read_bytes()[:5000])
    return Case(train_cli, _train_args(env, TINY, out, "--resume"), out / "latest.pt", None, [out],
                says="not a readable torch checkpoint")


@case
def train_fresh_run_over_a_run(env, tmp):
    out = tmp / "run"
    out.mkdir()
    shutil.copy(env.checkpoint, out / "latest.pt")
    (out / "log.jsonl").write_text('{"step": 1}\n')
    return Case(train_cli, _train_args(env, TINY, out), out, None, [out],
                says="holds a training run (latest.pt, log.jsonl): continue it with --resume")


@case
def train_scan_changed_since_gtdb(env, tmp):
    data = _copy_data(env, tmp)
    scan = data / "training" / "velodyne" / "000009.bin"
    points = np.fromfile(scan, "<f4")
    points[-1] = 7.0
    points.tofile(scan)
    return Case(train_cli, _train_args(env, TINY, tmp / "run", data=data), scan, None, [tmp / "run", data],
                says=f"differs in content from the scan {env.gtdb / 'frames_train.parquet'} was built from")


@case
def train_shapes_from_other_gtdb(env, tmp):
    args = _train_args(env, TINY, tmp / "run") + ["--shapes", str(env.shapes)]
    args[args.index("--gtdb") + 1] = str(env.other_gtdb)
    return Case(train_cli, args, env.shapes / "shapes_train.parquet", None, [tmp / "run"],
                says=f"was assembled from another gtdb than {env.other_gtdb / 'objects_train.parquet'}")


@case
def train_out_inside_data(env, tmp):
    data = _copy_data(env, tmp)
    out = data / "training" / "runs"
    return Case(train_cli, _train_args(env, TINY, out, data=data), out / "latest.pt", None, [data],
                says=f"output lies inside the input {data / 'training'}; choose another output path")


# --------------------------------------------------------------------------------------------- btc-eval
def _eval_args(gt: Path, pred: Path, *extra: str) -> list[str]:
    return ["--gt", str(gt), "--pred", str(pred), "--ids", str(gt.parent.parent / "ImageSets" / "val.txt"), *extra]


def _predictions(env: Env, tmp: Path, skip: int = 0) -> Path:
    """Ground truth copied as 16-field predictions, for the val frames except the first `skip`."""
    pred = tmp / "pred"
    pred.mkdir()
    ids = (env.data / "ImageSets" / "val.txt").read_text().split()
    for fid in ids[skip:]:
        lines = [ln for ln in (env.data / "training" / "label_2" / f"{fid}.txt").read_text().splitlines()
                 if ln.strip() and not ln.startswith("DontCare")]
        (pred / f"{fid}.txt").write_text("".join(f"{ln} 0.9\n" for ln in lines))
    return pred


@case
def eval_empty_pred_dir(env, tmp):
    pred = tmp / "pred"
    pred.mkdir()
    ids = (env.data / "ImageSets" / "val.txt").read_text().split()
    return Case(eval_cli, _eval_args(env.data / "training" / "label_2", pred), pred, None, [pred],
                says=f"no prediction file for any of the {len(ids)} frames (looked for {ids[0]}.txt, ...); "
                     "the directory holds 0 *.txt files")


@case
def eval_some_predictions_missing(env, tmp):
    pred = _predictions(env, tmp, skip=2)
    ids = (env.data / "ImageSets" / "val.txt").read_text().split()
    return Case(eval_cli, _eval_args(env.data / "training" / "label_2", pred), pred, None, [pred],
                says=f"no prediction file for 2 of {len(ids)} frames: {ids[0]}, {ids[1]} (--allow-missing")


@case
def eval_prediction_without_score(env, tmp):
    pred = _predictions(env, tmp)
    path = min(pred.iterdir())
    lines = path.read_text().splitlines()
    lines[0] = " ".join(lines[0].split()[:15])
    path.write_text("\n".join(lines) + "\n")
    return Case(eval_cli, _eval_args(env.data / "training" / "label_2", pred), path, 1, [pred],
                says="15 fields, expected 16")


@case
def eval_gt_malformed(env, tmp):
    data = _copy_data(env, tmp)
    gt = data / "training" / "label_2"
    fid = (data / "ImageSets" / "val.txt").read_text().split()[0]
    (gt / f"{fid}.txt").write_text("Car 0.00 0 1.0 1 2 3\n")
    pred = _predictions(env, tmp)
    return Case(eval_cli, _eval_args(gt, pred), gt / f"{fid}.txt", 1, [pred, data], says="7 fields, expected 15")


@case
def eval_json_under_a_file(env, tmp):
    pred = _predictions(env, tmp)
    blocker = tmp / "file"
    blocker.write_text("x")
    return Case(eval_cli, _eval_args(env.data / "training" / "label_2", pred, "--out-json", str(blocker / "r.json")),
                blocker / "r.json", None, [tmp], says=f"cannot be created: {blocker} is not a directory")


@case
def eval_json_into_gt_dir(env, tmp):
    data = _copy_data(env, tmp)
    gt = data / "training" / "label_2"
    pred = _predictions(env, tmp)
    return Case(eval_cli, _eval_args(gt, pred, "--out-json", str(gt / "r.json")), gt / "r.json", None, [data, pred],
                says=f"output lies inside the input {gt}; choose another output path")


@case
def eval_checkpoint_not_torch(env, tmp):
    ckpt = tmp / "model.pt"
    ckpt.write_text("not a checkpoint\n")
    args = ["--checkpoint", str(ckpt), "--data-root", str(env.data), "--gtdb", str(env.gtdb), "--out-dir",
            str(tmp / "pred")]
    return Case(eval_cli, args, ckpt, None, [tmp / "pred"], says="not a readable torch checkpoint (UnpicklingError)")


@case
def eval_checkpoint_truncated(env, tmp):
    ckpt = tmp / "model.pt"
    ckpt.write_bytes(env.checkpoint.read_bytes()[: env.checkpoint.stat().st_size // 2])
    args = ["--checkpoint", str(ckpt), "--data-root", str(env.data), "--gtdb", str(env.gtdb), "--out-dir",
            str(tmp / "pred")]
    return Case(eval_cli, args, ckpt, None, [tmp / "pred"], says="not a readable torch checkpoint")


@case
def eval_checkpoint_predictions_into_labels(env, tmp):
    data = _copy_data(env, tmp)
    out = data / "training" / "label_2"
    args = ["--checkpoint", str(env.checkpoint), "--data-root", str(data), "--gtdb", str(env.gtdb), "--out-dir",
            str(out)]
    return Case(eval_cli, args, out, None, [data],
                says=f"output lies inside the input {data / 'training'}; choose another output path")


# ------------------------------------------------------------------------------------------------- demo
@case
def demo_bad_config(env, tmp):
    path = tmp / "bad.toml"
    path.write_text(TINY.read_text().replace("epochs = 2\n", "epochs = 0\n", 1))
    return Case(demo_cli, ["--out", str(tmp / "demo"), "--config", str(path)], path, None, [tmp / "demo"],
                says="optim.epochs: must be >= 1, got 0")


@case
def demo_out_under_a_file(env, tmp):
    blocker = tmp / "file"
    blocker.write_text("x")
    return Case(demo_cli, ["--out", str(blocker / "demo"), "--frames", "4"], blocker / "demo" / "data", None, [tmp],
                says=f"cannot create the output directory: {blocker} is a file")


# ------------------------------------------------------------------------------------------------ Waymo
# A synthetic v2 root (2 training segments, 1 validation segment, 2 frames each) and what every stage made of
# it, built once; cases copy what they damage, and every output folder holds an earlier run's output.
@dataclass
class WaymoEnv:
    v2: Path
    gtdb: Path  # training and validation
    sharded: Path  # training as shards 1/2 and 2/2
    other: Path  # shard 2/2 of training built with --first-return-only: other settings
    shapes: Path
    labels: Path  # labels_validation.parquet: an earlier bake-labels output
    run: Path  # a training run (latest.pt, empty log.jsonl) of `config`
    config: Path  # a tiny Waymo training config


WAYMO_CASES: dict[str, Callable[[WaymoEnv, Path], Case]] = {}


def waymo_case(fn: Callable[[WaymoEnv, Path], Case]) -> Callable[[WaymoEnv, Path], Case]:
    WAYMO_CASES[fn.__name__] = fn
    return fn


def _waymo_config(path: Path) -> Path:
    """synth_tiny with Waymo's dataset, class, grid and anchor: a cheap model over a Waymo gtdb."""
    text = TINY.read_text().replace('classes = ["Car"]', 'dataset = "waymo"\nclasses = ["Vehicle"]\nfov_only = false')
    text = text.replace('[["Car", 4]]', '[["Vehicle", 2]]').replace('grid = "kitti_coarse"', 'grid = "waymo"')
    text = re.sub(r"(?m)^point_cloud_range = .*$", "point_cloud_range = [-25.6, -25.6, -4.2, 25.6, 25.6, 1.8]", text)
    text = re.sub(r"(?m)^voxel_size = .*$", "voxel_size = [0.16, 0.16, 0.15]", text)
    text += ('\n[[model.rpn.anchors]]\nname = "Vehicle"\nsize = [4.7, 2.1, 1.7]\nbottom_height = -2.2\n'
             'matched_threshold = 0.55\nunmatched_threshold = 0.4\n')
    path.write_text(text)
    return path


def _prep_ok(args: list[str]) -> None:
    result = CliRunner().invoke(prep_cli, args)
    assert result.exit_code == 0, result.output


def _waymo_gtdb_args(v2: Path, out: Path, split: str = "training", *extra: str) -> list[str]:
    return ["build-gtdb", "--dataset", "waymo", "--data-root", str(v2), "--split", split, "--out", str(out), *extra]


@pytest.fixture(scope="module")
def wenv(tmp_path_factory) -> WaymoEnv:
    root = tmp_path_factory.mktemp("waymo_catalogue")
    v2 = root / "v2"
    write_waymo_root(v2, WaymoSynthConfig(seed=11, training_segments=2, validation_segments=1, frames=2))
    gtdb, sharded, other = root / "gtdb", root / "sharded", root / "other"
    for split in ("training", "validation"):
        _prep_ok(_waymo_gtdb_args(v2, gtdb, split))
    for k in (1, 2):
        _prep_ok(_waymo_gtdb_args(v2, sharded, "training", "--shard", f"{k}/2"))
    _prep_ok(_waymo_gtdb_args(v2, other, "training", "--shard", "2/2", "--first-return-only"))
    _prep_ok(["assemble-shapes", "--gtdb", str(gtdb), "--out", str(root / "shapes"), "--topk", "20", "--quiet"])
    _prep_ok(["bake-labels", "--gtdb", str(gtdb), "--shapes", str(root / "shapes"), "--split", "validation",
              "--out", str(root / "labels"), "--grid", "waymo", "--quiet"])
    config_path = _waymo_config(root / "waymo_tiny.toml")
    config = load_config(config_path)
    model = BtcDet(config)
    optimizer, scheduler = build_optimizer(model, config, 1)
    save_checkpoint(root / "run" / "latest.pt", model, optimizer, scheduler, TrainState(), config)
    (root / "run" / "log.jsonl").write_text("")
    return WaymoEnv(v2, gtdb, sharded, other, root / "shapes", root / "labels", root / "run", config_path)


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# build-gtdb --dataset waymo
def _segment_file(v2: Path, component: str) -> Path:
    """The first training segment's file of a component."""
    return min((v2 / "training" / component).glob("*.parquet"))


def _waymo_build_case(env: WaymoEnv, tmp: Path, damage: Callable[[Path], Path], says: str) -> Case:
    """build-gtdb of a copy of the v2 root that damage(root) breaks (returning the path the error must name),
    into a copy of the gtdb: the earlier tables and stores of both splits must survive."""
    v2 = _copy(env.v2, tmp / "v2")
    names = damage(v2)
    out = _copy(env.gtdb, tmp / "gtdb")
    return Case(prep_cli, _waymo_gtdb_args(v2, out), names, None, [out, v2], says=says)


def _edit_top_image(path: Path, edit: Callable[[pa.Table, str, int], pa.Array], column: str) -> Path:
    """Replace `column` of a lidar component file by edit(table, column, row of frame 0's TOP image)."""
    table = pq.read_table(path)
    row = int(np.flatnonzero(table.column(waymo_v2.LASER).to_numpy() == 1)[0])
    index = table.schema.get_field_index(column)
    pq.write_table(table.set_column(index, table.schema.field(index), edit(table, column, row)), path)
    return path


def _drop_last_value(table: pa.Table, column: str, row: int) -> pa.Array:
    col = table.column(column).combine_chunks()
    offsets = col.offsets.to_numpy().copy()
    values = np.delete(col.values.to_numpy(), offsets[row + 1] - 1)
    offsets[row + 1:] -= 1
    return pa.ListArray.from_arrays(pa.array(offsets, pa.int32()), pa.array(values, pa.float32()))


def _halve_rows(table: pa.Table, column: str, row: int) -> pa.Array:
    """[64, 2650, 4] -> [32, 5300, 4]: the same number of values, but not one row per beam."""
    shapes = table.column(column).combine_chunks().values.to_numpy().copy().reshape(-1, 3)
    shapes[row, :2] = shapes[row, 0] // 2, shapes[row, 1] * 2
    return pa.FixedSizeListArray.from_arrays(pa.array(shapes.ravel(), pa.int32()), 3)


@waymo_case
def waymo_missing_component_folder(env, tmp):
    def damage(v2):
        shutil.rmtree(v2 / "training" / "lidar_pose")
        return v2 / "training" / "lidar_pose"
    return _waymo_build_case(env, tmp, damage, "missing component folder")


@waymo_case
def waymo_segment_missing_from_one_component(env, tmp):
    def damage(v2):
        path = _segment_file(v2, "lidar_box")
        path.unlink()
        return path
    return _waymo_build_case(env, tmp, damage, "has no lidar_box file")


@waymo_case
def waymo_range_image_values_differ_from_shape(env, tmp):
    def damage(v2):
        return _edit_top_image(_segment_file(v2, "lidar"), _drop_last_value, waymo_v2.RANGE_IMAGE[1][0])
    return _waymo_build_case(env, tmp, damage, "has 678399 values, but its shape [64, 2650, 4] needs 678400")


@waymo_case
def waymo_range_image_rows_differ_from_beams(env, tmp):
    def damage(v2):
        return _edit_top_image(_segment_file(v2, "lidar"), _halve_rows, waymo_v2.RANGE_IMAGE[1][1])
    return _waymo_build_case(env, tmp, damage, "has 32 rows, but laser 1 has 64 beam inclinations")


@waymo_case
def waymo_truncated_component_file(env, tmp):
    def damage(v2):
        path = _segment_file(v2, "lidar")
        _damage_parquet(path, lambda d: d[: len(d) // 2])
        return path
    return _waymo_build_case(env, tmp, damage, "not a readable Parquet file")


def _nan_in(component: str, column: str, value: float = float("nan")):
    """A damage() that sets the first value of `column` in the first training segment's `component` file."""
    def damage(v2):
        path = _segment_file(v2, component)
        table = pq.read_table(path)
        index = table.schema.get_field_index(column)
        col = table.column(column).combine_chunks()
        if pa.types.is_floating(col.type):
            values = col.to_numpy(zero_copy_only=False).copy()
            values[0] = value
            new = pa.array(values, col.type)
        else:  # a list column: its first value
            flat = col.values.to_numpy(zero_copy_only=False).copy()
            flat[0] = value
            new = (pa.FixedSizeListArray.from_arrays(pa.array(flat), col.type.list_size)
                   if pa.types.is_fixed_size_list(col.type) else pa.ListArray.from_arrays(col.offsets, pa.array(flat)))
        pq.write_table(table.set_column(index, table.schema.field(index), new), path)
        return path
    return damage


@waymo_case
def waymo_nan_box_size(env, tmp):
    return _waymo_build_case(env, tmp, _nan_in("lidar_box", waymo_v2.BOX_SIZE[0]),
                             "the box of row 0 holds a NaN or infinite value")


@waymo_case
def waymo_infinite_vehicle_pose(env, tmp):
    return _waymo_build_case(env, tmp, _nan_in("vehicle_pose", waymo_v2.WORLD_FROM_VEHICLE, float("inf")),
                             "world_from_vehicle.transform of row 0 holds a NaN or infinite value")


@waymo_case
def waymo_nan_in_a_range_image(env, tmp):
    return _waymo_build_case(env, tmp, _nan_in("lidar", waymo_v2.RANGE_IMAGE[1][0]), "holds a NaN or infinite value")


@waymo_case
def waymo_zero_box_size(env, tmp):
    return _waymo_build_case(env, tmp, _nan_in("lidar_box", waymo_v2.BOX_SIZE[1], 0.0),
                             "the box of row 0 has a size <= 0")


@waymo_case
def waymo_missing_column(env, tmp):
    def damage(v2):
        path = _segment_file(v2, "lidar_box")
        pq.write_table(pq.read_table(path).drop_columns([waymo_v2.BOX_HEADING]), path)
        return path
    return _waymo_build_case(env, tmp, damage, f"missing column '{waymo_v2.BOX_HEADING}'")


@waymo_case
def waymo_root_given_to_kitti_build(env, tmp):
    out = _copy(env.gtdb, tmp / "gtdb")
    return Case(prep_cli, ["build-gtdb", "--data-root", str(env.v2), "--out", str(out)],
                env.v2 / "ImageSets" / "train.txt", None, [out, env.v2], says="build it with --dataset waymo")


@waymo_case
def kitti_root_given_to_waymo_build(env, tmp):
    kitti = tmp / "kitti"
    for sub in ("ImageSets", "training/velodyne", "training/label_2", "training/calib"):
        (kitti / sub).mkdir(parents=True)
    (kitti / "ImageSets" / "train.txt").write_text("000000\n")
    out = _copy(env.gtdb, tmp / "gtdb")
    return Case(prep_cli, _waymo_gtdb_args(kitti, out), kitti / "training" / "lidar", None, [out, kitti],
                says="as a KITTI root: build it without --dataset waymo")


# sharded splits
def _bake_waymo(gtdb: Path, out: Path, *extra: str, split: str = "training") -> list[str]:
    return ["bake-labels", "--gtdb", str(gtdb), "--split", split, "--out", str(out), "--grid", "waymo", "--quiet",
            *extra]


def _shard(gtdb: Path, table: str, k: int, n: int = 2) -> Path:
    return gtdb / f"{table}_training.shard-{k}-of-{n}.parquet"


@waymo_case
def waymo_shard_missing(env, tmp):
    gtdb = _copy(env.sharded, tmp / "gtdb")
    _shard(gtdb, "frames", 2).unlink()
    out = _copy(env.labels, tmp / "labels")
    return Case(prep_cli, _bake_waymo(gtdb, out), _shard(gtdb, "frames", 2), None, [out, gtdb],
                says="missing: shard 2 of 2 of split 'training' (run build-gtdb --shard 2/2)")


@waymo_case
def waymo_shard_missing_at_assemble_shapes(env, tmp):
    gtdb = _copy(env.sharded, tmp / "gtdb")
    _shard(gtdb, "objects", 1).unlink()
    out = _copy(env.shapes, tmp / "shapes")
    return Case(prep_cli, ["assemble-shapes", "--gtdb", str(gtdb), "--out", str(out), "--topk", "20", "--quiet"],
                _shard(gtdb, "objects", 1), None, [out, gtdb], says="missing: shard 1 of 2")


@waymo_case
def waymo_shard_from_other_settings(env, tmp):
    gtdb = _copy(env.sharded, tmp / "gtdb")
    for table in ("frames", "objects"):
        shutil.copy(_shard(env.other, table, 2), _shard(gtdb, table, 2))
    out = _copy(env.labels, tmp / "labels")
    return Case(prep_cli, _bake_waymo(gtdb, out), _shard(gtdb, "frames", 2), None, [out, gtdb],
                says="was built with other settings than")


@waymo_case
def waymo_shards_of_two_counts(env, tmp):
    gtdb = _copy(env.sharded, tmp / "gtdb")
    for table in ("frames", "objects"):
        shutil.copy(_shard(gtdb, table, 1), _shard(gtdb, table, 1, 3))
    out = _copy(env.labels, tmp / "labels")
    return Case(prep_cli, _bake_waymo(gtdb, out), _shard(gtdb, "frames", 1, 3), None, [out, gtdb],
                says="with different counts (2, 3)")


# the points store
def _store(gtdb: Path, folder: str = "scans_training") -> Path:
    return min((gtdb / folder).glob("*.parquet"))


def _flip_store(gtdb: Path) -> Path:
    path = _store(gtdb)
    _damage_parquet(path, _flip_data_page)
    return path


def _truncate_store(gtdb: Path) -> Path:
    path = _store(gtdb)
    _damage_parquet(path, lambda d: d[:-100])
    return path


def _rewrite_store(gtdb: Path) -> Path:
    """Frame 0's points moved, written with valid page checksums and the old footer (frame ids and hashes):
    only the hash of the frame read can tell."""
    path = _store(gtdb)
    store = pq.ParquetFile(path)
    schema = store.schema_arrow
    groups = [store.read_row_group(i) for i in range(store.num_row_groups)]
    points = groups[0].column("points")[0].values.to_numpy().reshape(-1, 4).copy()
    points[0, 0] += 0.25
    groups[0] = pa.Table.from_arrays([groups[0].column("frame_id"), list_column([points])], schema=schema)
    with table_writer(path, schema) as writer:
        for group in groups:
            writer.write_table(group.replace_schema_metadata(schema.metadata))
    return path


@waymo_case
def waymo_v2_root_as_data_root_at_bake_labels(env, tmp):
    out = _copy(env.labels, tmp / "labels")
    return Case(prep_cli, _bake_waymo(env.gtdb, out, "--data-root", str(env.v2)), env.v2, None, [out],
                says="a Waymo gtdb reads its scans from its own folder")


@waymo_case
def waymo_store_bit_flip_at_bake_labels(env, tmp):
    gtdb = _copy(env.gtdb, tmp / "gtdb")
    out = _copy(env.labels, tmp / "labels")
    return Case(prep_cli, _bake_waymo(gtdb, out), _flip_store(gtdb), None, [out, gtdb],
                says="CRC checksum verification failed")


@waymo_case
def waymo_store_truncated_at_bake_labels(env, tmp):
    gtdb = _copy(env.gtdb, tmp / "gtdb")
    out = _copy(env.labels, tmp / "labels")
    return Case(prep_cli, _bake_waymo(gtdb, out), _truncate_store(gtdb), None, [out, gtdb],
                says="not a readable Parquet file")


@waymo_case
def waymo_store_rewritten_at_bake_labels(env, tmp):
    gtdb = _copy(env.gtdb, tmp / "gtdb")
    out = _copy(env.labels, tmp / "labels")
    return Case(prep_cli, _bake_waymo(gtdb, out), _rewrite_store(gtdb), None, [out, gtdb],
                says="differs in content from what")


@waymo_case
def waymo_store_of_other_build_at_bake_labels(env, tmp):
    gtdb = _copy(env.sharded, tmp / "gtdb")
    path = _store(gtdb, "scans_training.shard-2-of-2")
    shutil.copy(_store(env.other, "scans_training.shard-2-of-2"), path)
    out = _copy(env.labels, tmp / "labels")
    return Case(prep_cli, _bake_waymo(gtdb, out), path, None, [out, gtdb],
                says="(a points store of another build-gtdb run)")


# btc-train: --resume of an earlier run, which must survive
def _train_waymo(env: WaymoEnv, gtdb: Path, out: Path, *extra: str, config: Path | None = None) -> list[str]:
    return ["--config", str(config or env.config), "--gtdb", str(gtdb), "--split", "training", "--out", str(out),
            "--resume", "--max-steps", "1", *extra]


# A store damaged inside a frame shows when the first step reads it (the start checks footers only), while the
# epoch's progress bar is open: the error must still be a line of its own.


@waymo_case
def waymo_v2_root_as_data_root_at_train(env, tmp):
    run = _copy(env.run, tmp / "run")
    return Case(train_cli, _train_waymo(env, env.gtdb, run, "--data-root", str(env.v2)), env.v2, None, [run],
                says="a Waymo gtdb reads its scans from its own folder")


@waymo_case
def waymo_store_bit_flip_at_train(env, tmp):
    gtdb = _copy(env.gtdb, tmp / "gtdb")
    run = _copy(env.run, tmp / "run")
    return Case(train_cli, _train_waymo(env, gtdb, run), _flip_store(gtdb), None, [run, gtdb],
                says="CRC checksum verification failed")


@waymo_case
def waymo_store_rewritten_at_train(env, tmp):
    gtdb = _copy(env.gtdb, tmp / "gtdb")
    run = _copy(env.run, tmp / "run")
    return Case(train_cli, _train_waymo(env, gtdb, run), _rewrite_store(gtdb), None, [run, gtdb],
                says="differs in content from what")


@waymo_case
def waymo_store_truncated_at_train(env, tmp):
    gtdb = _copy(env.gtdb, tmp / "gtdb")
    run = _copy(env.run, tmp / "run")
    return Case(train_cli, _train_waymo(env, gtdb, run), _truncate_store(gtdb), None, [run, gtdb],
                says="not a readable Parquet file")


@waymo_case
def waymo_kitti_config_at_train(env, tmp):
    run = _copy(env.run, tmp / "run")
    return Case(train_cli, _train_waymo(env, env.gtdb, run, config=TINY), env.gtdb / "frames_training.parquet", None,
                [run], says="holds waymo frames, but the config is for kitti")


# btc-eval --dataset waymo
@waymo_case
def waymo_eval_prediction_outside_split(env, tmp):
    ids = read_table(env.gtdb / "frames_validation.parquet").column("frame_id").to_pylist()
    stranger = read_table(env.gtdb / "frames_training.parquet").column("frame_id")[0].as_py()
    pred = tmp / "detections.parquet"
    box = dict(zip(("x", "y", "z", "l", "w", "h", "yaw"), ([v] for v in (10.0, 0.0, 1.0, 4.5, 2.0, 1.6, 0.0))))
    table = pa.table({"frame_id": [stranger], "class": ["Vehicle"], "score": [0.9], **box})
    write_table(with_metadata(table, {"schema": "btcdet.detections/1", "frame_ids": [*ids, stranger]}), pred)
    report = tmp / "report.json"
    report.write_text('{"frames": 2}\n')  # an earlier evaluation's report
    args = ["--dataset", "waymo", "--gtdb", str(env.gtdb), "--pred", str(pred), "--out-json", str(report)]
    return Case(eval_cli, args, pred, None, [report, pred], says=f"frame {stranger} is not in split 'validation'")


# ------------------------------------------------------------------------------------------------ runner
def _snapshot(path: Path) -> dict | None:
    if not path.exists():
        return None
    if path.is_file():
        return {".": hashlib.sha256(path.read_bytes()).hexdigest()}
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(path.rglob("*"))}


def test_catalogue_is_large_enough():
    assert len(CASES) >= 45 and len(WAYMO_CASES) >= 20


def _check(c: Case) -> None:
    before = {w: _snapshot(w) for w in c.watch}
    holder = OutputStage(c.hold_lock) if c.hold_lock else None
    if holder:
        holder.__enter__()
    try:
        result = CliRunner().invoke(c.cli, c.args)
    finally:
        if holder:
            holder.discard()
            holder.__exit__(None, None, None)
    assert result.exit_code == c.code, (result.output, result.exception)
    assert isinstance(result.exception, SystemExit), result.exception
    assert "Traceback" not in result.output + result.stderr
    last = result.stderr.strip().splitlines()[-1]
    where = f"{c.names}:{c.line}:" if c.line is not None else f"{c.names}"
    assert last.startswith("error: ") and where in last, last
    assert c.says, "a case must give the reason its error line states"
    assert c.says in last, (c.says, last)
    for w in c.watch:
        assert _snapshot(w) == before[w], f"{w} changed"


@pytest.mark.usefixtures("torch_one_thread")
@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input(name, env, tmp_path):
    _check(CASES[name](env, tmp_path))


@pytest.mark.usefixtures("torch_one_thread")
@pytest.mark.parametrize("name", sorted(WAYMO_CASES))
def test_waymo_bad_input(name, wenv, tmp_path):
    _check(WAYMO_CASES[name](wenv, tmp_path))


def test_debug_flag_shows_the_traceback(env, tmp_path):
    c = CASES["label_zero_dimension"](env, tmp_path)
    result = CliRunner().invoke(c.cli, ["--debug", *c.args])
    assert result.exit_code == 1 and not isinstance(result.exception, SystemExit)
    assert "non-positive dimensions" in str(result.exception)



def test_the_documented_count_is_the_catalogue():
    """docs/reliability.md states how many cases this catalogue holds."""
    text = (REPO / "docs" / "reliability.md").read_text()
    total, kitti, waymo = (int(n) for n in re.search(r"(\d+) cases: (\d+) on the real KITTI sample \(`CASES`\) "
                                                     r"and (\d+) on a", text).groups())
    assert (kitti, waymo, total) == (len(CASES), len(WAYMO_CASES), len(CASES) + len(WAYMO_CASES))
