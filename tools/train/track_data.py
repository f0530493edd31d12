"""Tracking sequences and the template/search pair dataset for training the Siamese mask tracker.

Layouts read:

* simulator (and OTB-like): ``ROOT/seq_XXX/img/0001.png`` (frames, sorted by name),
  ``ROOT/seq_XXX/groundtruth_rect.txt`` (one ``x,y,w,h`` line per frame; commas, tabs or
  spaces; a line of zeros, NaN or a non-positive size marks the target absent) and optionally
  ``ROOT/seq_XXX/masks/0001.png`` (binary mask of the landing area, > 127 is the target);
* any "folder of frames + ground-truth file" pair (UAV123: ``data_seq/UAV123/bike1/`` with
  ``anno/UAV123/bike1.txt``) via :func:`load_sequence`.

A training sample (:class:`PairDataset`) is a template crop from frame i and a search crop from
frame j of the same sequence, ``|i - j| <= max_gap``, cut with the tracker's own crop function
(``services.vision.tracker.crop_square``) and context rule, so training and tracking see the same
geometry. Augmentation: scale and shift of both crops (the search shift is what the score map
must find), Gaussian blur, brightness and contrast. With probability ``neg_prob`` the search crop
holds no target (a crop of another sequence, which may hold a different landing area: a
distractor, or a part of the same frame away from the target): every cell is then negative,
which is what makes the score drop when the target leaves the view.
"""

from __future__ import annotations

import logging
import math
import re
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from services.vision.tracker import context_side, crop_square

logger = logging.getLogger(__name__)

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp")


class TrackDatasetError(ValueError):
    """A sequence folder or ground-truth file that cannot be read."""


def read_groundtruth(path: str | Path) -> np.ndarray:
    """Boxes float64 (N, 4) x, y, w, h (image px, top-left corner); NaN rows where the target is absent."""
    path = Path(path)
    if not path.is_file():
        raise TrackDatasetError(f"ground-truth file not found: {path}")
    rows = []
    for k, line in enumerate(path.read_text().splitlines()):
        line = line.strip()
        if not line:
            continue
        parts = [p for p in re.split(r"[,\s]+", line) if p]
        if len(parts) < 4:
            raise TrackDatasetError(f"{path}:{k + 1}: want x,y,w,h, got {line!r}")
        try:
            x, y, w, h = (float(v) for v in parts[:4])
        except ValueError as e:
            raise TrackDatasetError(f"{path}:{k + 1}: not numbers: {line!r}") from e
        ok = all(math.isfinite(v) for v in (x, y, w, h)) and w > 0 and h > 0
        rows.append((x, y, w, h) if ok else (np.nan,) * 4)
    if not rows:
        raise TrackDatasetError(f"{path}: no boxes")
    return np.asarray(rows, np.float64)


def list_images(folder: Path) -> list[Path]:
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTS)


@dataclass
class TrackSequence:
    """One sequence: frame files, boxes (N, 4) x y w h with NaN rows where absent, optional mask files."""

    name: str
    frames: list[Path]
    boxes: np.ndarray
    masks: list[Path] | None = None

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def valid(self) -> np.ndarray:
        return np.all(np.isfinite(self.boxes), axis=1)


def load_sequence(
    frames_dir: str | Path, gt_file: str | Path, masks_dir: str | Path | None = None, name: str | None = None
) -> TrackSequence:
    """A sequence from a folder of frames and a ground-truth file (frames and lines paired in order)."""
    frames_dir = Path(frames_dir)
    if not frames_dir.is_dir():
        raise TrackDatasetError(f"frames folder not found: {frames_dir}")
    frames = list_images(frames_dir)
    boxes = read_groundtruth(gt_file)
    if not frames:
        raise TrackDatasetError(f"{frames_dir}: no images")
    n = min(len(frames), len(boxes))
    if len(frames) != len(boxes):
        logger.warning(
            "%s: %d frames but %d boxes; using the first %d", frames_dir, len(frames), len(boxes), n
        )
    masks = None
    if masks_dir is not None and Path(masks_dir).is_dir():
        mfiles = list_images(Path(masks_dir))
        if len(mfiles) >= n:
            masks = mfiles[:n]
        else:
            logger.warning("%s: %d masks for %d frames; masks ignored", masks_dir, len(mfiles), n)
    if name is None:
        name = frames_dir.parent.name if frames_dir.name == "img" else frames_dir.name
    return TrackSequence(name, frames[:n], boxes[:n], masks)


