"""Segmentation datasets and the paper's augmentation, for training Fast-SCNN on our 11 classes.

Two layouts are read:

* **sim** — the simulator's rendered datasets: ``<root>/images/*.png`` (RGB),
  ``<root>/labels/*.png`` (uint8, one class index of shared_schema.classes per pixel, 255 =
  ignore) paired by file stem, and ``<root>/meta.json`` (kept as the data summary).
* **colour** — any colour-coded mask dataset: a folder of images, a folder of RGB masks
  (paired by stem, any image extension), a ``class_dict.csv`` (``name,r,g,b``, header row,
  spaces tolerated; e.g. the Aerial Semantic Segmentation Drone Dataset's
  ``class_dict_seg.csv``) and a class-map file mapping each dataset class name to one of
  our class names (or ``ignore``). A class-map file is either TOML (a ``[map]`` table, or
  top-level ``"dataset name" = "our name"`` pairs) or CSV (``dataset_class,our_class``,
  optional header). Dataset classes missing from the map become ``unmapped`` (``void`` or
  ``ignore``); mask colours that are in no class_dict row become ignore.

Augmentation (training only, :func:`augment_pair`), as in the paper's section 4.1: random
resize 0.5-2 (relative to the model-input view: scale 1 maps the whole image onto the crop,
as the segmenter does at run time), translation by a random crop (padding with ignore where
the scaled image is smaller), horizontal flip, per-colour-channel noise and brightness.

Arrays: images uint8 (H, W, 3) RGB; labels uint8 (H, W) class indices, ``IGNORE_INDEX``
for pixels that take no part in the loss or the metrics. Samples handed to torch are
x float32 (3, h, w) normalised and y int64 (h, w).
"""

from __future__ import annotations

import csv
import json
import logging
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from shared_schema.classes import CLASS_INDEX, CLASS_NAMES, NUM_CLASSES, VOID, class_table_digest

logger = logging.getLogger(__name__)

IGNORE_INDEX = 255
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class DatasetError(ValueError):
    """A dataset folder, class table or class map that cannot be used, with the reason."""


# --------------------------------------------------------------------------- file lists


def _index_by_stem(folder: Path) -> dict[str, Path]:
    if not folder.is_dir():
        raise DatasetError(f"dataset folder not found: {folder}")
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS:
            out.setdefault(p.stem, p)
    return out


def pair_files(images_dir: Path, masks_dir: Path) -> list[tuple[Path, Path]]:
    """(image, mask) pairs matched by file stem, sorted; unmatched files are logged."""
    images, masks = _index_by_stem(Path(images_dir)), _index_by_stem(Path(masks_dir))
    common = sorted(set(images) & set(masks))
    lonely = len(images) + len(masks) - 2 * len(common)
    if lonely:
        logger.warning("%d files in %s / %s have no partner; skipped", lonely, images_dir, masks_dir)
    if not common:
        raise DatasetError(f"no image/mask pairs (same file stem) in {images_dir} and {masks_dir}")
    return [(images[s], masks[s]) for s in common]


def split_pairs(
    pairs: Sequence[Any], val_fraction: float, seed: int = 0, groups: Sequence[Any] | None = None
) -> tuple[list[Any], list[Any]]:
    """Deterministic train/val split by a seeded permutation; at least one val item if 0 < fraction.

    groups: one key per pair (e.g. the simulated world an image was rendered in); when given,
    whole groups go to one side, so near-duplicate views of one world do not sit in both
    train and val, provided the resulting val share is within 0.5x-2x of val_fraction (too
    few groups otherwise: it falls back to a per-image split, with a warning).
    """
    if not 0.0 <= val_fraction < 1.0:
        raise DatasetError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if groups is not None and len(groups) != len(pairs):
        raise DatasetError(f"{len(groups)} group keys for {len(pairs)} pairs")

    def by_keys(keys: list[Any]) -> tuple[list[Any], list[Any]]:
        uniq = sorted(set(keys), key=str)
        order = np.random.default_rng(seed).permutation(len(uniq))
        n_val = int(round(val_fraction * len(uniq)))
        if val_fraction > 0 and n_val == 0 and len(uniq) > 1:
            n_val = 1
        val_keys = {uniq[i] for i in order[:n_val].tolist()}
        train = [p for p, k in zip(pairs, keys, strict=True) if k not in val_keys]
        return train, [p for p, k in zip(pairs, keys, strict=True) if k in val_keys]

    if groups is not None and val_fraction > 0 and len(set(groups)) >= 2:
        train, val = by_keys(list(groups))
        share = len(val) / max(1, len(pairs))
        if 0.5 * val_fraction <= share <= 2.0 * val_fraction:
            return train, val
        logger.warning(
            "split by group would put %.0f %% of the images in val (asked %.0f %%, %d groups); splitting by image",
            100 * share,
            100 * val_fraction,
            len(set(groups)),
        )
    return by_keys(list(range(len(pairs))))


