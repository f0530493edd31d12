"""Train Fast-SCNN on a simulator or colour-coded dataset; write checkpoints, a model card and ONNX.

Usage::

    python -m tools.train.seg_train tools/train/configs/fastscnn_sim-11c_sgd-b16_384x640.toml \\
        [--out runs/NAME] [--resume [CKPT]] [--set train.epochs=3 --set data.root="..."] [--max-iters N]

The config is TOML with sections ``[data]``, ``[model]``, ``[train]``, ``[augment]``,
``[export]`` and a top-level ``experiment`` name (unknown keys are refused, naming the key).
Into the output folder (default ``runs/<experiment>``) go ``config.resolved.json``,
``checkpoints/last.pt`` and ``checkpoints/best.pt`` (best validation mIoU),
``metrics.jsonl`` (one line per validation), ``model.onnx`` (if ``export.onnx``),
``model_card.md`` and ``model_card.json``.

Recipe (paper section 4.1): SGD momentum 0.9, batch 16, cross-entropy (ignore index 255;
void too when ``data.void_as_ignore``), the paper's augmentation. The paper's lr 0.001 is
the code default; the shipped config raises it (see its comments) because we train from
scratch, with no pretrained weights, on a short CPU budget. Schedules: poly (default,
power 0.9), cosine, constant, each with optional linear warm-up, stepped per iteration.

``--resume`` continues from a checkpoint (default ``<out>/checkpoints/last.pt``) with the
model, optimiser, iteration, epoch and position inside the epoch (the per-epoch sample order
is a seeded permutation, so a resumed run sees the same batches).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import logging
import math
import os
import platform
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Sampler

from shared_schema.classes import CLASS_NAMES, NUM_CLASSES, class_table_digest
from tools.train import datasets as ds
from tools.train.fastscnn import DEFAULT_MEAN, DEFAULT_STD, FastSCNN, check_input_size, count_parameters

logger = logging.getLogger(__name__)


class ConfigError(ValueError):
    """A training config that cannot be used; the message names the key."""


# --------------------------------------------------------------------------- config


def _from_dict(cls, data: dict[str, Any], where: str):
    if not isinstance(data, dict):
        raise ConfigError(f"[{where}] must be a table, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown key(s) in [{where}]: {unknown}; known: {sorted(names)}")
    try:
        return cls(**data)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"[{where}]: {e}") from e


@dataclass
class DataConfig:
    type: str = "sim"  # "sim" (images/, labels/, meta.json) or "colour" (RGB masks + class_dict)
    root: str = ""
    val_root: str = ""  # separate validation folder of the same layout; else split root
    # more folders of the same layout whose images all go to training (never to validation,
    # so the validation split stays that of root): e.g. the simulator's "clutter" worlds
    extra_roots: list[str] = field(default_factory=list)
    val_fraction: float = 0.1
    images_dir: str = "images"  # colour layout only (relative to root)
    masks_dir: str = "masks"  # colour layout only
    class_dict: str = "class_dict.csv"  # colour layout only
    class_map: str = ""  # colour layout only: TOML or CSV
    unmapped: str = "void"  # colour layout: dataset classes missing from the map -> void | ignore
    void_as_ignore: bool = False
    cache: bool = True

    def __post_init__(self) -> None:
        if self.type not in ("sim", "colour"):
            raise ValueError(f"type must be 'sim' or 'colour', got {self.type!r}")
        if self.type == "colour" and not self.class_map:
            raise ValueError("type 'colour' needs class_map (dataset class name -> our class name)")


@dataclass
class ModelConfig:
    input_size_hw: list[int] = field(default_factory=lambda: [384, 640])
    dropout: float = 0.1
    version: str = ""  # default: <experiment>-<date>

    def __post_init__(self) -> None:
        if len(self.input_size_hw) != 2:
            raise ValueError(f"input_size_hw must be [H, W], got {self.input_size_hw}")
        check_input_size(*self.input_size_hw)


@dataclass
class TrainConfig:
    epochs: int = 150
    batch_size: int = 16
    lr: float = 0.001  # the paper's; see the shipped config
    momentum: float = 0.9
    weight_decay: float = 4e-5
    nesterov: bool = False
    schedule: str = "poly"  # poly | cosine | constant
    poly_power: float = 0.9
    warmup_iters: int = 0
    max_iters: int = 0  # > 0 caps the total number of iterations
    num_threads: int = 2  # torch.set_num_threads
    num_workers: int = 0  # DataLoader workers
    seed: int = 0
    val_every_epochs: int = 1
    checkpoint_every_iters: int = 0  # > 0 also saves last.pt inside an epoch
    progress: bool = True
    # "none" | "inverse_sqrt": class c's loss weight is sqrt(median frequency / frequency of c)
    # over the training labels, capped at class_weight_max (rare classes such as people and
    # obstacles are a few thousandths of the pixels and are otherwise not learnt at all)
    class_weights: str = "none"
    class_weight_max: float = 10.0
    # start from these weights (a seg_train checkpoint .pt, or an exported .onnx model, whose
    # folded batch norms are unfolded) with a fresh optimiser and schedule: fine-tuning
    init_from: str = ""

    def __post_init__(self) -> None:
        if self.schedule not in ("poly", "cosine", "constant"):
            raise ValueError(f"schedule must be poly, cosine or constant, got {self.schedule!r}")
        if self.class_weights not in ("none", "inverse_sqrt"):
            raise ValueError(f"class_weights must be none or inverse_sqrt, got {self.class_weights!r}")
        if self.class_weight_max < 1.0:
            raise ValueError(f"class_weight_max must be >= 1, got {self.class_weight_max}")
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError("epochs and batch_size must be >= 1 and lr > 0")


@dataclass
class ExportConfig:
    onnx: bool = True
    input_size_hw: list[int] = field(default_factory=list)  # default: model.input_size_hw
    with_confidence: bool = False  # costs ~20-30 % of CPU inference time at 512x1024
    opset: int = 18


@dataclass
class Config:
    experiment: str = "fastscnn"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    augment: ds.AugmentConfig = field(default_factory=ds.AugmentConfig)
    export: ExportConfig = field(default_factory=ExportConfig)

    SECTIONS = {
        "data": DataConfig,
        "model": ModelConfig,
        "train": TrainConfig,
        "augment": ds.AugmentConfig,
        "export": ExportConfig,
    }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        unknown = sorted(set(data) - set(cls.SECTIONS) - {"experiment"})
        if unknown:
            raise ConfigError(
                f"unknown top-level key(s): {unknown}; known: experiment, {sorted(cls.SECTIONS)}"
            )
        kwargs: dict[str, Any] = {k: _from_dict(c, data.get(k, {}), k) for k, c in cls.SECTIONS.items()}
        return cls(experiment=str(data.get("experiment", "fastscnn")), **kwargs)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def load_config(path: str | Path, overrides: list[str] = ()) -> Config:
    """TOML file plus ``section.key=value`` overrides (value parsed as TOML, else a string)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError as e:
        raise ConfigError(f"config file not found: {path}") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from e
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"--set wants section.key=value, got {item!r}")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        *parents, leaf = key.strip().split(".")
        node = data
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    cfg = Config.from_dict(data)
    base = path.parent
    for attr in ("root", "val_root"):  # relative paths are relative to the working directory
        val = getattr(cfg.data, attr)
        if val and not Path(val).is_absolute() and not Path(val).exists() and (base / val).exists():
            setattr(cfg.data, attr, str(base / val))
    return cfg