def list_sequences(root: str | Path) -> list[TrackSequence]:
    """All ``ROOT/*/`` folders holding ``groundtruth_rect.txt`` (frames in ``img/``, masks in ``masks/``)."""
    root = Path(root)
    if not root.is_dir():
        raise TrackDatasetError(f"tracking dataset folder not found: {root}")
    seqs = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        gt = d / "groundtruth_rect.txt"
        if not gt.is_file():
            continue
        img = d / "img" if (d / "img").is_dir() else d
        seqs.append(load_sequence(img, gt, d / "masks", name=d.name))
    if not seqs:
        raise TrackDatasetError(f"{root}: no sequence folders with groundtruth_rect.txt")
    return seqs


def split_sequences(
    seqs: list[TrackSequence], val_fraction: float, seed: int = 0
) -> tuple[list[TrackSequence], list[TrackSequence]]:
    """Split by whole sequences (no frame of a validation sequence is seen in training)."""
    if val_fraction <= 0 or len(seqs) < 2:
        return list(seqs), []
    order = np.random.default_rng(seed).permutation(len(seqs))
    n_val = min(len(seqs) - 1, max(1, int(round(val_fraction * len(seqs)))))
    val = {int(i) for i in order[:n_val]}
    return [s for k, s in enumerate(seqs) if k not in val], [s for k, s in enumerate(seqs) if k in val]


@dataclass
class AugmentConfig:
    max_gap: int = 50  # frames between template and search
    template_shift: float = 0.02  # fraction of the template crop side
    template_scale: float = 0.05  # log-uniform +-
    search_shift_px: float = 56.0  # search-crop px (the score map covers +-96)
    search_scale: float = 0.25  # log-uniform +-
    blur_prob: float = 0.2
    blur_sigma_max: float = 1.5
    brightness: float = 0.2  # additive, fraction of 255
    contrast: float = 0.2  # multiplicative +-
    neg_prob: float = 0.25  # search crop without the target
    neg_same_frame_prob: float = 0.5  # of the negatives: away from the target in the same frame

    def __post_init__(self) -> None:
        if self.max_gap < 0 or not 0.0 <= self.neg_prob <= 1.0:
            raise ValueError("max_gap must be >= 0 and neg_prob in [0, 1]")


def _photometric(img: np.ndarray, aug: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    x = img.astype(np.float32)
    if aug.contrast > 0 or aug.brightness > 0:
        c = 1.0 + rng.uniform(-aug.contrast, aug.contrast)
        b = rng.uniform(-aug.brightness, aug.brightness) * 255.0
        x = (x - 128.0) * c + 128.0 + b
    if aug.blur_prob > 0 and rng.random() < aug.blur_prob:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.3, aug.blur_sigma_max)))
    return np.clip(x, 0, 255).astype(np.uint8)


class FrameCache:
    """Decoded RGB frames and masks, least recently used dropped beyond max_items."""

    def __init__(self, max_items: int = 256):
        self.max_items = max_items
        self._d: OrderedDict[tuple[str, bool], np.ndarray] = OrderedDict()

    def get(self, path: Path, mask: bool = False) -> np.ndarray:
        key = (str(path), mask)
        if key in self._d:
            self._d.move_to_end(key)
            return self._d[key]
        if mask:
            m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if m is None:
                raise TrackDatasetError(f"cannot read mask {path}")
            img = (m > 127).astype(np.float32)
        else:
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise TrackDatasetError(f"cannot read image {path}")
            img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if self.max_items > 0:
            self._d[key] = img
            if len(self._d) > self.max_items:
                self._d.popitem(last=False)
        return img


