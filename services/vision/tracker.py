"""Tracking core of the vision service: a SiamMask-like Siamese tracker run with onnxruntime.

The tracker follows one landing area chosen by a request (``flight/track_request`` -> the
service calls :meth:`SiamTracker.init` with the frame and a box); it never picks a target by
itself. Per frame, :meth:`SiamTracker.track` returns a :class:`TrackResult`: the state
(``TRACKING`` / ``LOST``, ``IDLE`` before any init), a score, the axis-aligned box, the
rotated rectangle fitted to the mask (``cv2.minAreaRect`` of the largest contour), the mask
outline as a polygon and the servo quantity (target centre minus image centre, pixels, and
metres on the ground for a nadir camera when altitude and intrinsics are given:
``dx_m = dx_px * altitude / fx``).

Steps of one tracking frame (:meth:`SiamTracker._track_step`):

1. crop a square search window around the last centre (side ``s_x = s_z * 255/127`` with
   ``s_z = sqrt((w + p)(h + p))``, ``p = context_amount * (w + h)``), resized to 255 px;
2. run the search branch with the template kernel stored at init: score map (sigmoid of the
   logits, 25 x 25), box distances (l, t, r, b) per cell, a mask per cell;
3. pick the cell with the best score after a scale/aspect-change penalty and a cosine
   window (SiamRPN / SiamMask's test-time rules), move the target there and smooth its size;
4. warp that cell's mask into the image, threshold, take the largest contour, its
   ``minAreaRect`` and its simplified outline;
5. state: a raw score under ``lost_score``, or (class check, when ``track`` is given the
   segmentation's labels of the frame and init a class) a box holding less than
   ``min_class_fraction`` of the target's class, holds the last position and marks the frame
   not confident; ``lost_frames`` low-score frames in a row, ``class_lost_checks`` labelled
   frames of the wrong class in a row, or the box leaving the image (visible fraction under
   ``min_visible_fraction``), give ``LOST``: no box is published. The class check is there
   because the score alone does not drop when the target is gone (the shipped model scored
   ~0.97 on plain grass after a paved pad left the view).

While ``LOST`` the tracker keeps its template (the same area) and tries to re-acquire it
(:meth:`SiamTracker._reacquire`): from the segmentation candidates given to ``track`` (same
class, plausible size ratio and position, and an appearance check: the peak of the template's
cross-correlation on a crop around the candidate), else, optionally, from the score at the
last position. A frame that re-acquires says so (``reacquired=True``).

Coordinates: image pixels, x right, y down, origin at the top-left corner of the top-left
pixel (pixel (i, j) covers [i, i+1) x [j, j+1)); boxes are (x, y, w, h) in that frame; the
image centre is (W/2, H/2), or the principal point (cx, cy) when intrinsics K are given.

Backends (``TrackerConfig.backend``): ``onnx`` (the exported template and search branches,
see ``tools/train/track_export.py``; metadata checked at load, a mismatch raises
:class:`ModelContractError`) and ``correlation`` (normalised cross-correlation of the
template's centre on the search crop, no model: a deterministic stand-in with the same
geometry, used to test the tracker logic and as a fallback).

This module does no I/O beyond loading model files; onnxruntime is imported only when an
ONNX backend is built.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from services.vision.segmenter import InvalidFrameError, ModelContractError, ModelLoadError, resolve_providers

logger = logging.getLogger(__name__)

__all__ = [
    "IDLE", "LOST", "TRACKING", "CorrelationBackend", "InvalidFrameError", "ModelContractError", "OnnxBackend",
    "SiamTracker", "TrackResult", "TrackerConfig", "TrackerContract", "TrackerInputError", "crop_square",
    "context_side", "grid_points",
]

TRACKING, LOST, IDLE = "TRACKING", "LOST", "IDLE"
CONTRACT_VERSION = 1
ARCHITECTURE = "siammask"
BRANCH_TEMPLATE, BRANCH_SEARCH = "template", "search"
INPUT_UINT8_NHWC = "uint8_nhwc_rgb"
BOX_FORMAT = "ltrb_search_px"  # distances from the cell to the box edges, search-crop pixels
CLS_FORMAT = "logit"
MASK_FORMAT = "logit_rows"  # (1, M*M, R, R): an M x M mask (row-major) per cell over the RoW window


class TrackerInputError(ValueError):
    """A box, frame or argument the tracker cannot use (NaN, empty, out of the image, ...)."""


# --------------------------------------------------------------------------- geometry


def context_side(w: float, h: float, context_amount: float = 0.5) -> float:
    """Side (px) of the square context window around a w x h target: sqrt((w + p)(h + p)), p = c (w + h)."""
    p = context_amount * (w + h)
    return math.sqrt((w + p) * (h + p))


def grid_points(score_size: int, stride: int, search_size: int) -> np.ndarray:
    """Search-crop pixel coordinate of each response cell (same for columns / x and rows / y): (R,) float64."""
    return search_size / 2.0 + (np.arange(score_size, dtype=np.float64) - (score_size - 1) / 2.0) * stride


def crop_affine(center_xy: Sequence[float], side_px: float, out_size: int) -> np.ndarray:
    """The 2x3 affine (for cv2.warpAffine with WARP_INVERSE_MAP) from crop pixel indices to image pixel indices.

    The crop is a square of side_px image pixels centred on center_xy (continuous image coordinates),
    resampled to out_size x out_size.
    """
    s = side_px / out_size
    cx, cy = float(center_xy[0]), float(center_xy[1])
    return np.array([[s, 0.0, cx + (0.5 - out_size / 2.0) * s - 0.5], [0.0, s, cy + (0.5 - out_size / 2.0) * s - 0.5]])


def crop_square(image: np.ndarray, center_xy: Sequence[float], side_px: float, out_size: int,
                pad_value: Sequence[float] | float | None = None, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """A square crop of an image resampled to out_size x out_size; outside the image: pad_value.

    image: (H, W, C) or (H, W), any dtype cv2 takes. center_xy: (x, y) continuous image px.
    side_px: crop side in image px. pad_value: per-channel fill (default: the image mean, SiamFC style).
    Returns (out_size, out_size[, C]) of the image's dtype.
    """
    if pad_value is None:
        pad_value = cv2.mean(image)[: image.shape[2] if image.ndim == 3 else 1]
    if np.isscalar(pad_value):
        pad_value = (float(pad_value),) * 4
    m = crop_affine(center_xy, side_px, out_size)
    return cv2.warpAffine(image, m, (out_size, out_size), flags=interpolation | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=tuple(float(v) for v in pad_value))


def iou_xywh(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes a, b float (N, 4) x y w h; NaN rows of a (no prediction) give 0. Returns (N,)."""
    a, b = np.asarray(a, np.float64).reshape(-1, 4), np.asarray(b, np.float64).reshape(-1, 4)
    ax2, ay2, bx2, by2 = a[:, 0] + a[:, 2], a[:, 1] + a[:, 3], b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]
    iw = np.clip(np.minimum(ax2, bx2) - np.maximum(a[:, 0], b[:, 0]), 0, None)
    ih = np.clip(np.minimum(ay2, by2) - np.maximum(a[:, 1], b[:, 1]), 0, None)
    inter = iw * ih
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return np.nan_to_num(iou, nan=0.0)