# --------------------------------------------------------------------------- data


def build_datasets(
    cfg: Config,
) -> tuple[ds.SegmentationDataset, ds.SegmentationDataset | None, dict[str, Any]]:
    """Train and validation datasets and a data summary for the model card."""
    d = cfg.data
    if not d.root:
        raise ConfigError("[data] root is empty: set the dataset folder")
    root = Path(d.root)

    def pairs_of(folder: Path) -> tuple[list, dict]:
        if d.type == "sim":
            return ds.sim_dataset_pairs(folder)
        return ds.pair_files(folder / d.images_dir, folder / d.masks_dir), {}

    if d.type == "sim":
        decoder: Any = ds.IndexMaskDecoder()
    else:
        class_dict = ds.read_class_dict(root / d.class_dict)
        cmap_path = Path(d.class_map)
        if not cmap_path.is_absolute() and not cmap_path.exists():
            cmap_path = root / d.class_map
        decoder = ds.ColourMaskDecoder(class_dict, ds.read_class_map(cmap_path), d.unmapped)
    pairs, meta = pairs_of(root)
    if d.val_root:
        train_pairs, (val_pairs, _) = pairs, pairs_of(Path(d.val_root))
        split = "val_root"
    else:
        groups = ds.sim_groups(pairs, meta) if d.type == "sim" else None
        train_pairs, val_pairs = ds.split_pairs(pairs, d.val_fraction, cfg.train.seed, groups)
        split = "by image"
        if groups is not None and val_pairs:
            world = dict(zip(pairs, groups, strict=True))
            if not {world[p] for p in val_pairs} & {world[p] for p in train_pairs}:
                split = "by world (scenario:seed)"
    extra: dict[str, int] = {}
    for extra_root in d.extra_roots:
        more, _ = pairs_of(Path(extra_root))
        if not more:
            raise ConfigError(f"[data] extra_roots: {extra_root} holds no image/label pairs")
        train_pairs = [*train_pairs, *more]
        extra[str(extra_root)] = len(more)
    hw = tuple(cfg.model.input_size_hw)
    common = dict(
        decoder=decoder,
        crop_hw=hw,
        mean=DEFAULT_MEAN,
        std=DEFAULT_STD,
        void_as_ignore=d.void_as_ignore,
        cache=d.cache,
    )
    train_ds = ds.SegmentationDataset(train_pairs, augment=cfg.augment, seed=cfg.train.seed, **common)
    val_ds = ds.SegmentationDataset(val_pairs, augment=None, **common) if val_pairs else None
    summary = {
        "type": d.type,
        "root": str(root),
        "val_root": d.val_root or None,
        "num_train": len(train_pairs),
        "num_val": len(val_pairs),
        "extra_roots": extra or None,
        "void_as_ignore": d.void_as_ignore,
        "split": split,
        "meta": ds.summarize_meta(meta),
        **decoder.summary(),
    }
    return train_ds, val_ds, summary


