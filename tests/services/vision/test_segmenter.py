"""Segmenter: model contract checks, provider choice, frame checks, output shape/dtype."""

import json
import logging

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper  # noqa: E402

from services.vision.segmenter import (  # noqa: E402
    InvalidFrameError,
    ModelContract,
    ModelContractError,
    ModelLoadError,
    Segmenter,
    resolve_providers,
)
from shared_schema.classes import CLASS_NAMES, class_table_digest  # noqa: E402

H, W = 32, 48


def _contract(**kw):
    base = dict(
        input_size_hw=(H, W),
        class_names=CLASS_NAMES,
        class_table_digest=class_table_digest(),
        mean=(0.485, 0.456, 0.406),
        std=(0.229, 0.224, 0.225),
        model_version="toy-1",
    )
    base.update(kw)
    return ModelContract(**base)


def _toy_model(path, meta=None, shape=(1, H, W, 3)):
    """labels = floor(max(r, g, b) / 32): a known per-pixel function, uint8 NHWC in, uint8 out."""
    nodes = [
        helper.make_node("Cast", ["image"], ["f"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMax", ["f", "axes"], ["m"], keepdims=0),
        helper.make_node("Div", ["m", "d"], ["q"]),
        helper.make_node("Floor", ["q"], ["fl"]),
        helper.make_node("Cast", ["fl"], ["labels"], to=TensorProto.UINT8),
    ]
    graph = helper.make_graph(
        nodes,
        "toy",
        [helper.make_tensor_value_info("image", TensorProto.UINT8, list(shape))],
        [helper.make_tensor_value_info("labels", TensorProto.UINT8, [shape[0], shape[1], shape[2]])],
        initializer=[
            helper.make_tensor("axes", TensorProto.INT64, [1], [3]),
            helper.make_tensor("d", TensorProto.FLOAT, [], [32.0]),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    for k, v in (meta if meta is not None else _contract().to_metadata()).items():
        e = model.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(model, str(path))
    return path


def test_segment_runs_model_and_resizes_back(tmp_path):
    seg = Segmenter(_toy_model(tmp_path / "toy.onnx"), intra_op_threads=1, inter_op_threads=1)
    assert seg.input_size_hw == (H, W) and seg.providers == ["CPUExecutionProvider"]
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    labels = seg.segment(img)
    want = (img.max(axis=2) // 32).astype(np.uint8)
    assert labels.dtype == np.uint8 and labels.shape == (H, W), f"{labels.dtype} {labels.shape}"
    assert np.array_equal(labels, want), (
        f"{int((labels != want).sum())} pixels differ from the model's function"
    )
    # a frame of another size: resized in, labels resized back (nearest: values stay in the model's set)
    big = np.repeat(np.repeat(img, 4, axis=0), 4, axis=1)[:, :180]
    out = seg.segment(big)
    assert out.shape == big.shape[:2] and out.dtype == np.uint8, f"{out.shape} vs frame {big.shape}"
    assert set(np.unique(out).tolist()) <= set(range(8))
    agree = float((out == (big.max(axis=2) // 32)).mean())
    assert agree > 0.5, f"resized labels agree with the frame on only {agree:.2%}"
    labels2, conf = seg.segment_with_confidence(img)
    assert conf is None and np.array_equal(labels2, labels)


def test_wrong_class_table_is_refused(tmp_path):
    meta = _contract(class_table_digest="0123456789abcdef").to_metadata()
    with pytest.raises(ModelContractError, match="class table mismatch"):
        Segmenter(_toy_model(tmp_path / "bad.onnx", meta))
    meta = _contract(class_names=CLASS_NAMES[:-1], class_table_digest="deadbeefdeadbeef").to_metadata()
    with pytest.raises(ModelContractError, match="10 classes"):
        Segmenter(_toy_model(tmp_path / "bad10.onnx", meta))


def test_missing_or_malformed_metadata_is_refused(tmp_path):
    with pytest.raises(ModelContractError, match="lacks"):
        Segmenter(_toy_model(tmp_path / "nometa.onnx", {}))
    meta = _contract().to_metadata()
    meta["input_size_hw"] = "[32]"
    with pytest.raises(ModelContractError, match="input_size_hw"):
        Segmenter(_toy_model(tmp_path / "size.onnx", meta))
    meta = _contract(input_size_hw=(64, 64)).to_metadata()  # metadata disagrees with the graph
    with pytest.raises(ModelContractError, match="shape"):
        Segmenter(_toy_model(tmp_path / "shape.onnx", meta))
    meta = _contract().to_metadata()
    meta["contract_version"] = "99"
    with pytest.raises(ModelContractError, match="version 99"):
        Segmenter(_toy_model(tmp_path / "v99.onnx", meta))


def test_missing_and_corrupt_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        Segmenter(tmp_path / "nope.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not an onnx file")
    with pytest.raises(ModelLoadError, match="could not load"):
        Segmenter(junk)


@pytest.mark.parametrize(
    "frame, match",
    [
        (np.zeros((H, W), np.uint8), "shape"),
        (np.zeros((H, W, 4), np.uint8), "shape"),
        (np.zeros((0, W, 3), np.uint8), "empty"),
        (np.zeros((H, W, 3), np.float32), "uint8"),
        ([[1, 2, 3]], "numpy"),
    ],
)
def test_bad_frames_raise_clear_errors(tmp_path, frame, match):
    seg = Segmenter(_toy_model(tmp_path / "toy.onnx"))
    with pytest.raises(InvalidFrameError, match=match):
        seg.segment(frame)


def test_provider_resolution(caplog):
    avail = ["CUDAExecutionProvider", "CPUExecutionProvider"]
    want = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    assert resolve_providers(want, avail) == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    opts = ("CUDAExecutionProvider", {"device_id": 0})
    assert resolve_providers([opts], avail) == [opts, "CPUExecutionProvider"]
    with caplog.at_level(logging.WARNING):
        assert resolve_providers(["TensorrtExecutionProvider"], ["CPUExecutionProvider"]) == [
            "CPUExecutionProvider"
        ]
    assert "using CPU" in caplog.text


def test_contract_metadata_round_trip():
    c = _contract(metrics={"miou": 0.7}, training_data={"type": "sim"}, outputs=("labels", "confidence"))
    back = ModelContract.from_metadata(c.to_metadata())
    assert back.input_size_hw == c.input_size_hw and back.metrics == {"miou": 0.7}
    assert back.outputs == ("labels", "confidence") and back.class_names == CLASS_NAMES
    assert json.loads(c.to_metadata()["class_names"]) == list(CLASS_NAMES)


def test_exported_fastscnn_output_shape_and_dtype(tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnxscript")
    from tools.train.export import export_onnx
    from tools.train.fastscnn import FastSCNN

    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = FastSCNN().eval()
    path = tmp_path / "fs.onnx"
    export_onnx(net, path, (64, 128), with_confidence=True, model_version="fs-test")
    logits_path = tmp_path / "fs_logits.onnx"
    export_onnx(net, logits_path, (64, 128), input_format="float32_nchw_normalized", output="logits")
    seg = Segmenter(path, intra_op_threads=1)
    seg_logits = Segmenter(logits_path, intra_op_threads=1)
    img = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    labels, conf = seg.segment_with_confidence(img)
    assert labels.shape == (120, 160) and labels.dtype == np.uint8, f"{labels.shape} {labels.dtype}"
    assert conf is not None and conf.shape == (120, 160) and conf.dtype == np.float32
    assert (
        labels.max() < len(CLASS_NAMES)
        and 1.0 / len(CLASS_NAMES) - 1e-4 <= conf.min()
        and conf.max() <= 1.0 + 1e-6
    )
    labels_l, conf_l = seg_logits.segment_with_confidence(img)
    agree = float((labels_l == labels).mean())
    assert agree > 0.999, f"uint8/labels graph and float/logits graph agree on only {agree:.4%}"
    assert np.abs(conf_l - conf).max() < 1e-3
    assert seg.contract.model_version == "fs-test"
