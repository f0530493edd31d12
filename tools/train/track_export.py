"""Export a trained Siamese mask tracker to two ONNX graphs with their contract in ``metadata_props``.

Usage::

    python -m tools.train.track_export runs/NAME/checkpoints/best.pt runs/NAME/ [--opset 18] [--version V]

writes ``template.onnx`` and ``search.onnx`` into the folder:

* template branch: ``template`` uint8 (1, 127, 127, 3) RGB -> ``kernel`` float32 (1, C, 6, 6)
  (the cast, normalisation and NHWC -> NCHW run in the graph);
* search branch: ``search`` uint8 (1, 255, 255, 3) RGB and ``kernel`` -> ``cls`` float32 (1, 1, R, R)
  logits, ``box`` float32 (1, 4, R, R) distances l, t, r, b from each cell to the box edges
  (search-crop px), ``mask`` float32 (1, M*M, R, R) per-cell mask logits over the RoW window.

Metadata: see ``services.vision.tracker.TrackerContract`` (geometry, normalisation, formats,
model version, backbone, a ``pair_id`` shared by the two files, metrics, training data) plus
``exported_at``, ``torch_version``, ``parameters``. The tracker refuses a file whose contract
does not match. Exporter: ``torch.onnx.export(..., dynamo=True)``, static shapes, batch 1.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import logging
import sys
import uuid
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from services.vision.tracker import BRANCH_SEARCH, BRANCH_TEMPLATE, TrackerContract
from tools.train import siammask as sm

logger = logging.getLogger(__name__)

DEFAULT_OPSET = 18
TEMPLATE_FILE, SEARCH_FILE = "template.onnx", "search.onnx"


class _Norm(nn.Module):
    def __init__(self, mean: Sequence[float], std: Sequence[float]):
        super().__init__()
        self.register_buffer("offset", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1) * 255.0)
        self.register_buffer("scale", 1.0 / (torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1) * 255.0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x.permute(0, 3, 1, 2).to(torch.float32) - self.offset) * self.scale


class TemplateBranch(nn.Module):
    """uint8 (1, 127, 127, 3) RGB -> kernel float (1, C, 6, 6)."""

    def __init__(self, net: sm.SiamMask, mean=sm.DEFAULT_MEAN, std=sm.DEFAULT_STD):
        super().__init__()
        self.net, self.norm = net, _Norm(mean, std)

    def forward(self, template: torch.Tensor) -> torch.Tensor:
        return self.net.template(self.norm(template))


class SearchBranch(nn.Module):
    """uint8 (1, 255, 255, 3) RGB + kernel -> cls logits, box ltrb, mask logits."""

    def __init__(self, net: sm.SiamMask, mean=sm.DEFAULT_MEAN, std=sm.DEFAULT_STD):
        super().__init__()
        self.net, self.norm = net, _Norm(mean, std)

    def forward(self, search: torch.Tensor, kernel: torch.Tensor):
        return self.net.track(self.norm(search), kernel)


def _export(
    module: nn.Module,
    args: tuple,
    path: Path,
    input_names: list[str],
    output_names: list[str],
    opset: int,
    dynamo: bool,
) -> None:
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        kwargs: dict[str, Any] = dict(
            input_names=input_names, output_names=output_names, opset_version=opset, dynamo=dynamo
        )
        if dynamo:
            kwargs.update(external_data=False, verbose=False)
        torch.onnx.export(module, args, str(path), **kwargs)


def write_metadata(path: str | Path, meta: dict[str, str]) -> None:
    """Replace the file's metadata_props keys given in meta (others kept)."""
    import onnx

    model = onnx.load(str(path))
    keep = {p.key: p.value for p in model.metadata_props if p.key not in meta}
    del model.metadata_props[:]
    for k, v in {**keep, **meta}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(model, str(path))


