"""Tiny ONNX segmentation models with a known per-pixel rule, carrying a real model contract."""

from __future__ import annotations

from pathlib import Path

from shared_schema.classes import CLASS_NAMES, GRASS, PAVED, class_table_digest


def bright_is_paved_model(path: Path, h: int, w: int, version: str = "toy-bright-1", digest: str | None = None) -> Path:
    """labels = PAVED where max(r, g, b) >= 128 else GRASS; uint8 NHWC (1,h,w,3) in, uint8 (1,h,w) out."""
    import onnx
    from onnx import TensorProto, helper

    from services.vision.segmenter import ModelContract

    nodes = [
        helper.make_node("ReduceMax", ["image", "axes"], ["m"], keepdims=0),
        helper.make_node("GreaterOrEqual", ["m", "thr"], ["bright"]),
        helper.make_node("Where", ["bright", "paved", "grass"], ["labels"]),
    ]
    graph = helper.make_graph(
        nodes, "bright_is_paved",
        [helper.make_tensor_value_info("image", TensorProto.UINT8, [1, h, w, 3])],
        [helper.make_tensor_value_info("labels", TensorProto.UINT8, [1, h, w])],
        initializer=[helper.make_tensor("axes", TensorProto.INT64, [1], [3]),
                     helper.make_tensor("thr", TensorProto.UINT8, [], [128]),
                     helper.make_tensor("paved", TensorProto.UINT8, [], [PAVED]),
                     helper.make_tensor("grass", TensorProto.UINT8, [], [GRASS])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    contract = ModelContract(input_size_hw=(h, w), class_names=CLASS_NAMES,
                             class_table_digest=digest or class_table_digest(), mean=(0.5, 0.5, 0.5),
                             std=(0.25, 0.25, 0.25), model_version=version)
    for k, v in contract.to_metadata().items():
        e = model.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(model, str(path))
    return path
