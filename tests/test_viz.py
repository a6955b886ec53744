"""btc-viz, btc_model/viz.py and btc_model/viz_occlusion.py: the figures are valid PNGs whose pixels show what
they claim: box outlines in their colours where the axes put them, the P(O_S) colour scale, an object's points,
R_OC voxels, Omega's voxels and label shape, the background; the command writes a bird's-eye, a camera and an
occlusion view per frame and the PR curves of a btc-eval JSON, leaves out boxes below --min-score, and refuses
bad input as one line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from btc_model import viz_occlusion as occlusion
from btc_model.viz import (GT_COLOR, OCCUPANCY_CMAP, POINT_COLOR, PRED_COLOR, bev_figure, camera_figure, pyplot,
                           save_png)
from btc_prep.geometry import box_corners, camera_to_lidar_boxes
from btc_prep.kitti import read_calib, read_image_set
from cli.eval import main as eval_cli
from cli.viz import main as viz_cli

plt = pyplot("test.png")
RANGE = (0.0, -32.0, -3.0, 40.96, 32.0, 1.0)


def _rgb(color: str) -> np.ndarray:
    from matplotlib.colors import to_rgb

    return np.array(to_rgb(color))


def _read(path: Path) -> np.ndarray:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return plt.imread(path)[..., :3]


def _pixels(fig, ax, xy: np.ndarray) -> np.ndarray:
    """(row, col) pixel indices of data points in the saved PNG (same dpi as the figure, no crop)."""
    disp = ax.transData.transform(xy)
    height = round(fig.get_figheight() * fig.dpi)
    return np.column_stack([height - 1 - np.floor(disp[:, 1]), np.floor(disp[:, 0])]).astype(np.int64)


def _edge_samples(a: np.ndarray, b: np.ndarray, n: int = 15) -> np.ndarray:
    t = np.linspace(0.15, 0.85, n)[:, None]
    return a + t * (b - a)


def _share_close(image: np.ndarray, rc: np.ndarray, color: np.ndarray, tol: float = 0.12) -> float:
    got = image[rc[:, 0], rc[:, 1]]
    return float(np.mean(np.abs(got - color).max(axis=1) < tol))


def test_bev_pixels(tmp_path):
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(30, 40, (500, 2)) * [1, 0.2], np.zeros((500, 2))]).astype(np.float32)
    gt = np.array([[12.0, 8.0, -1.0, 4.0, 1.8, 1.5, 0.3]])
    pred = np.array([[20.0, -10.0, -1.0, 4.2, 1.7, 1.5, -0.5]])
    occupancy = np.full((400, 256), np.nan, np.float32)
    occupancy[100:140, 50:80] = 1.0  # y in [-16, -9.6) m, x in [8, 12.8) m at 0.16 m cells
    fig, ax = bev_figure(tmp_path / "bev.png", points, RANGE, pred, np.array([0.87]), gt, occupancy,
                         (0.0, 40.96, -32.0, 32.0), title="frame x")
    save_png(fig, tmp_path / "bev.png")
    image = _read(tmp_path / "bev.png")
    assert image.shape[:2] == (round(fig.get_figheight() * 100), round(fig.get_figwidth() * 100))
    for box, color in ((gt[0], GT_COLOR), (pred[0], PRED_COLOR)):
        c = box_corners(box[None])[0][:4, :2]
        samples = np.concatenate([_edge_samples(c[k], c[(k + 1) % 4]) for k in range(4)])
        assert _share_close(image, _pixels(fig, ax, samples), _rgb(color)) > 0.9, color
    # The occupied cells carry the colour map's top colour; empty space inside the axes stays white.
    import matplotlib

    top = np.array(matplotlib.colormaps[OCCUPANCY_CMAP](1.0)[:3])
    cells = _pixels(fig, ax, np.array([[9.0, -14.0], [11.5, -11.0], [10.0, -10.5]]))
    assert _share_close(image, cells, top, tol=0.05) == 1.0
    blank = _pixels(fig, ax, np.array([[5.0, 25.0], [30.0, 20.0], [35.0, -25.0]]))
    assert _share_close(image, blank, np.ones(3), tol=0.02) == 1.0
    # A colour bar for P(O_S), axis labels, tick labels and a legend.
    colorbar = [a for a in fig.axes if a is not ax]
    assert len(colorbar) == 1 and "P(O_S)" in colorbar[0].get_ylabel()
    assert ax.get_xlabel().startswith("x (m") and ax.get_ylabel().startswith("y (m")
    assert [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["ground truth", "prediction (score)"]
    assert "0.87" in [t.get_text() for t in ax.texts]


def test_camera_pixels(kitti_root, tmp_path):
    calib = read_calib(kitti_root / "training" / "calib" / "000001.txt")
    image = np.full((375, 1242, 3), 40, np.uint8)
    box = camera_to_lidar_boxes(np.array([[1.0, 1.6, 15.0]]), np.array([[1.5, 1.6, 3.9]]), np.array([0.4]), calib)
    fig, ax = camera_figure(tmp_path / "cam.png", image, calib, box, np.array([0.6]), None)
    save_png(fig, tmp_path / "cam.png")
    png = _read(tmp_path / "cam.png")
    assert png.shape[:2] == (round(fig.get_figheight() * 100), round(fig.get_figwidth() * 100))
    uv, _ = calib.lidar_to_image(box_corners(box)[0])
    samples = np.concatenate([_edge_samples(uv[a], uv[b]) for a, b in ((0, 1), (4, 5), (0, 4), (2, 6))])
    assert _share_close(png, _pixels(fig, ax, samples), _rgb(PRED_COLOR)) > 0.9
    # Away from the box the picture is the image itself (grey 40).
    far = _pixels(fig, ax, np.array([[50.0, 50.0], [1200.0, 330.0]]))
    assert _share_close(png, far, np.full(3, 40 / 255), tol=0.02) == 1.0


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    import torch

    from btc_model.config import load_config
    from btc_model.detector import BtcDet
    from btc_model.train import TrainState, build_optimizer, save_checkpoint

    config = load_config(Path(__file__).resolve().parents[1] / "btc_model" / "configs" / "synth_tiny.toml")
    torch.manual_seed(0)
    model = BtcDet(config)
    optimizer, scheduler = build_optimizer(model, config, 1)
    path = tmp_path_factory.mktemp("ckpt") / "latest.pt"
    save_checkpoint(path, model, optimizer, scheduler, TrainState(), config)
    return path


@pytest.mark.slow
@pytest.mark.usefixtures("torch_one_thread")
def test_btc_viz_command(checkpoint, kitti_root, tmp_path):
    ids = read_image_set(kitti_root / "ImageSets" / "val.txt")
    labels = kitti_root / "training" / "label_2"
    pred = tmp_path / "pred"
    pred.mkdir()
    for i in ids:  # the ground truth itself as predictions, with a score: a non-trivial PR curve
        pred.joinpath(f"{i}.txt").write_text("".join(line + " 0.9\n" for line in (labels / f"{i}.txt").read_text()
                                                     .splitlines() if line.strip()))
    res = CliRunner().invoke(eval_cli, ["--gt", str(labels), "--pred", str(pred), "--ids",
                                        str(kitti_root / "ImageSets" / "val.txt"), "--out-json",
                                        str(tmp_path / "eval.json")])
    assert res.exit_code == 0, res.output
    out = tmp_path / "figures"
    res = CliRunner().invoke(viz_cli, ["--checkpoint", str(checkpoint), "--data-root", str(kitti_root),
                                       "--split", "val", "--subset", "training", "--limit", "2", "--eval-json",
                                       str(tmp_path / "eval.json"), "--out", str(out)])
    assert res.exit_code == 0, res.output + res.stderr
    names = {f"{i}_{kind}.png" for i in ids[:2] for kind in ("bev", "camera")} | {"pr_curves.png"}
    assert {p.name for p in out.iterdir()} == names
    bev, camera = _read(out / f"{ids[0]}_bev.png"), _read(out / f"{ids[0]}_camera.png")
    assert bev.shape[1] == 1000 and camera.shape[1] == 1200
    # The untrained model's boxes are drawn in the BEV; the labelled cars in the camera view.
    assert (np.abs(bev - _rgb(PRED_COLOR)).max(axis=2) < 0.1).sum() > 500
    assert (np.abs(camera - _rgb(GT_COLOR)).max(axis=2) < 0.1).sum() > 200
    assert np.mean(np.abs(bev - 1.0).max(axis=2) < 0.01) > 0.5  # mostly white background
    assert _read(out / "pr_curves.png").shape[0] > 300


def test_btc_viz_bad_input(tmp_path):
    bad = tmp_path / "eval.json"
    bad.write_text('{"classes": {"Car": {}}}')
    out = tmp_path / "out"
    res = CliRunner().invoke(viz_cli, ["--eval-json", str(bad), "--out", str(out)])
    assert res.exit_code == 1 and "Traceback" not in res.output + res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith(f"error: {bad}: not an evaluation JSON")
    assert not out.exists()
    res = CliRunner().invoke(viz_cli, ["--out", str(out)])
    assert res.exit_code == 2


def test_no_torch_for_pr_curves():
    import subprocess
    import sys

    code = ("import sys; import btc_model.viz, btc_model.viz_occlusion, btc_model.evaluation.pr_plot; "
            "sys.exit('torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1], check=False)
    assert done.returncode == 0


def _occlusion_objects(kitti_root, count: int = 2):
    """The cars of frame 000004 with most points, with their real R_OC / R_SM, S-bar = own + mirrored points
    and Omega's P(O_S) = 1 in one occluded voxel of the first car: the one farthest from its points and box
    outline, so that the figure shows it unobstructed."""
    from btc_prep.gtdb import frame_objects
    from btc_prep.kitti import KittiLayout
    from btc_prep.spherical import SphericalGrid, compute_regions

    grid = SphericalGrid.kitti_coarse()
    objects = frame_objects(KittiLayout(kitti_root, "training"), "000004")
    points = objects.points
    regions = compute_regions(points, grid)
    first = occlusion.object_occlusions(points, objects.boxes, objects.labels.names, objects.shapes(),
                                        [len(s) for s in objects.shapes()], regions, None, 0.5, count)[0]
    centres = occlusion.voxel_footprints(first.occluded, grid).mean(axis=1)
    clutter = np.concatenate([first.points[:, :2], _outline_samples(first.box)])
    far = first.occluded[np.argmax(np.linalg.norm(centres[:, None] - clutter[None], axis=2).min(axis=1))]
    probability = np.zeros(grid.shape, np.float32)
    probability[tuple(far)] = 1.0
    found = occlusion.object_occlusions(points, objects.boxes, objects.labels.names, objects.shapes(),
                                        [len(s) for s in objects.shapes()], regions, probability, 0.5, count)
    return grid, regions, objects, found, far


def test_occlusion_objects(kitti_root):
    from btc_prep.geometry import points_in_boxes
    from btc_prep.spherical import voxel_centres_cartesian

    grid, regions, objects, found, far = _occlusion_objects(kitti_root, count=3)
    counts = points_in_boxes(objects.points, objects.boxes).sum(axis=0)
    assert [len(o.points) for o in found] == sorted(counts, reverse=True)[:3] and len(found[0].points) > 50
    n_r = grid.shape[0]
    for obj in found:
        for voxels in (obj.occluded, obj.signal_miss):
            assert points_in_boxes(voxel_centres_cartesian(voxels, grid), obj.box[None]).all()
        rays = regions.first_hit[obj.occluded[:, 1], obj.occluded[:, 2]]
        assert len(obj.occluded) > 10 and (obj.occluded[:, 0] >= rays).all()  # at or behind the first return
        sm = regions.first_hit[obj.signal_miss[:, 1], obj.signal_miss[:, 2]]
        assert (sm == n_r).all() and regions.signal_miss[obj.signal_miss[:, 1], obj.signal_miss[:, 2]].all()
        # S-bar placed at the box: its first points are the scan's own points of the object, back where they were.
        assert np.allclose(obj.shape_own[:len(obj.points)], obj.points, atol=1e-3)
        assert len(obj.shape_own) > len(obj.points) and len(obj.shape_borrowed) == 0
    assert found[0].predicted.tolist() == [far.tolist()] and len(found[1].predicted) == 0


def _away_from(xy: np.ndarray, others: np.ndarray, distance: float) -> np.ndarray:
    """The rows of xy farther than `distance` from every row of others."""
    if not len(others):
        return xy
    d = np.linalg.norm(xy[:, None, :] - others[None, :, :2], axis=2).min(axis=1)
    return xy[d > distance]


def _outline_samples(box: np.ndarray) -> np.ndarray:
    """Points every few centimetres along a box's drawn outline: its footprint and the heading tick."""
    c = box_corners(box[None])[0][:4, :2]
    t = np.linspace(0.0, 1.0, 100)[:, None]
    ends = [(c[k], c[(k + 1) % 4]) for k in range(4)] + [(box[:2], (c[0] + c[3]) / 2)]
    return np.concatenate([a + t * (b - a) for a, b in ends])