def box_visible_fraction(bbox_xywh: Sequence[float], width: int, height: int) -> float:
    """Fraction of a box's area that lies inside a width x height image."""
    x, y, w, h = bbox_xywh
    iw = max(0.0, min(x + w, width) - max(x, 0.0))
    ih = max(0.0, min(y + h, height) - max(y, 0.0))
    return (iw * ih) / max(w * h, 1e-9)


def check_frame(image: Any) -> np.ndarray:
    """Validate an RGB frame: uint8 (H, W, 3), H and W >= 8."""
    if not isinstance(image, np.ndarray):
        raise InvalidFrameError(f"frame must be a numpy array, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise InvalidFrameError(f"frame must be (H, W, 3) RGB, got shape {image.shape}")
    if image.dtype != np.uint8:
        raise InvalidFrameError(f"frame must be uint8, got {image.dtype}")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise InvalidFrameError(f"frame too small: shape {image.shape}")
    return image


def check_bbox(bbox_xywh: Any, width: int, height: int, min_size_px: float = 2.0) -> tuple[float, float, float, float]:
    """A finite (x, y, w, h) with w, h >= min_size_px that overlaps the image; else TrackerInputError."""
    try:
        x, y, w, h = (float(v) for v in bbox_xywh)
    except (TypeError, ValueError) as e:
        raise TrackerInputError(f"bbox must be 4 numbers (x, y, w, h), got {bbox_xywh!r}") from e
    if not all(math.isfinite(v) for v in (x, y, w, h)):
        raise TrackerInputError(f"bbox has non-finite values: {(x, y, w, h)}")
    if w < min_size_px or h < min_size_px:
        raise TrackerInputError(f"bbox {(x, y, w, h)} smaller than {min_size_px} px")
    if box_visible_fraction((x, y, w, h), width, height) <= 0.0:
        raise TrackerInputError(f"bbox {(x, y, w, h)} lies outside the {width}x{height} image")
    return x, y, w, h


# --------------------------------------------------------------------------- model contract


@dataclass(frozen=True)
class TrackerContract:
    """What one exported branch promises; stored as string ``metadata_props`` in its ONNX file.

    Geometry: template_size / search_size (px, square crops), stride (px per response cell),
    score_size R (cells), mask_size M (a per-cell M x M mask over a row_size-px RoW window),
    kernel_shape (C, h, w) of the template features. mean / std: RGB on [0, 1] values, applied
    inside the graph to uint8 NHWC input. pair_id: shared by the two branches of one export.
    """

    branch: str
    template_size: int
    search_size: int
    stride: int
    score_size: int
    mask_size: int
    row_size: int
    kernel_shape: tuple[int, int, int]
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    pair_id: str
    input_format: str = INPUT_UINT8_NHWC
    box_format: str = BOX_FORMAT
    cls_format: str = CLS_FORMAT
    mask_format: str = MASK_FORMAT
    model_version: str = "unversioned"
    architecture: str = ARCHITECTURE
    backbone: str = "unknown"
    opset: int = 0
    metrics: dict[str, Any] = field(default_factory=dict)
    training_data: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, str] = field(default_factory=dict)

    _INT_KEYS = ("template_size", "search_size", "stride", "score_size", "mask_size", "row_size")
    _STR_KEYS = ("branch", "pair_id", "input_format", "box_format", "cls_format", "mask_format", "model_version",
                 "architecture", "backbone")
    _JSON_KEYS = ("kernel_shape", "mean", "std", "metrics", "training_data")

    def to_metadata(self) -> dict[str, str]:
        meta = {"contract_version": str(CONTRACT_VERSION), "opset": str(self.opset)}
        for k in self._INT_KEYS:
            meta[k] = str(getattr(self, k))
        for k in self._STR_KEYS:
            meta[k] = str(getattr(self, k))
        for k in self._JSON_KEYS:
            v = getattr(self, k)
            meta[k] = json.dumps(list(v) if isinstance(v, tuple) else v, sort_keys=True)
        for k, v in self.extra.items():
            meta.setdefault(k, str(v))
        return meta

    @classmethod
    def from_metadata(cls, meta: Mapping[str, str], source: str = "model") -> TrackerContract:
        """Parse and validate; raises ModelContractError naming the bad or missing key."""
        required = ("contract_version", "architecture", "branch", "pair_id", "kernel_shape", "mean", "std", *cls._INT_KEYS)
        missing = [k for k in required if k not in meta]
        if missing:
            raise ModelContractError(f"{source}: metadata lacks {missing}; is this a tracker branch exported by "
                                     "tools/train/track_export.py?")
        if meta["architecture"] != ARCHITECTURE:
            raise ModelContractError(f"{source}: architecture {meta['architecture']!r}, this tracker runs {ARCHITECTURE!r}")
        try:
            version = int(meta["contract_version"])
            ints = {k: int(meta[k]) for k in cls._INT_KEYS}
        except ValueError as e:
            raise ModelContractError(f"{source}: a geometry key is not an integer: {e}") from e
        if version != CONTRACT_VERSION:
            raise ModelContractError(f"{source}: tracker contract version {version}, this software reads {CONTRACT_VERSION}")
        if any(v <= 0 for v in ints.values()):
            raise ModelContractError(f"{source}: geometry must be positive, got {ints}")

        def _json(key: str, default: Any = None) -> Any:
            if key not in meta:
                return default
            try:
                return json.loads(meta[key])
            except json.JSONDecodeError as e:
                raise ModelContractError(f"{source}: metadata {key!r} is not valid JSON: {meta[key]!r}") from e

        ks, mean, std = _json("kernel_shape"), _json("mean"), _json("std")
        if not (isinstance(ks, list) and len(ks) == 3 and all(isinstance(v, int) and v > 0 for v in ks)):
            raise ModelContractError(f"{source}: kernel_shape must be [C, h, w] positive ints, got {ks!r}")
        for key, val in (("mean", mean), ("std", std)):
            if not (isinstance(val, list) and len(val) == 3 and all(isinstance(v, (int, float)) for v in val)):
                raise ModelContractError(f"{source}: {key} must be 3 numbers, got {val!r}")
        if any(s <= 0 for s in std):
            raise ModelContractError(f"{source}: std must be positive, got {std!r}")
        branch = meta["branch"]
        if branch not in (BRANCH_TEMPLATE, BRANCH_SEARCH):
            raise ModelContractError(f"{source}: branch {branch!r} is neither {BRANCH_TEMPLATE!r} nor {BRANCH_SEARCH!r}")
        for key, want in (("input_format", INPUT_UINT8_NHWC), ("box_format", BOX_FORMAT), ("cls_format", CLS_FORMAT),
                          ("mask_format", MASK_FORMAT)):
            if meta.get(key, want) != want:
                raise ModelContractError(f"{source}: {key} {meta[key]!r}, this tracker reads {want!r}")
        known = set(required) | set(cls._STR_KEYS) | set(cls._JSON_KEYS) | {"opset"}
        return cls(
            branch=branch, **ints, kernel_shape=tuple(ks), mean=tuple(float(v) for v in mean), std=tuple(float(v) for v in std),
            pair_id=str(meta["pair_id"]), model_version=meta.get("model_version", "unversioned"),
            backbone=meta.get("backbone", "unknown"), opset=int(meta.get("opset", "0") or 0),
            metrics=_json("metrics", {}) or {}, training_data=_json("training_data", {}) or {},
            extra={k: v for k, v in meta.items() if k not in known},
        )

    def geometry(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in (*self._INT_KEYS, "kernel_shape", "mean", "std")}


