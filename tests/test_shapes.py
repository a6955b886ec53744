"""assemble-shapes: H terms by hand, fast top-k vs dense brute force, the released variant vs a direct loop,
S-bar contents, the train-only source pool, the real sample, and resume-after-kill byte identity."""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys
from pathlib import Path

import numba
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from scipy.spatial import cKDTree

from btc_prep import heuristic as H
from btc_prep import shapes as S
from btc_prep.gtdb import GTDB_SCHEMA, read_objects
from btc_prep.parquet_io import list_column, with_metadata, write_table_atomic
from btc_prep.shapes_released import ReleasedConfig, select_released
from cli.prep import main as prep_cli

import references as R
import itertools

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------- helpers
def surface_object(rng: np.random.Generator, dims: np.ndarray, n: int) -> np.ndarray:
    """n points on the visible faces of a box (a random two of the four sides plus the top), with noise."""
    faces = rng.choice(4, size=2, replace=False)
    pts = rng.uniform(-0.5, 0.5, size=(n, 3)) * dims
    face = rng.integers(0, 3, size=n)
    for f in range(2):
        sel = face == f
        axis, sign = divmod(int(faces[f]), 2)
        pts[sel, axis] = (sign - 0.5) * dims[axis]
    pts[face == 2, 2] = dims[2] / 2
    pts += rng.normal(scale=0.01, size=pts.shape)
    return np.clip(pts, -dims / 2, dims / 2).astype(np.float32)


def random_objects(seed: int, n: int, cls: str = "Car", mirror: bool = True, frame_base: int = 0,
                   max_points: int = 300) -> H.ObjectSet:
    rng = np.random.default_rng(seed)
    dims = rng.uniform([3.4, 1.5, 1.4], [4.6, 1.9, 1.8], size=(n, 3))
    own, mir = [], []
    for d in dims:
        p = surface_object(rng, d, int(rng.integers(0, max_points)))
        own.append(p)
        m = p.copy()
        m[:, 1] *= -1
        mir.append(m if mirror else np.zeros((0, 3), np.float32))
    return H.ObjectSet.from_lists([f"{frame_base + i:06d}" for i in range(n)], [i % 3 for i in range(n)],
                                  [cls] * n, dims, own, mir)


def target_of(objs: H.ObjectSet, i: int, cfg: H.ShapeConfig) -> H.Target:
    return H.make_target(objs.own(i), objs.mirrored(i), objs.dims[i], cfg.voxel_size, cfg.ground_clearance)


def pool_of(objs: H.ObjectSet, cfg: H.ShapeConfig) -> H.SourcePool:
    return H.SourcePool(objs, cfg.voxel_size, cfg.min_points, cfg.ground_clearance)


# ---------------------------------------------------------------------------------------------- the terms
def test_size_iou_closed_form_and_against_sampling():
    assert H.size_iou([4, 2, 1.5], [[2, 1, 1.5]])[0] == pytest.approx(0.25)          # B inside A: 3 / 12
    assert H.size_iou([4, 2, 1], [[2, 4, 1]])[0] == pytest.approx(4 / 12)           # 2*2*1 / (8 + 8 - 4)
    assert H.size_iou([1, 1, 1], [[1, 1, 1]])[0] == pytest.approx(1.0)
    rng = np.random.default_rng(3)
    grid = (np.stack(np.meshgrid(*[np.arange(-2.5, 2.5, 0.04) + 0.02] * 3, indexing="ij"), -1)).reshape(-1, 3)
    for _ in range(3):
        a, b = rng.uniform(0.5, 4.5, 3), rng.uniform(0.5, 4.5, 3)
        in_a, in_b = H.in_box(grid, a), H.in_box(grid, b)
        sampled = (in_a & in_b).sum() / (in_a | in_b).sum()
        assert H.size_iou(a, b[None])[0] == pytest.approx(sampled, abs=0.01)


