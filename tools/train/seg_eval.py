"""Evaluate a shipped segmentation model (ONNX, through the vision service's Segmenter) on a
held-out dataset: per-class IoU, mIoU, pixel accuracy, and ms per frame.

    python -m tools.train.seg_eval MODEL.onnx DATASET_DIR [--json out.json] [--update-model]

DATASET_DIR is a simulator dataset (images/, labels/) or a colour-coded one with
--class-dict/--class-map. With --update-model the held-out metrics are written into the
model's metadata (the contract's `metrics`) so the model carries what it was measured at.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from services.vision.segmenter import Segmenter, read_model_metadata
from shared_schema.classes import CLASS_NAMES, NUM_CLASSES

from . import datasets as ds
from .seg_train import iou_from_confusion

log = logging.getLogger(__name__)


def evaluate(model: str | Path, root: str | Path, threads: int = 2, limit: int | None = None) -> dict:
    seg = Segmenter(model, intra_op_threads=threads)
    pairs, meta = ds.sim_dataset_pairs(Path(root))
    if limit:
        pairs = pairs[:limit]
    decode = ds.IndexMaskDecoder()
    cm = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    times = []
    for img_path, lbl_path in pairs:
        bgr = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ds.DatasetError(f"cannot read {img_path}")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        truth = decode(lbl_path)
        t0 = time.perf_counter()
        pred = seg.segment(rgb)
        times.append((time.perf_counter() - t0) * 1e3)
        keep = truth != ds.IGNORE_INDEX
        idx = truth[keep].astype(np.int64) * NUM_CLASSES + pred[keep].astype(np.int64)
        cm += np.bincount(idx, minlength=NUM_CLASSES * NUM_CLASSES).reshape(NUM_CLASSES, NUM_CLASSES)
    res = iou_from_confusion(cm)
    res.update(n_images=len(pairs), dataset=str(root), dataset_meta={k: meta.get(k) for k in ("scenarios", "seeds")},
               ms_per_frame_p50=float(np.percentile(times, 50)) if times else None,
               pixels_per_class={CLASS_NAMES[i]: int(cm[i].sum()) for i in range(NUM_CLASSES)})
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model")
    p.add_argument("dataset")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--limit", type=int)
    p.add_argument("--json")
    p.add_argument("--update-model", action="store_true", help="write the held-out metrics into the model metadata")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    res = evaluate(args.model, args.dataset, args.threads, args.limit)
    lines = [f"held-out {res['n_images']} images from {args.dataset}: mIoU {res['miou']:.3f}, "
             f"pixel accuracy {res['pixel_accuracy']:.3f}, {res['ms_per_frame_p50']:.1f} ms/frame"]
    for name, v in res["iou"].items():
        lines.append(f"  {name:<11} IoU {'  n/a' if v is None else f'{v:.3f}'}  ({res['pixels_per_class'][name]} px)")
    sys.stdout.write("\n".join(lines) + "\n")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    if args.update_model:
        from .export import write_metadata

        meta = read_model_metadata(args.model)
        metrics = json.loads(meta.get("metrics", "{}") or "{}")
        metrics["heldout"] = {"miou": res["miou"], "pixel_accuracy": res["pixel_accuracy"],
                              "per_class_iou": res["iou"], "n_images": res["n_images"],
                              "dataset": res["dataset"]}
        meta["metrics"] = json.dumps(metrics)
        write_metadata(args.model, meta)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