# --------------------------------------------------------------------------- backends


class Backend(Protocol):
    """Template and search branches with the response-grid geometry they produce."""

    template_size: int
    search_size: int
    stride: int
    score_size: int
    mask_size: int
    row_size: int

    def template(self, crop: np.ndarray, target_wh: tuple[float, float] | None = None) -> Any:
        """crop uint8 (T, T, 3) RGB, target centred, of size target_wh (crop px) -> an opaque template kernel."""

    def search(self, crop: np.ndarray, kernel: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """crop uint8 (S, S, 3) RGB -> score float (R, R) in [0, 1], box float (4, R, R) ltrb search-crop px,
        mask logits float (M*M, R, R) or None."""


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # stable for large |x|


class OnnxBackend:
    """The exported template and search branches in onnxruntime.

    template_model / search_model: ONNX files from tools/train/track_export.py.
    providers: onnxruntime execution providers, best first (filtered by what is installed; CPU last).
    expect_template_size / expect_search_size: crop sizes this software is configured for; a model
    with other sizes is refused (ModelContractError).
    """

    def __init__(self, template_model: str | Path, search_model: str | Path,
                 providers: Sequence[Any] = ("CPUExecutionProvider",), intra_op_threads: int = 1, inter_op_threads: int = 1,
                 expect_template_size: int | None = 127, expect_search_size: int | None = 255):
        try:
            import onnxruntime as ort
        except ImportError as e:  # pragma: no cover - depends on the install
            raise ImportError("the ONNX tracker needs onnxruntime: pip install 'lars-uav[vision]'") from e
        chosen = resolve_providers(list(providers), ort.get_available_providers())
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(intra_op_threads)
        opts.inter_op_num_threads = int(inter_op_threads)
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sessions, contracts = [], []
        for path, branch in ((Path(template_model), BRANCH_TEMPLATE), (Path(search_model), BRANCH_SEARCH)):
            if not path.is_file():
                raise FileNotFoundError(f"tracker {branch} model not found: {path} (export with tools/train/track_export.py)")
            try:
                sess = ort.InferenceSession(str(path), sess_options=opts, providers=chosen)
            except Exception as e:  # onnxruntime raises its own exception types
                raise ModelLoadError(f"onnxruntime could not load {path}: {e}") from e
            c = TrackerContract.from_metadata(dict(sess.get_modelmeta().custom_metadata_map), source=str(path))
            if c.branch != branch:
                raise ModelContractError(f"{path}: is the {c.branch!r} branch, expected the {branch!r} branch")
            sessions.append(sess)
            contracts.append(c)
        tc, sc = contracts
        if tc.pair_id != sc.pair_id or tc.geometry() != sc.geometry():
            raise ModelContractError(f"{template_model} and {search_model} are not from the same export: pair_id "
                                     f"{tc.pair_id} vs {sc.pair_id}, geometry {tc.geometry()} vs {sc.geometry()}")
        for name, want, have in (("template_size", expect_template_size, tc.template_size),
                                 ("search_size", expect_search_size, tc.search_size)):
            if want is not None and want != have:
                raise ModelContractError(f"{search_model}: model {name} is {have} px, the tracker is configured for {want} px")
        self._t_sess, self._s_sess = sessions
        self.contract = sc
        self._check_graph()
        for k in ("template_size", "search_size", "stride", "score_size", "mask_size", "row_size"):
            setattr(self, k, getattr(sc, k))
        self.providers = list(self._s_sess.get_providers())
        logger.info("tracker model %s (%s, pair %s) on %s", sc.model_version, sc.backbone, sc.pair_id, self.providers)

    def _check_graph(self) -> None:
        c = self.contract
        t_in = {i.name: list(i.shape) for i in self._t_sess.get_inputs()}
        s_in = {i.name: list(i.shape) for i in self._s_sess.get_inputs()}
        want_t = {"template": [1, c.template_size, c.template_size, 3]}
        want_s = {"search": [1, c.search_size, c.search_size, 3], "kernel": [1, *c.kernel_shape]}
        if t_in != want_t or s_in != want_s:
            raise ModelContractError(f"graph inputs {t_in} / {s_in} do not match the metadata ({want_t} / {want_s})")
        outs = [o.name for o in self._s_sess.get_outputs()]
        if outs[:3] != ["cls", "box", "mask"]:
            raise ModelContractError(f"search branch outputs {outs}, expected ['cls', 'box', 'mask']")

    def template(self, crop: np.ndarray, target_wh: tuple[float, float] | None = None) -> np.ndarray:
        return self._t_sess.run(["kernel"], {"template": np.ascontiguousarray(crop)[None]})[0]

    def search(self, crop: np.ndarray, kernel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cls, box, mask = self._s_sess.run(["cls", "box", "mask"], {"search": np.ascontiguousarray(crop)[None], "kernel": kernel})
        return _sigmoid(cls[0, 0].astype(np.float64)), box[0], mask[0]


class CorrelationBackend:
    """No-model stand-in with the ONNX backend's geometry: normalised cross-correlation.

    The kernel is the target's part of the template crop (its size from ``target_wh``, else
    template_size * target_frac square); the score of a cell is the best TM_CCOEFF_NORMED value within the
    cell's stride x stride neighbourhood (clipped to [0, 1]); its box is the kernel's size placed at
    that best match, so localisation is exact to a pixel; its mask fills that box.
    """

    def __init__(self, template_size: int = 127, search_size: int = 255, stride: int = 8, score_size: int = 25,
                 mask_size: int = 16, target_frac: float = 0.5):
        self.template_size, self.search_size, self.stride = template_size, search_size, stride
        self.score_size, self.mask_size, self.row_size = score_size, mask_size, template_size
        self.target_frac = target_frac

    def template(self, crop: np.ndarray, target_wh: tuple[float, float] | None = None) -> np.ndarray:
        t = self.template_size
        kw, kh = target_wh if target_wh is not None else (t * self.target_frac,) * 2
        kw, kh = (int(min(t, max(3, round(v)))) for v in (kw, kh))
        ox, oy = (t - kw) // 2, (t - kh) // 2
        return cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY)[oy : oy + kh, ox : ox + kw].astype(np.float32)

    def search(self, crop: np.ndarray, kernel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        g = cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY).astype(np.float32)
        if float(kernel.std()) < 1e-3:  # flat template: nothing to correlate
            ncc = np.zeros((g.shape[0] - kernel.shape[0] + 1, g.shape[1] - kernel.shape[1] + 1), np.float32)
        else:
            ncc = cv2.matchTemplate(g, kernel, cv2.TM_CCOEFF_NORMED)
        ncc = np.nan_to_num(ncc, nan=0.0)
        r, st = self.score_size, self.stride
        kh, kw = kernel.shape
        pts = grid_points(r, st, self.search_size)
        score = np.zeros((r, r))
        box = np.zeros((4, r, r), np.float32)
        hx, hy = kw / 2.0, kh / 2.0
        for i, py in enumerate(pts):
            for j, px in enumerate(pts):
                # NCC index (v, u) has its match centred at (u + kw/2, v + kh/2) (continuous crop coords)
                u0, v0 = int(math.floor(px - hx - st / 2)) + 1, int(math.floor(py - hy - st / 2)) + 1
                u0, v0 = max(u0, 0), max(v0, 0)
                win = ncc[v0 : v0 + st, u0 : u0 + st]
                if win.size == 0:
                    continue
                a = int(np.argmax(win))
                bv, bu = divmod(a, win.shape[1])
                score[i, j] = max(0.0, float(win[bv, bu]))
                mx, my = u0 + bu + hx, v0 + bv + hy
                box[:, i, j] = (px - (mx - hx), py - (my - hy), (mx + hx) - px, (my + hy) - py)
        m = self.mask_size
        mask = np.full((m * m, r, r), -10.0, np.float32)
        cell = self.row_size / m
        c = (np.arange(m) + 0.5) * cell - self.row_size / 2.0  # mask cell centres relative to the RoW centre
        for i in range(r):
            for j in range(r):
                lx, ty, rx, by = box[:, i, j]
                inside = ((c[None, :] >= -lx) & (c[None, :] <= rx)) & ((c[:, None] >= -ty) & (c[:, None] <= by))
                mask[:, i, j] = np.where(inside, 10.0, -10.0).reshape(-1)
        return score, box, mask


def build_backend(cfg: TrackerConfig) -> Backend:
    if cfg.backend == "onnx":
        return OnnxBackend(cfg.template_model, cfg.search_model, cfg.providers, cfg.intra_op_threads, cfg.inter_op_threads,
                           cfg.template_size, cfg.search_size)
    return CorrelationBackend(cfg.template_size, cfg.search_size)


# --------------------------------------------------------------------------- config / result


@dataclass
class TrackerConfig:
    """Tracker settings (plain values; the vision service builds this from its config)."""

    backend: str = "onnx"  # onnx | correlation
    template_model: str = ""
    search_model: str = ""
    providers: list[Any] = field(default_factory=lambda: ["CPUExecutionProvider"])
    intra_op_threads: int = 1
    inter_op_threads: int = 1
    template_size: int = 127
    search_size: int = 255
    context_amount: float = 0.5
    penalty_k: float = 0.04  # scale / aspect change penalty
    window_influence: float = 0.4  # cosine window weight
    size_lr: float = 0.4  # size smoothing, times penalty * score
    mask_threshold: float = 0.5
    min_mask_area_px: int = 9
    polygon_epsilon_px: float = 1.0  # outline simplification (cv2.approxPolyDP)
    lost_score: float = 0.3  # raw score below this: frame not confident, position held
    lost_frames: int = 5  # this many not-confident frames in a row -> LOST
    min_visible_fraction: float = 0.3  # box fraction inside the image below this -> LOST (left the view)
    min_size_px: float = 4.0
    # class check, when init gave a class and track() gets the segmentation's labels of that
    # frame: a frame whose tracked box's central half holds less than this share of the
    # target's class is not confident (position held), and `class_lost_checks` such labelled
    # frames in a row -> LOST. (The shipped model kept a score of ~0.97 on plain grass after a
    # paved pad left the view, SiamMask's known failure: its score does not drop when the
    # target is gone.) The labels must be of the tracked frame: the vision service segments
    # at 2 Hz while tracking, and labels 0.5 s old put a 54 px wide road beside its box during
    # an approach (0% in the first closed loops). 0.25 keeps a road crossing its box at 45 deg
    # (~0.3-0.4 of the central half); a target that is gone leaves ~0.0. 0 turns it off.
    min_class_fraction: float = 0.0
    class_lost_checks: int = 2
    # re-acquisition while LOST
    reacq_min_score: float = 0.5  # appearance: correlation peak on the candidate's crop
    reacq_max_size_ratio: float = 2.0  # candidate area vs expected target area, either way
    reacq_require_class: bool = True  # when init gave a class
    # centre distance from the last confident position / image diagonal. While the track is
    # LOST the flight service holds, so the area should be re-found near where it was lost; a
    # candidate across the image is likely another area of the same class (random 106 with the
    # class check: re-detection on a candidate 37 m away, the approach given up as drifted).
    # 0.25 (~12 m at 30 m up) did not change random 106's outcome in one flight (its tracks
    # slid without a LOST), so the default stays 1.0 (anywhere in the image) until more show it
    reacq_max_jump_frac: float = 1.0
    reacq_center_cells: int = 3  # the peak must lie within this many cells of the candidate's centre
    reacq_max_candidates: int = 5  # appearance checks per frame (after the cheap filters)
    reacq_local: bool = True  # also re-acquire when the score comes back at the last position
    reacq_local_score: float = 0.6
    reacq_local_frames: int = 2

    def __post_init__(self) -> None:
        if self.backend not in ("onnx", "correlation"):
            raise ValueError(f"tracker backend must be 'onnx' or 'correlation', got {self.backend!r}")
        if self.backend == "onnx" and (not self.template_model or not self.search_model):
            raise ValueError("tracker backend 'onnx' needs template_model and search_model")
        if not 0.0 <= self.window_influence <= 1.0 or not 0.0 < self.lost_score < 1.0 or self.lost_frames < 1:
            raise ValueError("window_influence in [0, 1], lost_score in (0, 1) and lost_frames >= 1 required")
        if not 0.0 <= self.min_class_fraction <= 1.0 or self.class_lost_checks < 1:
            raise ValueError("min_class_fraction in [0, 1] and class_lost_checks >= 1 required")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrackerConfig:
        """From a mapping; unknown keys raise ValueError naming them."""
        names = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown tracker config key(s): {unknown}; known: {sorted(names)}")
        return cls(**dict(data))


@dataclass
class TrackResult:
    """The tracker's output for one frame (image pixel coordinates, see the module docstring).

    score: raw target score of the chosen cell in [0, 1]. bbox_xywh: axis-aligned box, None unless
    TRACKING. rotated_rect: ((cx, cy), (w, h), angle_deg) of cv2.minAreaRect of the mask's largest
    contour, or None. polygon_px: float32 (N, 2) mask outline (x, y), or None. center_px: target
    centre (rotated-rect centre when there is a mask, else the box centre). offset_px: center_px
    minus the image centre (or principal point). offset_m: offset_px * altitude / (fx, fy), metres on
    the ground along image x / y, when K and altitude were given. confident: TRACKING and score >=
    lost_score. reacquired: this frame re-acquired the target after LOST (candidate_id: which one).
    """

    state: str
    frame_index: int
    score: float = 0.0
    bbox_xywh: tuple[float, float, float, float] | None = None
    rotated_rect: tuple[tuple[float, float], tuple[float, float], float] | None = None
    polygon_px: np.ndarray | None = None
    center_px: tuple[float, float] | None = None
    offset_px: tuple[float, float] | None = None
    offset_m: tuple[float, float] | None = None
    confident: bool = False
    reacquired: bool = False
    candidate_id: int | None = None
    frames_low: int = 0
    lost_reason: str | None = None
    class_fraction: float | None = None  # share of the target's class in the box (class check)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["polygon_px"] = None if self.polygon_px is None else self.polygon_px.tolist()
        return d


# --------------------------------------------------------------------------- tracker


def _change(r: np.ndarray) -> np.ndarray:
    return np.maximum(r, 1.0 / r)


def _sz(w: np.ndarray, h: np.ndarray) -> np.ndarray:
    p = (w + h) * 0.5
    return np.sqrt((w + p) * (h + p))


class SiamTracker:
    """Single-target Siamese mask tracker with LOST state and re-acquisition (see the module docstring)."""

    def __init__(self, backend: Backend, config: TrackerConfig | None = None):
        self.backend = backend
        self.cfg = config or TrackerConfig(backend="correlation")
        r = backend.score_size
        self._points = grid_points(r, backend.stride, backend.search_size)
        self._window = np.outer(np.hanning(r), np.hanning(r))
        self._state = IDLE
        self._frame_index = -1
        self._class_index: int | None = None
        self._labels: np.ndarray | None = None  # this track() call's class image, for the class check

    @classmethod
    def from_config(cls, cfg: TrackerConfig) -> SiamTracker:
        return cls(build_backend(cfg), cfg)

    # ----------------------------------------------------------------- public

    @property
    def state(self) -> str:
        return self._state

    def reset(self) -> None:
        """Forget the target (back to IDLE)."""
        self._state = IDLE
        self._kernel = None

    @property
    def _class_check_on(self) -> bool:
        return self._class_index is not None and self.cfg.min_class_fraction > 0

    @property
    def class_index(self) -> int | None:
        """The target's terrain class given at init (None: unknown; no class check)."""
        return self._class_index

    def init(self, frame_rgb: np.ndarray, bbox_xywh: Sequence[float], class_index: int | None = None,
             altitude_m: float | None = None, K: np.ndarray | None = None) -> TrackResult:
        """Start tracking the area in bbox_xywh (requested by the flight service / operator).

        frame_rgb: uint8 (H, W, 3) RGB. bbox_xywh: (x, y, w, h) image px. class_index: terrain class
        of the area (shared_schema.classes), used to match candidates on re-acquisition. altitude_m:
        camera height above ground (m) now, to rescale the expected size on re-acquisition.
        Raises InvalidFrameError / TrackerInputError on bad input.
        """
        frame = check_frame(frame_rgb)
        hgt, wid = frame.shape[:2]
        x, y, w, h = check_bbox(bbox_xywh, wid, hgt, self.cfg.min_size_px)
        self._hw = (hgt, wid)
        self._center = np.array([x + w / 2.0, y + h / 2.0])
        self._size = np.array([w, h])
        self._class_index = class_index
        self._altitude_m = altitude_m
        self._area_px = w * h
        t = self.backend.template_size
        s_z = context_side(w, h, self.cfg.context_amount)
        crop = crop_square(frame, self._center, s_z, t)
        self._kernel = self.backend.template(crop, (w * t / s_z, h * t / s_z))
        self._state = TRACKING
        self._frames_low = 0
        self._class_fails = 0
        self._local_hits = 0
        self._frame_index = 0
        res = TrackResult(state=TRACKING, frame_index=0, score=1.0, bbox_xywh=(x, y, w, h), confident=True)
        self._fill_servo(res, self._center, K, altitude_m)
        logger.info("tracker init at %s (class %s)", [round(v, 1) for v in (x, y, w, h)], class_index)
        return res

    def track(self, frame_rgb: np.ndarray, candidates: Sequence[Any] | None = None, K: np.ndarray | None = None,
              altitude_m: float | None = None, labels: np.ndarray | None = None) -> TrackResult:
        """Track one frame.

        frame_rgb: uint8 (H, W, 3) RGB, the size of the init frame. candidates: segmentation candidates of
        this frame (objects with class_index, area_px, bbox_xywh, id; e.g. services.vision.candidates.Candidate),
        used only while LOST. K: float (3, 3) intrinsics (px). altitude_m: camera height above ground (m).
        labels: the segmentation's class image of this frame (not an older one: the target moves
        in the image), any resolution (scaled to the frame), for the class check
        (TrackerConfig.min_class_fraction); None: no check.
        Returns the frame's TrackResult; IDLE (nothing) before init. Raises InvalidFrameError for a frame
        that is not an RGB uint8 image of the init size.
        """
        if self._state == IDLE:
            return TrackResult(state=IDLE, frame_index=-1)
        frame = check_frame(frame_rgb)
        if frame.shape[:2] != self._hw:
            raise InvalidFrameError(f"frame size {frame.shape[:2]} differs from the init frame {self._hw}")
        self._frame_index += 1
        # the class check only when it is on: off (the default) it costs nothing per frame
        self._labels = labels if self._class_check_on else None
        if self._state == TRACKING:
            return self._track_step(frame, K, altitude_m)
        return self._reacquire(frame, candidates, K, altitude_m)

    def class_fraction(self, center: np.ndarray, size: np.ndarray) -> float | None:
        """Share of the target's class in the central half (w/2 x h/2) of the box at center with
        size (w, h) (frame px) in the labels given to this track() call; None without labels, a
        class or the check (min_class_fraction 0). The central
        half lies inside a compact area at any rotation (the whole axis-aligned box of a square
        pad turned 23 deg is 58% pad)."""
        lab = self._labels
        if lab is None:
            return None
        lab = np.asarray(lab)
        if lab.ndim != 2 or lab.size == 0:
            return None
        hgt, wid = self._hw
        sy, sx = lab.shape[0] / hgt, lab.shape[1] / wid
        w, h = size[0] / 2, size[1] / 2
        x, y = center[0] - w / 2, center[1] - h / 2
        x0, x1 = int(np.clip(math.floor(x * sx), 0, lab.shape[1] - 1)), int(np.clip(math.ceil((x + w) * sx), 1, lab.shape[1]))
        y0, y1 = int(np.clip(math.floor(y * sy), 0, lab.shape[0] - 1)), int(np.clip(math.ceil((y + h) * sy), 1, lab.shape[0]))
        win = lab[y0:max(y1, y0 + 1), x0:max(x1, x0 + 1)]
        return float(np.count_nonzero(win == self._class_index)) / max(win.size, 1)

    # ----------------------------------------------------------------- steps

    def _search(self, frame: np.ndarray, center: np.ndarray, size: np.ndarray) -> dict[str, Any]:
        """Run the search branch around center for a target of size (w, h) px; decode cells to image px."""
        b, c = self.backend, self.cfg
        s_z = context_side(size[0], size[1], c.context_amount)
        scale = b.template_size / s_z
        s_x = s_z * b.search_size / b.template_size
        crop = crop_square(frame, center, s_x, b.search_size)
        score, ltrb, mask = b.search(crop, self._kernel)
        score = np.nan_to_num(np.asarray(score, np.float64), nan=0.0, posinf=0.0, neginf=0.0)  # a broken model: no target
        ltrb = np.nan_to_num(np.asarray(ltrb, np.float64), nan=1.0, posinf=1.0, neginf=1.0)
        p = self._points
        px, py = p[None, :], p[:, None]
        l_, t_, r_, b_ = (ltrb[k].astype(np.float64) for k in range(4))
        cx_c = px + (r_ - l_) / 2.0
        cy_c = py + (b_ - t_) / 2.0
        pw, ph = np.maximum(l_ + r_, 1e-3), np.maximum(t_ + b_, 1e-3)
        return dict(score=score, cx=cx_c, cy=cy_c, pw=pw, ph=ph, mask=mask, scale=scale, center=center.copy())

    def _decode(self, out: dict[str, Any], idx: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Image-px centre and size (w, h) of cell idx of a search output."""
        s2 = self.backend.search_size / 2.0
        i, j = idx
        center = out["center"] + (np.array([out["cx"][i, j], out["cy"][i, j]]) - s2) / out["scale"]
        size = np.array([out["pw"][i, j], out["ph"][i, j]]) / out["scale"]
        return center, size

    def _track_step(self, frame: np.ndarray, K: np.ndarray | None, altitude_m: float | None) -> TrackResult:
        c = self.cfg
        out = self._search(frame, self._center, self._size)
        score, scale = out["score"], out["scale"]
        # scale / aspect change penalty and cosine window (SiamRPN test-time rules)
        tw, th = self._size * scale
        s_c = _change(_sz(out["pw"], out["ph"]) / _sz(np.float64(tw), np.float64(th)))
        r_c = _change((tw / th) / (out["pw"] / out["ph"]))
        penalty = np.exp(-(r_c * s_c - 1.0) * c.penalty_k)
        pscore = penalty * score * (1.0 - c.window_influence) + self._window * c.window_influence
        idx = np.unravel_index(int(np.argmax(pscore)), pscore.shape)
        raw = float(score[idx])
        res = TrackResult(state=TRACKING, frame_index=self._frame_index, score=raw)
        center, size = self._decode(out, idx)
        frac = self.class_fraction(center, size)  # None unless this frame came with labels
        res.class_fraction = frac
        wrong_class = frac is not None and frac < c.min_class_fraction
        if frac is not None:
            self._class_fails = self._class_fails + 1 if wrong_class else 0
            if self._class_fails >= c.class_lost_checks:
                return self._go_lost(res, f"the tracked box is {frac:.0%} the target's class in "
                                          f"{self._class_fails} segmented frames in a row")
        if raw < c.lost_score or wrong_class:  # not confident: hold the last position
            self._frames_low += raw < c.lost_score
            res.frames_low = self._frames_low
            if self._frames_low >= c.lost_frames:
                return self._go_lost(res, f"score under {c.lost_score} for {self._frames_low} frames")
            res.bbox_xywh = self._bbox()
            self._fill_servo(res, self._center, K, altitude_m)
            return res
        self._frames_low = 0
        lr = float(penalty[idx]) * raw * c.size_lr
        hgt, wid = self._hw
        self._size = np.clip((1.0 - lr) * self._size + lr * size, c.min_size_px, [wid, hgt])
        self._center = center
        if box_visible_fraction(self._bbox(), wid, hgt) < c.min_visible_fraction:
            return self._go_lost(res, "target left the view")
        res.bbox_xywh = self._bbox()
        res.confident = True
        self._fill_mask(res, out, idx)
        self._area_px = self._size[0] * self._size[1]
        if altitude_m is not None:
            self._altitude_m = altitude_m
        self._fill_servo(res, np.array(res.center_px) if res.center_px else self._center, K, altitude_m)
        return res

    def _go_lost(self, res: TrackResult, reason: str) -> TrackResult:
        self._state = LOST
        self._local_hits = 0
        res.state, res.lost_reason, res.confident, res.bbox_xywh = LOST, reason, False, None
        res.frames_low = self._frames_low
        logger.info("tracker LOST at frame %d: %s", self._frame_index, reason)
        return res

    def _bbox(self) -> tuple[float, float, float, float]:
        (cx, cy), (w, h) = self._center, self._size
        return (float(cx - w / 2), float(cy - h / 2), float(w), float(h))

    def _fill_mask(self, res: TrackResult, out: dict[str, Any], idx: tuple[int, int]) -> None:
        """Warp the chosen cell's mask into the image; rotated rect and outline of its largest contour."""
        mask = out["mask"]
        if mask is None:
            return
        b, c = self.backend, self.cfg
        i, j = idx
        m = b.mask_size
        prob = _sigmoid(mask[:, i, j].reshape(m, m).astype(np.float32))
        s2 = b.search_size / 2.0
        row_c = out["center"] + (np.array([self._points[j], self._points[i]]) - s2) / out["scale"]
        side = b.row_size / out["scale"]
        hgt, wid = self._hw
        x0, y0 = int(max(0, math.floor(row_c[0] - side / 2))), int(max(0, math.floor(row_c[1] - side / 2)))
        x1, y1 = int(min(wid, math.ceil(row_c[0] + side / 2))), int(min(hgt, math.ceil(row_c[1] + side / 2)))
        if x1 - x0 < 2 or y1 - y0 < 2:
            return
        # ROI pixel index -> mask pixel index: u = (x0 + k + 0.5 - (cx - side/2)) * m / side - 0.5
        k = m / side
        a = np.array([[k, 0.0, (x0 + 0.5 - (row_c[0] - side / 2)) * k - 0.5], [0.0, k, (y0 + 0.5 - (row_c[1] - side / 2)) * k - 0.5]])
        roi = cv2.warpAffine(prob, a, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        binary = (roi > c.mask_threshold).astype(np.uint8)
        contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        if not contours:
            return
        big = max(contours, key=cv2.contourArea)
        if cv2.contourArea(big) < c.min_mask_area_px:
            return
        off = np.float32([x0 + 0.5, y0 + 0.5])  # pixel index -> continuous coordinates
        (rcx, rcy), (rw, rh), ang = cv2.minAreaRect(big)
        res.rotated_rect = ((float(rcx + off[0]), float(rcy + off[1])), (float(rw + 1.0), float(rh + 1.0)), float(ang))
        poly = cv2.approxPolyDP(big, c.polygon_epsilon_px, True) if c.polygon_epsilon_px > 0 else big
        res.polygon_px = poly.reshape(-1, 2).astype(np.float32) + off
        res.center_px = res.rotated_rect[0]

    def _fill_servo(self, res: TrackResult, center: np.ndarray, K: np.ndarray | None, altitude_m: float | None) -> None:
        hgt, wid = self._hw
        res.center_px = (float(center[0]), float(center[1])) if res.center_px is None else res.center_px
        cx0, cy0 = wid / 2.0, hgt / 2.0
        fx = fy = None
        if K is not None:
            K = np.asarray(K, np.float64)
            if K.shape == (3, 3) and np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0:
                fx, fy, cx0, cy0 = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
            else:
                logger.warning("ignoring bad intrinsics K=%s", K.tolist())
        dx, dy = res.center_px[0] - cx0, res.center_px[1] - cy0
        res.offset_px = (float(dx), float(dy))
        if fx is not None and altitude_m is not None and math.isfinite(altitude_m) and altitude_m > 0:
            res.offset_m = (float(dx * altitude_m / fx), float(dy * altitude_m / fy))

    # ----------------------------------------------------------------- re-acquisition

    def _reacquire(self, frame: np.ndarray, candidates: Sequence[Any] | None, K: np.ndarray | None,
                   altitude_m: float | None) -> TrackResult:
        """One LOST frame: try the candidates, then (optionally) the last position."""
        c = self.cfg
        res = TrackResult(state=LOST, frame_index=self._frame_index, lost_reason="lost")
        best = self._match_candidates(frame, candidates or (), altitude_m)
        if best is not None:
            cand, out, idx, sim = best
            x, y, w, h = (float(v) for v in cand.bbox_xywh)
            self._center, self._size = np.array([x + w / 2, y + h / 2]), np.array([max(w, c.min_size_px), max(h, c.min_size_px)])
            res.candidate_id = getattr(cand, "id", None)
            return self._reacquired(res, out, idx, sim, K, altitude_m)
        if c.reacq_local:
            out = self._search(frame, self._center, self._size)
            r = out["score"].shape[0]
            idx = np.unravel_index(int(np.argmax(out["score"] * self._window)), (r, r))
            sim = float(out["score"][idx])
            res.score = sim
            center, size = self._decode(out, idx)
            frac = self.class_fraction(center, size)
            res.class_fraction = frac
            # with the class check on, the area is re-acquired only on a segmented frame that
            # shows its class there (the frames between count for the appearance alone)
            wrong_class = frac is not None and frac < c.min_class_fraction
            self._local_hits = self._local_hits + 1 if sim >= c.reacq_local_score and not wrong_class else 0
            seen = frac is not None or not self._class_check_on
            if self._local_hits >= c.reacq_local_frames and seen:
                self._center, self._size = center, np.maximum(size, c.min_size_px)
                return self._reacquired(res, out, idx, sim, K, altitude_m)
        return res

    def _reacquired(self, res: TrackResult, out: dict[str, Any], idx: tuple[int, int], sim: float,
                    K: np.ndarray | None, altitude_m: float | None) -> TrackResult:
        self._state, self._frames_low, self._local_hits, self._class_fails = TRACKING, 0, 0, 0
        res.state, res.reacquired, res.confident, res.score, res.lost_reason = TRACKING, True, True, sim, None
        res.bbox_xywh = self._bbox()
        self._fill_mask(res, out, idx)
        self._fill_servo(res, self._center, K, altitude_m)
        if altitude_m is not None:
            self._altitude_m = altitude_m
        self._area_px = self._size[0] * self._size[1]
        logger.info("tracker re-acquired at frame %d (candidate %s, score %.2f)", self._frame_index, res.candidate_id, sim)
        return res

    def _match_candidates(self, frame: np.ndarray, candidates: Sequence[Any], altitude_m: float | None):
        """The best candidate passing class, size, plausibility and appearance checks, or None."""
        c = self.cfg
        hgt, wid = self._hw
        expect = self._area_px
        if altitude_m is not None and self._altitude_m is not None and altitude_m > 0 and self._altitude_m > 0:
            expect *= (self._altitude_m / altitude_m) ** 2  # apparent area ~ 1 / altitude^2 (nadir)
        diag = math.hypot(wid, hgt)
        shortlist = []
        for cand in candidates:
            try:
                x, y, w, h = (float(v) for v in cand.bbox_xywh)
                area = float(getattr(cand, "area_px", w * h) or w * h)
            except (AttributeError, TypeError, ValueError):
                logger.debug("skipping a malformed candidate %r", cand)
                continue
            if not all(math.isfinite(v) for v in (x, y, w, h, area)) or w < c.min_size_px or h < c.min_size_px:
                continue
            cls_idx = getattr(cand, "class_index", None)
            if c.reacq_require_class and self._class_index is not None and cls_idx != self._class_index:
                continue
            box_area = w * h  # compare like with like: the tracker's size is a box
            ratio = max(box_area / expect, expect / box_area)
            if ratio > c.reacq_max_size_ratio:
                continue
            if math.hypot(x + w / 2 - self._center[0], y + h / 2 - self._center[1]) > c.reacq_max_jump_frac * diag:
                continue
            if box_visible_fraction((x, y, w, h), wid, hgt) < c.min_visible_fraction:
                continue
            shortlist.append((ratio, cand, (x, y, w, h)))
        shortlist.sort(key=lambda t: t[0])
        best = None
        r = self.backend.score_size
        mid = (r - 1) // 2
        for ratio, cand, (x, y, w, h) in shortlist[: c.reacq_max_candidates]:
            out = self._search(frame, np.array([x + w / 2, y + h / 2]), np.array([w, h]))
            lo, hi = max(0, mid - c.reacq_center_cells), min(r, mid + c.reacq_center_cells + 1)
            sub = out["score"][lo:hi, lo:hi]
            a = np.unravel_index(int(np.argmax(sub)), sub.shape)
            sim = float(sub[a])
            logger.debug("candidate %s: size ratio %.2f, similarity %.2f", getattr(cand, "id", None), ratio, sim)
            if sim >= c.reacq_min_score and (best is None or sim > best[3]):
                best = (cand, out, (a[0] + lo, a[1] + lo), sim)
        return best
