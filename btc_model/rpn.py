"""Region proposal network on the BEV map: anchors, target assignment, box coder (App. C's box encoding), losses (Eq. 13).

Layout. The BEV map is (B, C, H, W) with H along y and W along x. Every cell holds `per_location` anchors:
for each class of config.data.classes (in order) one anchor per rotation. Flat anchor index
a = (h * W + w) * per_location + k, which is also the order of the head's outputs after
(B, per_location * n, H, W) -> (B, H, W, per_location, n) -> (B, A, n).

Classes. As in the data pipeline's Batch, class labels are 1-based: label c + 1 is config.data.classes[c]
(GT labels, Boxes.labels, assignment labels; assignment also uses 0 = background, -1 = ignored). A batch of B samples passes its ground truth as two lists
of B tensors: boxes (G_b, 7) and labels (G_b,); G_b may be 0.

Matching uses the exact rotated BEV IoU by default (config model.rpn.assign_iou = "rotated"; the paper only
says "IoU"); "nearest_bev" selects OpenPCDet's axis-aligned approximation. Anchors of class c are matched
only against ground truth of class c.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from btc_model.boxes import Boxes, bev_iou, nearest_bev_iou, rotated_nms
from btc_model.config import AnchorClassConfig, BtcDetConfig, NmsConfig, RpnConfig, anchor_classes
from btc_model.sync_count import device_constant


def wrap_angle(angle: Tensor) -> Tensor:
    """Map angles to [-pi, pi)."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


# ------------------------------------------------------------------------------------------- anchors


@dataclass(frozen=True)
class Anchors:
    """All anchors of one BEV map, flattened in head-output order (see the module docstring)."""

    boxes: Tensor  # (A, 7) LiDAR boxes
    class_ids: Tensor  # (A,) int64, 0-based index into data.classes (the anchor matches GT label id + 1)
    feature_shape: tuple[int, int]  # (H, W)
    per_location: int

    def grid(self) -> Tensor:
        """(H, W, per_location, 7) view of `boxes`."""
        h, w = self.feature_shape
        return self.boxes.view(h, w, self.per_location, 7)


def generate_anchors(feature_shape: tuple[int, int], point_cloud_range: Sequence[float],
                     classes: Sequence[AnchorClassConfig], dtype: torch.dtype = torch.float32,
                     device: torch.device | str | None = None) -> Anchors:
    """Anchors at the centres of the H x W cells covering the x-y extent of point_cloud_range.

    Each class contributes one anchor per rotation: size (l, w, h), centre z = bottom_height + h / 2.
    """
    h, w = feature_shape
    x0, y0, _, x1, y1, _ = (float(v) for v in point_cloud_range)
    xs = x0 + (torch.arange(w, dtype=torch.float64) + 0.5) * (x1 - x0) / w
    ys = y0 + (torch.arange(h, dtype=torch.float64) + 0.5) * (y1 - y0) / h
    per_cell, ids = [], []
    for c, cls in enumerate(classes):
        l, wd, ht = cls.size
        for rot in cls.rotations:
            per_cell.append([l, wd, ht, cls.bottom_height + ht / 2, rot])
            ids.append(c)
    k = len(per_cell)
    spec = torch.tensor(per_cell, dtype=torch.float64)  # (k, 5)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    boxes = torch.empty(h, w, k, 7, dtype=torch.float64)
    boxes[..., 0] = gx[..., None]
    boxes[..., 1] = gy[..., None]
    boxes[..., 2] = spec[:, 3]
    boxes[..., 3:6] = spec[:, :3]
    boxes[..., 6] = spec[:, 4]
    class_ids = torch.tensor(ids, dtype=torch.long).repeat(h * w)
    return Anchors(boxes.reshape(-1, 7).to(dtype=dtype, device=device), class_ids.to(device), (h, w), k)


# --------------------------------------------------------------------------------------------- coder


