"""Segmentation core of the vision service: an ONNX model run with onnxruntime.

The model file carries its contract in ONNX ``metadata_props`` (written by
``tools/train/export.py``, read back here by :class:`ModelContract`): input size, input
format, normalisation, class names and the class-table digest, outputs, model version,
metrics and training data. A model whose class table differs from
``shared_schema.classes`` is refused with :class:`ModelContractError`.

The graph the exporter writes by default takes ``image`` uint8 (1, H, W, 3) RGB and does the
cast, the normalisation and the NHWC -> NCHW transpose inside, and ends in ArgMax, so it
returns ``labels`` uint8 (1, H, W) and, optionally, ``confidence`` float32 (1, H, W) (the
soft-max probability of the chosen class). The older float32 NCHW / logits form is also
accepted (normalisation and argmax then run in numpy here), so the two can be compared.

This module does no I/O beyond loading the model file, and imports onnxruntime only when a
:class:`Segmenter` is built.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from shared_schema.classes import CLASS_NAMES, NUM_CLASSES, class_table_digest

logger = logging.getLogger(__name__)

CONTRACT_VERSION = 1
INPUT_UINT8_NHWC = "uint8_nhwc_rgb"  # raw RGB, normalisation inside the graph
INPUT_FLOAT32_NCHW = "float32_nchw_normalized"  # (rgb/255 - mean) / std, done by the caller
INPUT_FORMATS = (INPUT_UINT8_NHWC, INPUT_FLOAT32_NCHW)
OUTPUT_LABELS = "labels"  # uint8 (1, H, W)
OUTPUT_CONFIDENCE = "confidence"  # float32 (1, H, W), in [0, 1]
OUTPUT_LOGITS = "logits"  # float32 (1, C, H, W)


class ModelContractError(ValueError):
    """The model file's metadata is missing, malformed or does not match this software."""


class ModelLoadError(RuntimeError):
    """onnxruntime could not load the model file (corrupt file, unsupported op, ...)."""


class InvalidFrameError(ValueError):
    """An input image that cannot be segmented (wrong type, shape, dtype or empty)."""


