"""ONNX export: numerics equal torch's, at the default size and at 512x1024; metadata contract."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

from services.vision.segmenter import ModelContract  # noqa: E402
from shared_schema.classes import CLASS_NAMES, class_table_digest  # noqa: E402
from tools.train.export import export_onnx  # noqa: E402
from tools.train.fastscnn import DEFAULT_MEAN, DEFAULT_STD, FastSCNN  # noqa: E402
from tools.train.seg_train import ModelConfig  # noqa: E402

torch.set_num_threads(1)
DEFAULT_HW = tuple(ModelConfig().input_size_hw)


def _random_net(seed=0):
    """A net with non-trivial batch-norm statistics, so the comparison is not of near-zeros."""
    torch.manual_seed(seed)
    net = FastSCNN().eval()
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.3, 0.3)
    return net


def _session(path):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("hw", [DEFAULT_HW, (512, 1024)], ids=lambda hw: f"{hw[0]}x{hw[1]}")
def test_onnx_logits_equal_torch(tmp_path, hw):
    net = _random_net()
    path = tmp_path / "m.onnx"
    export_onnx(net, path, hw, input_format="float32_nchw_normalized", output="logits")
    x = torch.randn(1, 3, *hw, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        want = net(x).numpy()
    got = _session(path).run(["logits"], {"input": x.numpy()})[0]
    assert got.shape == want.shape, f"onnx {got.shape} vs torch {want.shape}"
    assert np.abs(want).max() > 0.1, "degenerate comparison: torch logits are all near zero"
    err = float(np.abs(got - want).max())
    assert err < 1e-4, f"{hw}: ONNX vs torch max abs diff {err}"


def test_uint8_labels_graph_matches_torch_and_carries_contract(tmp_path):
    hw = (192, 384)
    net = _random_net(2)
    path = tmp_path / "labels.onnx"
    contract = export_onnx(
        net,
        path,
        hw,
        with_confidence=True,
        model_version="t-1",
        metrics={"miou": 0.5},
        training_data={"num_train": 3},
    )
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (1, *hw, 3), dtype=np.uint8)
    sess = _session(path)
    labels, conf = sess.run(["labels", "confidence"], {"image": img})
    x = (
        torch.from_numpy(img).permute(0, 3, 1, 2).float() / 255 - torch.tensor(DEFAULT_MEAN).view(1, 3, 1, 1)
    ) / torch.tensor(DEFAULT_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        logits = net(x)
    want_labels = logits.argmax(1).numpy()
    want_conf = torch.softmax(logits, 1).amax(1).numpy()
    assert labels.dtype == np.uint8 and labels.shape == (1, *hw), f"labels {labels.dtype} {labels.shape}"
    agree = float((labels == want_labels).mean())
    assert agree > 0.999, f"labels agree with torch argmax on only {agree:.4%} of pixels"
    err = float(np.abs(conf - want_conf).max())
    assert err < 1e-4, f"confidence max abs diff {err}"

    meta = dict(sess.get_modelmeta().custom_metadata_map)
    parsed = ModelContract.from_metadata(meta)
    assert parsed.input_size_hw == hw
    assert parsed.class_table_digest == class_table_digest() == contract.class_table_digest
    assert parsed.class_names == CLASS_NAMES
    assert parsed.mean == pytest.approx(DEFAULT_MEAN) and parsed.std == pytest.approx(DEFAULT_STD)
    assert parsed.outputs == ("labels", "confidence")
    assert parsed.model_version == "t-1" and parsed.metrics == {"miou": 0.5}
    assert parsed.training_data == {"num_train": 3}
    assert int(meta["opset"]) == 18 and int(meta["parameters"]) > 1_000_000
    json.loads(meta["metrics"])  # valid JSON


def test_onnx_weights_load_back_into_torch_for_fine_tuning(tmp_path):
    """The exporter folds batch norms into convs; load_onnx_weights unfolds them so training can go on."""
    from tools.train.export import load_onnx_weights

    hw = (64, 96)
    src = _random_net(3)
    path = tmp_path / "m.onnx"
    export_onnx(src, path, hw, input_format="float32_nchw_normalized", output="logits", model_version="src-1")
    gen = torch.Generator().manual_seed(4)
    calib = [torch.randn(4, 3, *hw, generator=gen) for _ in range(2)]
    dst = FastSCNN()
    meta = load_onnx_weights(dst, path, calib)
    assert meta["model_version"] == "src-1"
    x = torch.randn(2, 3, *hw, generator=gen)
    with torch.no_grad():
        want = src(x)
        got_eval = dst.eval()(x)
        dst.train()
        for m in dst.modules():  # training-mode batch norm without dropout noise
            if isinstance(m, torch.nn.Dropout):
                m.p = 0.0
        got_train = dst(torch.cat(calib))
        want_train = src(torch.cat(calib))
    err = float((got_eval - want).abs().max())
    assert err < 1e-3 * float(want.abs().max()), f"eval-mode logits differ by {err}"
    # in training mode the norms use batch statistics; on the calibration batch they match
    rel = float((got_train - want_train).abs().mean() / want_train.abs().mean())
    assert rel < 0.05, f"training-mode logits differ by {rel:.3f} of their mean magnitude"
    agree = float((got_train.argmax(1) == want_train.argmax(1)).float().mean())
    assert agree > 0.95, f"training-mode labels agree on {agree:.2%} of pixels"


def test_onnx_weights_refuse_another_class_table(tmp_path):
    from tools.train.export import load_onnx_weights, write_metadata

    path = tmp_path / "m.onnx"
    export_onnx(_random_net(), path, (64, 96))
    write_metadata(path, {"class_table_digest": "0000000000000000"})
    with pytest.raises(ValueError, match="class table digest"):
        load_onnx_weights(FastSCNN(), path)
