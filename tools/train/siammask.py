"""SiamMask-like Siamese tracker with a mask branch (paper section 4.2), for training in PyTorch.

Structure (one shared backbone over both crops, as in the paper's Figure 5)::

    template crop 127x127 --backbone(stride 8)--> 16x16 --adjust 1x1--> C --centre crop 8x8--> neck_z 3x3 --> kernel (C, 6, 6)
    search   crop 255x255 --backbone(stride 8)--> 32x32 --adjust 1x1--> C ------------------> neck_x 3x3 --> (C, 30, 30)
    depthwise cross-correlation (each channel of the search map with the same channel of the kernel) --> (C, 25, 25)
    heads on the correlation map (1x1 conv, BN, ReLU, 1x1 conv):
        cls  (1, 25, 25)       target logit per location (anchor-free, see below)
        box  (4, 25, 25)       distances (l, t, r, b) from the location to the box edges, search-crop pixels
        mask (M*M, 25, 25)     an M x M mask (logits) per location, over the 127x127 "response of a
                               candidate window" (RoW) centred on that location, as SiamMask

Grid geometry (exact for this layout; the tracker and the labels use the same formula):
response cell (i, j) (row, column) sits at search-crop pixel coordinate
``x = S/2 + (j - (R-1)/2) * stride``, ``y = S/2 + (i - (R-1)/2) * stride`` with S = 255, R = 25,
stride = 8 (continuous coordinates, pixel k covers [k, k+1)). The centre cell means "the target
has not moved".

Classification is anchor-free (one logit per location, like SiamFC++ / SiamBAN) rather than
RPN anchors: fewer outputs and no anchor shapes to tune for landing areas, whose aspect ratio
varies a lot with altitude and yaw. A location is positive when it lies inside the ellipse
with semi-axes (w/4, h/4) around the target centre (at least ``min_pos_radius_px``),
negative outside the ellipse (w/2, h/2), ignored between. Search crops without the target
(negative pairs) have every location negative, so the score drops when the target is gone.
Box regression: IoU loss on positive locations. Mask: the paper's eq. 1 (see :func:`mask_loss`)
on the positive RoWs.

Backbones (config ``type``): ``mobilenetv2`` (default, reduced width, stride 8, dilated last
stage: fast on a CPU / Jetson), ``resnet18`` (basic blocks, reduced width), ``resnet50``
(bottleneck blocks, the paper's; layer3 dilated so the stride stays 8). No pretrained weights:
everything trains from scratch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

DEFAULT_MEAN = (0.485, 0.456, 0.406)
DEFAULT_STD = (0.229, 0.224, 0.225)
TEMPLATE_SIZE = 127
SEARCH_SIZE = 255
STRIDE = 8
TEMPLATE_FEAT_CROP = 8  # template features are centre-cropped to this many cells before the neck


@dataclass
class BackboneConfig:
    type: str = "mobilenetv2"  # mobilenetv2 | resnet18 | resnet50
    width: float = 1.0  # channel multiplier (all types)
    # mobilenetv2: stages of (expansion t, channels c, repeats n, stride s, dilation d) after a
    # 3x3/s2 stem; the strides must multiply to 4 (stem 2 x 4 = 8)
    stem_channels: int = 16
    stages: list[list[int]] = field(
        default_factory=lambda: [[1, 16, 1, 2, 1], [4, 24, 1, 2, 1], [4, 48, 2, 1, 2], [4, 64, 1, 1, 2]]
    )

    def __post_init__(self) -> None:
        if self.type not in ("mobilenetv2", "resnet18", "resnet50"):
            raise ValueError(f"backbone type must be mobilenetv2, resnet18 or resnet50, got {self.type!r}")
        if self.width <= 0:
            raise ValueError(f"width must be > 0, got {self.width}")
        if self.type == "mobilenetv2":
            stride = 2
            for st in self.stages:
                if len(st) != 5:
                    raise ValueError(f"each stage is [t, c, n, s, d], got {st}")
                stride *= int(st[3])
            if stride != STRIDE:
                raise ValueError(f"mobilenetv2 stages give stride {stride}, need {STRIDE}")


@dataclass
class ModelConfig:
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    channels: int = 64  # adjust / neck / correlation channels
    head_channels: int = 64
    mask_size: int = 16  # M: per-RoW mask is M x M over the 127-px RoW window
    row_size: int = TEMPLATE_SIZE  # side of the RoW window, search-crop pixels
    version: str = ""  # model version string; default <experiment>-<date>

    def __post_init__(self) -> None:
        if isinstance(self.backbone, dict):
            self.backbone = BackboneConfig(**self.backbone)
        if self.mask_size < 4 or self.channels < 4:
            raise ValueError(f"mask_size and channels must be >= 4, got {self.mask_size}, {self.channels}")


def _make_div(v: float, d: int = 8) -> int:
    return max(d, int(v + d / 2) // d * d)


def conv_bn_relu(
    cin: int, cout: int, k: int = 3, s: int = 1, d: int = 1, groups: int = 1, relu: bool = True
) -> nn.Sequential:
    layers: list[nn.Module] = [
        nn.Conv2d(cin, cout, k, s, padding=d * (k // 2), dilation=d, groups=groups, bias=False),
        nn.BatchNorm2d(cout),
    ]
    if relu:
        layers.append(nn.ReLU6(inplace=True))
    return nn.Sequential(*layers)


class InvertedResidual(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, expand: int, dilation: int = 1):
        super().__init__()
        hidden = cin * expand
        layers: list[nn.Module] = []
        if expand != 1:
            layers.append(conv_bn_relu(cin, hidden, 1))
        layers += [
            conv_bn_relu(hidden, hidden, 3, stride, d=dilation, groups=hidden),
            conv_bn_relu(hidden, cout, 1, relu=False),
        ]
        self.conv = nn.Sequential(*layers)
        self.residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv(x)
        return x + y if self.residual else y


class MobileNetV2Trunk(nn.Module):
    """A reduced MobileNetV2 trunk with output stride 8 (dilated stages after the third stride)."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        c = _make_div(cfg.stem_channels * cfg.width)
        layers: list[nn.Module] = [conv_bn_relu(3, c, 3, 2)]
        for t, ch, n, s, d in cfg.stages:
            out = _make_div(ch * cfg.width)
            for k in range(n):
                layers.append(InvertedResidual(c, out, s if k == 0 else 1, t, d if k > 0 or s == 1 else 1))
                c = out
        self.features = nn.Sequential(*layers)
        self.out_channels = c

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        out = planes * self.expansion
        self.body = nn.Sequential(
            nn.Conv2d(cin, planes, 3, stride, dilation, dilation, bias=False),
            nn.BatchNorm2d(planes),
            nn.ReLU(inplace=True),
            nn.Conv2d(planes, out, 3, 1, dilation, dilation, bias=False),
            nn.BatchNorm2d(out),
        )
        self.down = (
            None
            if stride == 1 and cin == out
            else nn.Sequential(nn.Conv2d(cin, out, 1, stride, bias=False), nn.BatchNorm2d(out))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + (x if self.down is None else self.down(x)))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        out = planes * self.expansion
        self.body = nn.Sequential(
            nn.Conv2d(cin, planes, 1, bias=False),
            nn.BatchNorm2d(planes),
            nn.ReLU(inplace=True),
            nn.Conv2d(planes, planes, 3, stride, dilation, dilation, bias=False),
            nn.BatchNorm2d(planes),
            nn.ReLU(inplace=True),
            nn.Conv2d(planes, out, 1, bias=False),
            nn.BatchNorm2d(out),
        )
        self.down = (
            None
            if stride == 1 and cin == out
            else nn.Sequential(nn.Conv2d(cin, out, 1, stride, bias=False), nn.BatchNorm2d(out))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + (x if self.down is None else self.down(x)))


