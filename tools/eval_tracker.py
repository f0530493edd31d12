"""Evaluate the Siamese mask tracker against OpenCV's TrackerMIL and a template-matching baseline.

Usage::

    python -m tools.eval_tracker --model-dir runs/NAME [--sim-root data/sim/tracking_val] \\
        [--seq FRAMES_DIR GT_FILE ...] [--max-frames 300] [--trackers siammask,mil,template] \\
        [--threads 1] [--json out.json] [--per-seq]

Sequences: every ``seq_*/`` of ``--sim-root`` (the simulator layout: ``img/``, ``groundtruth_rect.txt``)
and each ``--seq FRAMES_DIR GT_FILE`` pair (the UAV123 / OTB layout: a folder of frames and one
``x,y,w,h`` line per frame). Each tracker starts from the ground truth of the first frame
with a visible target and runs over the same frames (decoded once, beforehand, so the
frames per second count tracking only).

Metrics (OTB style, over the frames where the ground truth shows the target):

* success: the area under the success curve, the mean over thresholds t = 0, 0.05, ..., 1 of
  the fraction of frames with IoU >= t (IoU > 0 at t = 0). OTB counts IoU > t, which caps a
  perfect tracker at 20/21; counting the boundary makes a perfect tracker score 1.0. A frame
  without a box (LOST) has IoU 0.
* precision@20px: the fraction of frames whose box centre is within 20 px of the truth's.
* absent_box_rate: over frames where the target is absent, the fraction where the tracker
  still published a box (a tracker that knows the target is gone scores 0).
* fps: tracked frames per second (after init), per tracker.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.vision.tracker import iou_xywh  # the vision service matches candidates with it too

logger = logging.getLogger(__name__)

THRESHOLDS = np.round(np.arange(0.0, 1.0 + 1e-9, 0.05), 2)
PRECISION_PX = 20.0


# --------------------------------------------------------------------------- metrics


def centre_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (px) between box centres; inf where a has no prediction. a, b (N, 4) x y w h -> (N,)."""
    a, b = np.asarray(a, np.float64).reshape(-1, 4), np.asarray(b, np.float64).reshape(-1, 4)
    d = np.hypot(a[:, 0] + a[:, 2] / 2 - b[:, 0] - b[:, 2] / 2, a[:, 1] + a[:, 3] / 2 - b[:, 1] - b[:, 3] / 2)
    return np.where(np.isfinite(d), d, np.inf)


def success_curve(ious: np.ndarray, thresholds: np.ndarray = THRESHOLDS) -> np.ndarray:
    """Fraction of frames with IoU >= t per threshold (IoU > 0 at t = 0)."""
    ious = np.asarray(ious, np.float64)
    if ious.size == 0:
        return np.zeros(len(thresholds))
    return np.array([np.mean(ious > 0) if t == 0 else np.mean(ious >= t - 1e-9) for t in thresholds])


def sequence_metrics(pred_xywh: np.ndarray, gt_xywh: np.ndarray, skip_first: bool = False) -> dict[str, Any]:
    """success, precision@20px, curve and frame counts of one run. pred / gt (N, 4), NaN = none / absent."""
    pred, gt = np.asarray(pred_xywh, np.float64), np.asarray(gt_xywh, np.float64)
    if skip_first:
        pred, gt = pred[1:], gt[1:]
    present = np.all(np.isfinite(gt), axis=1)
    has_box = np.all(np.isfinite(pred), axis=1)
    ious = iou_xywh(pred[present], gt[present])
    err = centre_error(pred[present], gt[present])
    curve = success_curve(ious)
    absent = ~present
    return {
        "frames": int(present.sum()),
        "absent_frames": int(absent.sum()),
        "success": float(curve.mean()) if present.any() else float("nan"),
        "precision_20px": float(np.mean(err <= PRECISION_PX)) if present.any() else float("nan"),
        "mean_iou": float(ious.mean()) if present.any() else float("nan"),
        "absent_box_rate": float(has_box[absent].mean()) if absent.any() else None,
        "curve": [round(float(v), 4) for v in curve],
    }