@dataclass(frozen=True)
class ModelContract:
    """What a segmentation model promises; stored as string ``metadata_props`` in the ONNX file.

    input_size_hw: (H, W) pixels of the model input. mean/std: RGB, on values scaled to [0, 1].
    outputs: output tensor names present, from OUTPUT_LABELS / OUTPUT_CONFIDENCE / OUTPUT_LOGITS.
    """

    input_size_hw: tuple[int, int]
    class_names: tuple[str, ...]
    class_table_digest: str
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    input_format: str = INPUT_UINT8_NHWC
    input_name: str = "image"
    outputs: tuple[str, ...] = (OUTPUT_LABELS,)
    model_version: str = "unversioned"
    architecture: str = "fast_scnn"
    opset: int = 0
    metrics: dict[str, Any] = field(default_factory=dict)
    training_data: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, str] = field(default_factory=dict)

    _JSON_KEYS = ("input_size_hw", "class_names", "mean", "std", "outputs", "metrics", "training_data")

    @property
    def view_range_m(self) -> tuple[float, float] | None:
        """(min, max) m: the altitudes of the training views (a simulator dataset records them
        in training_data.meta.config.altitude_m), i.e. the view distances the model knows;
        None when the training data does not say (a colour-coded dataset)."""
        try:
            lo, hi = (float(v) for v in self.training_data["meta"]["config"]["altitude_m"])
        except (KeyError, TypeError, ValueError):
            return None
        return (lo, hi) if math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi else None

    def to_metadata(self) -> dict[str, str]:
        """The ``metadata_props`` key -> string value mapping for an ONNX file."""
        meta = {
            "contract_version": str(CONTRACT_VERSION),
            "architecture": self.architecture,
            "input_name": self.input_name,
            "input_format": self.input_format,
            "input_size_hw": json.dumps(list(self.input_size_hw)),
            "mean": json.dumps(list(self.mean)),
            "std": json.dumps(list(self.std)),
            "class_names": json.dumps(list(self.class_names)),
            "num_classes": str(len(self.class_names)),
            "class_table_digest": self.class_table_digest,
            "outputs": json.dumps(list(self.outputs)),
            "model_version": self.model_version,
            "opset": str(self.opset),
            "metrics": json.dumps(self.metrics, sort_keys=True),
            "training_data": json.dumps(self.training_data, sort_keys=True),
        }
        for k, v in self.extra.items():
            meta.setdefault(k, str(v))
        return meta

    @classmethod
    def from_metadata(cls, meta: Mapping[str, str], source: str = "model") -> ModelContract:
        """Parse and validate metadata; raises ModelContractError naming the bad key."""
        required = ("contract_version", "input_size_hw", "class_names", "class_table_digest", "mean", "std")
        missing = [k for k in required if k not in meta]
        if missing:
            raise ModelContractError(
                f"{source}: metadata lacks {missing}; is this a model exported by tools/train/export.py?"
            )
        try:
            version = int(meta["contract_version"])
        except ValueError as e:
            raise ModelContractError(
                f"{source}: contract_version {meta['contract_version']!r} is not an int"
            ) from e
        if version != CONTRACT_VERSION:
            raise ModelContractError(
                f"{source}: model contract version {version}, this software reads {CONTRACT_VERSION}"
            )

        def _json(key: str, default: Any = None) -> Any:
            if key not in meta:
                return default
            try:
                return json.loads(meta[key])
            except json.JSONDecodeError as e:
                raise ModelContractError(
                    f"{source}: metadata {key!r} is not valid JSON: {meta[key]!r}"
                ) from e

        size = _json("input_size_hw")
        if not (
            isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)
        ):
            raise ModelContractError(f"{source}: input_size_hw must be [H, W] positive ints, got {size!r}")
        mean, std = _json("mean"), _json("std")
        for key, val in (("mean", mean), ("std", std)):
            if not (
                isinstance(val, list) and len(val) == 3 and all(isinstance(v, (int, float)) for v in val)
            ):
                raise ModelContractError(f"{source}: {key} must be 3 numbers, got {val!r}")
        if any(s <= 0 for s in std):
            raise ModelContractError(f"{source}: std must be positive, got {std!r}")
        names = _json("class_names")
        if not (isinstance(names, list) and all(isinstance(n, str) for n in names)):
            raise ModelContractError(f"{source}: class_names must be a list of strings, got {names!r}")
        input_format = meta.get("input_format", INPUT_UINT8_NHWC)
        if input_format not in INPUT_FORMATS:
            raise ModelContractError(f"{source}: input_format {input_format!r} not one of {INPUT_FORMATS}")
        outputs = tuple(_json("outputs", [OUTPUT_LABELS]))
        known = {k for k in meta if k not in cls._JSON_KEYS}
        return cls(
            input_size_hw=(int(size[0]), int(size[1])),
            class_names=tuple(names),
            class_table_digest=str(meta["class_table_digest"]),
            mean=tuple(float(v) for v in mean),
            std=tuple(float(v) for v in std),
            input_format=input_format,
            input_name=meta.get("input_name", "image"),
            outputs=outputs,
            model_version=meta.get("model_version", "unversioned"),
            architecture=meta.get("architecture", "unknown"),
            opset=int(meta.get("opset", "0") or 0),
            metrics=_json("metrics", {}) or {},
            training_data=_json("training_data", {}) or {},
            extra={k: meta[k] for k in known},
        )

    def check_class_table(self, source: str = "model") -> None:
        """Raise ModelContractError unless the model's classes are exactly shared_schema's."""
        ours = class_table_digest()
        if self.class_table_digest != ours or tuple(self.class_names) != CLASS_NAMES:
            raise ModelContractError(
                f"{source}: class table mismatch: model has digest {self.class_table_digest} with "
                f"{len(self.class_names)} classes {list(self.class_names)}, this software expects digest "
                f"{ours} with {NUM_CLASSES} classes {list(CLASS_NAMES)}; retrain or re-export the model "
                "with the current shared_schema.classes"
            )