def test_heuristic_terms_on_hand_made_sets():
    cfg = H.ShapeConfig(alpha=2.0, beta=6.0, voxel_size=1.0, fit="none", topk=None, min_points=0)
    a = np.array([[0.2, 0.2, 0.2], [1.2, 0.2, 0.2]]).astype(np.float32)  # voxels (0,0,0), (1,0,0)
    b = np.array([[0.2, 0.2, 0.7], [2.5, 0.5, 0.5], [2.7, 0.5, 0.5], [0.2, 0.2, -0.9]]).astype(np.float32)
    # nearest B point: 0.5 for the first A point, |(1.2,.2,.2)-(.2,.2,.7)| = sqrt(1.25) for the second
    chamfer = 0.5 + np.sqrt(1.25)
    # B voxels (0,0,0), (2,0,0), (2,0,0), (0,0,-1): new ones are (2,0,0) and (0,0,-1)
    dims_a, dims_b = np.array([4.0, 2.0, 2.0]), np.array([4.0, 2.0, 1.0])
    iou = 0.5
    terms = R.brute_force_terms(a, dims_a, b, dims_b, cfg)
    assert (terms.chamfer, terms.iou, terms.extra) == (pytest.approx(chamfer), pytest.approx(iou), 2)
    assert terms.total == pytest.approx(chamfer - 2.0 * iou + 6.0 / 2)
    assert H.half_chamfer(a, b) == pytest.approx(chamfer)

    # the fast path on a one-source pool gives the same numbers
    objs = H.ObjectSet.from_lists(["b"], [0], ["Car"], dims_b[None], [b])
    pool = pool_of(objs, cfg)
    target = H.make_target(a, np.zeros((0, 3)), dims_a, cfg.voxel_size)
    sel = H.select_sources(target, pool, cfg)
    assert sel.sources.tolist() == [0]
    np.testing.assert_allclose([sel.chamfer[0], sel.iou[0], sel.extra[0], sel.total[0]],
                               [chamfer, iou, 2, terms.total])

    # clip: A's box is x in [-2, 2]; voxel (2,0,0) has its centre at x = 2.5, outside; only (0,0,-1) counts
    clip = H.ShapeConfig(alpha=2.0, beta=6.0, voxel_size=1.0, fit="clip", topk=None, min_points=0)
    assert R.brute_force_terms(a, dims_a, b, dims_b, clip).extra == 1
    assert H.select_sources(target, pool_of(objs, clip), clip).extra.tolist() == [1]
    np.testing.assert_array_equal(H.borrowed_points(target, pool_of(objs, clip), 0, clip), b[[3]])
    np.testing.assert_array_equal(np.sort(H.borrowed_points(target, pool, 0, cfg), axis=0), np.sort(b[[1, 2, 3]], axis=0))

    # mean reduction divides the chamfer term by |P_A|
    mean = H.ShapeConfig(alpha=2.0, beta=6.0, voxel_size=1.0, fit="none", topk=None, min_points=0,
                         chamfer_reduce="mean")
    assert H.select_sources(target, pool_of(objs, mean), mean).chamfer[0] == pytest.approx(chamfer / 2)


