"""Fast-SCNN (Poudel et al. 2019) as laid out in the paper's Table 1 (section 4.1).

Layer plan for an input of H x W x 3 (the paper's table uses 1024 x 2048):

=====================  =========  =======  ======  ===  ============
block                  in         out ch   stride  n    output res
=====================  =========  =======  ======  ===  ============
Conv2D 3x3             3          32       2       1    1/2
DSConv                 32         48       2       1    1/4
DSConv                 48         64       2       1    1/8  (-> FFM)
bottleneck (t=6)       64         64       2       3    1/16
bottleneck (t=6)       64         96       2       3    1/32
bottleneck (t=6)       96         128      1       3    1/32
PPM (bins 1,2,3,6)     128        128      -       -    1/32
FFM                    64 + 128   128      -       -    1/8
DSConv                 128        128      1       2    1/8
Conv2D 1x1             128        11       1       1    1/8
bilinear upsampling    11         11       -       -    1/1
=====================  =========  =======  ======  ===  ============

Every convolution is followed by batch norm; ReLU follows all of them except the linear
projection of a bottleneck, the two branches of the FFM before their sum (ReLU after the
sum) and the final classifier convolution. A bottleneck is an inverted residual
(1x1 expand x6, depthwise 3x3 with the stride, 1x1 linear projection) with an identity
shortcut when stride is 1 and the channel count is unchanged. About 1.1 M parameters.

ONNX and the pyramid pooling module
-----------------------------------
The PPM averages the 1/32 map over 1x1, 2x2, 3x3 and 6x6 bins (PyTorch's
``adaptive_avg_pool2d``: bin ``i`` of ``n`` over a length ``L`` covers
``[floor(i*L/n), ceil((i+1)*L/n))``). When ``n`` does not divide ``L`` (bin 3 over the
16 x 32 map of a 512 x 1024 input) the TorchScript ONNX exporter refuses the op. We do not
restrict input sizes to multiples of 192: :class:`ExactAdaptiveAvgPool2d` computes the same
region means as ``P_h @ x @ P_w^T`` with two fixed pooling matrices (row ``i`` of ``P_h``
holds ``1/len`` over bin ``i``'s rows). The matrices are built from the static feature
size, so they become constants in an exported graph and the model exports at any static
input size that is a multiple of 32, with numerics equal to ``adaptive_avg_pool2d`` (up to
float rounding of the summation order, ~1e-7). The same code runs in training, so export
and training share one formulation. The 1/32 maps are tiny, so the matmuls cost nothing
measurable next to the convolutions.

Arrays: the model takes ``x`` float32 (N, 3, H, W), normalised RGB
(``(rgb/255 - mean) / std``), H and W multiples of 32; it returns logits float32
(N, NUM_CLASSES, H, W).
"""

from __future__ import annotations

import logging
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from shared_schema.classes import NUM_CLASSES

logger = logging.getLogger(__name__)

# Normalisation of the input (ImageNet statistics, RGB, on values scaled to [0, 1]).
DEFAULT_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
DEFAULT_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
PPM_BINS: tuple[int, ...] = (1, 2, 3, 6)
OUTPUT_STRIDE = 32  # input H and W must be multiples of this


class ConvBNReLU(nn.Sequential):
    """Standard convolution + BN + ReLU."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int = 3, stride: int = 1, relu: bool = True):
        layers: list[nn.Module] = [
            nn.Conv2d(in_ch, out_ch, kernel, stride, padding=kernel // 2, bias=False),
            nn.BatchNorm2d(out_ch),
        ]
        if relu:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


class DWConvBNReLU(nn.Sequential):
    """Depthwise 3x3 convolution + BN + ReLU (channel count unchanged)."""

    def __init__(self, ch: int, stride: int = 1, relu: bool = True):
        layers: list[nn.Module] = [
            nn.Conv2d(ch, ch, 3, stride, padding=1, groups=ch, bias=False),
            nn.BatchNorm2d(ch),
        ]
        if relu:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


class DSConv(nn.Sequential):
    """Depthwise separable convolution: depthwise 3x3 (stride) + BN + ReLU, pointwise 1x1 + BN + ReLU."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__(DWConvBNReLU(in_ch, stride), ConvBNReLU(in_ch, out_ch, kernel=1))


