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


def test_class_weights_favour_rare_classes_and_are_capped():
    counts = np.zeros(len(seg_train.CLASS_NAMES), np.int64)
    counts[1], counts[3], counts[9] = 10_000, 1_000_000, 10  # paved, grass, person
    assert seg_train.class_weights_from_counts(counts, "none", 10.0) is None
    w = seg_train.class_weights_from_counts(counts, "inverse_sqrt", 10.0)
    assert w[3] == pytest.approx(1.0), "the commonest class weighs 1"
    assert w[1] == pytest.approx(10.0), f"paved at 1/100 of grass weighs sqrt(100) = 10, got {w[1]}"
    assert w[9] == pytest.approx(10.0), f"person capped at 10, got {w[9]}"
    assert w[0] == 0.0 and w[5] == 0.0, "absent classes get no weight"
    with pytest.raises(seg_train.ConfigError):
        seg_train.class_weights_from_counts(np.zeros_like(counts), "inverse_sqrt", 10.0)


def test_fine_tuning_starts_from_an_exported_model(tmp_path, tiny_data):
    """init_from an ONNX file: after one tiny step the model labels like the source, not like a fresh net."""
    import onnxruntime as ort

    from tools.train.datasets import read_rgb

    cfg = _config(tmp_path, tiny_data, onnx=True)
    src = tmp_path / "src"
    assert seg_train.main([str(cfg), "--out", str(src), "--max-iters", "30", "--log-level", "WARNING"]) == 0
    ft = tmp_path / "ft"
    args = [str(cfg), "--out", str(ft), "--max-iters", "1", "--log-level", "WARNING"]
    args += ["--set", f'train.init_from="{src / "model.onnx"}"', "--set", 'train.class_weights="inverse_sqrt"']
    args += ["--set", "train.lr=0.00001", "--set", "train.seed=5"]
    assert seg_train.main(args) == 0
    card = json.loads((ft / "model_card.json").read_text())
    assert card["initialised_from"]["iterations"] == 30, card["initialised_from"]
    assert set(card["data"]["class_weights"]) == set(seg_train.CLASS_NAMES)
    fresh = tmp_path / "fresh"
    args = [str(cfg), "--out", str(fresh), "--max-iters", "1", "--log-level", "WARNING", "--set", "train.seed=5"]
    assert seg_train.main(args) == 0

    def labels(run):
        sess = ort.InferenceSession(str(run / "model.onnx"), providers=["CPUExecutionProvider"])
        imgs = sorted((tiny_data / "images").glob("*.png"))[:4]
        return np.stack([sess.run(None, {"image": read_rgb(p)[None]})[0][0] for p in imgs])

    want = labels(src)
    same, other = float((labels(ft) == want).mean()), float((labels(fresh) == want).mean())
    # one step moves the batch-norm running statistics a tenth towards an augmented batch, and
    # a 30-iteration source has small margins: most, not all, labels survive it
    assert same > 0.75 and other < same - 0.3, (
        f"pixels labelled as the source model: fine-tuned {same:.2%}, fresh net {other:.2%}"
    )


def test_extra_roots_add_training_images_only(tmp_path, tiny_data):
    extra = write_synthetic_sim_dataset(tmp_path / "extra", 6, (64, 96), seed=3)
    cfg = seg_train.load_config(_config(tmp_path, tiny_data), [f'data.extra_roots=["{extra}"]'])
    train_ds, val_ds, summary = seg_train.build_datasets(cfg)
    base_train, base_val, _ = seg_train.build_datasets(seg_train.load_config(_config(tmp_path, tiny_data)))
    assert len(train_ds) == len(base_train) + 6 and summary["extra_roots"] == {str(extra): 6}
    assert [p for p, _ in val_ds.pairs] == [p for p, _ in base_val.pairs], "validation split changed"
    bad = seg_train.load_config(_config(tmp_path, tiny_data), [f'data.extra_roots=["{tmp_path / "none"}"]'])
    with pytest.raises((seg_train.ConfigError, ValueError, FileNotFoundError)):
        seg_train.build_datasets(bad)
