"""The detector end to end on small synthetic scenes: every stage, training, resume, DDP, variants."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from btc_model.config import VARIANTS, config_from_dict, config_to_dict
from btc_model.data.collate import collate
from btc_model.data.dataset import DataSources
from btc_model.detector import BtcDet
from btc_model.evaluation import evaluate, format_table
from btc_model.infer import ground_truth_labels, run_inference
from btc_model.roi_head import SparseGridAggregation
from btc_model.train import dataset_from_config, model_from_checkpoint, train
from cli.eval import main as eval_cli
from conftest import synth_sources, tiny_config_tables
from references import PAPER_VARIANTS

REPO = Path(__file__).resolve().parents[1]
NO_AUGMENT = {"gt_sampling": False, "flip_probability": 0.0, "rotation_range": [0.0, 0.0], "scale_range": [1.0, 1.0]}


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> DataSources:
    return synth_sources(tmp_path_factory.mktemp("synth"))


def tiny(**overrides) -> dict:
    """The raw tables of btc_model/configs/synth_tiny.toml with dotted-key overrides (a variant then fills the rest)."""
    return tiny_config_tables(**overrides)


def _config(**overrides):
    return config_from_dict(tiny(**overrides))


def test_every_stage_has_gradients(scenes):
    config = _config(**{"data.augment": NO_AUGMENT})
    dataset = dataset_from_config(config, scenes, training=True)
    batch = collate([dataset[0], dataset[1]])
    torch.manual_seed(0)
    model = BtcDet(config).train()
    output = model(batch)
    n_anchors = 50 * 32 * 2
    assert output.rpn.cls_logits.shape == (2, n_anchors, 1) and output.rpn.box_codes.shape == (2, n_anchors, 7)
    assert output.occupancy_logits.num_sites > 0 and output.occupancy_cartesian.features.shape[1] == 2
    losses = model.loss(output, batch)
    assert set(losses) == {"rpn_cls", "rpn_loc", "rpn_dir", "rpn", "shape", "roi_cls", "roi_reg", "roi", "total"}
    expected = losses["rpn"] + 0.3 * losses["shape"] + losses["roi"]
    assert math.isclose(losses["total"].item(), expected.item(), rel_tol=1e-6)
    losses["total"].backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing


def _log(out_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (out_dir / "log.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_overfits_two_frames(scenes, tmp_path):
    """The full model (Omega, fusion, RPN, ROI head) learns two frames by heart: the loss falls steadily,
    the proposals recover the boxes (RPN recall at 3D IoU 0.5 >= 0.9) and the final boxes reach 3D AP >= 90
    at IoU 0.7. 120 steps at lr 0.01 on one CPU thread: seeds 0 and 1 both reach recall 1.0 and AP 100, with the
    last 20 steps' loss at 0.11-0.14 of the first 20's."""
    config = _config(**{"data.augment": NO_AUGMENT, "optim.epochs": 60, "optim.batch_size": 1, "optim.lr": 0.01,
                        "optim.occ_lr": 0.01})
    train(config, scenes, tmp_path, progress=False)
    losses = [r["total"] for r in _log(tmp_path)]
    assert len(losses) == 120
    assert np.mean(losses[-20:]) < 0.2 * np.mean(losses[:20])
    assert np.mean(losses[-40:]) < np.mean(losses[20:60])
    model = model_from_checkpoint(tmp_path / "latest.pt")
    dataset = dataset_from_config(config, scenes, training=False)
    result = run_inference(model, dataset)
    assert result.num_gt > 10 and result.proposal_recall[0.5] >= 0.9, result.proposal_recall
    # The devkit's AP samples 41 recall thresholds *by index*: with fewer than 41 valid objects it cannot
    # reach 100 even for perfect boxes (docs/evaluation.md). Listing the two frames 4 times gives > 41
    # moderate cars without changing precision or recall.
    gt = ground_truth_labels(dataset, result.frame_ids)
    ap = evaluate(gt * 4, result.predictions * 4, classes=("Car",))
    assert ap.n_gt[0, 1] > 41
    assert ap.ap("Car", "3d", "moderate", recall_points=40) >= 90, format_table(ap)
    # btc-eval --checkpoint runs the same inference from the command line.
    cli = CliRunner().invoke(eval_cli, ["--checkpoint", str(tmp_path / "latest.pt"), "--data-root",
                                        str(scenes.data_root), "--gtdb", str(scenes.gtdb_dir), "--split", "train",
                                        "--classes", "Car", "--out-dir", str(tmp_path / "pred")])
    assert cli.exit_code == 0, cli.output
    assert "Car AP_R40@0.70, 0.70, 0.70" in cli.output and "occupancy t=0.5" in cli.output
    assert sorted(p.name for p in (tmp_path / "pred").iterdir()) == ["000000.txt", "000001.txt"]


@pytest.mark.slow
def test_resume_gives_the_same_next_step(scenes, tmp_path):
    config = _config(**{"optim.epochs": 3, "optim.batch_size": 1})  # 2 steps per epoch, augmentation on
    train(config, scenes, tmp_path / "full", progress=False)
    train(config, scenes, tmp_path / "cut", max_steps=3, progress=False)  # stops inside epoch 2
    train(config, scenes, tmp_path / "cut", resume=True, progress=False)
    full, cut = _log(tmp_path / "full"), _log(tmp_path / "cut")
    assert [r["step"] for r in cut] == [1, 2, 3, 4, 5, 6]
    for a, b in zip(full, cut):
        assert a["total"] == pytest.approx(b["total"], rel=1e-5, abs=1e-7), (a, b)
    ckpt = torch.load(tmp_path / "cut" / "latest.pt", weights_only=False)
    assert ckpt["epoch"] == 3 and ckpt["step"] == 6 and config_from_dict(ckpt["config"]) == config


def test_resume_refuses_another_config(scenes, tmp_path):
    config = _config(**{"optim.epochs": 1, "optim.batch_size": 2})
    train(config, scenes, tmp_path, progress=False)
    other = _config(**{"optim.epochs": 2, "optim.batch_size": 2})
    with pytest.raises(Exception, match="different config"):
        train(other, scenes, tmp_path, resume=True, progress=False)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_variants_build_and_train_one_step(scenes, tmp_path, variant, monkeypatch):
    """Each ablation variant trains one step and builds and runs what its row of Tables 4 / 5 says: Omega and
    L_shape only where P(O_S) is learned, on the row's grid; soft, hard or binary fused values; the two
    occupancy channels (probability, has-value) on the inputs of exactly the row's layers of Psi and of f_geo."""
    from btc_model.roi_head import RoiHead
    from btc_prep.spherical import SphericalGrid

    assert set(PAPER_VARIANTS) == set(VARIANTS)
    # What the row's config values make observable: Omega's grid only where P(O_S) is learned; the fused values
    # soft P, hard 1(P >= 0.5), or 1 on every region voxel for the binary R_OC u R_SM map whatever the integration.
    source, coords, integration, layers, fgeo = PAPER_VARIANTS[variant]
    omega_grid = coords if source == "learned" else None
    values = {"none": None, "region_map": "binary"}.get(source, integration)
    outputs, roi_occupancy = [], []  # what the training step's forward gave, and what f_geo was given
    forward, roi_forward = BtcDet.forward, RoiHead.forward

    def spy_forward(self, batch, *args, **kwargs):
        outputs.append(forward(self, batch, *args, **kwargs))
        return outputs[-1]

    def spy_roi_forward(self, features, occupancy, *args, **kwargs):
        roi_occupancy.append(occupancy)
        return roi_forward(self, features, occupancy, *args, **kwargs)

    monkeypatch.setattr(BtcDet, "forward", spy_forward)
    monkeypatch.setattr(RoiHead, "forward", spy_roi_forward)
    config = _config(variant=variant, **{"data.augment": NO_AUGMENT})
    result = train(dataclasses.replace(config, optim=dataclasses.replace(config.optim, epochs=1)), scenes,
                   tmp_path, progress=False)
    assert math.isfinite(result.last_losses["total"])
    (output,), (fgeo_map,) = outputs, roi_occupancy  # one step
    model, occ = result.model, config.model.occupancy
    learned = source == "learned"
    assert set(result.last_losses) == {"rpn_cls", "rpn_loc", "rpn_dir", "rpn", "roi_cls", "roi_reg", "roi",
                                       "total"} | ({"shape"} if learned else set())
    # Omega: its parameters and its logits only where P(O_S) is learned, on the spherical or the Cartesian grid
    assert any(n.startswith("occupancy_net.") for n, _ in model.named_parameters()) == learned
    if learned:
        n_r, n_phi, n_theta = SphericalGrid.named(occ.grid).shape
        expected = config.data.voxel_grid().spatial_shape if omega_grid == "cartesian" else (n_theta, n_phi, n_r)
        assert tuple(output.occupancy_logits.spatial_shape) == tuple(expected)
    else:
        assert output.occupancy_logits is None
    # the fused map P(O_S)_perp on the detection voxels
    fused = output.occupancy_cartesian
    if source == "none":
        assert fused is None
    else:
        assert tuple(fused.spatial_shape) == tuple(config.data.voxel_grid().spatial_shape) and fused.num_sites > 0
        prob, has_value = fused.features[:, 0], fused.features[:, 1]
        assert bool((has_value == 1).all())
        zero_one = (prob == 0) | (prob == 1)
        if values == "soft":
            assert float(prob.min()) >= occ.fusion_min_probability and float(prob.max()) <= 1
            assert not bool(zero_one.all())
        elif values == "hard":
            assert bool(zero_one.all())
        else:
            assert bool((prob == 1).all())
    # Psi: the map fused at exactly the row's layers, two more input channels there (4 point features at layer 1)
    assert tuple(i + 1 for i, m in enumerate(output.backbone.occupancy_per_stage) if m is not None) == layers
    channels = config.model.backbone.channels
    assert model.backbone.layer1[0].in_channels == 4 + 2 * (1 in layers)
    for i in (2, 3, 4):
        assert model.backbone.blocks[str(i)][0].in_channels == channels[i - 1] + 2 * (i in layers)
    # f_geo: stage 2 brought to stage 3's width, stage 3, stage 4, and the map's two channels where it fuses
    assert (fgeo_map is fused) if fgeo else (fgeo_map is None)
    assert model.roi_head.geometry.in_channels == 2 * channels[2] + channels[3] + 2 * fgeo