def test_occlusion_pixels(kitti_root, tmp_path):
    grid, _, _, found, far = _occlusion_objects(kitti_root)
    path = tmp_path / "occlusion.png"
    fig, axes = occlusion.occlusion_figure(path, found, grid, 0.5, title="frame 000004")
    save_png(fig, path)
    image = _read(path)
    assert axes.shape == (2, 2) and image.shape[:2] == (round(fig.get_figheight() * 100),
                                                       round(fig.get_figwidth() * 100))
    obj = found[0]
    top, bottom = axes[:, 0]
    outline = _outline_samples(obj.box)
    # An observed point away from the box outline is drawn in the point colour, above the voxels.
    point = _away_from(obj.points[:, :2], outline, 0.15)[:1]
    assert _share_close(image, _pixels(fig, top, point), _rgb(POINT_COLOR)) == 1.0
    # The centres of column footprints away from points and outline carry their kind's colour.
    footprints, kind = occlusion.bev_columns(obj, grid)
    centres = footprints.mean(axis=1)
    for k, color in ((occlusion.COLUMN_OCCLUDED, occlusion.OCCLUDED_COLOR),
                     (occlusion.COLUMN_PREDICTED, occlusion.OMEGA_COLOR)):
        free = _away_from(_away_from(centres[kind == k], obj.points, 0.12), outline, 0.12)
        assert len(free), k
        assert _share_close(image, _pixels(fig, top, free), _rgb(color)) > 0.9, color
    assert (kind == occlusion.COLUMN_PREDICTED).sum() == 1
    predicted = occlusion.voxel_footprints(far[None], grid)[0].mean(axis=0)
    assert np.linalg.norm(centres[kind == occlusion.COLUMN_PREDICTED][0] - predicted) < 0.3
    # The label panel: S-bar's points; background away from everything (off the 1 m grid lines) stays white.
    label = _away_from(obj.shape_own[:, :2], outline, 0.15)[:5]
    assert _share_close(image, _pixels(fig, bottom, label), _rgb(POINT_COLOR)) > 0.9
    x0, x1 = top.get_xlim()
    y0, y1 = top.get_ylim()
    blank = np.array([[np.floor(x0) + 1.5, np.floor(y1) - 0.5], [np.floor(x1) - 0.5, np.floor(y0) + 1.5]])
    for ax in (top, bottom):
        assert _share_close(image, _pixels(fig, ax, blank), np.ones(3), tol=0.02) == 1.0
    # Metres on both axes, a 1 m scale bar, the sensor's direction, a legend naming every layer.
    assert top.get_xlabel().startswith("x (m") and bottom.get_ylabel().startswith("y (m")
    assert "to sensor" in [t.get_text() for t in top.texts]
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert legend[:4] == ["scan points (observed)", "R_OC (occluded)", "R_SM (signal miss)", "Ω: P(O_S) ≥ 0.5"]
    assert "Car at" in top.get_title() and fig.get_suptitle() == "frame 000004"


