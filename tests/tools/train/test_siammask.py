"""Siamese mask tracker training side: shapes, grid geometry, eq. 1 mask loss, pair dataset, ONNX export, tiny training + resume."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from support.track_synth import make_dataset, write_sequence

from tools.train import siammask as sm
from tools.train import track_data as td

torch.set_num_threads(1)


def _randomise_bn(net: torch.nn.Module, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.rand(m.running_mean.shape, generator=g) - 0.5)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)


@pytest.mark.parametrize("backbone,width", [("mobilenetv2", 1.0), ("resnet18", 0.25), ("resnet50", 0.125)])
def test_shapes(backbone, width):
    net = sm.SiamMask(sm.ModelConfig(backbone=sm.BackboneConfig(type=backbone, width=width), mask_size=12)).eval()
    with torch.no_grad():
        k = net.template(torch.randn(1, 3, 127, 127))
        cls, box, mask = net.track(torch.randn(1, 3, 255, 255), k)
    assert k.shape == (1, 64, 6, 6), f"{backbone}: kernel {tuple(k.shape)}"
    assert net.score_size == 25
    assert cls.shape == (1, 1, 25, 25) and box.shape == (1, 4, 25, 25) and mask.shape == (1, 144, 25, 25)
    assert bool((box > 0).all()), "box distances must be positive"


def test_bad_backbone_config():
    with pytest.raises(ValueError, match="stride"):
        sm.BackboneConfig(stages=[[1, 16, 1, 2, 1], [4, 24, 1, 1, 1]])
    with pytest.raises(ValueError, match="type"):
        sm.BackboneConfig(type="vgg")


def test_labels_follow_grid_geometry():
    # a 64 px target centred 16 px right and 8 px down of the search-crop centre -> cell (13, 14)
    c = 127.5
    box = torch.tensor([[c + 16 - 32, c + 8 - 32, c + 16 + 32, c + 8 + 32]])
    lab = sm.cls_labels(box, torch.tensor([True]), 25)[0]
    pos = (lab == 1).nonzero().float()
    assert lab[13, 14] == 1, "the cell under the target centre must be positive"
    assert torch.allclose(pos.mean(0), torch.tensor([13.0, 14.0]), atol=0.01), f"positives centred at {pos.mean(0).tolist()}"
    assert (lab == 0).sum() > 0 and (lab == -1).sum() > 0
    neg = sm.cls_labels(box, torch.tensor([False]), 25)[0]
    assert bool((neg == 0).all()), "a negative pair must have every cell negative"
    t = sm.box_targets(box, 25)[0, :, 13, 14]
    assert torch.allclose(t, torch.tensor([32.0, 32.0, 32.0, 32.0])), f"ltrb at the target cell {t.tolist()}"


def test_mask_loss_is_eq1():
    g = torch.Generator().manual_seed(0)
    m = torch.randn(3, 4, 5, generator=g)
    c = torch.where(torch.rand(3, 4, 5, generator=g) > 0.5, 1.0, -1.0)
    y = torch.tensor([1.0, -1.0, 1.0])
    ref = 0.0
    for n in range(3):
        s = sum(math.log(1 + math.exp(-float(c[n, i, j]) * float(m[n, i, j]))) for i in range(4) for j in range(5))
        ref += (1 + float(y[n])) / (2 * 4 * 5) * s
    assert float(sm.mask_loss(m, c, y, reduction="sum")) == pytest.approx(ref, rel=1e-5)
    assert float(sm.mask_loss(m, c, y)) == pytest.approx(ref / 2, rel=1e-5), "mean: divided by the 2 positive RoWs"
    # the negative RoW has no influence
    m2 = m.clone()
    m2[1] = 100.0
    assert float(sm.mask_loss(m2, c, y, reduction="sum")) == pytest.approx(ref, rel=1e-5)


def test_row_mask_targets_cut_the_right_window():
    mask = torch.zeros(1, 1, 255, 255)
    mask[0, 0, 96:160, 112:176] = 1.0  # 64x64 square centred at (144, 128): cell column 14, row 12
    t = sm.row_mask_targets(mask, torch.tensor([0]), torch.tensor([[12, 14]]), 25, 16)[0]
    # the RoW window (127 px) centred on the square holds it in its middle half
    on = (t > 0).nonzero().float()
    assert torch.allclose(on.mean(0), torch.tensor([7.5, 7.5]), atol=0.6), f"square at {on.mean(0).tolist()} in the mask"
    assert 0.2 < float((t > 0).float().mean()) < 0.3, "a 64 px square fills ~1/4 of a 127 px window"


def test_pair_dataset_geometry_and_negatives(tmp_path):
    root = make_dataset(tmp_path / "d", n_seq=2, n_frames=6, size_hw=(160, 200), seed=1)
    seqs = td.list_sequences(root)
    assert [s.name for s in seqs] == ["seq_001", "seq_002"] and all(s.masks is not None for s in seqs)
    ds = td.PairDataset(seqs, 40, td.AugmentConfig(neg_prob=0.3, blur_prob=0.0), seed=3)
    n_pos = n_neg = 0
    for k in range(40):
        it = ds[k]
        assert it["template"].shape == (127, 127, 3) and it["search"].shape == (255, 255, 3)
        if bool(it["positive"]):
            n_pos += 1
            ys, xs = np.nonzero(it["mask"][0].numpy())
            x1, y1, x2, y2 = it["box"].tolist()
            assert abs(xs.min() - x1) <= 2 and abs(xs.max() + 1 - x2) <= 2 and abs(ys.min() - y1) <= 2, (
                f"item {k}: mask bbox {(xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)} vs box {(x1, y1, x2, y2)}")
        else:
            n_neg += 1
            assert not bool(it["mask_valid"]) and float(it["mask"].sum()) == 0
    assert n_neg >= 4 and n_pos >= 20, f"{n_pos} positive / {n_neg} negative pairs for neg_prob 0.3"
    a, b = ds[5], ds[5]
    assert torch.equal(a["search"], b["search"]), "items must be reproducible"


def test_pair_gap_respected(tmp_path):
    # frame k is uniformly grey level 10 k (plus a target): the crops' means tell which frames were paired
    n = 20
    frames = np.stack([np.full((120, 160, 3), 10 * k, np.uint8) for k in range(n)])
    frames[:, 50:70, 70:90] = 255
    boxes = np.tile([70.0, 50.0, 20.0, 20.0], (n, 1))
    write_sequence(tmp_path, "seq_001", frames, boxes)
    aug = td.AugmentConfig(max_gap=3, neg_prob=0.0, blur_prob=0.0, brightness=0.0, contrast=0.0, search_scale=0.0,
                           template_scale=0.0, template_shift=0.0, search_shift_px=0.0)
    ds = td.PairDataset(td.list_sequences(tmp_path), 50, aug, seed=0)
    gaps = []
    for k in range(50):
        it = ds[k]
        i = int(round(float(it["template"][:5, :5].float().mean()) / 10))  # corner: background (or image-mean padding)
        j = int(round(float(it["search"][:5, :5].float().mean()) / 10))
        gaps.append(abs(i - j))
    assert max(gaps) <= 3, f"frame gaps {sorted(set(gaps))} exceed max_gap 3"
    assert max(gaps) >= 2, "the gap never varies: pairs are not drawn across frames"


def test_read_groundtruth_formats(tmp_path):
    p = tmp_path / "gt.txt"
    p.write_text("1,2,3,4\n5\t6\t7\t8\n0,0,0,0\nNaN,NaN,NaN,NaN\n9 10 11 12\n")
    b = td.read_groundtruth(p)
    assert b.shape == (5, 4) and b[0].tolist() == [1, 2, 3, 4] and b[4].tolist() == [9, 10, 11, 12]
    assert np.isnan(b[2]).all() and np.isnan(b[3]).all()
    p.write_text("1,2,3\n")
    with pytest.raises(td.TrackDatasetError, match="x,y,w,h"):
        td.read_groundtruth(p)


def test_onnx_matches_torch(tmp_path):
    import onnxruntime as ort

    from services.vision.tracker import TrackerContract
    from tools.train.track_export import SearchBranch, TemplateBranch, export_onnx

    torch.manual_seed(1)
    net = sm.SiamMask()
    _randomise_bn(net)
    t_path, s_path = export_onnx(net, tmp_path, model_version="t1", metrics={"val_loss": 0.5})
    rng = np.random.default_rng(0)
    z = rng.integers(0, 256, (1, 127, 127, 3), dtype=np.uint8)
    x = rng.integers(0, 256, (1, 255, 255, 3), dtype=np.uint8)
    ts = ort.InferenceSession(str(t_path), providers=["CPUExecutionProvider"])
    ss = ort.InferenceSession(str(s_path), providers=["CPUExecutionProvider"])
    k = ts.run(["kernel"], {"template": z})[0]
    outs = ss.run(["cls", "box", "mask"], {"search": x, "kernel": k})
    with torch.no_grad():
        kt = TemplateBranch(net.eval())(torch.from_numpy(z))
        ref = SearchBranch(net)(torch.from_numpy(x), kt)
    assert np.abs(k - kt.numpy()).max() < 1e-4, "template branch differs"
    for name, a, b in zip(("cls", "box", "mask"), outs, ref, strict=True):
        d = float(np.abs(a - b.numpy()).max())
        assert d < 1e-4, f"{name}: max abs diff {d} (scale {float(np.abs(b).max()):.2f})"
    meta = dict(ss.get_modelmeta().custom_metadata_map)
    c = TrackerContract.from_metadata(meta)
    assert (c.branch, c.template_size, c.search_size, c.score_size, c.mask_size) == ("search", 127, 255, 25, 16)
    assert c.metrics == {"val_loss": 0.5} and c.model_version == "t1"


def test_tiny_training_resume_and_card(tmp_path):
    from tools.train.track_train import main

    root = make_dataset(tmp_path / "data", n_seq=3, n_frames=8, size_hw=(160, 200), seed=2)
    cfg = "tools/train/configs/siammask_sim-track_mnv2s8-w1_b16_127-255.toml"
    out = tmp_path / "run"
    common = ["--out", str(out), "--set", f'data.root="{root}"', "--set", "train.num_threads=1", "--set", "train.batch_size=2",
              "--set", "data.val_fraction=0.34", "--set", "data.val_pairs=4", "--set", "train.progress=false",
              "--set", "train.val_every_iters=2", "--set", "train.warmup_iters=1", "--set", "export.eval_max_frames=4"]
    assert main([cfg, *common, "--max-iters", "2", "--set", "export.onnx=false"]) == 0
    ck = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert ck["iteration"] == 2
    assert main([cfg, *common, "--max-iters", "4", "--resume"]) == 0
    card = json.loads((out / "model_card.json").read_text())
    assert card["iterations"] == 4, f"resume did not continue to 4 iterations: {card['iterations']}"
    assert card["seconds_per_iter"] > 0 and card["machine"]["cpu_count"] >= 1
    assert card["data"]["val_sequences"] and card["metrics"]["val_loss"] > 0
    assert card["onnx"] == ["template.onnx", "search.onnx"] and (out / "search.onnx").is_file()
    assert card["tracking_eval"]["frames"] > 0 and 0.0 <= card["tracking_eval"]["success"] <= 1.0
    assert (out / "model_card.md").read_text().startswith("# Model card")
    assert len((out / "metrics.jsonl").read_text().splitlines()) >= 2
    assert main([cfg, "--out", str(out), "--set", "train.bogus=1"]) == 2, "an unknown config key must be refused"
