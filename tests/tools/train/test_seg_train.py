"""Training CLI: a tiny run lowers the loss, writes checkpoints, model card and ONNX; resume; config checks."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("tqdm")

from tools.train import seg_train  # noqa: E402
from tools.train.datasets import write_synthetic_sim_dataset  # noqa: E402

torch.set_num_threads(1)

CONFIG = """
experiment = "tiny"
[data]
type = "sim"
root = "{root}"
val_fraction = 0.2
[model]
input_size_hw = [64, 96]
version = "tiny-test"
[train]
epochs = 100
batch_size = 4
lr = 0.05
warmup_iters = 0
num_threads = 1
seed = 0
progress = false
[augment]
scale_min = 0.8
scale_max = 1.25
[export]
onnx = {onnx}
"""


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    return write_synthetic_sim_dataset(tmp_path_factory.mktemp("sim"), 10, (64, 96), seed=0)


def _config(tmp_path, root, onnx=False):
    path = tmp_path / "tiny.toml"
    path.write_text(CONFIG.format(root=root, onnx=str(onnx).lower()))
    return path


def test_tiny_training_lowers_loss_and_writes_outputs(tmp_path, tiny_data):
    out = tmp_path / "run"
    rc = seg_train.main(
        [
            str(_config(tmp_path, tiny_data, onnx=True)),
            "--out",
            str(out),
            "--max-iters",
            "30",
            "--log-level",
            "WARNING",
        ]
    )
    assert rc == 0, f"seg_train exited {rc}"
    card = json.loads((out / "model_card.json").read_text())
    losses = torch.load(out / "checkpoints" / "last.pt", weights_only=False)["loss_history"]
    assert len(losses) == 30, f"{len(losses)} losses recorded, expected 30"
    first, last = float(np.mean(losses[:5])), float(np.mean(losses[-5:]))
    assert last < 0.8 * first, (
        f"loss did not go down enough: first 5 mean {first:.3f}, last 5 mean {last:.3f}"
    )
    assert card["iterations"] == 30 and card["model_version"] == "tiny-test"
    assert card["data"]["num_train"] == 8 and card["data"]["num_val"] == 2, card["data"]
    m = card["metrics"]
    assert m is not None and 0.0 <= m["miou"] <= 1.0 and set(m["iou"]) >= {"paved", "grass"}, m
    assert card["train_time_s"] > 0 and card["machine"]["cpu_count"] >= 1
    assert (out / "model_card.md").read_text().startswith("# Model card: tiny-test")
    assert (out / "checkpoints" / "best.pt").is_file() and (out / "config.resolved.json").is_file()
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert len(lines) >= 2, f"expected a validation per epoch, got {len(lines)} lines"
    # the exported model carries the run's contract
    import onnxruntime as ort

    meta = (
        ort.InferenceSession(str(out / "model.onnx"), providers=["CPUExecutionProvider"])
        .get_modelmeta()
        .custom_metadata_map
    )
    assert json.loads(meta["input_size_hw"]) == [64, 96] and meta["model_version"] == "tiny-test"
    assert json.loads(meta["metrics"])["miou"] == pytest.approx(m["miou"])
    assert json.loads(meta["training_data"])["num_train"] == 8


def test_resume_continues_from_last_checkpoint(tmp_path, tiny_data):
    cfg = _config(tmp_path, tiny_data)
    out = tmp_path / "run"
    assert seg_train.main([str(cfg), "--out", str(out), "--max-iters", "3", "--log-level", "WARNING"]) == 0
    first = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert first["iteration"] == 3
    assert (
        seg_train.main(
            [str(cfg), "--out", str(out), "--max-iters", "5", "--resume", "--log-level", "WARNING"]
        )
        == 0
    )
    second = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert second["iteration"] == 5, f"resumed run ended at iteration {second['iteration']}, expected 5"
    assert second["loss_history"][:3] == first["loss_history"], "resume lost the earlier loss history"
    assert len(second["loss_history"]) == 5


def test_config_rejects_unknown_keys_and_bad_values(tmp_path, tiny_data):
    path = tmp_path / "bad.toml"
    path.write_text("[train]\nlearning_rate = 0.1\n")
    with pytest.raises(seg_train.ConfigError, match="learning_rate"):
        seg_train.load_config(path)
    path.write_text("[model]\ninput_size_hw = [100, 96]\n")
    with pytest.raises(seg_train.ConfigError, match="multiples of 32"):
        seg_train.load_config(path)
    cfg = seg_train.load_config(_config(tmp_path, tiny_data), ["train.lr=0.2", 'train.schedule="cosine"'])
    assert cfg.train.lr == 0.2 and cfg.train.schedule == "cosine"
    assert seg_train.main([str(tmp_path / "missing.toml")]) == 2


def test_shipped_config_loads():
    from pathlib import Path

    configs = sorted((Path(seg_train.__file__).parent / "configs").glob("fastscnn_*.toml"))
    assert configs, "no shipped training config"
    for c in configs:
        cfg = seg_train.load_config(c)
        h, w = cfg.model.input_size_hw
        assert c.stem == cfg.experiment and f"{h}x{w}" in c.stem, (
            f"{c.name}: experiment {cfg.experiment}, size {h}x{w}"
        )


def test_lr_schedules():
    tc = seg_train.TrainConfig(lr=0.1, schedule="poly", warmup_iters=10)
    assert seg_train.lr_at(0, 100, tc) == pytest.approx(0.01)
    assert seg_train.lr_at(10, 100, tc) == pytest.approx(0.1)
    assert seg_train.lr_at(99, 100, tc) < 0.01
    tc = seg_train.TrainConfig(lr=0.1, schedule="cosine")
    assert seg_train.lr_at(50, 100, tc) == pytest.approx(0.05)


def test_iou_from_confusion():
    cm = np.zeros((11, 11), np.int64)
    cm[1, 1], cm[1, 3], cm[3, 3] = 6, 2, 4  # paved: tp 6, fn 2; grass: tp 4, fp 2
    m = seg_train.iou_from_confusion(cm)
    assert m["iou"]["paved"] == pytest.approx(6 / 8) and m["iou"]["grass"] == pytest.approx(4 / 6)
    assert m["iou"]["water"] is None
    assert m["miou"] == pytest.approx((6 / 8 + 4 / 6) / 2) and m["pixel_accuracy"] == pytest.approx(10 / 12)