class PairDataset(Dataset):
    """Template/search pairs; ``len`` is ``num_pairs``, item k is random but reproducible (seed, epoch, k).

    Item: dict with template uint8 (127, 127, 3) RGB, search uint8 (255, 255, 3) RGB, box float32 (4,)
    x1 y1 x2 y2 search-crop px, positive bool, mask float32 (1, 255, 255) in {0, 1}, mask_valid bool.
    With ``augment`` None only the search shift / negatives remain (validation).
    """

    def __init__(
        self,
        sequences: list[TrackSequence],
        num_pairs: int,
        augment: AugmentConfig | None = None,
        seed: int = 0,
        template_size: int = 127,
        search_size: int = 255,
        context_amount: float = 0.5,
        cache_items: int = 256,
    ):
        seqs = [s for s in sequences if int(s.valid.sum()) >= 1]
        if not seqs:
            raise TrackDatasetError("no sequence with a visible target")
        self.seqs = seqs
        self.num_pairs = int(num_pairs)
        self.train = augment is not None
        self.aug = augment or AugmentConfig(
            template_shift=0.0,
            template_scale=0.0,
            search_scale=0.1,
            blur_prob=0.0,
            brightness=0.0,
            contrast=0.0,
        )
        self.seed, self.epoch = int(seed), 0
        self.t_size, self.s_size, self.context = template_size, search_size, context_amount
        w = np.array([s.valid.sum() for s in seqs], np.float64)
        self._p = w / w.sum()
        self._cache = FrameCache(cache_items)

    def __len__(self) -> int:
        return self.num_pairs

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def summary(self) -> dict:
        return {
            "sequences": len(self.seqs),
            "frames": int(sum(len(s) for s in self.seqs)),
            "with_masks": int(sum(s.masks is not None for s in self.seqs)),
            "pairs_per_epoch": self.num_pairs,
        }

    def __getitem__(self, k: int) -> dict:
        rng = np.random.default_rng([self.seed, self.epoch, int(k)])
        a = self.aug
        si = int(rng.choice(len(self.seqs), p=self._p))
        seq = self.seqs[si]
        valid = np.flatnonzero(seq.valid)
        i = int(rng.choice(valid))
        near = valid[np.abs(valid - i) <= a.max_gap]
        j = int(rng.choice(near))
        # template: target centred (small jitter), its context window
        x, y, w, h = seq.boxes[i]
        s_z = context_side(w, h, self.context) * math.exp(rng.uniform(-a.template_scale, a.template_scale))
        c = np.array([x + w / 2, y + h / 2]) + rng.uniform(-1, 1, 2) * a.template_shift * s_z
        frame_i = self._cache.get(seq.frames[i])
        template = crop_square(frame_i, c, s_z, self.t_size)
        # search: the target of frame j, shifted and rescaled
        x, y, w, h = seq.boxes[j]
        frame_j = frame_i if j == i else self._cache.get(seq.frames[j])
        s_x = (
            context_side(w, h, self.context)
            * self.s_size
            / self.t_size
            * math.exp(rng.uniform(-a.search_scale, a.search_scale))
        )
        scale = self.s_size / s_x
        positive = not (rng.random() < a.neg_prob)
        mask = np.zeros((self.s_size, self.s_size), np.float32)
        mask_valid = False
        box = np.zeros(4, np.float32)
        if positive:
            shift = rng.uniform(-a.search_shift_px, a.search_shift_px, 2) / scale  # image px
            cs = np.array([x + w / 2, y + h / 2]) - shift
            search = crop_square(frame_j, cs, s_x, self.s_size)
            box[:] = (
                (x - cs[0]) * scale + self.s_size / 2,
                (y - cs[1]) * scale + self.s_size / 2,
                (x + w - cs[0]) * scale + self.s_size / 2,
                (y + h - cs[1]) * scale + self.s_size / 2,
            )
            if seq.masks is not None:
                m = self._cache.get(seq.masks[j], mask=True)
                mask = crop_square(m, cs, s_x, self.s_size, pad_value=0.0)
                mask = (mask > 0.5).astype(np.float32)
                mask_valid = True
        else:
            search = self._negative_crop(rng, seq, frame_j, (x, y, w, h), s_x)
        if self.train:
            template = _photometric(template, a, rng)
            search = _photometric(search, a, rng)
        return {
            "template": torch.from_numpy(np.ascontiguousarray(template)),
            "search": torch.from_numpy(np.ascontiguousarray(search)),
            "box": torch.from_numpy(box),
            "positive": torch.tensor(positive),
            "mask": torch.from_numpy(mask)[None],
            "mask_valid": torch.tensor(mask_valid),
        }

    def _negative_crop(
        self, rng: np.random.Generator, seq: TrackSequence, frame: np.ndarray, box, s_x: float
    ) -> np.ndarray:
        """A search crop that does not hold the target of seq (same frame away from it, or another sequence)."""
        x, y, w, h = box
        hgt, wid = frame.shape[:2]
        if rng.random() < self.aug.neg_same_frame_prob:
            # centres whose search window (half side s_x/2 shrunk to the score map's reach) misses the target
            reach = s_x / 2 * 0.8 + max(w, h) / 2
            for _ in range(10):
                c = rng.uniform([0, 0], [wid, hgt])
                if abs(c[0] - (x + w / 2)) > reach or abs(c[1] - (y + h / 2)) > reach:
                    return crop_square(frame, c, s_x, self.s_size)
        others = [s for s in self.seqs if s is not seq] or [seq]
        other = others[int(rng.integers(len(others)))]
        f = int(rng.integers(len(other)))
        img = self._cache.get(other.frames[f])
        if other is seq:  # single sequence: the far corner of another frame (best effort)
            c = np.array([wid - (x + w / 2), hgt - (y + h / 2)])
        else:
            c = rng.uniform([0, 0], [img.shape[1], img.shape[0]])
        return crop_square(img, c, s_x, self.s_size)


def collate(items: list[dict]) -> dict:
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}