class EpochSampler(Sampler[int]):
    """A seeded permutation per epoch, starting at a given position (for resume)."""

    def __init__(self, n: int, seed: int):
        self.n, self.seed, self.epoch, self.start = n, seed, 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def __iter__(self):
        g = torch.Generator().manual_seed(self.seed * 100003 + self.epoch)
        return iter(torch.randperm(self.n, generator=g)[self.start :].tolist())

    def __len__(self) -> int:
        return self.n - self.start


# --------------------------------------------------------------------------- metrics


def class_pixel_counts(dataset: ds.SegmentationDataset) -> np.ndarray:
    """Labelled pixels per class over the dataset's (decoded, unaugmented) labels."""
    counts = np.zeros(NUM_CLASSES, np.int64)
    for i in range(len(dataset)):
        _, label = dataset.load(i)
        counts += np.bincount(label[label < NUM_CLASSES].ravel(), minlength=NUM_CLASSES)[:NUM_CLASSES]
    return counts


def class_weights_from_counts(counts: np.ndarray, mode: str, cap: float) -> np.ndarray | None:
    """Loss weight per class (None for "none"); classes without pixels get weight 0 (no targets)."""
    if mode == "none":
        return None
    counts = np.asarray(counts, np.float64)
    present = counts > 0
    if not present.any():
        raise ConfigError("class_weights: the training labels hold no class pixels")
    freq = counts / counts.sum()
    w = np.zeros_like(freq)
    w[present] = np.sqrt(np.median(freq[present]) / freq[present])
    w[present] = np.clip(w[present] / w[present].min(), 1.0, cap)
    return w


