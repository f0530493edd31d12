"""Export a trained Fast-SCNN to ONNX with its model contract in ``metadata_props``.

Usage::

    python -m tools.train.export runs/NAME/checkpoints/best.pt runs/NAME/model.onnx \\
        [--input-size 512 1024] [--confidence] [--format uint8|float32] [--output labels|logits]

Graph (default, chosen after measuring): input ``image`` uint8 (1, H, W, 3) RGB; the cast,
the normalisation ``(x/255 - mean)/std`` and the NHWC -> NCHW transpose run inside the
graph; the logits are upsampled to (H, W) and reduced by ArgMax in the graph, so the output
is ``labels`` uint8 (1, H, W), plus, with ``with_confidence``, ``confidence`` float32
(1, H, W), the soft-max probability of the chosen class (``1 / sum(exp(l - max l))``). The
service then only resizes. Measured with ``Segmenter.segment`` on a model-size frame,
onnxruntime 1.32 CPU, 2 intra-op threads, on the shared 2-core Xeon (load ~2.3):

=================================  ==============  ==============
graph                              512x1024        1024x2048
=================================  ==============  ==============
float32 NCHW in, logits out (+np)  58 ms (min)     374 ms (min)
uint8 NHWC in, labels out          37 ms           255 ms
uint8 NHWC in, labels + confidence 54 ms           359 ms
=================================  ==============  ==============

so labels-in-graph is the default and confidence is opt-in (``--confidence``). The float32
NCHW input / logits output form (``--format float32 --output logits``) is kept for comparing
numerics with torch.

Exporter: ``torch.onnx.export(..., dynamo=True)`` (torch.export + onnxscript), static
shapes. The PPM's adaptive pooling is written as fixed pooling matrices (see
``tools/train/fastscnn.py``), so any input size that is a multiple of 32 exports (also
512x1024, whose 16x32 map bin 3 does not divide) with numerics equal to
``adaptive_avg_pool2d``. The exported file is self-contained (no external data).

Metadata keys: see ``services.vision.segmenter.ModelContract.to_metadata`` (contract_version,
architecture, input_name, input_format, input_size_hw, mean, std, class_names, num_classes,
class_table_digest, outputs, model_version, opset, metrics, training_data) plus
``exported_at``, ``torch_version``, ``parameters``.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import io
import logging
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from services.vision.segmenter import (
    INPUT_FLOAT32_NCHW,
    INPUT_UINT8_NHWC,
    OUTPUT_CONFIDENCE,
    OUTPUT_LABELS,
    OUTPUT_LOGITS,
    ModelContract,
)
from shared_schema.classes import CLASS_NAMES, NUM_CLASSES, class_table_digest
from tools.train.fastscnn import DEFAULT_MEAN, DEFAULT_STD, FastSCNN, check_input_size, count_parameters

logger = logging.getLogger(__name__)

DEFAULT_OPSET = 18


class DeployWrapper(nn.Module):
    """Wraps a segmentation net for deployment.

    input_format "uint8_nhwc_rgb": x uint8 (1, H, W, 3) RGB, normalised inside; else x float32
    (1, 3, H, W) already normalised. output "labels": (labels uint8 (1, H, W)[, confidence
    float32 (1, H, W)]); "logits": logits float32 (1, C, H, W).
    """

    def __init__(
        self,
        net: nn.Module,
        mean: Sequence[float],
        std: Sequence[float],
        input_format: str = INPUT_UINT8_NHWC,
        output: str = OUTPUT_LABELS,
        with_confidence: bool = False,
    ):
        super().__init__()
        self.net = net
        self.input_format = input_format
        self.output = output
        self.with_confidence = with_confidence
        self.register_buffer("offset", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1) * 255.0)
        self.register_buffer("scale", 1.0 / (torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1) * 255.0))

    def forward(self, x: torch.Tensor):
        if self.input_format == INPUT_UINT8_NHWC:
            x = (x.permute(0, 3, 1, 2).to(torch.float32) - self.offset) * self.scale
        logits = self.net(x)
        if self.output == OUTPUT_LOGITS:
            return logits
        labels = torch.argmax(logits, dim=1).to(torch.uint8)
        if not self.with_confidence:
            return labels
        top = torch.amax(logits, dim=1, keepdim=True)
        conf = 1.0 / torch.sum(torch.exp(logits - top), dim=1)
        return labels, conf


def export_onnx(
    net: nn.Module,
    path: str | Path,
    input_size_hw: tuple[int, int],
    *,
    mean: Sequence[float] = DEFAULT_MEAN,
    std: Sequence[float] = DEFAULT_STD,
    input_format: str = INPUT_UINT8_NHWC,
    output: str = OUTPUT_LABELS,
    with_confidence: bool = False,
    model_version: str = "unversioned",
    metrics: dict[str, Any] | None = None,
    training_data: dict[str, Any] | None = None,
    opset: int = DEFAULT_OPSET,
    dynamo: bool = True,
) -> ModelContract:
    """Export ``net`` (eval mode is set) at the static input size and write the contract; returns it."""
    import onnx

    h, w = int(input_size_hw[0]), int(input_size_hw[1])
    check_input_size(h, w)
    if input_format not in (INPUT_UINT8_NHWC, INPUT_FLOAT32_NCHW):
        raise ValueError(f"input_format {input_format!r} unknown")
    if output not in (OUTPUT_LABELS, OUTPUT_LOGITS):
        raise ValueError(f"output {output!r} unknown")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wrapper = DeployWrapper(net, mean, std, input_format, output, with_confidence).eval()
    if input_format == INPUT_UINT8_NHWC:
        example, input_name = torch.zeros(1, h, w, 3, dtype=torch.uint8), "image"
    else:
        example, input_name = torch.zeros(1, 3, h, w, dtype=torch.float32), "input"
    if output == OUTPUT_LOGITS:
        outputs: tuple[str, ...] = (OUTPUT_LOGITS,)
    else:
        outputs = (OUTPUT_LABELS, OUTPUT_CONFIDENCE) if with_confidence else (OUTPUT_LABELS,)
    noisy = [logging.getLogger(n) for n in ("onnx_ir", "onnxscript", "torch.onnx")]
    levels = [lg.level for lg in noisy]
    with warnings.catch_warnings(), torch.no_grad(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        for lg in noisy:
            lg.setLevel(logging.ERROR)
        kwargs: dict[str, Any] = dict(
            input_names=[input_name], output_names=list(outputs), opset_version=opset, dynamo=dynamo
        )
        if dynamo:
            kwargs.update(external_data=False, verbose=False)
        try:
            torch.onnx.export(wrapper, (example,), str(path), **kwargs)
        finally:
            for lg, lv in zip(noisy, levels, strict=True):
                lg.setLevel(lv)
    contract = ModelContract(
        input_size_hw=(h, w),
        class_names=tuple(CLASS_NAMES),
        class_table_digest=class_table_digest(),
        mean=tuple(float(v) for v in mean),
        std=tuple(float(v) for v in std),
        input_format=input_format,
        input_name=input_name,
        outputs=outputs,
        model_version=model_version,
        architecture="fast_scnn",
        opset=opset,
        metrics=metrics or {},
        training_data=training_data or {},
        extra={
            "exported_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "torch_version": torch.__version__,
            "parameters": str(count_parameters(net)),
        },
    )
    write_metadata(path, contract.to_metadata())
    onnx.checker.check_model(str(path))
    logger.info("exported %s: %dx%d %s -> %s, opset %d", path, h, w, input_format, list(outputs), opset)
    return contract


def write_metadata(path: str | Path, meta: dict[str, str]) -> None:
    """Replace the file's metadata_props with ``meta`` (other keys kept)."""
    import onnx

    model = onnx.load(str(path))
    keep = {p.key: p.value for p in model.metadata_props if p.key not in meta}
    del model.metadata_props[:]
    for k, v in {**keep, **meta}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(model, str(path))