class ResNetTrunk(nn.Module):
    """ResNet conv1..layer3 with layer3 dilated (stride 8), as SiamMask's ResNet-50 (3x3 stem conv, no max-pool
    stride change: conv1 s2 + layer1 s2 + layer2 s2 = 8)."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        block, layers = (BasicBlock, (2, 2, 2)) if cfg.type == "resnet18" else (Bottleneck, (3, 4, 6))
        w = [_make_div(v * cfg.width) for v in (64, 64, 128, 256)]
        self.stem = nn.Sequential(
            nn.Conv2d(3, w[0], 7, 2, 3, bias=False), nn.BatchNorm2d(w[0]), nn.ReLU(inplace=True)
        )
        cin = w[0]
        stages = []
        for planes, n, s, d in zip(w[1:], layers, (2, 2, 1), (1, 1, 2), strict=True):
            blocks = []
            for k in range(n):
                blocks.append(block(cin, planes, s if k == 0 else 1, d))
                cin = planes * block.expansion
            stages.append(nn.Sequential(*blocks))
        self.layers = nn.Sequential(*stages)
        self.out_channels = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(self.stem(x))


def build_backbone(cfg: BackboneConfig) -> nn.Module:
    return MobileNetV2Trunk(cfg) if cfg.type == "mobilenetv2" else ResNetTrunk(cfg)


def xcorr_depthwise(x: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Depthwise cross-correlation. x (B, C, H, W), kernel (B, C, h, w) -> (B, C, H-h+1, W-w+1)."""
    b, c = kernel.shape[:2]
    out = F.conv2d(
        x.reshape(1, b * c, x.shape[2], x.shape[3]),
        kernel.reshape(b * c, 1, kernel.shape[2], kernel.shape[3]),
        groups=b * c,
    )
    return out.reshape(b, c, out.shape[2], out.shape[3])