def test_edge_cases_no_new_voxel_empty_target_few_sources():
    cfg = H.ShapeConfig(alpha=1.0, beta=4.0, voxel_size=0.5, topk=None, min_points=3, fit="none")
    a = np.array([[0.1, 0.1, 0.1], [0.6, 0.1, 0.1], [0.1, 0.6, 0.1]])
    dims = np.array([2.0, 2.0, 2.0])
    same_voxels = a + 0.05                                               # inside A's voxels: adds nothing
    one_new = np.concatenate([a, [[-0.4, -0.4, -0.4]]])
    too_sparse = np.array([[-0.6, -0.6, -0.6], [0.9, 0.9, 0.9]])         # 2 points < min_points
    objs = H.ObjectSet.from_lists(["f"] * 3, [0, 1, 2], ["Car"] * 3, np.tile(dims, (3, 1)),
                                  [same_voxels, one_new, too_sparse])
    pool = pool_of(objs, cfg)
    target = H.make_target(a, np.zeros((0, 3)), dims, cfg.voxel_size)
    sel = H.select_sources(target, pool, cfg)
    assert sel.sources.tolist() == [1]                                   # fewer than 3 valid sources: 1
    assert sel.extra.tolist() == [1.0] and sel.total[0] == pytest.approx(0.0 - 1.0 + 4.0)
    # A without points: chamfer term 0, every voxel of B is new
    empty = H.make_target(np.zeros((0, 3)), np.zeros((0, 3)), dims, cfg.voxel_size)
    sel = H.select_sources(empty, pool, cfg)
    assert sel.sources.tolist() == [1, 0]
    np.testing.assert_allclose(sel.chamfer, 0.0)
    np.testing.assert_allclose(sel.extra, [4, 3])
    np.testing.assert_allclose(sel.total, [-1 + 4 / 4, -1 + 4 / 3])
    # no valid source at all
    none = H.ShapeConfig(min_points=100).for_class("Car")
    assert H.select_sources(target, pool_of(objs, none), none).sources.tolist() == []


@pytest.mark.parametrize("cfg", [
    H.ShapeConfig(topk=None, min_points=0).for_class("Car"),
    H.ShapeConfig(topk=None, min_points=30, fit="none", chamfer_reduce="mean", alpha=1.0, beta=3.0),
    H.ShapeConfig(topk=12, voxel_size=0.2, ground_clearance=0.1, num_sources=4).for_class("Pedestrian"),
])
def test_top_k_equals_dense_brute_force(cfg):
    objs = random_objects(seed=7, n=32)
    pool = pool_of(objs, cfg)
    for i in range(0, len(objs), 2):
        target = target_of(objs, i, cfg)
        fast = H.select_sources(target, pool, cfg, exclude=i)
        brute = R.brute_force_select(target, pool, cfg, exclude=i)
        assert fast.sources.tolist() == [c for c, _ in brute]
        assert i not in fast.sources
        np.testing.assert_allclose(fast.total, [t.total for _, t in brute], rtol=1e-9)
        np.testing.assert_allclose(fast.chamfer, [t.chamfer for _, t in brute], rtol=1e-9)
        np.testing.assert_allclose(fast.extra, [t.extra for _, t in brute])
        np.testing.assert_allclose(fast.iou, [t.iou for _, t in brute])


def test_prefilter_keeps_the_largest_size_iou_and_breaks_ties_by_index():
    assert H.top_k_desc(np.array([0.5, 0.9, 0.5, 0.7, 0.5]), 3).tolist() == [0, 1, 3]
    assert H.top_k_desc(np.array([0.5, 0.9, 0.5, 0.7, 0.5]), 4).tolist() == [0, 1, 2, 3]
    # identical sources tie on H: the lower pool index wins, in both fast and brute force
    objs = random_objects(seed=2, n=6)
    dup = objs.take(np.array([0, 1, 1, 2, 3, 4, 5, 1]))
    cfg = H.ShapeConfig(topk=None, min_points=0).for_class("Car")
    pool = pool_of(dup, cfg)
    target = target_of(dup, 1, cfg)
    fast = H.select_sources(target, pool, cfg, exclude=1)
    assert fast.sources.tolist() == [c for c, _ in R.brute_force_select(target, pool, cfg, exclude=1)]