def encode_boxes(boxes: Tensor, anchors: Tensor) -> Tensor:
    """Paper App. C box encoding: (dx, dy) / d_a, dz / h_a, log size ratios, theta_g - theta_a. (..., 7) -> (..., 7)."""
    xa, ya, za, la, wa, ha, ra = anchors.unbind(-1)
    xg, yg, zg, lg, wg, hg, rg = boxes.unbind(-1)
    diag = torch.sqrt(la ** 2 + wa ** 2)
    return torch.stack([(xg - xa) / diag, (yg - ya) / diag, (zg - za) / ha,
                        torch.log(lg / la), torch.log(wg / wa), torch.log(hg / ha), rg - ra], dim=-1)


def decode_boxes(codes: Tensor, anchors: Tensor) -> Tensor:
    """Inverse of encode_boxes (the yaw is theta_t + theta_a, not wrapped)."""
    xa, ya, za, la, wa, ha, ra = anchors.unbind(-1)
    xt, yt, zt, lt, wt, ht, rt = codes.unbind(-1)
    diag = torch.sqrt(la ** 2 + wa ** 2)
    return torch.stack([xt * diag + xa, yt * diag + ya, zt * ha + za,
                        torch.exp(lt) * la, torch.exp(wt) * wa, torch.exp(ht) * ha, rt + ra], dim=-1)


def direction_bins(yaw: Tensor, dir_offset: float, num_bins: int) -> Tensor:
    """Direction-classifier target: bin k holds yaws in dir_offset + [k, k + 1) * 2 pi / num_bins (mod 2 pi)."""
    period = 2 * math.pi / num_bins
    shifted = torch.remainder(yaw - dir_offset, 2 * math.pi)
    return torch.floor(shifted / period).long().clamp(0, num_bins - 1)


def apply_direction(yaw: Tensor, bins: Tensor, dir_offset: float, num_bins: int) -> Tensor:
    """Move each yaw by a multiple of 2 pi / num_bins into its predicted bin; result wrapped to [-pi, pi)."""
    period = 2 * math.pi / num_bins
    within = torch.remainder(yaw - dir_offset, period)
    return wrap_angle(within + dir_offset + period * bins.to(yaw.dtype))


# ------------------------------------------------------------------------------------------- targets


@dataclass
class AnchorTargets:
    """Per-anchor training targets of a batch; A = number of anchors."""

    labels: Tensor  # (B, A) int64: -1 ignored, 0 background, c + 1 class c
    box_codes: Tensor  # (B, A, 7) box codes of the matched GT (0 where labels <= 0)
    dir_bins: Tensor  # (B, A) int64 direction bin of the matched GT (0 where labels <= 0)
    matched_gt: Tensor  # (B, A) int64 index into the sample's GT list, -1 where labels <= 0


def _match_iou(anchors: Tensor, gt: Tensor, mode: str) -> Tensor:
    if mode == "rotated":
        return bev_iou(anchors, gt)
    if mode == "nearest_bev":
        return nearest_bev_iou(anchors, gt)
    raise ValueError(f"unknown assign_iou {mode!r}: use 'rotated' or 'nearest_bev'")