def _head(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, hidden, 1, bias=False),
        nn.BatchNorm2d(hidden),
        nn.ReLU(inplace=True),
        nn.Conv2d(hidden, cout, 1),
    )


class SiamMask(nn.Module):
    """The tracker network. See the module docstring for shapes and geometry."""

    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        self.backbone = build_backbone(cfg.backbone)
        c = cfg.channels
        self.adjust = nn.Sequential(
            nn.Conv2d(self.backbone.out_channels, c, 1, bias=False), nn.BatchNorm2d(c)
        )
        # neck: depthwise-separable 3x3 (valid) per branch, as SiamRPN++'s conv_kernel / conv_search
        self.neck_z = nn.Sequential(
            nn.Conv2d(c, c, 3, groups=c, bias=False),
            nn.BatchNorm2d(c),
            nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 1, bias=False),
            nn.BatchNorm2d(c),
            nn.ReLU(inplace=True),
        )
        self.neck_x = nn.Sequential(
            nn.Conv2d(c, c, 3, groups=c, bias=False),
            nn.BatchNorm2d(c),
            nn.ReLU(inplace=True),
            nn.Conv2d(c, c, 1, bias=False),
            nn.BatchNorm2d(c),
            nn.ReLU(inplace=True),
        )
        h = cfg.head_channels
        self.cls_head = _head(c, h, 1)
        self.box_head = _head(c, h, 4)
        self.mask_head = _head(c, h, cfg.mask_size * cfg.mask_size)
        self.score_size = self._score_size()
        nn.init.constant_(self.cls_head[-1].bias, -2.0)  # start with a low score (prior ~0.12)
        nn.init.constant_(self.box_head[-1].bias, math.log(32.0 / STRIDE))

    def _score_size(self) -> int:
        t = math.ceil(TEMPLATE_SIZE / STRIDE)
        s = math.ceil(SEARCH_SIZE / STRIDE)
        return (s - 2) - (min(t, TEMPLATE_FEAT_CROP) - 2) + 1

    def _features(self, x: torch.Tensor) -> torch.Tensor:
        return self.adjust(self.backbone(x))

    def template(self, z: torch.Tensor) -> torch.Tensor:
        """z float (B, 3, 127, 127) normalised RGB -> kernel (B, C, 6, 6)."""
        f = self._features(z)
        k = TEMPLATE_FEAT_CROP
        top = (f.shape[2] - k) // 2
        left = (f.shape[3] - k) // 2
        return self.neck_z(f[:, :, top : top + k, left : left + k])

    def correlate(self, x: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
        """x float (B, 3, 255, 255) normalised RGB, kernel (B, C, 6, 6) -> correlation map (B, C, 25, 25)."""
        return xcorr_depthwise(self.neck_x(self._features(x)), kernel)

    def heads(self, corr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """cls logits (B, 1, R, R); box ltrb (B, 4, R, R) search-crop px (> 0); mask logits (B, M*M, R, R)."""
        cls = self.cls_head(corr)
        box = torch.exp(torch.clamp(self.box_head(corr), -6.0, 6.0)) * STRIDE
        return cls, box, self.mask_head(corr)

    def track(self, x: torch.Tensor, kernel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.heads(self.correlate(x, kernel))

    def forward(self, z: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.track(x, self.template(z))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# --------------------------------------------------------------------------- grid and labels


def grid_points(score_size: int, stride: int = STRIDE, search_size: int = SEARCH_SIZE) -> torch.Tensor:
    """Search-crop pixel coordinates of the response cells: (R,) float32, same for x (columns) and y (rows)."""
    return (
        search_size / 2.0 + (torch.arange(score_size, dtype=torch.float32) - (score_size - 1) / 2.0) * stride
    )


def cls_labels(
    boxes: torch.Tensor, positive: torch.Tensor, score_size: int, min_pos_radius_px: float = 8.0
) -> torch.Tensor:
    """Classification labels per response cell.

    boxes: float (B, 4) target box x1, y1, x2, y2 in search-crop pixels. positive: bool (B,), False
    for negative pairs (no target in the crop). Returns float (B, R, R): 1 positive, 0 negative, -1 ignore.
    """
    p = grid_points(score_size)
    cx = (boxes[:, 0] + boxes[:, 2]) / 2
    cy = (boxes[:, 1] + boxes[:, 3]) / 2
    w = (boxes[:, 2] - boxes[:, 0]).clamp(min=1.0)
    h = (boxes[:, 3] - boxes[:, 1]).clamp(min=1.0)
    dx = p.view(1, 1, -1) - cx.view(-1, 1, 1)
    dy = p.view(1, -1, 1) - cy.view(-1, 1, 1)

    def inside(ax: torch.Tensor, ay: torch.Tensor) -> torch.Tensor:
        return (dx / ax.view(-1, 1, 1)) ** 2 + (dy / ay.view(-1, 1, 1)) ** 2 <= 1.0

    r = torch.tensor(float(min_pos_radius_px))
    pos = inside(torch.maximum(w / 4, r), torch.maximum(h / 4, r))
    outer = inside(torch.maximum(w / 2, r * 1.5), torch.maximum(h / 2, r * 1.5))
    lab = torch.where(pos, 1.0, torch.where(outer, -1.0, 0.0))
    return torch.where(positive.view(-1, 1, 1), lab, torch.zeros_like(lab))


def cls_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Balanced binary cross-entropy: mean over positives and mean over negatives, averaged.

    logits (B, 1, R, R); labels (B, R, R) in {1, 0, -1 ignore}.
    """
    lg = logits[:, 0]
    pos, neg = labels == 1, labels == 0
    bce = F.binary_cross_entropy_with_logits(lg, labels.clamp(min=0), reduction="none")
    lp = bce[pos].mean() if pos.any() else lg.sum() * 0
    ln = bce[neg].mean() if neg.any() else lg.sum() * 0
    return 0.5 * lp + 0.5 * ln


def box_targets(boxes: torch.Tensor, score_size: int) -> torch.Tensor:
    """ltrb distances (B, 4, R, R) from each cell to the edges of boxes (B, 4) x1 y1 x2 y2 (search-crop px)."""
    p = grid_points(score_size)
    px = p.view(1, 1, -1).expand(boxes.shape[0], score_size, score_size)
    py = p.view(1, -1, 1).expand(boxes.shape[0], score_size, score_size)
    b = boxes.view(-1, 4, 1, 1)
    return torch.stack([px - b[:, 0], py - b[:, 1], b[:, 2] - px, b[:, 3] - py], dim=1)


def iou_loss(
    pred_ltrb: torch.Tensor, target_ltrb: torch.Tensor, labels: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """-log IoU of ltrb boxes at positive cells; returns (loss, mean IoU). pred/target (B, 4, R, R), labels (B, R, R)."""
    pos = labels == 1
    if not pos.any():
        z = pred_ltrb.sum() * 0
        return z, z.detach()
    p = pred_ltrb.permute(0, 2, 3, 1)[pos]
    t = target_ltrb.permute(0, 2, 3, 1)[pos].clamp(min=0)
    area_p = (p[:, 0] + p[:, 2]) * (p[:, 1] + p[:, 3])
    area_t = (t[:, 0] + t[:, 2]) * (t[:, 1] + t[:, 3])
    iw = torch.minimum(p[:, 0], t[:, 0]) + torch.minimum(p[:, 2], t[:, 2])
    ih = torch.minimum(p[:, 1], t[:, 1]) + torch.minimum(p[:, 3], t[:, 3])
    inter = iw.clamp(min=0) * ih.clamp(min=0)
    iou = (inter + 1.0) / (area_p + area_t - inter + 1.0)
    return -torch.log(iou).mean(), iou.mean().detach()


def row_mask_targets(
    masks: torch.Tensor,
    batch_idx: torch.Tensor,
    cell_ij: torch.Tensor,
    score_size: int,
    mask_size: int,
    row_size: int = TEMPLATE_SIZE,
) -> torch.Tensor:
    """Ground-truth masks of RoWs, resampled to mask_size x mask_size.

    masks: float (B, 1, S, S) search-crop mask in [0, 1]. batch_idx: long (P,) sample of each RoW;
    cell_ij: long (P, 2) (row, col) of each RoW's cell. Returns float (P, M, M) in {-1, +1}
    (the c_n^{ij} of eq. 1).
    """
    s = masks.shape[-1]
    p = grid_points(score_size)
    cy = p[cell_ij[:, 0]]
    cx = p[cell_ij[:, 1]]
    # mask cell centres inside the RoW window, search-crop px -> grid_sample's [-1, 1] (align_corners=False)
    u = (torch.arange(mask_size, dtype=torch.float32) + 0.5) / mask_size * row_size - row_size / 2.0
    gx = (cx.view(-1, 1, 1) + u.view(1, 1, -1)) / s * 2 - 1
    gy = (cy.view(-1, 1, 1) + u.view(1, -1, 1)) / s * 2 - 1
    grid = torch.stack([gx.expand(-1, mask_size, mask_size), gy.expand(-1, mask_size, mask_size)], dim=-1)
    sampled = F.grid_sample(
        masks[batch_idx], grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )
    return torch.where(sampled[:, 0] > 0.5, 1.0, -1.0)


def mask_loss(
    mask_logits: torch.Tensor, target_pm1: torch.Tensor, row_labels_pm1: torch.Tensor, reduction: str = "mean"
) -> torch.Tensor:
    """The paper's eq. 1 (SiamMask's mask loss).

    L = sum_n (1 + y_n) / (2 w h) * sum_ij log(1 + exp(-c_n^ij m_n^ij))

    mask_logits: float (N, M, M) the m_n (logits); target_pm1: float (N, M, M) c_n in {-1, +1};
    row_labels_pm1: float (N,) y_n in {-1, +1}; negative RoWs get weight 0.
    reduction "sum" is eq. 1 as written; "mean" divides it by the number of positive RoWs
    (what SiamMask's code does), so the loss scale does not depend on the batch.
    """
    n = mask_logits.shape[0]
    if n == 0:
        return mask_logits.sum() * 0
    wh = float(mask_logits.shape[-1] * mask_logits.shape[-2])
    weight = (1.0 + row_labels_pm1) / (2.0 * wh)
    per_row = F.softplus(-target_pm1 * mask_logits).flatten(1).sum(1)  # log(1 + e^{-c m}), stable
    total = (weight * per_row).sum()
    if reduction == "sum":
        return total
    return total / (row_labels_pm1 > 0).sum().clamp(min=1)


@dataclass
class LossWeights:
    cls: float = 1.0
    box: float = 1.0
    mask: float = 1.0


def compute_losses(
    model: SiamMask,
    batch: dict[str, torch.Tensor],
    weights: LossWeights,
    max_mask_rows: int = 64,
    min_pos_radius_px: float = 8.0,
) -> dict[str, torch.Tensor]:
    """Forward a batch and return the loss terms and a few diagnostics.

    batch: template (B, 3, 127, 127), search (B, 3, 255, 255) float normalised; box (B, 4) x1 y1 x2 y2
    search-crop px; positive bool (B,); mask (B, 1, 255, 255) float; mask_valid bool (B,).
    """
    kernel = model.template(batch["template"])
    corr = model.correlate(batch["search"], kernel)
    cls = model.cls_head(corr)  # the mask head runs only on the positive RoWs below
    box = torch.exp(torch.clamp(model.box_head(corr), -6.0, 6.0)) * STRIDE
    r = cls.shape[-1]
    labels = cls_labels(batch["box"], batch["positive"], r, min_pos_radius_px)
    l_cls = cls_loss(cls, labels)
    l_box, mean_iou = iou_loss(box, box_targets(batch["box"], r), labels)
    # mask: only positive RoWs of samples with a ground-truth mask (the others have weight 0 in eq. 1)
    rows = (labels == 1) & batch["mask_valid"].view(-1, 1, 1)
    idx = rows.nonzero()
    if idx.shape[0] > max_mask_rows:  # bound the cost: a random subset of the positive RoWs
        idx = idx[torch.randperm(idx.shape[0])[:max_mask_rows]]
    m = model.cfg.mask_size
    if idx.shape[0]:
        feats = corr[idx[:, 0], :, idx[:, 1], idx[:, 2]]  # (P, C)
        logits = model.mask_head(feats[:, :, None, None])[:, :, 0, 0].view(-1, m, m)
        target = row_mask_targets(batch["mask"], idx[:, 0], idx[:, 1:], r, m, model.cfg.row_size)
        l_mask = mask_loss(logits, target, torch.ones(idx.shape[0]))
        with torch.no_grad():
            pm, tm = logits > 0, target > 0
            mask_iou = (
                (pm & tm).flatten(1).sum(1).float() / (pm | tm).flatten(1).sum(1).clamp(min=1).float()
            ).mean()
    else:
        l_mask = corr.sum() * 0
        mask_iou = torch.tensor(float("nan"))
    total = weights.cls * l_cls + weights.box * l_box + weights.mask * l_mask
    return {
        "loss": total,
        "cls": l_cls,
        "box": l_box,
        "mask": l_mask,
        "box_iou": mean_iou,
        "mask_iou": mask_iou,
        "cls_logits": cls.detach(),
        "labels": labels,
    }


def peak_stats(
    cls_logits: torch.Tensor, boxes: torch.Tensor, positive: torch.Tensor, tol_px: float = STRIDE
) -> dict[str, float]:
    """Validation diagnostics: for positive pairs, the fraction whose score peak lies within tol_px of the
    target centre, and the mean peak score (sigmoid) of positive and of negative pairs."""
    r = cls_logits.shape[-1]
    p = grid_points(r)
    score = torch.sigmoid(cls_logits[:, 0]).flatten(1)
    peak, arg = score.max(1)
    px, py = p[arg % r], p[arg // r]
    cx, cy = (boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2
    hit = torch.hypot(px - cx, py - cy) <= tol_px
    out = {"n_pos": int(positive.sum()), "n_neg": int((~positive).sum())}
    out["peak_hits"] = int((hit & positive).sum())
    out["pos_peak_sum"] = float(peak[positive].sum())
    out["neg_peak_sum"] = float(peak[~positive].sum())
    return out


def normalise(
    images_uint8_nhwc: torch.Tensor, mean: Sequence[float] = DEFAULT_MEAN, std: Sequence[float] = DEFAULT_STD
) -> torch.Tensor:
    """uint8 (B, H, W, 3) RGB -> float (B, 3, H, W) normalised ((x/255 - mean)/std)."""
    m = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1) * 255.0
    s = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1) * 255.0
    return (images_uint8_nhwc.permute(0, 3, 1, 2).to(torch.float32) - m) / s