def load_checkpoint_model(ckpt_path: str | Path) -> tuple[FastSCNN, dict[str, Any]]:
    """A FastSCNN in eval mode from a seg_train checkpoint, and the checkpoint dict."""
    ckpt_path = Path(ckpt_path)
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {ckpt_path}")
    state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    cfg = state.get("config", {})
    net = FastSCNN(NUM_CLASSES, dropout=cfg.get("model", {}).get("dropout", 0.1))
    net.load_state_dict(state["model"])
    return net.eval(), state


def load_onnx_weights(
    net: FastSCNN, onnx_path: str | Path, calibration: Sequence[torch.Tensor] = ()
) -> dict[str, str]:
    """Load an exported model's weights into ``net`` so training can go on from it.

    The exporter folds each batch norm into the convolution before it (the ONNX file holds
    ``<conv>.weight`` and ``<conv>.weight_bias``), so the batch norms are unfolded again: with
    per-channel mean m and standard deviation s of the folded convolution's output y (measured
    on ``calibration``, normalised float batches), the norm gets running statistics (m, s^2),
    weight s and bias m + b, which gives y + b both in eval mode and, for batches like the
    calibration ones, in training mode. Without calibration batches m = 0 and s = 1 (exact in
    eval mode only). Returns the file's metadata (model_version, training_data, ...).
    """
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(onnx_path))
    meta = {p.key: p.value for p in model.metadata_props}
    if meta.get("architecture") not in (None, "fast_scnn"):
        raise ValueError(f"{onnx_path}: architecture {meta.get('architecture')!r} is not fast_scnn")
    if meta.get("class_table_digest") not in (None, class_table_digest()):
        raise ValueError(
            f"{onnx_path}: class table digest {meta.get('class_table_digest')} differs from "
            f"shared_schema's {class_table_digest()}"
        )
    init = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    modules = dict(net.named_modules())
    folded: list[tuple[nn.Conv2d, nn.BatchNorm2d, torch.Tensor]] = []
    with torch.no_grad():
        for name, mod in modules.items():
            if not isinstance(mod, nn.Conv2d):
                continue
            key = f"net.{name}.weight"
            if key not in init:
                raise ValueError(f"{onnx_path}: no weights for layer {name!r}; not this architecture")
            w = torch.from_numpy(init[key].copy())
            if w.shape != mod.weight.shape:
                raise ValueError(f"{onnx_path}: {name} weight {tuple(w.shape)} != {tuple(mod.weight.shape)}")
            mod.weight.copy_(w)
            parent, _, idx = name.rpartition(".")
            bn = modules.get(f"{parent}.{int(idx) + 1}") if idx.isdigit() else None
            # the exporter's optimiser drops all-zero biases: a missing one is zero
            zeros = torch.zeros(mod.out_channels)
            if isinstance(bn, nn.BatchNorm2d):
                bias = init.get(f"{key}_bias")
                folded.append((mod, bn, zeros if bias is None else torch.from_numpy(bias.copy())))
            elif mod.bias is not None:
                bias = init.get(f"net.{name}.bias")
                mod.bias.copy_(zeros if bias is None else torch.from_numpy(bias.copy()))
        for _, bn, b in folded:
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
            bn.weight.fill_(1.0)
            bn.bias.copy_(b)
        if calibration:
            _calibrate_unfolded(net, folded, calibration)
    return meta