def test_assembly_keeps_all_own_points_and_borrows_only_new_voxels():
    cfg = H.ShapeConfig(topk=None, min_points=0)
    objs = random_objects(seed=11, n=20)
    pool = pool_of(objs, cfg)
    heur = H.PaperHeuristic(cfg)
    for i in range(0, 20, 3):
        sel, shape = heur.process("Car", objs.own(i), objs.mirrored(i), objs.dims[i], pool, i)
        own = np.concatenate([objs.own(i), objs.mirrored(i)])
        assert shape.num_own == len(own)
        np.testing.assert_array_equal(shape.points[:len(own)], own)
        assert shape.points.dtype == np.float32
        borrowed = shape.points[shape.num_own:]
        assert len(borrowed) == shape.borrowed_counts.sum() and len(sel.sources) == len(shape.borrowed_counts)
        vox_a = set(H.voxel_keys(own, cfg.voxel_size).tolist())
        assert not vox_a & set(H.voxel_keys(borrowed, cfg.voxel_size).tolist())
        assert H.in_box(borrowed, objs.dims[i] + cfg.voxel_size).all()
        # every borrowed point is a point of the chosen sources
        srcs = np.concatenate([pool.source_cloud(int(s)) for s in sel.sources]) if len(sel.sources) else own
        assert cKDTree(srcs).query(borrowed)[0].max(initial=0) < 1e-6
        # the extra term counts exactly the voxels that were borrowed from each source
        start = shape.num_own
        for s, n, extra in zip(sel.sources, shape.borrowed_counts, sel.extra):
            assert len(np.unique(H.voxel_keys(shape.points[start:start + n], cfg.voxel_size))) == extra
            start += n


# ---------------------------------------------------------------------------------------------- released
def released_direct(target: H.Target, pool: H.SourcePool, cfg: ReleasedConfig, exclude: int):
    """The released rules with every D computed exactly and Python sets for cells."""
    half = target.dims / 2
    cand = [c for c in range(len(pool)) if c != exclude and pool.valid[c] and pool.num_voxels[c] > cfg.min_cells]
    iou = {c: H.size_iou(target.dims, pool.dims[c][None])[0] for c in cand}
    if cfg.topk is not None:
        cand = sorted(sorted(cand, key=lambda c: (-iou[c], c))[:cfg.topk])

    def cells(p):
        return {(int(np.floor(x / cfg.cell_size)), int(np.floor(y / cfg.cell_size))) for x, y, _ in p}

    def dist(c):
        b = pool.source_cloud(c)
        return 0.0 if len(target.cloud) == 0 else \
            np.sqrt(((target.cloud[:, None] - b[None]) ** 2).sum(-1)).min(1).max()

    union, assembly, out = cells(target.cloud), target.cloud, []
    for _ in range(cfg.max_sources):
        if len(union) >= cfg.max_union_cells or not cand:
            break
        scored = []
        for c in cand:
            b = pool.source_cloud(c)
            extra = len(cells(b[(np.abs(b) <= half).all(1)]) - union)
            if extra:
                h = dist(c) + cfg.beta / extra + cfg.iou_penalty * (iou[c] < cfg.iou_thresh) \
                    + cfg.small_extra_penalty * (extra < cfg.small_extra)
                scored.append((h, c, extra))
        if not scored:
            break
        h, c, extra = min(scored)
        if iou[c] < cfg.iou_thresh and len(target.cloud):
            break
        cand.remove(c)
        b = pool.source_cloud(c)
        d = np.sqrt(((b[:, None] - assembly[None]) ** 2).sum(-1)).min(1)
        pts = b[d > cfg.nearest_dist]
        if len(pts) <= 4:
            continue
        out.append((c, h, extra))
        assembly = np.concatenate([assembly, pts])
        union |= cells(b[(np.abs(b) <= half).all(1)])
    return out


@pytest.mark.parametrize("cfg", [
    ReleasedConfig(min_cells=5, beta=50.0, max_sources=2, nearest_dist=0.1, iou_thresh=0.7, topk=15),
    ReleasedConfig(min_cells=0, beta=5.0, max_sources=3, nearest_dist=0.05, iou_thresh=0.5, topk=None,
                   max_union_cells=150),
])
def test_released_variant_equals_direct_greedy(cfg):
    objs = random_objects(seed=5, n=30, max_points=150)
    pool = H.SourcePool(objs, cfg.cell_size, 0, cfg.ground_clearance, bev=True)
    for i in range(len(objs)):
        target = H.make_target(objs.own(i), objs.mirrored(i), objs.dims[i], cfg.cell_size, cfg.ground_clearance,
                               bev=True)
        sel, added = select_released(target, pool, cfg, exclude=i)
        direct = released_direct(target, pool, cfg, i)
        assert sel.sources.tolist() == [c for c, _, _ in direct]
        np.testing.assert_allclose(sel.total, [h for _, h, _ in direct], rtol=1e-9)
        np.testing.assert_allclose(sel.extra, [e for _, _, e in direct])
        assert all(len(p) > 4 for p in added)