@pytest.mark.parametrize("layout, point_branches, aggregation", [("released", False, "dense"), ("paper", True, "sparse")])
def test_roi_head_options_train_one_step(scenes, tmp_path, layout, point_branches, aggregation):
    """The released f_geo layout, the point branches (raw and occupancy points) and the sparse aggregation
    train end to end, and the point branches receive gradients."""
    config = _config(**{"data.augment": NO_AUGMENT, "optim.epochs": 1, "model.roi.fgeo_layout": layout,
                        "model.roi.point_branches": point_branches, "model.roi.aggregation": aggregation})
    result = train(config, scenes, tmp_path, progress=False)
    assert math.isfinite(result.last_losses["total"])
    head = result.model.roi_head
    assert head.geometry.layout == layout
    assert isinstance(head.aggregate, SparseGridAggregation) == (aggregation == "sparse")
    assert (head.raw_points is not None) == point_branches == (head.occupancy_points is not None)
    if point_branches:
        for branch in (head.raw_points, head.occupancy_points):
            assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in branch.parameters())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, config_dict: dict, sources: DataSources, out: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    result = train(config_from_dict(config_dict), sources, Path(out) / "run", max_steps=2, progress=False)
    torch.save(result.model.state_dict(), Path(out) / f"rank{rank}.pt")
    torch.distributed.destroy_process_group()


@pytest.mark.slow
def test_ddp_two_cpu_processes_gloo(scenes, tmp_path):
    config = config_to_dict(_config(**{"data.augment": NO_AUGMENT, "optim.batch_size": 2}))
    # fork: the ranks start with this process's imports (spawn spends most of the test importing torch again)
    torch.multiprocessing.start_processes(_ddp_worker, args=(2, _free_port(), config, scenes, str(tmp_path)),
                                          nprocs=2, start_method="fork")
    log = _log(tmp_path / "run")
    assert [r["step"] for r in log] == [1, 2]  # 2 frames / (2 ranks x 1 each): one step per epoch; rank 0 logs
    a, b = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    # Each rank saw a different frame, but DDP averaged the gradients: the weights stay identical.
    weights = [k for k in a if "running" not in k and "num_batches" not in k]
    assert all(torch.equal(a[k], b[k]) for k in weights)
    assert any(not torch.equal(a[k], b[k]) for k in a if "running_mean" in k)  # BN statistics stay per rank