def init_weights(model: FastSCNN, path: str, calibration_ds: ds.SegmentationDataset) -> dict[str, Any]:
    """Load ``train.init_from`` into the model; returns what the model card records of it."""
    src = Path(path)
    if not src.is_file():
        raise ConfigError(f"train.init_from: {src} not found")
    if src.suffix == ".onnx":
        from tools.train.export import load_onnx_weights

        n = min(len(calibration_ds), 32)
        xs = torch.stack([calibration_ds[i][0] for i in range(n)])
        meta = load_onnx_weights(model, src, [xs[i : i + 8] for i in range(0, n, 8)])
        data = json.loads(meta.get("training_data", "{}") or "{}")
        return {
            "path": str(src),
            "model_version": meta.get("model_version"),
            "iterations": data.get("iterations"),
            "train_time_s": data.get("train_time_s"),
        }
    state = torch.load(src, map_location="cpu", weights_only=False)
    model.load_state_dict(state["model"] if "model" in state else state)
    return {
        "path": str(src),
        "model_version": (state.get("config") or {}).get("model", {}).get("version"),
        "iterations": state.get("iteration"),
        "train_time_s": state.get("train_time_s"),
    }


def confusion_matrix(
    pred: torch.Tensor, target: torch.Tensor, num_classes: int = NUM_CLASSES
) -> torch.Tensor:
    """(C, C) int64 counts, rows = ground truth, columns = prediction; ignore pixels skipped."""
    keep = target != ds.IGNORE_INDEX
    idx = target[keep].to(torch.int64) * num_classes + pred[keep].to(torch.int64)
    return torch.bincount(idx, minlength=num_classes * num_classes).reshape(num_classes, num_classes)


def iou_from_confusion(cm: np.ndarray) -> dict[str, Any]:
    """Per-class IoU (None where a class is absent from both truth and prediction), mIoU, pixel accuracy."""
    cm = np.asarray(cm, np.float64)
    tp = np.diag(cm)
    union = cm.sum(0) + cm.sum(1) - tp
    iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
    total = cm.sum()
    return {
        "miou": float(np.nanmean(iou)) if np.isfinite(iou).any() else 0.0,
        "pixel_accuracy": float(tp.sum() / total) if total else 0.0,
        "iou": {CLASS_NAMES[i]: (None if np.isnan(v) else float(v)) for i, v in enumerate(iou)},
        "gt_pixel_fraction": {CLASS_NAMES[i]: float(v) for i, v in enumerate(cm.sum(1) / max(total, 1))},
    }


@torch.no_grad()
def evaluate(model: nn.Module, loader: DataLoader, criterion: nn.Module) -> dict[str, Any]:
    """Validation loss, per-class IoU and mIoU."""
    model.eval()
    cm = torch.zeros(NUM_CLASSES, NUM_CLASSES, dtype=torch.int64)
    loss_sum, n = 0.0, 0
    for x, y in loader:
        logits = model(x)
        loss_sum += float(criterion(logits, y)) * x.shape[0]
        n += x.shape[0]
        cm += confusion_matrix(logits.argmax(1), y)
    out = iou_from_confusion(cm.numpy())
    out["loss"] = loss_sum / max(n, 1)
    return out


# --------------------------------------------------------------------------- schedule


def lr_at(it: int, total: int, cfg: TrainConfig) -> float:
    """Learning rate of iteration it (0-based) of total."""
    if cfg.warmup_iters and it < cfg.warmup_iters:
        return cfg.lr * (it + 1) / cfg.warmup_iters
    frac = min(1.0, (it - cfg.warmup_iters) / max(1, total - cfg.warmup_iters))
    if cfg.schedule == "poly":
        return cfg.lr * (1.0 - frac) ** cfg.poly_power
    if cfg.schedule == "cosine":
        return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * frac))
    return cfg.lr


# --------------------------------------------------------------------------- machine / card