def sim_groups(pairs: Sequence[tuple[Path, Path]], meta: dict[str, Any]) -> list[str] | None:
    """Per-pair world key "scenario:seed" from a simulator meta.json's items, or None if unknown."""
    items = meta.get("items")
    if not isinstance(items, list):
        return None
    by_stem = {}
    for it in items:
        if isinstance(it, dict) and "image" in it:
            by_stem[Path(str(it["image"])).stem] = f"{it.get('scenario')}:{it.get('seed')}"
    keys = [by_stem.get(img.stem) for img, _ in pairs]
    return None if any(k is None for k in keys) else keys


# --------------------------------------------------------------------------- decoders


def read_rgb(path: Path) -> np.ndarray:
    """Image file -> uint8 (H, W, 3) RGB."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"cannot read image {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class IndexMaskDecoder:
    """Label PNG holding class indices (the simulator's layout) -> uint8 (H, W)."""

    def __call__(self, path: Path) -> np.ndarray:
        lbl = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if lbl is None:
            raise DatasetError(f"cannot read label image {path}")
        if lbl.ndim == 3:
            raise DatasetError(f"label image {path} has {lbl.shape[2]} channels; expected one (class index)")
        if lbl.dtype != np.uint8:
            raise DatasetError(f"label image {path} is {lbl.dtype}; expected uint8 class indices")
        bad = (lbl >= NUM_CLASSES) & (lbl != IGNORE_INDEX)
        if bad.any():
            raise DatasetError(
                f"label image {path} has values {sorted(np.unique(lbl[bad]).tolist())[:8]} outside 0..{NUM_CLASSES - 1} / {IGNORE_INDEX}"
            )
        return lbl

    def summary(self) -> dict[str, Any]:
        return {"labels": "class-index PNG"}


def read_class_dict(path: Path) -> list[tuple[str, tuple[int, int, int]]]:
    """``class_dict.csv`` (name,r,g,b with a header row) -> [(name, (r, g, b))] in file order."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"class_dict file not found: {path}")
    rows: list[tuple[str, tuple[int, int, int]]] = []
    with path.open(newline="", encoding="utf-8-sig") as f:
        reader = csv.reader(f)
        header = [h.strip().lower() for h in next(reader, [])]
        try:
            cols = [header.index(k) for k in ("name", "r", "g", "b")]
        except ValueError as e:
            raise DatasetError(f"{path}: header must have name,r,g,b columns, got {header}") from e
        for lineno, row in enumerate(reader, start=2):
            if not row or not "".join(row).strip():
                continue
            try:
                name = row[cols[0]].strip()
                rgb = tuple(int(row[c].strip()) for c in cols[1:])
            except (IndexError, ValueError) as e:
                raise DatasetError(f"{path}:{lineno}: bad row {row}") from e
            if not all(0 <= v <= 255 for v in rgb):
                raise DatasetError(f"{path}:{lineno}: colour {rgb} outside 0..255")
            rows.append((name, rgb))  # type: ignore[arg-type]
    if not rows:
        raise DatasetError(f"{path}: no classes")
    return rows


def read_class_map(path: Path) -> dict[str, str]:
    """Class-map file (TOML or CSV) -> {dataset class name: our class name or 'ignore'}."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"class map file not found: {path}")
    mapping: dict[str, str] = {}
    if path.suffix.lower() == ".toml":
        with path.open("rb") as f:
            try:
                data = tomllib.load(f)
            except tomllib.TOMLDecodeError as e:
                raise DatasetError(f"{path}: invalid TOML: {e}") from e
        table = data.get("map", data)
        for k, v in table.items():
            if not isinstance(v, str):
                raise DatasetError(f"{path}: value of {k!r} must be a class name string, got {v!r}")
            mapping[str(k).strip()] = v.strip()
    else:
        with path.open(newline="", encoding="utf-8-sig") as f:
            for lineno, row in enumerate(csv.reader(f), start=1):
                if not row or row[0].strip().startswith("#"):
                    continue
                if len(row) < 2:
                    raise DatasetError(f"{path}:{lineno}: need 'dataset_class,our_class', got {row}")
                src, dst = row[0].strip(), row[1].strip()
                if lineno == 1 and dst not in CLASS_INDEX and dst.lower() != "ignore":
                    continue  # header row
                mapping[src] = dst
    for src, dst in mapping.items():
        if dst not in CLASS_INDEX and dst.lower() != "ignore":
            raise DatasetError(
                f"{path}: {src!r} maps to {dst!r}, which is none of {list(CLASS_NAMES)} or 'ignore'"
            )
    return mapping


class ColourMaskDecoder:
    """RGB colour-coded mask -> uint8 (H, W) of our class indices, through class_dict + class map.

    class_dict: [(dataset class name, (r, g, b))]. class_map: {dataset name: our name | 'ignore'}.
    unmapped: what dataset classes absent from the map become: 'void' or 'ignore'.
    """

    def __init__(
        self,
        class_dict: Sequence[tuple[str, tuple[int, int, int]]],
        class_map: dict[str, str],
        unmapped: str = "void",
    ):
        if unmapped not in ("void", "ignore"):
            raise DatasetError(f"unmapped must be 'void' or 'ignore', got {unmapped!r}")
        names = {n for n, _ in class_dict}
        extra = sorted(set(class_map) - names)
        if extra:
            raise DatasetError(f"class map names {extra} are not in the class_dict ({sorted(names)})")
        keys, values, self.table = [], [], {}
        for name, (r, g, b) in class_dict:
            dst = class_map.get(name, unmapped)
            idx = IGNORE_INDEX if dst.lower() == "ignore" else CLASS_INDEX[dst]
            key = (r << 16) | (g << 8) | b
            if key in keys:
                raise DatasetError(f"class_dict colour {(r, g, b)} used twice (at {name!r})")
            keys.append(key)
            values.append(idx)
            self.table[name] = CLASS_NAMES[idx] if idx != IGNORE_INDEX else "ignore"
        unmapped_names = sorted(names - set(class_map))
        if unmapped_names:
            logger.info("dataset classes without a class-map entry -> %s: %s", unmapped, unmapped_names)
        order = np.argsort(keys)
        self._keys = np.asarray(keys, np.int64)[order]
        self._values = np.asarray(values, np.uint8)[order]

    def decode(self, mask_rgb: np.ndarray) -> np.ndarray:
        """mask_rgb uint8 (H, W, 3) RGB -> labels uint8 (H, W); unknown colours -> IGNORE_INDEX."""
        m = mask_rgb.astype(np.int64)
        key = (m[..., 0] << 16) | (m[..., 1] << 8) | m[..., 2]
        pos = np.clip(np.searchsorted(self._keys, key), 0, len(self._keys) - 1)
        hit = self._keys[pos] == key
        return np.where(hit, self._values[pos], np.uint8(IGNORE_INDEX)).astype(np.uint8)

    def __call__(self, path: Path) -> np.ndarray:
        return self.decode(read_rgb(path))

    def summary(self) -> dict[str, Any]:
        return {"labels": "colour-coded RGB mask", "class_map": dict(self.table)}


# --------------------------------------------------------------------------- augmentation


@dataclass
class AugmentConfig:
    """Training augmentation (paper section 4.1). Colour values are on the 0..255 scale."""

    enabled: bool = True
    scale_min: float = 0.5
    scale_max: float = 2.0
    hflip: bool = True
    channel_noise_std: float = 8.0  # per-channel additive offset, sigma
    pixel_noise_std: float = 3.0  # per-pixel Gaussian noise, sigma
    brightness: float = 0.25  # multiplicative factor in [1 - b, 1 + b]

    def __post_init__(self) -> None:
        if not 0 < self.scale_min <= self.scale_max:
            raise ValueError(
                f"augment: need 0 < scale_min <= scale_max, got {self.scale_min}, {self.scale_max}"
            )
        if self.channel_noise_std < 0 or self.pixel_noise_std < 0 or not 0 <= self.brightness < 1:
            raise ValueError("augment: noise sigmas must be >= 0 and brightness in [0, 1)")


def resize_to(
    image: np.ndarray, label: np.ndarray, size_hw: tuple[int, int], area: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Resize image and label (nearest) to size_hw = (h, w).

    The image is resized bilinearly, as the segmenter does at run time (cv2 INTER_LINEAR),
    so training views look like run-time inputs; ``area`` uses INTER_AREA (for the one-off
    shrink of very large source images when they are loaded).
    """
    h, w = size_hw
    if image.shape[:2] == (h, w):
        return image, label
    image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if area else cv2.INTER_LINEAR)
    label = cv2.resize(label, (w, h), interpolation=cv2.INTER_NEAREST)
    return image, label


def augment_pair(
    image: np.ndarray,
    label: np.ndarray,
    crop_hw: tuple[int, int],
    cfg: AugmentConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """One random training view: image uint8 (h, w, 3), label uint8 (h, w) at crop_hw."""
    ch, cw = crop_hw
    # random resize, relative to the run-time view (whole image -> crop size)
    s = float(np.exp(rng.uniform(np.log(cfg.scale_min), np.log(cfg.scale_max))))
    th, tw = max(1, int(round(ch * s))), max(1, int(round(cw * s)))
    image, label = resize_to(image, label, (th, tw))
    # pad (ignore) where smaller than the crop, then a random crop = translation
    ph, pw = max(0, ch - th), max(0, cw - tw)
    if ph or pw:
        top, left = int(rng.integers(0, ph + 1)), int(rng.integers(0, pw + 1))
        image = cv2.copyMakeBorder(
            image, top, ph - top, left, pw - left, cv2.BORDER_CONSTANT, value=(124, 116, 104)
        )
        label = cv2.copyMakeBorder(
            label, top, ph - top, left, pw - left, cv2.BORDER_CONSTANT, value=IGNORE_INDEX
        )
    y0 = int(rng.integers(0, image.shape[0] - ch + 1))
    x0 = int(rng.integers(0, image.shape[1] - cw + 1))
    image, label = image[y0 : y0 + ch, x0 : x0 + cw], label[y0 : y0 + ch, x0 : x0 + cw]
    if cfg.hflip and rng.random() < 0.5:
        image, label = image[:, ::-1], label[:, ::-1]
    # brightness and colour-channel noise
    img = image.astype(np.float32) * float(rng.uniform(1 - cfg.brightness, 1 + cfg.brightness))
    if cfg.channel_noise_std > 0:
        img += rng.normal(0.0, cfg.channel_noise_std, size=3).astype(np.float32)
    if cfg.pixel_noise_std > 0:
        img += rng.normal(0.0, cfg.pixel_noise_std, size=img.shape).astype(np.float32)
    image = np.clip(img, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(image), np.ascontiguousarray(label)


# --------------------------------------------------------------------------- torch dataset


class SegmentationDataset(Dataset):
    """(image, mask) pairs -> (x float32 (3, h, w) normalised, y int64 (h, w)) at crop_hw = (h, w).

    decoder: mask path -> uint8 (H, W) class indices. augment: None for validation (whole
    image resized to crop_hw). void_as_ignore: void pixels are excluded from loss and metrics.
    cache: keep decoded pairs (pre-shrunk to scale_max x crop) in memory.
    """

    def __init__(
        self,
        pairs: Sequence[tuple[Path, Path]],
        decoder,
        crop_hw: tuple[int, int],
        mean: Sequence[float],
        std: Sequence[float],
        augment: AugmentConfig | None = None,
        void_as_ignore: bool = False,
        cache: bool = False,
        seed: int = 0,
    ):
        if not pairs:
            raise DatasetError("dataset is empty")
        self.pairs = list(pairs)
        self.decoder = decoder
        self.crop_hw = (int(crop_hw[0]), int(crop_hw[1]))
        self.augment = augment if augment is not None and augment.enabled else None
        self.void_as_ignore = void_as_ignore
        self._mean = np.asarray(mean, np.float32) * 255.0
        self._inv_std = 1.0 / (np.asarray(std, np.float32) * 255.0)
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] | None = {} if cache else None
        self.seed = seed
        self._calls = 0

    def __len__(self) -> int:
        return len(self.pairs)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Decoded pair i: image uint8 (H, W, 3), label uint8 (H, W), shrunk to at most the largest view."""
        if self._cache is not None and i in self._cache:
            return self._cache[i]
        img_path, mask_path = self.pairs[i]
        image, label = read_rgb(img_path), self.decoder(mask_path)
        if image.shape[:2] != label.shape[:2]:
            raise DatasetError(
                f"{img_path} is {image.shape[:2]} but its mask {mask_path} is {label.shape[:2]}"
            )
        if self.void_as_ignore:
            label = np.where(label == VOID, np.uint8(IGNORE_INDEX), label)
        smax = self.augment.scale_max if self.augment else 1.0
        lim_h, lim_w = int(np.ceil(self.crop_hw[0] * smax)), int(np.ceil(self.crop_hw[1] * smax))
        if image.shape[0] > lim_h and image.shape[1] > lim_w:  # shrink large sources once, never enlarge
            image, label = resize_to(image, label, (lim_h, lim_w), area=True)
        if self._cache is not None:
            self._cache[i] = (image, label)
        return image, label

    def view(self, i: int, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Sample i as uint8 image (h, w, 3) and label (h, w): augmented if training, else resized."""
        image, label = self.load(i)
        if self.augment is None:
            return resize_to(image, label, self.crop_hw)
        if rng is None:
            info = torch.utils.data.get_worker_info()
            wid = info.id if info is not None else 0
            self._calls += 1
            rng = np.random.default_rng([self.seed, wid, i, self._calls, torch.initial_seed() % (2**31)])
        return augment_pair(image, label, self.crop_hw, self.augment, rng)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        image, label = self.view(i)
        x = ((image.astype(np.float32) - self._mean) * self._inv_std).transpose(2, 0, 1)
        return torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(label.astype(np.int64))


# --------------------------------------------------------------------------- dataset specs


def sim_dataset_pairs(root: Path) -> tuple[list[tuple[Path, Path]], dict[str, Any]]:
    """Pairs and meta.json content (or {}) of a simulator dataset folder."""
    root = Path(root)
    pairs = pair_files(root / "images", root / "labels")
    meta: dict[str, Any] = {}
    meta_path = root / "meta.json"
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{meta_path}: invalid JSON: {e}") from e
    else:
        logger.warning("%s has no meta.json", root)
    digest = meta.get("class_table_digest")
    if digest is not None and digest != class_table_digest():
        raise DatasetError(
            f"{root}: dataset class table digest {digest} differs from shared_schema's {class_table_digest()} "
            f"(dataset classes {meta.get('classes')}); re-render it or map it as a colour dataset"
        )
    return pairs, meta


def summarize_meta(meta: dict[str, Any], max_items: int = 24) -> dict[str, Any]:
    """A compact copy of a meta.json for model cards: scalars and short lists kept."""
    out: dict[str, Any] = {}
    for k, v in list(meta.items())[:max_items]:
        if isinstance(v, (str, int, float, bool)) or v is None:
            out[k] = v
        elif isinstance(v, (list, dict)) and len(json.dumps(v)) <= 400:
            out[k] = v
        else:
            out[k] = f"<{type(v).__name__} of {len(v)}>"
    return out


# --------------------------------------------------------------------------- synthetic data


def write_synthetic_sim_dataset(root: Path, n: int, size_hw: tuple[int, int], seed: int = 0) -> Path:
    """Write a tiny simulator-layout dataset (for tests and timing runs): class-coloured
    rectangles and discs on a background class, with noise. Returns root.

    The colour of each class is shared_schema's preview colour, so a model can learn it.
    """
    from shared_schema.classes import CLASSES

    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "labels").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    h, w = size_hw
    for k in range(n):
        label = np.full((h, w), int(rng.integers(1, NUM_CLASSES)), np.uint8)
        for _ in range(int(rng.integers(2, 6))):
            cls = int(rng.integers(0, NUM_CLASSES))
            y0, x0 = int(rng.integers(0, h)), int(rng.integers(0, w))
            if rng.random() < 0.5:
                y1, x1 = (
                    min(h, y0 + int(rng.integers(h // 8, h // 2))),
                    min(w, x0 + int(rng.integers(w // 8, w // 2))),
                )
                label[y0:y1, x0:x1] = cls
            else:
                cv2.circle(label, (x0, y0), int(rng.integers(min(h, w) // 10, min(h, w) // 4)), cls, -1)
        lut = np.array([c.rgb for c in CLASSES], np.float32)
        image = lut[label] + rng.normal(0, 12, size=(h, w, 3))
        image = np.clip(image, 0, 255).astype(np.uint8)
        cv2.imwrite(str(root / "images" / f"{k:05d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "labels" / f"{k:05d}.png"), label)
    (root / "meta.json").write_text(
        json.dumps(
            {"generator": "write_synthetic_sim_dataset", "count": n, "size_hw": list(size_hw), "seed": seed}
        )
    )
    return root