class Bottleneck(nn.Module):
    """Inverted residual: 1x1 expand (t) + BN + ReLU, dw 3x3 (stride) + BN + ReLU, 1x1 linear + BN."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, expansion: int = 6):
        super().__init__()
        hidden = in_ch * expansion
        self.use_residual = stride == 1 and in_ch == out_ch
        self.block = nn.Sequential(
            ConvBNReLU(in_ch, hidden, kernel=1),
            DWConvBNReLU(hidden, stride),
            ConvBNReLU(hidden, out_ch, kernel=1, relu=False),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.block(x)
        return x + out if self.use_residual else out


@lru_cache(maxsize=64)
def _pool_matrix_np(length: int, bins: int) -> np.ndarray:
    """(bins, length) float32 matrix whose row i averages adaptive bin i (floor/ceil bounds).

    Cached as numpy, never as a tensor: a tensor made while torch.export traces would be a
    fake tensor and must not leak into later eager calls.
    """
    m = np.zeros((bins, length), dtype=np.float32)
    for i in range(bins):
        start = (i * length) // bins
        end = -((-(i + 1) * length) // bins)  # ceil((i+1)*length/bins)
        m[i, start:end] = 1.0 / (end - start)
    m.setflags(write=False)
    return m


def adaptive_pool_matrix(length: int, bins: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """The pooling matrix of ``adaptive_avg_pool1d(length -> bins)``, shape (bins, length)."""
    if length < 1 or bins < 1:
        raise ValueError(f"adaptive pool needs length >= 1 and bins >= 1, got {length}, {bins}")
    return torch.tensor(_pool_matrix_np(int(length), int(bins)).tolist(), device=device, dtype=dtype)


class ExactAdaptiveAvgPool2d(nn.Module):
    """``adaptive_avg_pool2d(x, bins)`` as ``P_h @ x @ P_w^T``; exportable at any static size."""

    def __init__(self, bins: int):
        super().__init__()
        self.bins = int(bins)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = int(x.shape[-2]), int(x.shape[-1])
        if self.bins == 1:
            return x.mean(dim=(-2, -1), keepdim=True)
        p_h = adaptive_pool_matrix(h, self.bins, x.device, x.dtype)  # (b, H)
        p_w = adaptive_pool_matrix(w, self.bins, x.device, x.dtype)  # (b, W)
        return torch.matmul(torch.matmul(p_h, x), p_w.transpose(0, 1))


class PyramidPooling(nn.Module):
    """PPM: pool to each bin size, 1x1 conv to in/4 channels, upsample, concat with input, 1x1 conv."""

    def __init__(self, in_ch: int, out_ch: int, bins: tuple[int, ...] = PPM_BINS):
        super().__init__()
        inter = in_ch // 4
        self.pools = nn.ModuleList(ExactAdaptiveAvgPool2d(b) for b in bins)
        self.convs = nn.ModuleList(ConvBNReLU(in_ch, inter, kernel=1) for _ in bins)
        self.out = ConvBNReLU(in_ch + inter * len(bins), out_ch, kernel=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        feats = [x]
        for pool, conv in zip(self.pools, self.convs, strict=True):
            feats.append(F.interpolate(conv(pool(x)), size=size, mode="bilinear", align_corners=True))
        return self.out(torch.cat(feats, dim=1))


class LearningToDownsample(nn.Sequential):
    def __init__(self):
        super().__init__(
            ConvBNReLU(3, 32, kernel=3, stride=2), DSConv(32, 48, stride=2), DSConv(48, 64, stride=2)
        )


class GlobalFeatureExtractor(nn.Module):
    """Bottleneck stages 64/s2 x3, 96/s2 x3, 128/s1 x3 (expansion 6), then the PPM."""

    STAGES: tuple[tuple[int, int, int], ...] = ((64, 2, 3), (96, 2, 3), (128, 1, 3))

    def __init__(self, in_ch: int = 64, expansion: int = 6):
        super().__init__()
        stages = []
        ch = in_ch
        for out_ch, stride, n in self.STAGES:
            blocks = [Bottleneck(ch, out_ch, stride, expansion)]
            blocks += [Bottleneck(out_ch, out_ch, 1, expansion) for _ in range(n - 1)]
            stages.append(nn.Sequential(*blocks))
            ch = out_ch
        self.stage1, self.stage2, self.stage3 = stages
        self.ppm = PyramidPooling(ch, 128)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.ppm(self.stage3(self.stage2(self.stage1(x))))


class FeatureFusion(nn.Module):
    """FFM: high-res (1/8) 1x1 conv + BN; low-res upsampled, depthwise 3x3 + BN + ReLU, 1x1 + BN; add; ReLU."""

    def __init__(self, high_ch: int = 64, low_ch: int = 128, out_ch: int = 128):
        super().__init__()
        self.low_dw = DWConvBNReLU(low_ch, stride=1)
        self.low_pw = ConvBNReLU(low_ch, out_ch, kernel=1, relu=False)
        self.high_pw = ConvBNReLU(high_ch, out_ch, kernel=1, relu=False)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, high: torch.Tensor, low: torch.Tensor) -> torch.Tensor:
        low = F.interpolate(low, size=high.shape[-2:], mode="bilinear", align_corners=True)
        return self.relu(self.high_pw(high) + self.low_pw(self.low_dw(low)))


class Classifier(nn.Module):
    """Two DSConv 128 and a 1x1 convolution to the class count (dropout before it when training)."""

    def __init__(self, ch: int = 128, num_classes: int = NUM_CLASSES, dropout: float = 0.1):
        super().__init__()
        self.ds1 = DSConv(ch, ch, 1)
        self.ds2 = DSConv(ch, ch, 1)
        self.dropout = nn.Dropout(dropout)
        self.conv = nn.Conv2d(ch, num_classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.dropout(self.ds2(self.ds1(x))))


class FastSCNN(nn.Module):
    """Fast-SCNN. ``forward(x)``: x float32 (N, 3, H, W) normalised RGB, H, W multiples of 32;
    returns logits float32 (N, num_classes, H, W)."""

    def __init__(self, num_classes: int = NUM_CLASSES, dropout: float = 0.1):
        super().__init__()
        self.num_classes = num_classes
        self.learning_to_downsample = LearningToDownsample()
        self.global_features = GlobalFeatureExtractor(64)
        self.fusion = FeatureFusion(64, 128, 128)
        self.classifier = Classifier(128, num_classes, dropout)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = int(x.shape[-2]), int(x.shape[-1])
        if h % OUTPUT_STRIDE or w % OUTPUT_STRIDE:
            raise ValueError(f"Fast-SCNN input H and W must be multiples of {OUTPUT_STRIDE}, got {h}x{w}")
        high = self.learning_to_downsample(x)  # 1/8, 64 ch
        low = self.global_features(high)  # 1/32, 128 ch
        logits = self.classifier(self.fusion(high, low))  # 1/8, num_classes
        return F.interpolate(logits, size=(h, w), mode="bilinear", align_corners=True)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def check_input_size(h: int, w: int) -> None:
    """Raise ValueError unless (h, w) is a valid static model input size."""
    if h < OUTPUT_STRIDE or w < OUTPUT_STRIDE or h % OUTPUT_STRIDE or w % OUTPUT_STRIDE:
        raise ValueError(f"model input size must be positive multiples of {OUTPUT_STRIDE}, got {h}x{w}")