# ---------------------------------------------------------------------------------------------- Parquet runs
def write_objects(path: Path, objs: H.ObjectSet, split: str) -> None:
    """A gtdb objects table with the columns assemble-shapes reads (x, y, z + intensity 0)."""
    def pts4(values, offsets):
        return [np.column_stack([values[a:b], np.zeros(b - a, np.float32)]) for a, b in itertools.pairwise(offsets)]

    table = pa.table({
        "frame_id": pa.array(list(objs.frame_id), pa.string()),
        "object_index": pa.array(objs.object_index, pa.int32()), "class": pa.array(list(objs.cls), pa.string()),
        "box_l": objs.dims[:, 0], "box_w": objs.dims[:, 1], "box_h": objs.dims[:, 2],
        "num_points": pa.array(objs.num_points, pa.int32()),
        "points": list_column(pts4(objs.own_values, objs.own_offsets)),
        "num_mirrored": pa.array(np.diff(objs.mir_offsets).astype(np.int32), pa.int32()),
        "mirrored": list_column(pts4(objs.mir_values, objs.mir_offsets)),
    })
    write_table_atomic(with_metadata(table, {"schema": GTDB_SCHEMA, "table": "objects", "split": split,
                                                 "fingerprint": f"synthetic-{split}"}), path)


@pytest.fixture
def small_gtdb(tmp_path) -> Path:
    """Train: 30 cars + 8 pedestrians; val: 12 cars, each with an exact twin in val (a perfect source)."""
    gtdb = tmp_path / "gtdb"
    train = random_objects(seed=1, n=30)
    peds = random_objects(seed=2, n=8, cls="Pedestrian", mirror=False, frame_base=500)
    both = H.ObjectSet.from_lists(
        [*train.frame_id, *peds.frame_id], [*train.object_index, *peds.object_index], [*train.cls, *peds.cls],
        np.concatenate([train.dims, peds.dims]), [train.own(i) for i in range(30)] + [peds.own(i) for i in range(8)],
        [train.mirrored(i) for i in range(30)] + [peds.mirrored(i) for i in range(8)])
    rng = np.random.default_rng(3)
    dims = np.repeat(rng.uniform([3.4, 1.5, 1.4], [4.6, 1.9, 1.8], size=(6, 3)), 2, axis=0)
    own = []
    for i, d in enumerate(dims):
        partial = surface_object(rng, d, 150)
        # the twin holds the partial object's points plus a full surface: its ideal source, were val a pool
        own.append(partial if i % 2 == 0 else np.concatenate([own[-1], surface_object(rng, d, 400),
                                                              surface_object(rng, d, 400)]))
    mirrored = [np.column_stack([p[:, 0], -p[:, 1], p[:, 2]]) for p in own]
    val = H.ObjectSet.from_lists([f"{900 + i // 2:06d}" for i in range(12)], [i % 2 for i in range(12)],
                                 ["Car"] * 12, dims, own, mirrored)
    write_objects(gtdb / "objects_train.parquet", both, "train")
    write_objects(gtdb / "objects_val.parquet", val, "val")
    return gtdb


