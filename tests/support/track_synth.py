"""Synthetic tracking sequences with known truth: a textured patch moving over a textured background.

``make_frames`` returns frames, boxes and masks in memory; ``write_sequence`` writes the
simulator's tracking layout (``seq/img/0001.png``, ``seq/groundtruth_rect.txt`` with
``x,y,w,h`` per line, ``seq/masks/0001.png``) so the dataset, training and evaluation code
can read it like real data.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def texture(h: int, w: int, rng: np.random.Generator, scale: int = 8, contrast: float = 1.0) -> np.ndarray:
    """Smooth random colour texture, uint8 (h, w, 3)."""
    small = rng.uniform(0, 255, (max(2, h // scale), max(2, w // scale), 3)).astype(np.float32)
    big = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    fine = rng.normal(0, 12, (h, w, 3)).astype(np.float32)
    img = 128 + contrast * (big - 128) + fine
    return np.clip(img, 0, 255).astype(np.uint8)


def make_target(th: int, tw: int, rng: np.random.Generator) -> np.ndarray:
    """A distinctive target patch: a bright checker over its own texture, uint8 (th, tw, 3)."""
    patch = texture(th, tw, rng, scale=4, contrast=1.5)
    yy, xx = np.mgrid[0:th, 0:tw]
    checker = ((yy // max(2, th // 4) + xx // max(2, tw // 4)) % 2).astype(bool)
    patch[checker] = (0.4 * patch[checker] + 0.6 * np.array([240, 60, 40])).astype(np.uint8)
    return patch


def path_centres(n: int, start_xy: tuple[float, float], velocity_xy: tuple[float, float], wobble_px: float = 0.0) -> np.ndarray:
    """Target centres (n, 2) float: straight line plus an optional sinusoidal wobble."""
    t = np.arange(n, dtype=np.float64)
    cx = start_xy[0] + velocity_xy[0] * t + wobble_px * np.sin(t / 5.0)
    cy = start_xy[1] + velocity_xy[1] * t + wobble_px * np.cos(t / 7.0)
    return np.stack([cx, cy], 1)


def make_frames(n: int = 30, size_hw: tuple[int, int] = (240, 320), target_hw: tuple[int, int] = (40, 48),
                start_xy: tuple[float, float] = (100.0, 110.0), velocity_xy: tuple[float, float] = (3.0, 1.5),
                seed: int = 0, present: np.ndarray | None = None, wobble_px: float = 0.0, background: np.ndarray | None = None,
                noise_std: float = 3.0):
    """Frames uint8 (n, H, W, 3) RGB, boxes float (n, 4) x, y, w, h (NaN where absent), masks uint8 (n, H, W) {0, 1}.

    The target (integer-placed, so the truth is exact to a pixel) is drawn where ``present[k]`` (default all).
    """
    rng = np.random.default_rng(seed)
    h, w = size_hw
    th, tw = target_hw
    bg = texture(h, w, rng) if background is None else background
    patch = make_target(th, tw, rng)
    centres = path_centres(n, start_xy, velocity_xy, wobble_px)
    present = np.ones(n, bool) if present is None else np.asarray(present, bool)
    frames = np.empty((n, h, w, 3), np.uint8)
    boxes = np.full((n, 4), np.nan)
    masks = np.zeros((n, h, w), np.uint8)
    for k in range(n):
        img = bg.copy()
        if present[k]:
            x0, y0 = int(round(centres[k, 0] - tw / 2)), int(round(centres[k, 1] - th / 2))
            xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + tw, w), min(y0 + th, h)
            if xb > xa and yb > ya:
                img[ya:yb, xa:xb] = patch[ya - y0 : yb - y0, xa - x0 : xb - x0]
                masks[k, ya:yb, xa:xb] = 1
                boxes[k] = (x0, y0, tw, th)
        if noise_std > 0:
            img = np.clip(img.astype(np.float32) + rng.normal(0, noise_std, img.shape), 0, 255).astype(np.uint8)
        frames[k] = img
    return frames, boxes, masks


def write_sequence(root: Path, name: str, frames: np.ndarray, boxes: np.ndarray, masks: np.ndarray | None = None) -> Path:
    """Write a sequence in the simulator / OTB layout; absent frames get a ``0,0,0,0`` line. Returns the folder."""
    seq = Path(root) / name
    (seq / "img").mkdir(parents=True, exist_ok=True)
    if masks is not None:
        (seq / "masks").mkdir(exist_ok=True)
    lines = []
    for k, img in enumerate(frames):
        cv2.imwrite(str(seq / "img" / f"{k + 1:04d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        if masks is not None:
            cv2.imwrite(str(seq / "masks" / f"{k + 1:04d}.png"), masks[k] * 255)
        b = boxes[k]
        lines.append("0,0,0,0" if not np.all(np.isfinite(b)) else ",".join(f"{v:g}" for v in b))
    (seq / "groundtruth_rect.txt").write_text("\n".join(lines) + "\n")
    return seq


def make_dataset(root: Path, n_seq: int = 3, n_frames: int = 12, size_hw: tuple[int, int] = (200, 260), seed: int = 0) -> Path:
    """A small tracking dataset of n_seq sequences with different targets, speeds and sizes."""
    rng = np.random.default_rng(seed)
    for s in range(n_seq):
        th, tw = int(rng.integers(28, 56)), int(rng.integers(28, 56))
        start = (float(rng.uniform(60, size_hw[1] - 60)), float(rng.uniform(60, size_hw[0] - 60)))
        vel = (float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3)))
        f, b, m = make_frames(n_frames, size_hw, (th, tw), start, vel, seed=seed * 100 + s)
        write_sequence(root, f"seq_{s + 1:03d}", f, b, m)
    return Path(root)