def test_occlusion_without_omega_or_objects(kitti_root, tmp_path):
    grid, _, _, found, _ = _occlusion_objects(kitti_root)
    for obj in found:
        obj.predicted = None  # what a model without Omega on spherical voxels gives
    fig, axes = occlusion.occlusion_figure(tmp_path / "a.png", found, grid, 0.5)
    assert "Ω: P(O_S) ≥ 0.5" not in [t.get_text() for t in fig.legends[0].get_texts()]
    assert axes[0, 0].get_title().endswith("scan and regions")
    plt.close(fig)
    fig, axes = occlusion.occlusion_figure(tmp_path / "b.png", [], grid, 0.5, missing="no Car")
    save_png(fig, tmp_path / "b.png")
    assert axes.shape == (1, 1) and [t.get_text() for t in axes[0, 0].texts] == ["no Car"]
    assert (_read(tmp_path / "b.png").min(axis=2) < 0.5).sum() > 50  # the message is drawn


@pytest.mark.usefixtures("torch_one_thread")
def test_btc_viz_occlusion_and_min_score(checkpoint, kitti_root, sample_gtdb, tmp_path):
    out = tmp_path / "figures"
    res = CliRunner().invoke(viz_cli, ["--checkpoint", str(checkpoint), "--data-root", str(kitti_root),
                                       "--split", "val", "--subset", "training", "--limit", "1", "--view", "bev",
                                       "--view", "occlusion", "--gtdb", str(sample_gtdb), "--objects", "2",
                                       "--min-score", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output + res.stderr
    fid = read_image_set(kitti_root / "ImageSets" / "val.txt")[0]
    assert {p.name for p in out.iterdir()} == {f"{fid}_bev.png", f"{fid}_occlusion.png"}
    # test_btc_viz_command draws the untrained model's boxes (scores below 1) on this frame; at --min-score 1
    # none is left, and the ground truth is still drawn.
    bev = _read(out / f"{fid}_bev.png")
    assert (np.abs(bev - _rgb(PRED_COLOR)).max(axis=2) < 0.1).sum() == 0
    assert (np.abs(bev - _rgb(GT_COLOR)).max(axis=2) < 0.1).sum() > 30
    figure = _read(out / f"{fid}_occlusion.png")
    assert figure.shape[1] == 700  # one column: the frame holds one car
    assert (np.abs(figure - _rgb(occlusion.OCCLUDED_COLOR)).max(axis=2) < 0.02).sum() > 2000
    res = CliRunner().invoke(viz_cli, ["--checkpoint", str(checkpoint), "--data-root", str(kitti_root),
                                       "--split", "val", "--subset", "training", "--view", "occlusion",
                                       "--out", str(tmp_path / "other")])
    assert res.exit_code == 2 and "--gtdb" in res.output
    for extra, name in ((["--objects", "2"], "--objects"), (["--occupancy-threshold", "0.3"], "--occupancy-threshold"),
                        (["--shapes", str(tmp_path)], "--shapes")):  # the occlusion view's options without it
        res = CliRunner().invoke(viz_cli, ["--checkpoint", str(checkpoint), "--data-root", str(kitti_root),
                                           "--split", "val", "--subset", "training", *extra,
                                           "--out", str(tmp_path / "other")])
        assert res.exit_code == 2 and f"{name}: only for --view occlusion" in res.output, res.output
    assert not (tmp_path / "other").exists()
    # A frame the GT database does not hold is named, and nothing is written.
    root = tmp_path / "kitti"
    (root / "ImageSets").mkdir(parents=True)
    (root / "ImageSets" / "val.txt").write_text("000003\n")  # a train frame
    (root / "training").symlink_to(kitti_root / "training")
    res = CliRunner().invoke(viz_cli, ["--checkpoint", str(checkpoint), "--data-root", str(root), "--split", "val",
                                       "--subset", "training", "--view", "occlusion", "--gtdb", str(sample_gtdb),
                                       "--out", str(tmp_path / "other")])
    assert res.exit_code == 1 and "Traceback" not in res.output + res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith(f"error: {sample_gtdb}: holds no frame 000003 in split val")
    assert not (tmp_path / "other").exists()