ProviderSpec = str | tuple[str, dict]


def resolve_providers(requested: Sequence[ProviderSpec], available: Sequence[str]) -> list[ProviderSpec]:
    """Keep the requested providers (names or (name, options)) that onnxruntime has, in order.

    Falls back to ["CPUExecutionProvider"] when none is available; CPU is always kept last
    as a fallback for ops the accelerated providers do not take.
    """
    chosen: list[ProviderSpec] = []
    for p in requested:
        name = p[0] if isinstance(p, (tuple, list)) else p
        if name in available:
            chosen.append(tuple(p) if isinstance(p, list) else p)
        else:
            logger.info(
                "onnxruntime provider %s not available here (have %s); skipped", name, list(available)
            )
    names = [p[0] if isinstance(p, tuple) else p for p in chosen]
    if "CPUExecutionProvider" not in names:
        if not chosen:
            logger.warning("none of the requested providers %s is available; using CPU", list(requested))
        chosen.append("CPUExecutionProvider")
    return chosen


def read_model_metadata(model_path: str | Path) -> dict[str, str]:
    """The ``metadata_props`` of an ONNX file, via onnxruntime (no full onnx import)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    return dict(sess.get_modelmeta().custom_metadata_map)


class Segmenter:
    """Runs a segmentation model on RGB frames.

    model_path: ONNX file with a :class:`ModelContract` in its metadata.
    providers: onnxruntime execution providers wanted, best first (names or (name, options)),
        e.g. ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"];
        filtered by ``onnxruntime.get_available_providers()``.
    intra_op_threads / inter_op_threads: onnxruntime thread pools; 0 lets onnxruntime choose.
    """

    def __init__(
        self,
        model_path: str | Path,
        providers: Sequence[ProviderSpec] = ("CPUExecutionProvider",),
        intra_op_threads: int = 0,
        inter_op_threads: int = 0,
    ):
        try:
            import onnxruntime as ort
        except ImportError as e:  # pragma: no cover - depends on the install
            raise ImportError("Segmenter needs onnxruntime: pip install 'lars-uav[vision]'") from e
        path = Path(model_path)
        if not path.is_file():
            raise FileNotFoundError(
                f"segmentation model not found: {path} (export one with tools/train/export.py)"
            )
        chosen = resolve_providers(list(providers), ort.get_available_providers())
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(intra_op_threads)
        opts.inter_op_num_threads = int(inter_op_threads)
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self._session = ort.InferenceSession(str(path), sess_options=opts, providers=chosen)
        except Exception as e:  # onnxruntime raises its own exception types
            raise ModelLoadError(f"onnxruntime could not load {path}: {e}") from e
        meta = dict(self._session.get_modelmeta().custom_metadata_map)
        self.contract = ModelContract.from_metadata(meta, source=str(path))
        self.contract.check_class_table(source=str(path))
        self._check_graph(path)
        self.model_path = path
        self.providers: list[str] = list(self._session.get_providers())
        self._mean = np.asarray(self.contract.mean, np.float32) * 255.0
        self._inv_std = 1.0 / (np.asarray(self.contract.std, np.float32) * 255.0)
        logger.info(
            "segmenter %s (version %s, input %dx%d %s, outputs %s) on %s",
            path.name,
            self.contract.model_version,
            *self.contract.input_size_hw,
            self.contract.input_format,
            list(self._output_names),
            self.providers,
        )

    def _check_graph(self, path: Path) -> None:
        inputs = self._session.get_inputs()
        if len(inputs) != 1:
            raise ModelContractError(f"{path}: expected one input, model has {[i.name for i in inputs]}")
        self._input_name = inputs[0].name
        h, w = self.contract.input_size_hw
        want = [1, h, w, 3] if self.contract.input_format == INPUT_UINT8_NHWC else [1, 3, h, w]
        if list(inputs[0].shape) != want:
            raise ModelContractError(
                f"{path}: input {self._input_name!r} has shape {inputs[0].shape}, metadata says {want}"
            )
        names = [o.name for o in self._session.get_outputs()]
        if OUTPUT_LABELS in names:
            self._output_names = [OUTPUT_LABELS] + ([OUTPUT_CONFIDENCE] if OUTPUT_CONFIDENCE in names else [])
        elif OUTPUT_LOGITS in names:
            self._output_names = [OUTPUT_LOGITS]
        else:
            raise ModelContractError(
                f"{path}: outputs {names} have neither {OUTPUT_LABELS!r} nor {OUTPUT_LOGITS!r}"
            )

    @property
    def input_size_hw(self) -> tuple[int, int]:
        """(H, W) of the model input in pixels."""
        return self.contract.input_size_hw

    @property
    def has_confidence(self) -> bool:
        return OUTPUT_CONFIDENCE in self._output_names or OUTPUT_LOGITS in self._output_names

    def _check_frame(self, image_rgb: Any) -> np.ndarray:
        if not isinstance(image_rgb, np.ndarray):
            raise InvalidFrameError(f"image must be a numpy array, got {type(image_rgb).__name__}")
        if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
            raise InvalidFrameError(f"image must be (H, W, 3) RGB, got shape {image_rgb.shape}")
        if image_rgb.shape[0] < 1 or image_rgb.shape[1] < 1:
            raise InvalidFrameError(f"image is empty: shape {image_rgb.shape}")
        if image_rgb.dtype != np.uint8:
            raise InvalidFrameError(f"image must be uint8, got {image_rgb.dtype}")
        return image_rgb

    def _infer(self, image_rgb: np.ndarray, want_confidence: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Model-size labels uint8 (h, w) and confidence float32 (h, w) or None."""
        image_rgb = self._check_frame(image_rgb)
        h, w = self.contract.input_size_hw
        if image_rgb.shape[:2] != (h, w):
            image_rgb = cv2.resize(image_rgb, (w, h), interpolation=cv2.INTER_LINEAR)
        if self.contract.input_format == INPUT_UINT8_NHWC:
            x = np.ascontiguousarray(image_rgb)[None]
        else:
            x = ((image_rgb.astype(np.float32) - self._mean) * self._inv_std).transpose(2, 0, 1)[None]
            x = np.ascontiguousarray(x)
        names = self._output_names if want_confidence else self._output_names[:1]
        out = self._session.run(names, {self._input_name: x})
        if names[0] == OUTPUT_LOGITS:
            logits = out[0][0]  # (C, h, w) float32
            labels = logits.argmax(axis=0).astype(np.uint8)
            conf = None
            if want_confidence:  # max soft-max probability = 1 / sum(exp(l - l_max))
                conf = (1.0 / np.exp(logits - logits.max(axis=0, keepdims=True)).sum(axis=0)).astype(
                    np.float32
                )
            return labels, conf
        labels = out[0][0].astype(np.uint8, copy=False)
        return labels, (out[1][0] if len(out) > 1 else None)

    def segment(self, image_rgb: np.ndarray) -> np.ndarray:
        """Per-pixel class labels of a frame.

        image_rgb: uint8 (H, W, 3), RGB, any size (resized to the model input with cv2).
        Returns labels uint8 (H, W), class indices of shared_schema.classes, nearest-neighbour
        resized back to the frame size.
        """
        labels, _ = self._infer(image_rgb, want_confidence=False)
        return self._resize_back(labels, image_rgb.shape[:2])

    def segment_with_confidence(self, image_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Labels uint8 (H, W) and confidence float32 (H, W) in [0, 1] (None if the model has none).

        Confidence is the soft-max probability of the chosen class (computed in numpy for a
        logits model), bilinearly resized back to the frame size.
        """
        labels, conf = self._infer(image_rgb, want_confidence=True)
        size = image_rgb.shape[:2]
        labels = self._resize_back(labels, size)
        if conf is not None and conf.shape != size:
            conf = cv2.resize(conf, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
        return labels, conf

    @staticmethod
    def _resize_back(labels: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
        if labels.shape == tuple(size_hw):
            return labels
        return cv2.resize(labels, (size_hw[1], size_hw[0]), interpolation=cv2.INTER_NEAREST)