def export_onnx(
    net: sm.SiamMask,
    out_dir: str | Path,
    *,
    model_version: str = "unversioned",
    metrics: dict[str, Any] | None = None,
    training_data: dict[str, Any] | None = None,
    opset: int = DEFAULT_OPSET,
    dynamo: bool = True,
    mean: Sequence[float] = sm.DEFAULT_MEAN,
    std: Sequence[float] = sm.DEFAULT_STD,
) -> tuple[Path, Path]:
    """Export both branches of ``net`` (eval mode is set) into out_dir; returns (template path, search path)."""
    import onnx

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    net = net.eval()
    t_path, s_path = out_dir / TEMPLATE_FILE, out_dir / SEARCH_FILE
    tb, sb = TemplateBranch(net, mean, std).eval(), SearchBranch(net, mean, std).eval()
    z = torch.zeros(1, sm.TEMPLATE_SIZE, sm.TEMPLATE_SIZE, 3, dtype=torch.uint8)
    x = torch.zeros(1, sm.SEARCH_SIZE, sm.SEARCH_SIZE, 3, dtype=torch.uint8)
    with torch.no_grad():
        kernel = tb(z)
    _export(tb, (z,), t_path, ["template"], ["kernel"], opset, dynamo)
    _export(sb, (x, kernel), s_path, ["search", "kernel"], ["cls", "box", "mask"], opset, dynamo)
    pair_id = uuid.uuid4().hex[:12]
    for path, branch in ((t_path, BRANCH_TEMPLATE), (s_path, BRANCH_SEARCH)):
        contract = TrackerContract(
            branch=branch,
            template_size=sm.TEMPLATE_SIZE,
            search_size=sm.SEARCH_SIZE,
            stride=sm.STRIDE,
            score_size=net.score_size,
            mask_size=net.cfg.mask_size,
            row_size=net.cfg.row_size,
            kernel_shape=tuple(int(v) for v in kernel.shape[1:]),
            mean=tuple(float(v) for v in mean),
            std=tuple(float(v) for v in std),
            pair_id=pair_id,
            model_version=model_version,
            backbone=net.cfg.backbone.type,
            opset=opset,
            metrics=metrics or {},
            training_data=training_data or {},
            extra={
                "exported_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                "torch_version": torch.__version__,
                "parameters": str(sm.count_parameters(net)),
            },
        )
        write_metadata(path, contract.to_metadata())
        onnx.checker.check_model(str(path))
    logger.info(
        "exported %s and %s (pair %s, version %s, opset %d)", t_path, s_path, pair_id, model_version, opset
    )
    return t_path, s_path


def update_metrics(paths: Sequence[Path], metrics: dict[str, Any]) -> None:
    """Merge metrics into the ``metrics`` metadata of exported branch files."""
    import onnx

    for p in paths:
        meta = {e.key: e.value for e in onnx.load(str(p)).metadata_props}
        merged = {**json.loads(meta.get("metrics", "{}") or "{}"), **metrics}
        write_metadata(p, {"metrics": json.dumps(merged, sort_keys=True)})


def load_checkpoint_model(ckpt_path: str | Path) -> tuple[sm.SiamMask, dict[str, Any]]:
    """A SiamMask in eval mode from a track_train checkpoint, and the checkpoint dict."""
    ckpt_path = Path(ckpt_path)
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {ckpt_path}")
    state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    mcfg = dict(state.get("config", {}).get("model", {}))
    backbone = sm.BackboneConfig(**mcfg.pop("backbone", {}))
    net = sm.SiamMask(sm.ModelConfig(backbone=backbone, **mcfg))
    net.load_state_dict(state["model"])
    return net.eval(), state


def _metrics_summary(m: dict[str, Any] | None) -> dict[str, Any]:
    if not m:
        return {}
    return {k: v for k, v in m.items() if isinstance(v, (int, float))}


def export_checkpoint(
    ckpt_path: str | Path, out_dir: str | Path, opset: int = DEFAULT_OPSET, model_version: str | None = None
) -> tuple[Path, Path]:
    """Export a track_train checkpoint, with metrics and a data summary from it."""
    net, state = load_checkpoint_model(ckpt_path)
    cfg = state.get("config", {})
    version = (
        model_version
        or cfg.get("model", {}).get("version")
        or f"{cfg.get('experiment', 'siammask')}-it{state.get('iteration', 0)}"
    )
    data = {k: v for k, v in (state.get("data") or {}).items() if k in ("root", "val_root", "train", "val")}
    data["iterations"] = state.get("iteration")
    data["train_time_s"] = round(float(state.get("train_time_s", 0.0)), 1)
    return export_onnx(
        net,
        out_dir,
        model_version=version,
        metrics=_metrics_summary(state.get("best_metrics") or state.get("last_metrics")),
        training_data=data,
        opset=opset,
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m tools.train.track_export",
        description="tracker checkpoint -> template.onnx + search.onnx",
    )
    p.add_argument("checkpoint", type=Path)
    p.add_argument("out_dir", type=Path)
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET)
    p.add_argument("--version", default=None, help="model version string (default from the checkpoint)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("onnx_ir").setLevel(logging.WARNING)
    try:
        paths = export_checkpoint(args.checkpoint, args.out_dir, opset=args.opset, model_version=args.version)
    except (FileNotFoundError, ValueError) as e:
        logger.error("%s", e)
        return 2
    logger.info("wrote %s", ", ".join(str(x) for x in paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