def pool_metrics(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Frame-weighted pooling of per-sequence results (each with 'ious'/'errs' arrays)."""
    ious = np.concatenate([r["ious"] for r in runs]) if runs else np.zeros(0)
    errs = np.concatenate([r["errs"] for r in runs]) if runs else np.zeros(0)
    absent = sum(r["absent_frames"] for r in runs)
    boxed = sum(r["absent_boxes"] for r in runs)
    t = sum(r["time_s"] for r in runs)
    n = sum(r["steps"] for r in runs)
    curve = success_curve(ious)
    return {"sequences": len(runs), "frames": int(ious.size), "success": float(curve.mean()) if ious.size else float("nan"),
            "precision_20px": float(np.mean(errs <= PRECISION_PX)) if errs.size else float("nan"),
            "absent_box_rate": (boxed / absent) if absent else None, "fps": (n / t) if t > 0 else float("nan"),
            "curve": [round(float(v), 4) for v in curve]}


# --------------------------------------------------------------------------- trackers


class Runner:
    """init(frame_rgb, box) then update(frame_rgb) -> box (x, y, w, h) or None."""

    name = "runner"

    def init(self, frame: np.ndarray, box: Sequence[float]) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def update(self, frame: np.ndarray) -> Sequence[float] | None:  # pragma: no cover - interface
        raise NotImplementedError


class SiamRunner(Runner):
    name = "siammask"

    def __init__(self, factory: Callable[[], Any]):
        self.factory = factory

    def init(self, frame, box):
        self.tracker = self.factory()
        self.tracker.init(frame, box)

    def update(self, frame):
        return self.tracker.track(frame).bbox_xywh


def mil_create():
    """OpenCV's MIL tracker (``TrackerMIL.create`` in OpenCV >= 4.5.x, ``TrackerMIL_create`` before)."""
    if hasattr(cv2, "TrackerMIL") and hasattr(cv2.TrackerMIL, "create"):
        return cv2.TrackerMIL.create()
    return cv2.TrackerMIL_create()


class MilRunner(Runner):
    name = "mil"

    def init(self, frame, box):
        self.t = mil_create()
        self.t.init(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), tuple(int(round(v)) for v in box))

    def update(self, frame):
        ok, box = self.t.update(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        return tuple(float(v) for v in box) if ok else None


class TemplateMatchRunner(Runner):
    """cv2.matchTemplate (TM_CCOEFF_NORMED) of the first frame's target patch in a window around the last box."""

    name = "template"

    def __init__(self, search_factor: float = 2.5):
        self.search_factor = search_factor

    def init(self, frame, box):
        g = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
        x, y, w, h = (int(round(v)) for v in box)
        x0, y0 = max(0, x), max(0, y)
        x1, y1 = min(g.shape[1], x + w), min(g.shape[0], y + h)
        self.patch = g[y0:y1, x0:x1].copy()
        self.box = np.array([x0, y0, x1 - x0, y1 - y0], np.float64)

    def update(self, frame):
        g = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
        ph, pw = self.patch.shape
        if ph < 2 or pw < 2:
            return None
        cx, cy = self.box[0] + self.box[2] / 2, self.box[1] + self.box[3] / 2
        hw, hh = max(pw, self.search_factor * pw / 2), max(ph, self.search_factor * ph / 2)
        x0, y0 = int(max(0, cx - hw)), int(max(0, cy - hh))
        x1, y1 = int(min(g.shape[1], cx + hw)), int(min(g.shape[0], cy + hh))
        win = g[y0:y1, x0:x1]
        if win.shape[0] < ph or win.shape[1] < pw:
            return tuple(self.box)
        res = cv2.matchTemplate(win, self.patch, cv2.TM_CCOEFF_NORMED)
        _, _, _, (bx, by) = cv2.minMaxLoc(res)
        self.box = np.array([x0 + bx, y0 + by, pw, ph], np.float64)
        return tuple(self.box)


# --------------------------------------------------------------------------- running


@dataclass
class LoadedSequence:
    name: str
    frames: np.ndarray  # uint8 (N, H, W, 3) RGB
    boxes: np.ndarray  # float (N, 4) x y w h, NaN where absent
    extra: dict[str, Any] = field(default_factory=dict)


def load_frames(seq, max_frames: int | None = None) -> LoadedSequence:
    """Decode a tools.train.track_data.TrackSequence into memory (RGB)."""
    n = len(seq.frames) if not max_frames else min(len(seq.frames), max_frames)
    imgs = []
    for p in seq.frames[:n]:
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"cannot read frame {p}")
        imgs.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    return LoadedSequence(seq.name, np.stack(imgs), np.asarray(seq.boxes[:n], np.float64))


def run_sequence(runner: Runner, seq: LoadedSequence) -> dict[str, Any]:
    """Init on the first frame with a visible target, track the rest; per-frame predictions and timing."""
    valid = np.flatnonzero(np.all(np.isfinite(seq.boxes), axis=1))
    if valid.size == 0:
        raise ValueError(f"{seq.name}: the target is never visible")
    start = int(valid[0])
    pred = np.full((len(seq.frames) - start, 4), np.nan)
    pred[0] = seq.boxes[start]
    runner.init(seq.frames[start], seq.boxes[start])
    t0 = time.perf_counter()
    for k in range(start + 1, len(seq.frames)):
        try:
            box = runner.update(seq.frames[k])
        except cv2.error as e:  # an OpenCV tracker that fails mid-sequence has lost the target
            logger.debug("%s on %s frame %d: %s", runner.name, seq.name, k, e)
            box = None
        if box is not None:
            pred[k - start] = box
    dt = time.perf_counter() - t0
    gt = seq.boxes[start:]
    m = sequence_metrics(pred, gt, skip_first=True)
    present = np.all(np.isfinite(gt[1:]), axis=1)
    has = np.all(np.isfinite(pred[1:]), axis=1)
    m.update(sequence=seq.name, steps=len(gt) - 1, time_s=dt, fps=(len(gt) - 1) / dt if dt > 0 else float("nan"),
             ious=iou_xywh(pred[1:][present], gt[1:][present]), errs=centre_error(pred[1:][present], gt[1:][present]),
             absent_boxes=int((has & ~present).sum()))
    return m