def test_sources_come_from_train_only_and_never_the_target(small_gtdb, tmp_path):
    cfg = H.ShapeConfig(topk=None, min_points=0)
    out = tmp_path / "out"
    summaries = S.assemble_shapes(small_gtdb, out, H.PaperHeuristic(cfg), classes=("Car", "Pedestrian"),
                                  chunk_size=7)
    assert [s.split for s in summaries] == ["train", "val"]
    train_ids = set(zip(read_objects(small_gtdb / "objects_train.parquet").column("frame_id").to_pylist(),
                        read_objects(small_gtdb / "objects_train.parquet").column("object_index").to_pylist()))
    for split in ("train", "val"):
        table = pq.read_table(out / f"shapes_{split}.parquet")
        objects = read_objects(small_gtdb / f"objects_{split}.parquet")
        assert table.column("frame_id").to_pylist() == objects.column("frame_id").to_pylist()
        assert table.column("object_index").to_pylist() == objects.column("object_index").to_pylist()
        for row in table.select(["frame_id", "object_index", "class", "source_frame_ids",
                                 "source_object_indices"]).to_pylist():
            srcs = set(zip(row["source_frame_ids"], row["source_object_indices"]))
            assert srcs <= train_ids and len(srcs) == 3
            assert (row["frame_id"], row["object_index"]) not in srcs
            assert all(f.startswith("0005") == (row["class"] == "Pedestrian") for f, _ in srcs)
    meta = json.loads(pq.read_schema(out / "shapes_val.parquet").metadata[b"btcdet"])
    assert meta["schema"] == S.SHAPES_SCHEMA and meta["source_split"] == "train" and meta["alpha"] == cfg.alpha
    assert not (out / ".shapes_work").exists()


def test_runner_rows_equal_direct_calls(small_gtdb, tmp_path):
    cfg = H.ShapeConfig(topk=10, min_points=5)
    S.assemble_shapes(small_gtdb, tmp_path / "o", H.PaperHeuristic(cfg), targets=("val",), classes=("Car",),
                      chunk_size=5, workers=2)
    table = pq.read_table(tmp_path / "o" / "shapes_val.parquet")
    train = S.objects_from_table(read_objects(small_gtdb / "objects_train.parquet"), ("Car",))
    val = S.objects_from_table(read_objects(small_gtdb / "objects_val.parquet"), ("Car",))
    pool = pool_of(train, cfg)
    for i, row in enumerate(table.to_pylist()):
        sel, shape = H.PaperHeuristic(cfg).process("Car", val.own(i), val.mirrored(i), val.dims[i], pool, -1)
        assert row["source_frame_ids"] == list(train.frame_id[sel.sources])
        assert row["h_total"] == sel.total.tolist() and row["num_own"] == shape.num_own
        np.testing.assert_array_equal(np.asarray(row["points"], np.float32).reshape(-1, 3), shape.points)


def _numba_threads(_index: int) -> int:
    return numba.get_num_threads()


@pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods(), reason="the chunk pool forks")
def test_chunk_workers_run_numba_at_one_thread(monkeypatch):
    monkeypatch.setattr(S, "_run_chunk", _numba_threads)
    assert set(S._map_chunks(list(range(4)), workers=2)) == {1}


def test_bad_inputs_name_the_file(small_gtdb, tmp_path):
    res = CliRunner().invoke(prep_cli, ["assemble-shapes", "--gtdb", str(small_gtdb), "--out", str(tmp_path / "o"),
                                        "--targets", "test", "--quiet"])
    assert res.exit_code == 1 and "objects_test.parquet" in res.output and "not found" in res.output
    (small_gtdb / "objects_val.parquet").replace(small_gtdb / "objects_train.parquet")
    res = CliRunner().invoke(prep_cli, ["assemble-shapes", "--gtdb", str(small_gtdb), "--out", str(tmp_path / "o")])
    assert res.exit_code == 1 and "split 'val'" in res.output
    assert not (tmp_path / "o" / "shapes_train.parquet").exists()