@dataclass
class _ChannelMoments:
    """Per-channel sum and sum of squares of (N, C, H, W) tensors, in float64."""

    s1: torch.Tensor | None = None
    s2: torch.Tensor | None = None
    n: int = 0

    def add(self, y: torch.Tensor) -> None:
        y = y.double()
        s1, s2 = y.sum((0, 2, 3)), (y * y).sum((0, 2, 3))
        self.s1 = s1 if self.s1 is None else self.s1 + s1
        self.s2 = s2 if self.s2 is None else self.s2 + s2
        self.n += y.numel() // y.shape[1]

    def mean_var(self) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.s1 / self.n
        return mean, (self.s2 / self.n - mean * mean).clamp_min(1e-8)


def _calibrate_unfolded(
    net: nn.Module, folded: list[tuple[nn.Conv2d, nn.BatchNorm2d, torch.Tensor]], batches: Sequence[torch.Tensor]
) -> None:
    """Per-channel output statistics of each folded conv (eval mode), written into its norm.
    Running sums, not the outputs: 32 full-resolution feature maps per layer would take GBs."""
    stats = [_ChannelMoments() for _ in folded]

    def hook(i):
        def fn(_m, _inp, out):
            stats[i].add(out.detach())

        return fn

    handles = [conv.register_forward_hook(hook(i)) for i, (conv, _, _) in enumerate(folded)]
    was_training = net.training
    net.eval()
    try:
        for x in batches:
            net(x)
    finally:
        for h in handles:
            h.remove()
        net.train(was_training)
    for (_conv, bn, b), st in zip(folded, stats, strict=True):
        mean, var = st.mean_var()
        bn.running_mean.copy_(mean.float())
        bn.running_var.copy_((var - bn.eps).clamp_min(1e-8).float())
        bn.weight.copy_(torch.sqrt(bn.running_var + bn.eps))
        bn.bias.copy_((mean.float() + b))