def assign_targets(anchors: Anchors, gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor],
                   thresholds: Sequence[tuple[float, float]], iou_mode: str, dir_offset: float,
                   num_dir_bins: int) -> AnchorTargets:
    """Match anchors to ground truth per class; thresholds[c] = (matched, unmatched) of GT label c + 1.

    Positive: IoU >= matched with some GT of its class (assigned to the best such GT), or the anchor is a
    GT's highest-IoU anchor (ties included, IoU > 0; assigned to that GT, the one with the higher IoU if
    several). Negative: every other anchor whose best IoU is < unmatched. The rest is ignored.
    """
    if len(gt_boxes) != len(gt_labels):
        raise ValueError(f"{len(gt_boxes)} GT box tensors but {len(gt_labels)} label tensors")
    boxes_a, ids = anchors.boxes, anchors.class_ids
    n_anchor = boxes_a.shape[0]
    dev = boxes_a.device
    n_cls = len(thresholds)
    gt_labels = [lab.to(device=dev).long() for lab in gt_labels]
    for gt, lab in zip(gt_boxes, gt_labels):
        if gt.dim() != 2 or gt.shape[1] != 7 or lab.shape != gt.shape[:1]:
            raise ValueError(f"GT boxes must be (G, 7) with labels (G,), got {tuple(gt.shape)}, {tuple(lab.shape)}")
    # One copy to the host for the whole batch: the number of anchors of each class (a stable sort by class
    # lists each class's anchors in index order) and whether some GT label is out of range.
    by_class = torch.sort(ids, stable=True).indices
    all_labels = torch.cat([ids.new_zeros(0), *gt_labels])
    *per_class, bad = torch.cat([(ids[None, :] == torch.arange(n_cls, device=dev)[:, None]).sum(dim=1),
                                 ((all_labels < 1) | (all_labels > n_cls)).any().reshape(1)]).tolist()
    if bad:
        lab = next(lab for lab in gt_labels if bool(((lab < 1) | (lab > n_cls)).any()))
        raise ValueError(f"GT labels must be 1-based class labels in [1, {n_cls}], got {lab.tolist()}")
    class_bounds = np.cumsum([0, *per_class]).tolist()
    out_labels, out_codes, out_bins, out_gt = [], [], [], []
    for gt, lab in zip(gt_boxes, gt_labels):
        gt = gt.to(device=dev, dtype=boxes_a.dtype)
        labels = torch.zeros(n_anchor, dtype=torch.long, device=dev)
        matched = torch.full((n_anchor,), -1, dtype=torch.long, device=dev)
        for c, (thr_pos, thr_neg) in enumerate(thresholds):
            a_idx = by_class[class_bounds[c]:class_bounds[c + 1]]
            if a_idx.numel() == 0 or gt.shape[0] == 0:
                continue  # every anchor of this class stays background
            # Against every GT, the other classes' at IoU -1: never a match, and a class without GT leaves its
            # anchors background, with no per-class selection of GT (a data-dependent size).
            iou = torch.where(lab[None, :] == c + 1, _match_iou(boxes_a[a_idx], gt, iou_mode), -1.0)  # (A_c, G)
            best_iou, best_gt = iou.max(dim=1)
            gt_best = iou.max(dim=0).values
            forced = (iou == gt_best[None, :]) & (gt_best[None, :] > 0)
            is_forced = forced.any(dim=1)
            forced_gt = torch.where(forced, iou, torch.full_like(iou, -1.0)).argmax(dim=1)
            pos = best_iou >= thr_pos
            neg = (best_iou < thr_neg) & ~pos & ~is_forced
            lab_c = torch.full_like(a_idx, -1)
            lab_c[neg] = 0
            lab_c[pos | is_forced] = c + 1
            labels[a_idx] = lab_c
            matched[a_idx] = torch.where(pos, best_gt, torch.where(is_forced, forced_gt, torch.full_like(best_gt, -1)))
        fg = torch.nonzero(matched >= 0).squeeze(1)
        codes = torch.zeros(n_anchor, 7, dtype=boxes_a.dtype, device=dev)
        bins = torch.zeros(n_anchor, dtype=torch.long, device=dev)
        if fg.numel():
            target = gt[matched[fg]]
            codes[fg] = encode_boxes(target, boxes_a[fg])
            bins[fg] = direction_bins(target[:, 6], dir_offset, num_dir_bins)
        out_labels.append(labels)
        out_codes.append(codes)
        out_bins.append(bins)
        out_gt.append(matched)
    return AnchorTargets(torch.stack(out_labels), torch.stack(out_codes), torch.stack(out_bins), torch.stack(out_gt))


# ---------------------------------------------------------------------------------------------- losses


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float, gamma: float) -> Tensor:
    """Elementwise -alpha_t (1 - p_t)^gamma log(p_t) (paper App. C), stable in the logits."""
    p = torch.sigmoid(logits)
    p_t = targets * p + (1 - targets) * (1 - p)
    alpha_t = targets * alpha + (1 - targets) * (1 - alpha)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    return alpha_t * (1 - p_t).pow(gamma) * ce