def _cli(gtdb: Path, out: Path, *extra: str, abort_after: int | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ}
    env.pop(S._ABORT_ENV, None)
    if abort_after is not None:
        env[S._ABORT_ENV] = str(abort_after)
    return subprocess.run([sys.executable, "-m", "cli.prep", "assemble-shapes", "--gtdb", str(gtdb), "--out",
                           str(out), "--quiet", "--chunk-size", "4", "--classes", "Car,Pedestrian", *extra],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_killed_run_resumes_to_identical_bytes(small_gtdb, tmp_path):
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    assert _cli(small_gtdb, whole).returncode == 0
    killed = _cli(small_gtdb, resumed, "--workers", "2", abort_after=4)
    assert killed.returncode == 75
    work = resumed / ".shapes_work" / "train"
    assert (work / "manifest.json").is_file() and len(list(work.glob("chunk_*.parquet"))) >= 4
    assert not (resumed / "shapes_train.parquet").exists()
    # a second kill, in the val split alone; then one run finishes both
    assert _cli(small_gtdb, resumed, "--targets", "val", abort_after=1).returncode == 75
    assert len(list((resumed / ".shapes_work" / "val").glob("chunk_*.parquet"))) == 1
    done = _cli(small_gtdb, resumed)
    assert done.returncode == 0, done.stderr
    for split in ("train", "val"):
        assert (whole / f"shapes_{split}.parquet").read_bytes() == (resumed / f"shapes_{split}.parquet").read_bytes()
    assert not (resumed / ".shapes_work").exists()


def test_changed_parameters_do_not_reuse_chunks(small_gtdb, tmp_path):
    out = tmp_path / "o"
    S.assemble_shapes(small_gtdb, out, H.PaperHeuristic(H.ShapeConfig()), targets=("val",), chunk_size=4,
                      stop_after_chunks=2)
    assert len(list((out / ".shapes_work" / "val").glob("chunk_*"))) == 2
    other = H.PaperHeuristic(H.ShapeConfig(alpha=1.0))
    [summary] = S.assemble_shapes(small_gtdb, out, other, targets=("val",), chunk_size=4)
    assert summary.chunks_reused == 0
    S.assemble_shapes(small_gtdb, tmp_path / "fresh", other, targets=("val",), chunk_size=4)
    assert (out / "shapes_val.parquet").read_bytes() == (tmp_path / "fresh" / "shapes_val.parquet").read_bytes()


# ---------------------------------------------------------------------------------------------- real sample
@pytest.mark.parametrize("heuristic", ["paper", "released"])
def test_real_sample_one_row_per_object(sample_gtdb, tmp_path, heuristic):
    out = tmp_path / heuristic
    res = CliRunner().invoke(prep_cli, ["assemble-shapes", "--gtdb", str(sample_gtdb), "--out", str(out),
                                        "--heuristic", heuristic, "--quiet", "--workers", "2", "--chunk-size", "8"])
    assert res.exit_code == 0, res.output
    classes = {"Car", "Pedestrian", "Cyclist"}
    for split in ("train", "val"):
        objects = read_objects(sample_gtdb / f"objects_{split}.parquet").to_pylist()
        want = [(o["frame_id"], o["object_index"], o["class"], o["num_points"] + o["num_mirrored"])
                for o in objects if o["class"] in classes]
        table = pq.read_table(out / f"shapes_{split}.parquet")
        assert table.schema.remove_metadata() == S.SHAPES_ARROW_SCHEMA
        rows = table.to_pylist()
        assert [(r["frame_id"], r["object_index"], r["class"], r["num_own"]) for r in rows] == want
        by_id = {(o["frame_id"], o["object_index"]): o for o in objects}
        for r in rows:
            pts = np.asarray(r["points"], np.float32).reshape(-1, 3)
            assert len(pts) == r["num_own"] + r["num_borrowed"] == r["num_own"] + sum(r["borrowed_counts"])
            own = np.asarray(by_id[(r["frame_id"], r["object_index"])]["points"], np.float32).reshape(-1, 4)
            np.testing.assert_array_equal(pts[:len(own)], own[:, :3])
            assert all(f in {"000000", "000003", "000007", "000009", "000142", "000217"}
                       for f in r["source_frame_ids"])
        if heuristic == "paper":
            assert sum(len(r["source_frame_ids"]) == 3 for r in rows) == len(rows)