def _metrics_summary(m: dict[str, Any] | None) -> dict[str, Any]:
    if not m:
        return {}
    return {k: m[k] for k in ("miou", "pixel_accuracy", "loss", "iou", "epoch", "iteration") if k in m}


def export_checkpoint(
    ckpt_path: str | Path,
    onnx_path: str | Path,
    input_size_hw: tuple[int, int] | None = None,
    with_confidence: bool = False,
    opset: int = DEFAULT_OPSET,
    model_version: str | None = None,
    input_format: str = INPUT_UINT8_NHWC,
    output: str = OUTPUT_LABELS,
) -> ModelContract:
    """Export a seg_train checkpoint, taking metrics, data summary and sizes from it."""
    net, state = load_checkpoint_model(ckpt_path)
    cfg = state.get("config", {})
    size = input_size_hw or tuple(cfg.get("model", {}).get("input_size_hw", (384, 640)))
    version = (
        model_version
        or cfg.get("model", {}).get("version")
        or f"{cfg.get('experiment', 'fastscnn')}-it{state.get('iteration', 0)}"
    )
    data = dict(state.get("data") or {})
    data["iterations"] = state.get("iteration")
    data["train_time_s"] = round(float(state.get("train_time_s", 0.0)), 1)
    return export_onnx(
        net,
        onnx_path,
        size,
        input_format=input_format,
        output=output,
        with_confidence=with_confidence,
        model_version=version,
        metrics=_metrics_summary(state.get("best_metrics") or state.get("last_metrics")),
        training_data=data,
        opset=opset,
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m tools.train.export", description="Fast-SCNN checkpoint -> ONNX with contract"
    )
    p.add_argument("checkpoint", type=Path)
    p.add_argument("onnx", type=Path)
    p.add_argument("--input-size", type=int, nargs=2, metavar=("H", "W"), default=None)
    p.add_argument(
        "--confidence", action="store_true", help="also output the soft-max confidence of each label"
    )
    p.add_argument("--format", choices=("uint8", "float32"), default="uint8")
    p.add_argument("--output", choices=(OUTPUT_LABELS, OUTPUT_LOGITS), default=OUTPUT_LABELS)
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET)
    p.add_argument("--version", default=None, help="model version string (default from the checkpoint)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        contract = export_checkpoint(
            args.checkpoint,
            args.onnx,
            tuple(args.input_size) if args.input_size else None,
            with_confidence=args.confidence,
            opset=args.opset,
            model_version=args.version,
            input_format=INPUT_UINT8_NHWC if args.format == "uint8" else INPUT_FLOAT32_NCHW,
            output=args.output,
        )
    except (FileNotFoundError, ValueError) as e:
        logger.error("%s", e)
        return 2
    logger.info("wrote %s (version %s, %dx%d)", args.onnx, contract.model_version, *contract.input_size_hw)
    return 0


if __name__ == "__main__":
    sys.exit(main())
