"""Train the Siamese mask tracker on tracking sequences; write checkpoints, a model card and the ONNX branches.

Usage::

    python -m tools.train.track_train tools/train/configs/siammask_sim-track_mnv2s8-w1_127-255.toml \\
        [--out runs/NAME] [--resume [CKPT]] [--set train.max_iters=200 --set data.root="..."] [--max-iters N]

Config sections (TOML, unknown keys refused naming the key): top-level ``experiment``,
``[data]``, ``[model]`` (with ``[model.backbone]``), ``[train]``, ``[augment]``, ``[export]``.
Into the output folder (default ``runs/<experiment>``) go ``config.resolved.json``,
``checkpoints/last.pt`` and ``checkpoints/best.pt`` (best validation loss; the last weights
when there is no validation split), ``metrics.jsonl`` (one line per validation),
``template.onnx`` / ``search.onnx`` (if ``export.onnx``), ``model_card.md`` and ``model_card.json``
(data, config, metrics, time, seconds per iteration, machine). With ``export.eval_val`` the
exported model is run as a tracker over the validation sequences (success / precision, like
``tools/eval_tracker.py``) and those numbers go into the card and the ONNX metadata.

Loss: balanced BCE on the anchor-free score map (negative pairs included), IoU loss on the box
distances at positive cells, and the paper's eq. 1 mask loss on positive RoWs (see
``tools/train/siammask.py``). ``--resume`` restores model, optimiser, iteration, epoch and the
position inside the epoch (pairs are a pure function of (seed, epoch, index), so a resumed run
sees the same pairs).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import logging
import math
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from tools.train import siammask as sm
from tools.train import track_data as td
from tools.train.seg_train import (
    ConfigError,
    _from_dict,
    git_commit,
    lr_at,
    machine_info,
    resume_path,
    save_checkpoint,
    training_cli,
)

logger = logging.getLogger(__name__)


@dataclass
class DataConfig:
    root: str = ""  # ROOT/seq_XXX/{img/, groundtruth_rect.txt, masks/}
    val_root: str = ""  # separate validation sequences; else val_fraction of root's sequences
    val_fraction: float = 0.1
    pairs_per_epoch: int = 4000
    val_pairs: int = 256
    cache_items: int = 512  # decoded frames kept in memory (per loader worker)


@dataclass
class TrainConfig:
    max_iters: int = 3000
    batch_size: int = 16
    optimizer: str = "adamw"  # adamw | sgd
    lr: float = 2e-3
    momentum: float = 0.9
    weight_decay: float = 1e-4
    schedule: str = "cosine"  # poly | cosine | constant
    poly_power: float = 0.9
    warmup_iters: int = 100
    grad_clip: float = 10.0
    num_threads: int = 2  # torch.set_num_threads
    num_workers: int = 0
    seed: int = 0
    val_every_iters: int = 500
    checkpoint_every_iters: int = 100
    progress: bool = True
    w_cls: float = 1.0
    w_box: float = 1.0
    w_mask: float = 1.0
    max_mask_rows: int = 64  # positive RoWs per batch that get the mask loss (cost bound)
    min_pos_radius_px: float = 8.0

    def __post_init__(self) -> None:
        if self.optimizer not in ("adamw", "sgd"):
            raise ValueError(f"optimizer must be adamw or sgd, got {self.optimizer!r}")
        if self.schedule not in ("poly", "cosine", "constant"):
            raise ValueError(f"schedule must be poly, cosine or constant, got {self.schedule!r}")
        if self.max_iters < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError("max_iters and batch_size must be >= 1 and lr > 0")


@dataclass
class ExportConfig:
    onnx: bool = True
    opset: int = 18
    eval_val: bool = True  # run the exported tracker over the validation sequences
    eval_max_frames: int = 300  # per sequence


@dataclass
class Config:
    experiment: str = "siammask"
    data: DataConfig = field(default_factory=DataConfig)
    model: sm.ModelConfig = field(default_factory=sm.ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    augment: td.AugmentConfig = field(default_factory=td.AugmentConfig)
    export: ExportConfig = field(default_factory=ExportConfig)

    SECTIONS = {"data": DataConfig, "train": TrainConfig, "augment": td.AugmentConfig, "export": ExportConfig}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        unknown = sorted(set(data) - set(cls.SECTIONS) - {"experiment", "model"})
        if unknown:
            raise ConfigError(
                f"unknown top-level key(s): {unknown}; known: experiment, model, {sorted(cls.SECTIONS)}"
            )
        kwargs: dict[str, Any] = {k: _from_dict(c, data.get(k, {}), k) for k, c in cls.SECTIONS.items()}
        model = dict(data.get("model", {}))
        backbone = _from_dict(sm.BackboneConfig, model.pop("backbone", {}), "model.backbone")
        mc = _from_dict(sm.ModelConfig, model, "model")
        mc.backbone = backbone
        return cls(experiment=str(data.get("experiment", "siammask")), model=mc, **kwargs)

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
    return Config.from_dict(data)


class OffsetSampler(Sampler[int]):
    """0..n-1 in order from a start position (items are already random per (seed, epoch, index))."""

    def __init__(self, n: int):
        self.n, self.start = n, 0

    def __iter__(self):
        return iter(range(self.start, self.n))

    def __len__(self) -> int:
        return self.n - self.start


def build_data(
    cfg: Config,
) -> tuple[td.PairDataset, td.PairDataset | None, list[td.TrackSequence], dict[str, Any]]:
    d = cfg.data
    if not d.root:
        raise ConfigError("[data] root is empty: set the tracking dataset folder")
    seqs = td.list_sequences(d.root)
    if d.val_root:
        train_seqs, val_seqs = seqs, td.list_sequences(d.val_root)
    else:
        train_seqs, val_seqs = td.split_sequences(seqs, d.val_fraction, cfg.train.seed)
    common = dict(cache_items=d.cache_items)
    train_ds = td.PairDataset(train_seqs, d.pairs_per_epoch, cfg.augment, seed=cfg.train.seed, **common)
    val_ds = (
        td.PairDataset(val_seqs, d.val_pairs, None, seed=cfg.train.seed + 7919, **common)
        if val_seqs
        else None
    )
    if val_ds is not None:
        val_ds.aug = dataclasses.replace(
            val_ds.aug,
            neg_prob=cfg.augment.neg_prob,
            max_gap=cfg.augment.max_gap,
            search_shift_px=cfg.augment.search_shift_px,
        )
    summary = {
        "root": str(d.root),
        "val_root": d.val_root or None,
        "train_sequences": [s.name for s in train_seqs],
        "val_sequences": [s.name for s in val_seqs],
        "train": train_ds.summary(),
        "val": val_ds.summary() if val_ds else None,
    }
    return train_ds, val_ds, val_seqs, summary


def _to_model_batch(b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = dict(b)
    out["template"] = sm.normalise(b["template"])
    out["search"] = sm.normalise(b["search"])
    return out


@torch.no_grad()
def evaluate(model: sm.SiamMask, loader: DataLoader, cfg: TrainConfig) -> dict[str, Any]:
    """Validation losses and score-map diagnostics over fixed pairs."""
    model.eval()
    sums: dict[str, float] = {}
    n = 0
    stats = {"n_pos": 0, "n_neg": 0, "peak_hits": 0, "pos_peak_sum": 0.0, "neg_peak_sum": 0.0}
    lw = sm.LossWeights(cfg.w_cls, cfg.w_box, cfg.w_mask)
    for b in loader:
        b = _to_model_batch(b)
        out = sm.compute_losses(model, b, lw, max_mask_rows=10**6, min_pos_radius_px=cfg.min_pos_radius_px)
        bs = b["search"].shape[0]
        for k in ("loss", "cls", "box", "mask", "box_iou", "mask_iou"):
            v = float(out[k])
            if math.isfinite(v):
                sums[k] = sums.get(k, 0.0) + v * bs
        n += bs
        for k, v in sm.peak_stats(out["cls_logits"], b["box"], b["positive"]).items():
            stats[k] += v
    m = {f"val_{k}": v / max(n, 1) for k, v in sums.items()}
    m["val_peak_hit_rate"] = stats["peak_hits"] / max(stats["n_pos"], 1)
    m["val_pos_peak_score"] = stats["pos_peak_sum"] / max(stats["n_pos"], 1)
    m["val_neg_peak_score"] = stats["neg_peak_sum"] / max(stats["n_neg"], 1)
    return m


def write_model_card(out_dir: Path, card: dict[str, Any]) -> None:
    """model_card.json and a readable model_card.md."""
    (out_dir / "model_card.json").write_text(json.dumps(card, indent=2, default=str))
    m = card.get("metrics") or {}
    tr = card.get("tracking_eval") or {}
    lines = [
        f"# Model card: {card['model_version']}",
        "",
        f"- Architecture: SiamMask-like, backbone {card['backbone']} ({card['parameters']:,} parameters), template "
        f"{sm.TEMPLATE_SIZE} px, search {sm.SEARCH_SIZE} px, stride {sm.STRIDE}, score map {card['score_size']}^2, "
        f"mask {card['config']['model']['mask_size']}^2 per RoW; anchor-free classification",
        f"- Data: `{card['data'].get('root')}`, train {card['data']['train']}, val {card['data'].get('val')}",
        f"- Training: {card['iterations']} iterations, {card['train_time_s']:.0f} s ({card['seconds_per_iter']:.3f} s/iter), "
        f"{card['config']['train']['optimizer']} lr {card['config']['train']['lr']} {card['config']['train']['schedule']}, "
        f"batch {card['config']['train']['batch_size']}",
        f"- Machine: {card['machine'].get('cpu_model', card['machine'].get('processor'))}, "
        f"{card['machine'].get('torch_threads')} torch threads, torch {card['machine'].get('torch')}",
        f"- Finished: {card['finished_at']}, git {card.get('git_commit')}",
        f"- ONNX: {card.get('onnx') or 'not exported'}",
        "",
        "## Validation (pairs)",
        "",
    ]
    lines += [f"- {k}: {v:.4f}" for k, v in m.items() if isinstance(v, float)] or ["No validation split."]
    lines += ["", "## Tracking on validation sequences", ""]
    if tr:
        lines += [
            f"- success (AUC): {tr.get('success'):.4f}",
            f"- precision@20px: {tr.get('precision_20px'):.4f}",
            f"- frames: {tr.get('frames')}, fps: {tr.get('fps'):.1f}",
        ]
    else:
        lines.append("Not run.")
    lines += ["", "## Config", "", "```json", json.dumps(card["config"], indent=2), "```", ""]
    (out_dir / "model_card.md").write_text("\n".join(lines))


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
    train_ds, val_ds, val_seqs, data_summary = build_data(cfg)
    tc = cfg.train
    bs = tc.batch_size
    iters_per_epoch = max(1, len(train_ds) // bs)
    total = min(tc.max_iters, max_iters) if max_iters else tc.max_iters
    sampler = OffsetSampler(len(train_ds))
    loader = DataLoader(
        train_ds,
        batch_size=bs,
        sampler=sampler,
        num_workers=tc.num_workers,
        drop_last=True,
        collate_fn=td.collate,
    )
    val_loader = (
        DataLoader(val_ds, batch_size=min(bs, 16), shuffle=False, num_workers=0, collate_fn=td.collate)
        if val_ds
        else None
    )

    model = sm.SiamMask(cfg.model)
    if tc.optimizer == "adamw":
        opt: torch.optim.Optimizer = torch.optim.AdamW(
            model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay
        )
    else:
        opt = torch.optim.SGD(
            model.parameters(), lr=tc.lr, momentum=tc.momentum, weight_decay=tc.weight_decay
        )
    lw = sm.LossWeights(tc.w_cls, tc.w_box, tc.w_mask)
    it, epoch, pos, best_loss, best_metrics, elapsed_before = 0, 0, 0, math.inf, None, 0.0
    history: list[dict[str, float]] = []
    if resume is not None:
        state = torch.load(resume, map_location="cpu", weights_only=False)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        it, epoch, pos = state["iteration"], state["epoch"], state["pos_in_epoch"]
        best_loss, best_metrics = state["best_loss"], state["best_metrics"]
        elapsed_before = state.get("train_time_s", 0.0)
        history = state.get("history", [])
        logger.info("resumed %s at iteration %d (epoch %d, batch %d)", resume, it, epoch, pos)
    logger.info(
        "SiamMask %s: %d params; %d train pairs/epoch, %d val pairs; %d iters, batch %d",
        cfg.model.backbone.type,
        sm.count_parameters(model),
        len(train_ds),
        len(val_ds) if val_ds else 0,
        total,
        bs,
    )

    def state_dict(last=None) -> dict[str, Any]:
        return dict(
            model=model.state_dict(),
            optimizer=opt.state_dict(),
            iteration=it,
            epoch=epoch,
            pos_in_epoch=pos,
            best_loss=best_loss,
            best_metrics=best_metrics,
            config=cfg.to_dict(),
            history=history,
            last_metrics=last,
            train_time_s=elapsed_before + (time.monotonic() - t_start),
            data=data_summary,
        )

    from tqdm import tqdm

    bar = tqdm(
        total=total, initial=it, disable=not tc.progress, unit="it", dynamic_ncols=True, file=sys.stderr
    )
    t_iter0, it0, last = time.monotonic(), it, None
    while it < total:
        train_ds.set_epoch(epoch)
        sampler.start = pos * bs
        model.train()
        for b in loader:
            for g in opt.param_groups:
                g["lr"] = lr_at(it, total, tc)
            out = sm.compute_losses(model, _to_model_batch(b), lw, tc.max_mask_rows, tc.min_pos_radius_px)
            loss = out["loss"]
            lv = float(loss.detach())
            if not math.isfinite(lv):
                raise FloatingPointError(f"loss is {lv} at iteration {it}; lower train.lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if tc.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
            opt.step()
            it, pos = it + 1, pos + 1
            history.append({k: round(float(out[k].detach()), 5) for k in ("loss", "cls", "box", "mask")})
            bar.update(1)
            bar.set_postfix(
                loss=f"{lv:.3f}", cls=f"{float(out['cls'].detach()):.3f}", mask=f"{float(out['mask'].detach()):.3f}"
            )
            if tc.checkpoint_every_iters and it % tc.checkpoint_every_iters == 0:
                save_checkpoint(ckpt_dir / "last.pt", **state_dict(last))
            do_val = val_loader is not None and (
                it >= total or (tc.val_every_iters and it % tc.val_every_iters == 0)
            )
            if do_val:
                last = evaluate(model, val_loader, tc)
                last.update(iteration=it, epoch=epoch)
                model.train()
                with (out_dir / "metrics.jsonl").open("a") as f:
                    f.write(json.dumps(last) + "\n")
                logger.info(
                    "it %d: val loss %.4f, peak hit %.3f, pos/neg peak score %.3f / %.3f",
                    it,
                    last["val_loss"],
                    last["val_peak_hit_rate"],
                    last["val_pos_peak_score"],
                    last["val_neg_peak_score"],
                )
                if last["val_loss"] < best_loss:
                    best_loss, best_metrics = last["val_loss"], last
                    save_checkpoint(ckpt_dir / "best.pt", **state_dict(last))
            if it >= total:
                break
        if pos >= iters_per_epoch:
            epoch, pos = epoch + 1, 0
    bar.close()
    save_checkpoint(ckpt_dir / "last.pt", **state_dict(last))
    train_time = elapsed_before + (time.monotonic() - t_start)
    done = it - it0
    s_per_iter = (time.monotonic() - t_iter0) / done if done else float("nan")
    if best_metrics is None:
        save_checkpoint(ckpt_dir / "best.pt", **state_dict(None))
    version = cfg.model.version or f"{cfg.experiment}-{_dt.datetime.now(_dt.UTC).strftime('%Y%m%dT%H%M%SZ')}"
    card: dict[str, Any] = {
        "model_version": version,
        "experiment": cfg.experiment,
        "architecture": "siammask",
        "backbone": cfg.model.backbone.type,
        "parameters": sm.count_parameters(model),
        "score_size": model.score_size,
        "mean": list(sm.DEFAULT_MEAN),
        "std": list(sm.DEFAULT_STD),
        "data": data_summary,
        "config": cfg.to_dict(),
        "iterations": it,
        "epochs_done": epoch + pos / iters_per_epoch,
        "train_time_s": train_time,
        "seconds_per_iter": s_per_iter,
        "first_train_loss": float(np.mean([h["loss"] for h in history[:10]])) if history else None,
        "final_train_loss": float(np.mean([h["loss"] for h in history[-10:]])) if history else None,
        "metrics": best_metrics,
        "machine": machine_info(),
        "git_commit": git_commit(),
        "finished_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "onnx": None,
        "tracking_eval": None,
    }
    if cfg.export.onnx:
        from tools.train.track_export import export_checkpoint

        paths = export_checkpoint(
            ckpt_dir / "best.pt", out_dir, opset=cfg.export.opset, model_version=version
        )
        card["onnx"] = [p.name for p in paths]
        if cfg.export.eval_val and val_seqs:
            from tools.eval_tracker import evaluate_onnx_on_sequences
            from tools.train.track_export import update_metrics

            card["tracking_eval"] = evaluate_onnx_on_sequences(
                paths[0], paths[1], val_seqs, cfg.export.eval_max_frames
            )
            update_metrics(paths, {"val_tracking": card["tracking_eval"]})
    write_model_card(out_dir, card)
    logger.info(
        "done: %d iterations in %.0f s (%.3f s/iter); outputs in %s", it, train_time, s_per_iter, out_dir
    )
    return card


def main(argv: list[str] | None = None) -> int:
    args = training_cli("python -m tools.train.track_train", __doc__.split("\n")[0], argv)
    try:
        cfg = load_config(args.config, args.overrides)
        out = args.out or Path("runs") / cfg.experiment
        card = train(cfg, out, resume=resume_path(out, args.resume), max_iters=args.max_iters)
    except (ConfigError, td.TrackDatasetError) as e:
        logger.error("%s", e)
        return 2
    logger.info(
        "model %s: %d iterations, %.0f s, %.3f s/iter",
        card["model_version"],
        card["iterations"],
        card["train_time_s"],
        card["seconds_per_iter"],
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