def smooth_l1(x: Tensor, beta: float) -> Tensor:
    """Elementwise 0.5 x^2 / beta for |x| < beta, else |x| - 0.5 beta."""
    ax = x.abs()
    return torch.where(ax < beta, 0.5 * ax ** 2 / beta, ax - 0.5 * beta)


def sin_difference(pred: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Replace the yaw codes (last dim index 6) by sin(p) cos(t) and cos(p) sin(t): their difference is
    sin(p - t), so the regression loss is blind to a flip by pi (paper App. C, after SECOND)."""
    p, t = pred[..., 6:7], target[..., 6:7]
    return (torch.cat([pred[..., :6], torch.sin(p) * torch.cos(t)], dim=-1),
            torch.cat([target[..., :6], torch.cos(p) * torch.sin(t)], dim=-1))


@dataclass
class RPNOutput:
    """Raw head outputs, flattened per anchor."""

    cls_logits: Tensor  # (B, A, n_classes)
    box_codes: Tensor  # (B, A, 7)
    dir_logits: Tensor  # (B, A, num_dir_bins)


def rpn_loss(output: RPNOutput, targets: AnchorTargets, settings: RpnConfig) -> dict[str, Tensor]:
    """Paper Eq. 13 with OpenPCDet's normalisation: each sample's terms are divided by its number of
    positive anchors (at least 1), then averaged over the batch. Returns the weighted terms and their sum."""
    labels = targets.labels
    b, _, n_cls = output.cls_logits.shape
    pos = labels > 0
    norm = pos.sum(dim=1, keepdim=True).clamp(min=1).to(output.cls_logits.dtype)
    cls_w = (labels >= 0).to(norm.dtype) / norm
    reg_w = pos.to(norm.dtype) / norm
    # a comparison, not F.one_hot, which on CPU reads the labels' min and max back to check them
    one_hot = (labels[..., None] == torch.arange(1, n_cls + 1, device=labels.device)).to(output.cls_logits.dtype)
    focal = sigmoid_focal_loss(output.cls_logits, one_hot, settings.focal_alpha, settings.focal_gamma)
    cls_loss = (focal.sum(dim=-1) * cls_w).sum() / b
    code_w = device_constant(settings.code_weights, output.box_codes.dtype, output.box_codes.device)
    pred, tgt = sin_difference(output.box_codes, targets.box_codes.to(output.box_codes.dtype))
    reg = smooth_l1((pred - tgt) * code_w, settings.smooth_l1_beta).sum(dim=-1)
    loc_loss = (reg * reg_w).sum() / b
    ce = F.cross_entropy(output.dir_logits.reshape(-1, output.dir_logits.shape[-1]), targets.dir_bins.reshape(-1),
                         reduction="none").view_as(labels)
    dir_loss = (ce * reg_w).sum() / b
    terms = {"rpn_cls": settings.cls_weight * cls_loss, "rpn_loc": settings.loc_weight * loc_loss,
             "rpn_dir": settings.dir_weight * dir_loss}
    terms["rpn"] = terms["rpn_cls"] + terms["rpn_loc"] + terms["rpn_dir"]
    return terms


# ------------------------------------------------------------------------------------------------ head


class AnchorHead(nn.Module):
    """1x1 convs for class scores, box codes and direction bins on the BEV map (paper App. D)."""

    def __init__(self, in_channels: int, feature_shape: tuple[int, int], point_cloud_range: Sequence[float],
                 classes: Sequence[AnchorClassConfig], settings: RpnConfig):
        super().__init__()
        anchors = generate_anchors(feature_shape, point_cloud_range, classes)
        self.settings = settings
        self.feature_shape = (int(feature_shape[0]), int(feature_shape[1]))
        self.num_classes = len(classes)
        self.per_location = anchors.per_location
        self.thresholds = tuple((c.matched_threshold, c.unmatched_threshold) for c in classes)
        # Not saved in the state dict: the anchors follow from the config.
        self.register_buffer("anchor_boxes", anchors.boxes, persistent=False)
        self.register_buffer("anchor_class_ids", anchors.class_ids, persistent=False)
        k = self.per_location
        self.conv_cls = nn.Conv2d(in_channels, k * self.num_classes, 1)
        self.conv_box = nn.Conv2d(in_channels, k * 7, 1)
        self.conv_dir = nn.Conv2d(in_channels, k * settings.num_dir_bins, 1)
        pi = settings.prior_probability
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - pi) / pi))  # every anchor starts at p = pi
        nn.init.normal_(self.conv_box.weight, mean=0.0, std=0.001)  # released: boxes start near the anchors
        nn.init.zeros_(self.conv_box.bias)

    @classmethod
    def from_config(cls, config: BtcDetConfig, in_channels: int) -> AnchorHead:
        return cls(in_channels, config.data.bev_feature_shape, config.data.point_cloud_range,
                   anchor_classes(config), config.model.rpn)

    @property
    def anchors(self) -> Anchors:
        return Anchors(self.anchor_boxes, self.anchor_class_ids, self.feature_shape, self.per_location)

    def _flat(self, x: Tensor, n: int) -> Tensor:
        b, _, h, w = x.shape
        return x.view(b, self.per_location, n, h, w).permute(0, 3, 4, 1, 2).reshape(b, h * w * self.per_location, n)

    def forward(self, bev_features: Tensor) -> RPNOutput:
        if bev_features.dim() != 4 or tuple(bev_features.shape[2:]) != self.feature_shape:
            raise ValueError(f"expected a BEV map (B, C, {self.feature_shape[0]}, {self.feature_shape[1]}), "
                             f"got {tuple(bev_features.shape)}")
        return RPNOutput(self._flat(self.conv_cls(bev_features), self.num_classes),
                         self._flat(self.conv_box(bev_features), 7),
                         self._flat(self.conv_dir(bev_features), self.settings.num_dir_bins))

    def targets(self, gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor]) -> AnchorTargets:
        s = self.settings
        return assign_targets(self.anchors, gt_boxes, gt_labels, self.thresholds, s.assign_iou, s.dir_offset,
                              s.num_dir_bins)

    def loss(self, output: RPNOutput, gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor]) -> dict[str, Tensor]:
        """Eq. 13 terms: rpn_cls, rpn_loc (box codes with the sin-difference yaw), rpn_dir, and their sum rpn."""
        if len(gt_boxes) != output.cls_logits.shape[0]:
            raise ValueError(f"batch of {output.cls_logits.shape[0]} outputs but {len(gt_boxes)} GT tensors")
        with torch.no_grad():
            targets = self.targets(gt_boxes, gt_labels)
        return rpn_loss(output, targets, self.settings)

    def decode(self, output: RPNOutput) -> Tensor:
        """(B, A, 7) boxes: codes applied to the anchors, yaw put into the predicted direction bin."""
        # At least float32: under autocast the head's codes are half precision, too coarse for box geometry.
        codes = output.box_codes.to(torch.promote_types(output.box_codes.dtype, torch.float32))
        boxes = decode_boxes(codes, self.anchor_boxes.to(codes.dtype)[None])
        bins = output.dir_logits.argmax(dim=-1)
        yaw = apply_direction(boxes[..., 6], bins, self.settings.dir_offset, self.settings.num_dir_bins)
        return torch.cat([boxes[..., :6], yaw[..., None]], dim=-1)

    @torch.no_grad()
    def proposals(self, output: RPNOutput, nms: NmsConfig) -> list[Boxes]:
        """Per sample: score = max sigmoid over classes (label = argmax + 1), top nms.pre_max, class-agnostic
        rotated NMS at nms.iou_threshold, at most nms.post_max boxes, by decreasing score."""
        boxes = self.decode(output)
        logits = output.cls_logits.to(torch.promote_types(output.cls_logits.dtype, torch.float32))
        scores, labels = torch.sigmoid(logits).max(dim=-1)
        result = []
        for b in range(boxes.shape[0]):
            keep = rotated_nms(boxes[b], scores[b], nms.iou_threshold, nms.pre_max, nms.post_max)
            result.append(Boxes(boxes[b, keep], scores[b, keep], labels[b, keep] + 1))
        return result
