"""RPN (anchors, assignment, coder, losses, head, proposals) and the BEV stages, against hand-worked values."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from btc_model.bev import BEVBackbone, HeightCompression
from btc_model.boxes import bev_iou
from btc_model.config import AnchorClassConfig, BtcDetConfig, RpnConfig, load_config
from btc_model.rpn import (AnchorHead, Anchors, AnchorTargets, RPNOutput, apply_direction, assign_targets,
                           decode_boxes, direction_bins, encode_boxes, generate_anchors, rpn_loss,
                           sigmoid_focal_loss, sin_difference, smooth_l1, wrap_angle)

REPO = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("torch_one_thread")

CAR = AnchorClassConfig("Car", (4.0, 2.0, 1.5), -1.75, 0.6, 0.45)
PED = AnchorClassConfig("Pedestrian", (0.8, 0.6, 1.73), -0.6, 0.5, 0.35)


# --------------------------------------------------------------------------------------------- anchors


def test_generate_anchors_layout():
    anchors = generate_anchors((3, 4), (0.0, -6.0, -3.0, 8.0, 6.0, 1.0), [CAR, PED])
    assert anchors.per_location == 4 and anchors.boxes.shape == (3 * 4 * 4, 7)
    grid = anchors.grid()
    assert grid.shape == (3, 4, 4, 7)
    # Cells are 2 m x 4 m; anchors sit at cell centres: x = 1, 3, 5, 7 and y = -4, 0, 4.
    assert grid[0, :, 0, 0].tolist() == [1.0, 3.0, 5.0, 7.0]
    assert grid[:, 0, 0, 1].tolist() == [-4.0, 0.0, 4.0]
    assert grid[1, 2, :, 6].tolist() == pytest.approx([0.0, math.pi / 2, 0.0, math.pi / 2])
    assert grid[0, 0, 0, 2].item() == pytest.approx(-1.75 + 0.75)  # bottom + h / 2
    assert grid[0, 0, 2, 2].item() == pytest.approx(-0.6 + 1.73 / 2)
    assert grid[2, 3, 3, 3:6].tolist() == pytest.approx([0.8, 0.6, 1.73])
    assert anchors.class_ids[:8].tolist() == [0, 0, 1, 1, 0, 0, 1, 1]


def test_head_output_order_matches_anchor_order():
    head = AnchorHead(2, (3, 4), (0.0, -6.0, -3.0, 8.0, 6.0, 1.0), [CAR, PED], RpnConfig())
    k, n = head.per_location, head.num_classes
    with torch.no_grad():
        for conv in (head.conv_cls, head.conv_box):
            conv.weight.zero_()
            conv.bias.zero_()
        # cls channel k_i * n + j carries 10 * k_i + j; box channel k_i * 7 + 0 carries the cell index.
        head.conv_cls.bias.copy_(torch.tensor([10.0 * ki + j for ki in range(k) for j in range(n)]))
        for ki in range(k):
            head.conv_box.weight[ki * 7, 0] = 1.0
    cell = torch.arange(12.0).view(1, 1, 3, 4)
    out = head(torch.cat([cell, torch.zeros_like(cell)], dim=1))
    a = torch.arange(out.cls_logits.shape[1])
    assert torch.equal(out.cls_logits[0, :, 1], 10.0 * (a % k) + 1)
    assert torch.equal(out.box_codes[0, :, 0], (a // k).float())
    assert out.dir_logits.shape == (1, 48, 2)


# ----------------------------------------------------------------------------------------------- coder


def test_encode_hand_values():
    anchor = torch.tensor([10.0, 2.0, -1.0, 4.0, 3.0, 1.5, 0.5])
    gt = torch.tensor([13.0, 6.0, -0.25, 8.0, 3.0, 3.0, -1.0])
    # d_a = sqrt(16 + 9) = 5.
    assert encode_boxes(gt, anchor).tolist() == pytest.approx([0.6, 0.8, 0.5, math.log(2), 0.0, math.log(2), -1.5])


def test_encode_decode_round_trip_across_pi():
    g = torch.Generator().manual_seed(0)
    n = 500
    anchors = torch.cat([torch.rand(n, 3, generator=g) * 40, torch.rand(n, 3, generator=g) * 3 + 0.5,
                         (torch.rand(n, 1, generator=g) > 0.5).double() * math.pi / 2], 1).double()
    boxes = torch.cat([anchors[:, :3] + torch.randn(n, 3, generator=g, dtype=torch.float64),
                       anchors[:, 3:6] * torch.exp(torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.3),
                       torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi], 1)
    boxes[:10, 6] = torch.tensor([math.pi - 1e-7, -math.pi, -math.pi + 1e-7, 3.1, -3.1, 0.0, math.pi / 2,
                                  -math.pi / 2, 2.9, -2.9], dtype=torch.float64)
    codes = encode_boxes(boxes, anchors)
    back = decode_boxes(codes, anchors)
    assert torch.allclose(back, boxes, atol=1e-12, rtol=0)
    assert torch.allclose(wrap_angle(back[:, 6]), wrap_angle(boxes[:, 6]), atol=1e-12)


def test_direction_bins_hand_values():
    yaw = torch.tensor([0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4 + 1e-6, math.pi / 4 - 1e-6])
    # offset pi/4: bin 0 holds [pi/4, 5pi/4), bin 1 the rest.
    assert direction_bins(yaw, math.pi / 4, 2).tolist() == [1, 0, 0, 1, 0, 1]


def test_apply_direction_recovers_heading_from_either_orientation():
    g = torch.Generator().manual_seed(1)
    yaw = (torch.rand(400, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    bins = direction_bins(yaw, math.pi / 4, 2)
    for guess in (yaw, yaw + math.pi, yaw - math.pi, yaw + 2 * math.pi):
        fixed = apply_direction(guess, bins, math.pi / 4, 2)
        assert torch.allclose(torch.sin(fixed - yaw), torch.zeros_like(yaw), atol=1e-9)
        assert torch.allclose(torch.cos(fixed - yaw), torch.ones_like(yaw), atol=1e-9)
        assert bool(((fixed >= -math.pi) & (fixed < math.pi)).all())


# ------------------------------------------------------------------------------------------- assignment


def _hand_anchors() -> tuple[Anchors, torch.Tensor, torch.Tensor]:
    # Car anchors 4 x 2 at yaw 0; x shifts give IoU = (4 - d) / (4 + d) with a GT of the same size.
    gt = torch.tensor([[0.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0],
                       [0.0, 20.0, -1.0, 4.0, 2.0, 1.5, math.pi]])
    d_half, d_030, d_020 = 4 / 3, 4 * 0.7 / 1.3, 4 * 0.8 / 1.2
    # a5 repeats a3, so the two tie exactly as GT 1's best anchor.
    car = [[0.0, 0.0], [d_half, 0.0], [30.0, 0.0], [d_030, 20.0], [-d_020, 20.0], [d_030, 20.0]]
    rows = [[x, y, -1.0, 4.0, 2.0, 1.5, 0.0] for x, y in car]
    rows.append([0.0, 0.0, -0.6, 0.8, 0.6, 1.73, 0.0])  # a pedestrian anchor on top of the car GT
    anchors = Anchors(torch.tensor(rows), torch.tensor([0, 0, 0, 0, 0, 0, 1]), (1, 7), 7)
    return anchors, gt, torch.tensor([1, 1])


@pytest.mark.parametrize("mode", ["rotated", "nearest_bev"])
def test_assignment_hand_made(mode):
    anchors, gt, labels = _hand_anchors()
    iou = bev_iou(anchors.boxes[:6], gt)
    assert iou[:, 0].tolist()[:3] == pytest.approx([1.0, 0.5, 0.0], abs=1e-6)
    assert iou[3:6, 1].tolist() == pytest.approx([0.3, 0.2, 0.3], abs=1e-6)
    t = assign_targets(anchors, [gt], [labels], [(0.6, 0.45), (0.5, 0.35)], mode, math.pi / 4, 2)
    # a0 IoU 1 -> positive; a1 IoU 0.5 in [0.45, 0.6) -> ignored; a2 -> negative; a3 and a5 tie as GT 1's
    # best anchor (0.3) -> both positive; a4 (0.2) -> negative; the pedestrian anchor sees no pedestrian.
    assert t.labels.tolist() == [[1, -1, 0, 1, 0, 1, 0]]
    assert t.matched_gt.tolist() == [[0, -1, -1, 1, -1, 1, -1]]
    fg = t.labels[0] > 0
    assert torch.allclose(t.box_codes[0, fg], encode_boxes(gt[t.matched_gt[0, fg]], anchors.boxes[fg]))
    assert torch.equal(t.box_codes[0, ~fg], torch.zeros(int((~fg).sum()), 7))
    # GT 0 has yaw 0 -> bin 1, GT 1 has yaw pi -> bin 0.
    assert t.dir_bins[0, fg].tolist() == [1, 0, 0]


def test_assignment_rotated_vs_nearest_bev():
    # GT turned by 0.7 rad (40 deg): OpenPCDet's nearest-BEV rectangle keeps it axis-aligned, so anchors along
    # x overlap it by (4 - dx) / (4 + dx); the exact rotated IoU is lower.
    gt = torch.tensor([[0.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.7]])
    anchors = Anchors(torch.tensor([[dx, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0] for dx in (0.0, 0.8, 1.6)]),
                      torch.tensor([0, 0, 0]), (1, 3), 3)
    rot_iou = bev_iou(anchors.boxes, gt)[:, 0]
    assert 0.45 <= rot_iou[1].item() < 0.6 and rot_iou[0].item() < 0.6 and rot_iou[2].item() < 0.45
    thr = [(0.6, 0.45)]
    rot = assign_targets(anchors, [gt], [torch.tensor([1])], thr, "rotated", math.pi / 4, 2)
    near = assign_targets(anchors, [gt], [torch.tensor([1])], thr, "nearest_bev", math.pi / 4, 2)
    assert rot.labels.tolist() == [[1, -1, 0]]  # anchor 0 only as the GT's best anchor
    assert near.labels.tolist() == [[1, 1, 0]]  # 1.0 and 2/3 >= 0.6; 2.4 / 5.6 < 0.45


def test_assignment_batch_with_empty_sample():
    anchors, gt, labels = _hand_anchors()
    t = assign_targets(anchors, [gt, torch.zeros(0, 7)], [labels, torch.zeros(0, dtype=torch.long)],
                       [(0.6, 0.45), (0.5, 0.35)], "rotated", math.pi / 4, 2)
    assert t.labels.shape == (2, 7) and t.labels[1].tolist() == [0] * 7 and t.matched_gt[1].tolist() == [-1] * 7
    with pytest.raises(ValueError, match="1-based"):
        assign_targets(anchors, [gt], [torch.tensor([0, 1])], [(0.6, 0.45), (0.5, 0.35)], "rotated", 0.0, 2)


# ----------------------------------------------------------------------------------------------- losses


def test_focal_loss_hand_values():
    logits = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64)
    targets = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    got = sigmoid_focal_loss(logits, targets, 0.25, 2.0).tolist()
    p = [1 / (1 + math.exp(-x)) for x in (0.3, -1.2, 2.0)]
    want = [-0.25 * (1 - p[0]) ** 2 * math.log(p[0]),
            -0.75 * p[1] ** 2 * math.log(1 - p[1]),
            -0.75 * p[2] ** 2 * math.log(1 - p[2])]
    assert got == pytest.approx(want, rel=1e-12)
    big = sigmoid_focal_loss(torch.tensor([60.0, -60.0]), torch.tensor([0.0, 1.0]), 0.25, 2.0)
    assert torch.isfinite(big).all() and big.tolist() == pytest.approx([0.75 * 60, 0.25 * 60], rel=1e-5)


def test_smooth_l1_and_sin_difference():
    beta = 1 / 9
    x = torch.tensor([0.05, -0.05, 0.5, -2.0], dtype=torch.float64)
    assert smooth_l1(x, beta).tolist() == pytest.approx([0.5 * 0.05 ** 2 / beta] * 2 + [0.5 - beta / 2,
                                                                                          2.0 - beta / 2])
    p = torch.tensor([[0.0] * 6 + [2.5]], dtype=torch.float64)
    t = torch.tensor([[0.0] * 6 + [0.3]], dtype=torch.float64)
    pp, tt = sin_difference(p, t)
    assert (pp - tt)[0, 6].item() == pytest.approx(math.sin(2.2), abs=1e-12)
    pp2, tt2 = sin_difference(p + torch.tensor([[0.0] * 6 + [math.pi]], dtype=torch.float64), t)
    assert (pp2 - tt2)[0, 6].item() == pytest.approx(-math.sin(2.2), abs=1e-12)  # |sin| blind to a flip


def test_rpn_loss_hand_computation():
    settings = RpnConfig()
    cls = torch.tensor([[[0.4], [-0.7], [1.3]]], dtype=torch.float64)
    box = torch.tensor([[[0.1, -0.2, 0.05, 0.0, 0.3, -0.1, 2.0], [9.0] * 7, [9.0] * 7]], dtype=torch.float64)
    dirs = torch.tensor([[[0.2, -0.4], [5.0, 0.0], [0.0, 5.0]]], dtype=torch.float64)
    tgt_codes = torch.tensor([[[0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.5], [0.0] * 7, [0.0] * 7]], dtype=torch.float64)
    targets = AnchorTargets(torch.tensor([[1, 0, -1]]), tgt_codes, torch.tensor([[1, 0, 0]]),
                            torch.tensor([[0, -1, -1]]))
    got = rpn_loss(RPNOutput(cls, box, dirs), targets, settings)
    p0, p1 = 1 / (1 + math.exp(-0.4)), 1 / (1 + math.exp(0.7))
    cls_want = -0.25 * (1 - p0) ** 2 * math.log(p0) - 0.75 * p1 ** 2 * math.log(1 - p1)  # one positive
    beta = 1 / 9

    def sl1(v):
        return 0.5 * v * v / beta if abs(v) < beta else abs(v) - 0.5 * beta

    diffs = [0.1, -0.2, 0.05, -0.2, 0.3, -0.1, math.sin(2.0 - 0.5)]
    loc_want = sum(sl1(v) for v in diffs)
    dir_want = -math.log(math.exp(-0.4) / (math.exp(0.2) + math.exp(-0.4)))
    assert got["rpn_cls"].item() == pytest.approx(cls_want, rel=1e-10)
    assert got["rpn_loc"].item() == pytest.approx(2.0 * loc_want, rel=1e-10)
    assert got["rpn_dir"].item() == pytest.approx(0.2 * dir_want, rel=1e-10)
    assert got["rpn"].item() == pytest.approx(cls_want + 2.0 * loc_want + 0.2 * dir_want, rel=1e-10)


# ------------------------------------------------------------------------------------------------- head


def _tiny_config() -> BtcDetConfig:
    return load_config(REPO / "btc_model" / "configs" / "synth_tiny.toml")


def test_head_init_shapes_and_gradients():
    cfg = _tiny_config()
    h, w = cfg.data.bev_feature_shape
    head = AnchorHead.from_config(cfg, 8)
    assert head.conv_cls.bias[0].item() == pytest.approx(-math.log(99.0))
    assert "anchor_boxes" not in head.state_dict()
    torch.manual_seed(0)
    x = torch.randn(2, 8, h, w, requires_grad=True)
    out = head(x)
    a = h * w * 2
    assert out.cls_logits.shape == (2, a, 1) and out.box_codes.shape == (2, a, 7) and out.dir_logits.shape == (2, a, 2)
    gt = [torch.tensor([[10.0, 3.0, -1.0, 4.0, 1.7, 1.5, 0.4]]), torch.zeros(0, 7)]
    lab = [torch.tensor([1]), torch.zeros(0, dtype=torch.long)]
    loss = head.loss(out, gt, lab)
    assert set(loss) == {"rpn", "rpn_cls", "rpn_loc", "rpn_dir"}
    loss["rpn"].backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    assert x.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="BEV map"):
        head(torch.zeros(1, 8, h + 1, w))


def test_height_compression_order():
    dense = torch.arange(2 * 3 * 4 * 5 * 6, dtype=torch.float32).view(2, 3, 4, 5, 6)
    out = HeightCompression()(dense)
    assert out.shape == (2, 12, 5, 6)
    assert torch.equal(out[1, 2 * 4 + 3], dense[1, 2, 3])  # channel c * D + d
    with pytest.raises(ValueError):
        HeightCompression()(torch.zeros(2, 3, 4))


def test_bev_backbone_paper_shapes_and_gradients():
    cfg = BtcDetConfig().model.bev
    net = BEVBackbone.from_config(32, cfg)
    assert net.out_channels == 256
    n_convs = sum(isinstance(m, torch.nn.Conv2d) for m in net.blocks.modules())
    assert n_convs == (1 + 5) * 2
    x = torch.randn(2, 32, 8, 12, requires_grad=True)
    y = net(x)
    assert y.shape == (2, 256, 8, 12)
    y.square().mean().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())
    with pytest.raises(ValueError, match="divisible"):
        net(torch.zeros(1, 32, 7, 12))
    with pytest.raises(ValueError, match="cumulative"):
        BEVBackbone(8, [1, 1], [1, 2], [8, 8], [1, 1], [8, 8])


def test_overfit_two_boxes_and_recover_them():
    cfg = _tiny_config()
    torch.manual_seed(0)
    h, w = cfg.data.bev_feature_shape
    features = torch.randn(1, 16, h, w)
    bev = BEVBackbone.from_config(16, cfg.model.bev)
    head = AnchorHead.from_config(cfg, bev.out_channels)
    gt = torch.tensor([[10.3, 3.1, -0.95, 4.2, 1.7, 1.5, 0.4], [25.7, -8.2, -1.0, 3.6, 1.55, 1.6, -2.5]])
    lab = torch.tensor([1, 1])
    opt = torch.optim.Adam(list(bev.parameters()) + list(head.parameters()), lr=3e-3)
    losses = []
    for _ in range(80):
        loss = head.loss(head(bev(features)), [gt], [lab])["rpn"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.02 * losses[0]
    assert max(losses[-10:]) < min(losses[:10])
    # Batch statistics (train mode): 80 steps are too few for BN's running averages (momentum 0.01).
    with torch.no_grad():
        props = head.proposals(head(bev(features)), cfg.model.rpn.nms_test)[0]
    assert len(props) <= cfg.model.rpn.nms_test.post_max
    assert bool((props.scores[:-1] >= props.scores[1:]).all()) and set(props.labels.tolist()) <= {1}
    iou = bev_iou(gt, props.boxes[:2])
    assert iou.max(dim=1).values.min().item() >= 0.5, iou
    # The angle is recovered with its direction, not only up to pi.
    best = props.boxes[iou.argmax(dim=1)]
    assert torch.cos(best[:, 6] - gt[:, 6]).min().item() > 0.9


def test_proposals_pre_and_post_counts():
    cfg = _tiny_config()
    head = AnchorHead.from_config(cfg, 4)
    torch.manual_seed(1)
    out = head(torch.randn(2, 4, *cfg.data.bev_feature_shape))
    nms = type(cfg.model.rpn.nms_test)(pre_max=30, post_max=5, iou_threshold=0.99)
    props = head.proposals(out, nms)
    assert len(props) == 2 and all(len(p) == 5 for p in props)
    scores = torch.sigmoid(out.cls_logits[0, :, 0])
    assert torch.allclose(props[0].scores, scores.sort(descending=True).values[:5])  # IoU 0.99 suppresses ~none
    assert F.mse_loss(props[0].boxes, head.decode(out)[0, scores.argsort(descending=True)[:5]]).item() < 1e-12