def machine_info() -> dict[str, Any]:
    info = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.is_available(),
    }
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["cpu_model"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return info


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def write_model_card(out_dir: Path, card: dict[str, Any]) -> None:
    """model_card.json and a readable model_card.md."""
    (out_dir / "model_card.json").write_text(json.dumps(card, indent=2, sort_keys=False))
    m = card.get("metrics") or {}
    lines = [
        f"# Model card: {card['model_version']}",
        "",
        f"- Architecture: Fast-SCNN ({card['parameters']:,} parameters), input {card['input_size_hw'][0]}x{card['input_size_hw'][1]}",
        f"- Classes ({len(card['class_names'])}, digest {card['class_table_digest']}): {', '.join(card['class_names'])}",
        f"- Data: {card['data'].get('type')} at `{card['data'].get('root')}`, {card['data'].get('num_train')} train / {card['data'].get('num_val')} val images",
        f"- Training: {card['iterations']} iterations, {card['epochs_done']} epochs, {card['train_time_s']:.0f} s "
        f"({card['seconds_per_iter']:.3f} s/iter), lr {card['config']['train']['lr']} {card['config']['train']['schedule']}, "
        f"batch {card['config']['train']['batch_size']}",
        f"- Machine: {card['machine'].get('cpu_model', card['machine'].get('processor'))}, "
        f"{card['machine'].get('torch_threads')} torch threads, torch {card['machine'].get('torch')}",
        f"- Finished: {card['finished_at']}, git {card.get('git_commit')}",
        f"- ONNX: {card.get('onnx') or 'not exported'}",
    ]
    init = card.get("initialised_from")
    if init:
        lines.append(
            f"- Initialised from: `{init.get('path')}` ({init.get('model_version')}, "
            f"{init.get('iterations')} iterations, {init.get('train_time_s')} s of earlier training)"
        )
    if card["data"].get("class_weights"):
        lines.append(f"- Class weights ({card['config']['train']['class_weights']}): {card['data']['class_weights']}")
    lines += [
        "",
        "## Validation metrics"
        + (f" (epoch {card.get('best_epoch')})" if card.get("best_epoch") is not None else ""),
        "",
    ]
    if m:
        lines += [
            f"mIoU **{m['miou']:.4f}**, pixel accuracy {m['pixel_accuracy']:.4f}, loss {m['loss']:.4f}",
            "",
        ]
        lines += ["| class | IoU | GT pixel fraction |", "|---|---|---|"]
        for name in card["class_names"]:
            v = m["iou"].get(name)
            lines.append(
                f"| {name} | {'-' if v is None else f'{v:.4f}'} | {m['gt_pixel_fraction'].get(name, 0):.4f} |"
            )
    else:
        lines.append("No validation split.")
    lines += ["", "## Config", "", "```json", json.dumps(card["config"], indent=2), "```", ""]
    (out_dir / "model_card.md").write_text("\n".join(lines))


# --------------------------------------------------------------------------- training


def save_checkpoint(path: Path, **state: Any) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def train(
    cfg: Config, out_dir: Path, resume: Path | None = None, max_iters: int | None = None
) -> dict[str, Any]:
    """Run the training; returns the model card dict (also written to out_dir)."""
    t_start = time.monotonic()
    torch.set_num_threads(cfg.train.num_threads)
    torch.manual_seed(cfg.train.seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_dir = out_dir / "checkpoints"
    ckpt_dir.mkdir(exist_ok=True)
    (out_dir / "config.resolved.json").write_text(json.dumps(cfg.to_dict(), indent=2))

    train_ds, val_ds, data_summary = build_datasets(cfg)
    tc = cfg.train
    bs = min(tc.batch_size, len(train_ds))
    iters_per_epoch = max(1, len(train_ds) // bs)  # drop_last
    total = tc.epochs * iters_per_epoch
    if tc.max_iters > 0:
        total = min(total, tc.max_iters)
    if max_iters:
        total = min(total, max_iters)
    sampler = EpochSampler(len(train_ds), tc.seed)
    loader = DataLoader(
        train_ds,
        batch_size=bs,
        sampler=sampler,
        num_workers=tc.num_workers,
        drop_last=True,
        persistent_workers=False,
    )
    val_loader = (
        DataLoader(val_ds, batch_size=max(1, min(bs, 8)), shuffle=False, num_workers=tc.num_workers)
        if val_ds
        else None
    )

    model = FastSCNN(NUM_CLASSES, dropout=cfg.model.dropout)
    opt = torch.optim.SGD(
        model.parameters(), lr=tc.lr, momentum=tc.momentum, weight_decay=tc.weight_decay, nesterov=tc.nesterov
    )
    weights = None
    if tc.class_weights != "none":
        counts = class_pixel_counts(train_ds)
        weights = class_weights_from_counts(counts, tc.class_weights, tc.class_weight_max)
        data_summary["class_pixels"] = {n: int(c) for n, c in zip(CLASS_NAMES, counts, strict=True)}
        data_summary["class_weights"] = {n: round(float(w), 3) for n, w in zip(CLASS_NAMES, weights, strict=True)}
        logger.info("class weights (%s): %s", tc.class_weights, data_summary["class_weights"])
    criterion = nn.CrossEntropyLoss(
        weight=None if weights is None else torch.tensor(weights, dtype=torch.float32),
        ignore_index=ds.IGNORE_INDEX,
    )
    init_info = None
    if tc.init_from and resume is None:
        init_info = init_weights(model, tc.init_from, train_ds)
        logger.info("initialised from %s (%s)", tc.init_from, init_info.get("model_version"))
    it, epoch, pos, best_miou, best_epoch, best_metrics, elapsed_before = 0, 0, 0, -1.0, None, None, 0.0
    loss_history: list[float] = []
    if resume is not None:
        state = torch.load(resume, map_location="cpu", weights_only=False)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        it, epoch, pos = state["iteration"], state["epoch"], state["pos_in_epoch"]
        best_miou, best_epoch, best_metrics = state["best_miou"], state["best_epoch"], state["best_metrics"]
        elapsed_before = state.get("train_time_s", 0.0)
        loss_history = state.get("loss_history", [])
        init_info = state.get("initialised_from")
        logger.info("resumed %s at iteration %d (epoch %d, batch %d)", resume, it, epoch, pos)
    logger.info(
        "Fast-SCNN %d params; %d train / %d val images; %d iters (%d per epoch), batch %d",
        count_parameters(model),
        len(train_ds),
        len(val_ds) if val_ds else 0,
        total,
        iters_per_epoch,
        bs,
    )

    def state_dict(last_metrics=None) -> dict[str, Any]:
        return dict(
            model=model.state_dict(),
            optimizer=opt.state_dict(),
            iteration=it,
            epoch=epoch,
            pos_in_epoch=pos,
            best_miou=best_miou,
            best_epoch=best_epoch,
            best_metrics=best_metrics,
            config=cfg.to_dict(),
            train_time_s=elapsed_before + (time.monotonic() - t_start),
            loss_history=loss_history,
            last_metrics=last_metrics,
            data=data_summary,
            initialised_from=init_info,
        )

    from tqdm import tqdm

    bar = tqdm(
        total=total, initial=it, disable=not tc.progress, unit="it", dynamic_ncols=True, file=sys.stderr
    )
    t_iter0, it0 = time.monotonic(), it
    last_metrics = None
    while it < total:
        sampler.set_epoch(epoch, pos * bs)
        model.train()
        for x, y in loader:
            for g in opt.param_groups:
                g["lr"] = lr_at(it, total, tc)
            loss = criterion(model(x), y)
            loss_value = float(loss.detach())
            if not math.isfinite(loss_value):
                raise FloatingPointError(f"loss is {loss_value} at iteration {it}; lower train.lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            it, pos = it + 1, pos + 1
            loss_history.append(round(loss_value, 5))
            bar.update(1)
            bar.set_postfix(loss=f"{loss_value:.3f}", lr=f"{opt.param_groups[0]['lr']:.2e}", epoch=epoch)
            if tc.checkpoint_every_iters and it % tc.checkpoint_every_iters == 0:
                save_checkpoint(ckpt_dir / "last.pt", **state_dict(last_metrics))
            if it >= total:
                break
        epoch_done = pos >= iters_per_epoch
        if epoch_done:
            epoch, pos = epoch + 1, 0
        if val_loader is not None and (it >= total or (epoch_done and epoch % tc.val_every_epochs == 0)):
            last_metrics = evaluate(model, val_loader, criterion)
            last_metrics.update(iteration=it, epoch=epoch)
            with (out_dir / "metrics.jsonl").open("a") as f:
                f.write(json.dumps(last_metrics) + "\n")
            logger.info(
                "epoch %d it %d: val loss %.4f mIoU %.4f",
                epoch,
                it,
                last_metrics["loss"],
                last_metrics["miou"],
            )
            if last_metrics["miou"] > best_miou:
                best_miou, best_epoch, best_metrics = last_metrics["miou"], epoch, last_metrics
                save_checkpoint(ckpt_dir / "best.pt", **state_dict(last_metrics))
        save_checkpoint(ckpt_dir / "last.pt", **state_dict(last_metrics))
    bar.close()
    train_time = elapsed_before + (time.monotonic() - t_start)
    done_iters = it - it0
    s_per_iter = (time.monotonic() - t_iter0) / done_iters if done_iters else float("nan")
    if best_metrics is None:  # no validation: the last weights are the model
        save_checkpoint(ckpt_dir / "best.pt", **state_dict(None))

    version = cfg.model.version or f"{cfg.experiment}-{_dt.datetime.now(_dt.UTC).strftime('%Y%m%dT%H%M%SZ')}"
    card: dict[str, Any] = {
        "model_version": version,
        "experiment": cfg.experiment,
        "architecture": "fast_scnn",
        "parameters": count_parameters(model),
        "input_size_hw": list(cfg.model.input_size_hw),
        "class_names": list(CLASS_NAMES),
        "class_table_digest": class_table_digest(),
        "mean": list(DEFAULT_MEAN),
        "std": list(DEFAULT_STD),
        "data": data_summary,
        "config": cfg.to_dict(),
        "iterations": it,
        "epochs_done": epoch + (pos / iters_per_epoch),
        "train_time_s": train_time,
        "seconds_per_iter": s_per_iter,
        "final_train_loss": float(np.mean(loss_history[-10:])) if loss_history else None,
        "first_train_loss": float(np.mean(loss_history[:10])) if loss_history else None,
        "metrics": best_metrics,
        "best_epoch": best_epoch,
        "initialised_from": init_info,
        "machine": machine_info(),
        "git_commit": git_commit(),
        "finished_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "onnx": None,
    }
    if cfg.export.onnx:
        from tools.train.export import export_checkpoint

        onnx_path = out_dir / "model.onnx"
        export_checkpoint(
            ckpt_dir / "best.pt",
            onnx_path,
            input_size_hw=tuple(cfg.export.input_size_hw or cfg.model.input_size_hw),
            with_confidence=cfg.export.with_confidence,
            opset=cfg.export.opset,
            model_version=version,
        )
        card["onnx"] = onnx_path.name
    write_model_card(out_dir, card)
    logger.info(
        "done: %d iterations in %.0f s (%.3f s/iter); outputs in %s", it, train_time, s_per_iter, out_dir
    )
    return card


def training_cli(prog: str, description: str, argv: list[str] | None) -> argparse.Namespace:
    """The command line shared by the training tools (config, --out, --resume, --set, --max-iters);
    sets up logging."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("config", type=Path, help="training config TOML")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/<experiment>)")
    p.add_argument("--resume", nargs="?", const="auto", default=None,
                   help="checkpoint to resume (default <out>/checkpoints/last.pt)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--max-iters", type=int, default=None, help="stop after this many iterations (smoke runs)")
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return args


def resume_path(out: Path, resume: str | None) -> Path | None:
    """The checkpoint --resume names ("auto": <out>/checkpoints/last.pt); ConfigError if missing."""
    if resume is None:
        return None
    path = out / "checkpoints" / "last.pt" if resume == "auto" else Path(resume)
    if not path.is_file():
        raise ConfigError(f"--resume: checkpoint not found: {path}")
    return path


def main(argv: list[str] | None = None) -> int:
    args = training_cli("python -m tools.train.seg_train", __doc__.split("\n")[0], argv)
    try:
        cfg = load_config(args.config, args.overrides)
        out = args.out or Path("runs") / cfg.experiment
        card = train(cfg, out, resume=resume_path(out, args.resume), max_iters=args.max_iters)
    except (ConfigError, ds.DatasetError) as e:
        logger.error("%s", e)
        return 2
    except FloatingPointError as e:
        logger.error("training diverged: %s", e)
        return 3
    m = card.get("metrics") or {}
    logger.info(
        "model %s: mIoU %s, %d iterations, %.0f s",
        card["model_version"],
        m.get("miou"),
        card["iterations"],
        card["train_time_s"],
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