def evaluate(runners: dict[str, Callable[[], Runner]], sequences: list[LoadedSequence]) -> dict[str, Any]:
    """Every runner over every sequence; pooled and per-sequence results."""
    out: dict[str, Any] = {"trackers": {}, "sequences": [s.name for s in sequences]}
    for name, make in runners.items():
        runs = [run_sequence(make(), s) for s in sequences]
        pooled = pool_metrics(runs)
        pooled["per_sequence"] = [{k: v for k, v in r.items() if k not in ("ious", "errs", "curve")} for r in runs]
        out["trackers"][name] = pooled
    return out


def format_table(result: dict[str, Any], per_seq: bool = False) -> str:
    lines = [f"{'tracker':<10} {'seqs':>4} {'frames':>6} {'success':>8} {'prec@20':>8} {'absent_box':>10} {'fps':>8}"]
    for name, r in result["trackers"].items():
        ab = "-" if r["absent_box_rate"] is None else f"{r['absent_box_rate']:.3f}"
        lines.append(f"{name:<10} {r['sequences']:>4} {r['frames']:>6} {r['success']:>8.4f} {r['precision_20px']:>8.4f} {ab:>10} {r['fps']:>8.1f}")
        if per_seq:
            for s in r["per_sequence"]:
                lines.append(f"  {s['sequence']:<20} {s['frames']:>6} {s['success']:>8.4f} {s['precision_20px']:>8.4f} {s['fps']:>8.1f}")
    return "\n".join(lines)


def siam_factory(template_model: str | Path | None, search_model: str | Path | None, threads: int = 1,
                 providers: Sequence[Any] = ("CPUExecutionProvider",), backend: str = "onnx", **overrides: Any) -> Callable[[], Any]:
    """A factory of SiamTrackers sharing one backend (the ONNX sessions are loaded once)."""
    from services.vision.tracker import SiamTracker, TrackerConfig, build_backend

    cfg = TrackerConfig(backend=backend, template_model=str(template_model or ""), search_model=str(search_model or ""),
                        providers=list(providers), intra_op_threads=threads, **overrides)
    be = build_backend(cfg)
    return lambda: SiamTracker(be, cfg)


def evaluate_onnx_on_sequences(template_model: Path, search_model: Path, seqs: list, max_frames: int | None = 300) -> dict[str, Any]:
    """SiamMask-only evaluation of track_data sequences (used by training for its model card)."""
    f = siam_factory(template_model, search_model)
    loaded = [load_frames(s, max_frames) for s in seqs]
    r = evaluate({"siammask": lambda: SiamRunner(f)}, loaded)["trackers"]["siammask"]
    return {k: r[k] for k in ("sequences", "frames", "success", "precision_20px", "absent_box_rate", "fps")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.eval_tracker", description=__doc__.split("\n")[0])
    p.add_argument("--model-dir", type=Path, default=None, help="folder with template.onnx and search.onnx")
    p.add_argument("--template-model", type=Path, default=None)
    p.add_argument("--search-model", type=Path, default=None)
    p.add_argument("--backend", choices=("onnx", "correlation"), default="onnx")
    p.add_argument("--sim-root", type=Path, action="append", default=[], help="folder of seq_*/ (simulator layout)")
    p.add_argument("--seq", nargs=2, action="append", default=[], metavar=("FRAMES_DIR", "GT_FILE"))
    p.add_argument("--max-frames", type=int, default=0, help="per sequence; 0 = all")
    p.add_argument("--trackers", default="siammask,mil,template")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--per-seq", action="store_true")
    p.add_argument("--log-level", default="WARNING")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from tools.train import track_data as td

    try:
        seqs = [s for root in args.sim_root for s in td.list_sequences(root)]
        seqs += [td.load_sequence(fr, gt) for fr, gt in args.seq]
        if not seqs:
            raise ValueError("no sequences: give --sim-root and/or --seq FRAMES_DIR GT_FILE")
        loaded = [load_frames(s, args.max_frames or None) for s in seqs]
        names = [n.strip() for n in args.trackers.split(",") if n.strip()]
        runners: dict[str, Callable[[], Runner]] = {}
        for n in names:
            if n == "siammask":
                tm, sm_ = args.template_model, args.search_model
                if args.model_dir is not None:
                    tm, sm_ = tm or args.model_dir / "template.onnx", sm_ or args.model_dir / "search.onnx"
                f = siam_factory(tm, sm_, args.threads, backend=args.backend)
                runners[n] = lambda f=f: SiamRunner(f)
            elif n == "mil":
                runners[n] = MilRunner
            elif n == "template":
                runners[n] = TemplateMatchRunner
            else:
                raise ValueError(f"unknown tracker {n!r}; known: siammask, mil, template")
        result = evaluate(runners, loaded)
    except (ValueError, FileNotFoundError, td.TrackDatasetError) as e:
        logger.error("%s", e)
        sys.stderr.write(f"error: {e}\n")
        return 2
    sys.stdout.write(format_table(result, args.per_seq) + "\n")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
