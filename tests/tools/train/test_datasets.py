"""Dataset loaders (simulator layout, colour-coded masks with a class map) and augmentation."""

import json

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from shared_schema.classes import CLASS_INDEX, CLASSES, NUM_CLASSES  # noqa: E402
from tools.train import datasets as ds  # noqa: E402
from tools.train.fastscnn import DEFAULT_MEAN, DEFAULT_STD  # noqa: E402

torch.set_num_threads(1)

# A foreign dataset: its own class names and colours (like the Semantic Drone Dataset).
FOREIGN = [
    ("unlabeled", (0, 0, 0)),
    ("paved-area", (128, 64, 128)),
    ("grass", (0, 102, 0)),
    ("gravel", (112, 103, 87)),
    ("water", (28, 42, 168)),
    ("tree", (51, 51, 0)),
    ("person", (255, 22, 96)),
    ("conflicting", (255, 0, 0)),
]
MAP = {
    "paved-area": "paved",
    "grass": "grass",
    "gravel": "hard_land",
    "water": "water",
    "tree": "vegetation",
    "person": "person",
    "conflicting": "ignore",
}  # "unlabeled" left out -> unmapped policy


def _write_colour_dataset(root, n=3, hw=(40, 60)):
    (root / "imgs").mkdir(parents=True)
    (root / "masks").mkdir()
    with (root / "class_dict.csv").open("w") as f:
        f.write("name, r, g, b\n")
        for name, (r, g, b) in FOREIGN:
            f.write(f"{name}, {r}, {g}, {b}\n")
    rng = np.random.default_rng(0)
    truth = []
    for k in range(n):
        idx = rng.integers(0, len(FOREIGN), size=hw)
        idx[0, 0] = 0  # make sure 'unlabeled' occurs
        idx[0, 1] = 7  # and 'conflicting'
        mask = np.array([c for _, c in FOREIGN], np.uint8)[idx]
        mask[1, 1] = (1, 2, 3)  # a colour in no class_dict row
        cv2.imwrite(str(root / "masks" / f"f{k}.png"), cv2.cvtColor(mask, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "imgs" / f"f{k}.jpg"), rng.integers(0, 256, (*hw, 3), dtype=np.uint8))
        truth.append(idx)
    return truth


def _expected(idx, unmapped):
    out = np.empty(idx.shape, np.uint8)
    for j, (name, _) in enumerate(FOREIGN):
        dst = MAP.get(name, unmapped)
        out[idx == j] = ds.IGNORE_INDEX if dst == "ignore" else CLASS_INDEX[dst]
    out[1, 1] = ds.IGNORE_INDEX
    return out


@pytest.mark.parametrize("fmt", ["toml", "csv"])
@pytest.mark.parametrize("unmapped", ["void", "ignore"])
def test_colour_dataset_with_class_map(tmp_path, fmt, unmapped):
    truth = _write_colour_dataset(tmp_path)
    if fmt == "toml":
        cmap = tmp_path / "map.toml"
        cmap.write_text("[map]\n" + "".join(f'"{k}" = "{v}"\n' for k, v in MAP.items()))
    else:
        cmap = tmp_path / "map.csv"
        cmap.write_text("dataset_class,our_class\n" + "".join(f"{k},{v}\n" for k, v in MAP.items()))
    dec = ds.ColourMaskDecoder(
        ds.read_class_dict(tmp_path / "class_dict.csv"), ds.read_class_map(cmap), unmapped
    )
    pairs = ds.pair_files(tmp_path / "imgs", tmp_path / "masks")
    assert [p[0].stem for p in pairs] == ["f0", "f1", "f2"], f"pairs {pairs}"
    for (_img_path, mask_path), idx in zip(pairs, truth, strict=True):
        got = dec(mask_path)
        want = _expected(idx, unmapped)
        wrong = int((got != want).sum())
        assert wrong == 0, f"{mask_path.name} ({fmt}, unmapped={unmapped}): {wrong} pixels mapped wrongly"
    # and through the torch dataset (validation mode: resize only)
    d = ds.SegmentationDataset(pairs, dec, (32, 64), DEFAULT_MEAN, DEFAULT_STD, augment=None)
    x, y = d[0]
    assert x.shape == (3, 32, 64) and x.dtype == torch.float32, f"x {x.shape} {x.dtype}"
    assert y.shape == (32, 64) and y.dtype == torch.int64, f"y {y.shape} {y.dtype}"
    allowed = set(_expected(truth[0], unmapped).ravel().tolist())
    assert set(y.unique().tolist()) <= allowed, f"labels {set(y.unique().tolist())} not within {allowed}"


def test_class_map_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[map]\n"grass" = "lawn"\n')
    with pytest.raises(ds.DatasetError, match="lawn"):
        ds.read_class_map(bad)
    ok = tmp_path / "ok.toml"
    ok.write_text('"no-such-class" = "grass"\n')
    with pytest.raises(ds.DatasetError, match="no-such-class"):
        ds.ColourMaskDecoder(FOREIGN, ds.read_class_map(ok))
    with pytest.raises(ds.DatasetError, match="not found"):
        ds.read_class_map(tmp_path / "missing.csv")


def test_sim_dataset_layout(tmp_path):
    root = ds.write_synthetic_sim_dataset(tmp_path / "sim", 4, (64, 96), seed=1)
    pairs, meta = ds.sim_dataset_pairs(root)
    assert len(pairs) == 4 and meta["count"] == 4, f"{len(pairs)} pairs, meta {meta}"
    lbl = ds.IndexMaskDecoder()(pairs[0][1])
    assert lbl.dtype == np.uint8 and lbl.shape == (64, 96) and lbl.max() < NUM_CLASSES
    cv2.imwrite(str(pairs[1][1]), np.full((64, 96), 42, np.uint8))  # out-of-table value
    with pytest.raises(ds.DatasetError, match="outside"):
        ds.IndexMaskDecoder()(pairs[1][1])
    train, val = ds.split_pairs(pairs, 0.25, seed=0)
    assert len(train) == 3 and len(val) == 1 and not set(train) & set(val)
    assert ds.split_pairs(pairs, 0.25, seed=0) == (train, val), "split is not deterministic"


def test_augmentation_keeps_image_and_label_aligned():
    # image = the class colour of each label pixel: after a geometric augmentation (noise and
    # brightness off) every pixel's colour must still be its label's colour.
    rng = np.random.default_rng(3)
    label = np.zeros((90, 120), np.uint8)
    label[:, 60:] = 3
    label[20:50, 10:40] = 1
    label[60:, :30] = 7
    lut = np.array([c.rgb for c in CLASSES], np.uint8)
    image = lut[label]
    cfg = ds.AugmentConfig(channel_noise_std=0, pixel_noise_std=0, brightness=0.0)
    for _ in range(20):
        img, lbl = ds.augment_pair(image, label, (64, 96), cfg, rng)
        assert img.shape == (64, 96, 3) and lbl.shape == (64, 96), f"shapes {img.shape} {lbl.shape}"
        valid = lbl != ds.IGNORE_INDEX
        assert valid.mean() > 0.2, "augmented view is mostly padding"
        # compare away from class borders (linear image resize blends colours there)
        interior = valid & (
            cv2.erode(lbl, np.ones((5, 5), np.uint8)) == cv2.dilate(lbl, np.ones((5, 5), np.uint8))
        )
        diff = np.abs(img[interior].astype(int) - lut[lbl[interior]].astype(int)).max(initial=0)
        assert diff <= 2, f"image colour differs from label colour by {diff} inside regions"


def test_flip_happens_about_half_the_time():
    rng = np.random.default_rng(5)
    label = np.zeros((64, 96), np.uint8)
    label[:, :20] = 2
    image = np.zeros((64, 96, 3), np.uint8)
    cfg = ds.AugmentConfig(
        scale_min=1.0, scale_max=1.0, channel_noise_std=0, pixel_noise_std=0, brightness=0.0
    )
    flipped = 0
    for _ in range(40):
        _, lbl = ds.augment_pair(image, label, (64, 96), cfg, rng)
        if np.array_equal(lbl, label[:, ::-1]):
            flipped += 1
        else:
            assert np.array_equal(lbl, label), "scale-1 view is neither the image nor its mirror"
    assert 8 <= flipped <= 32, f"{flipped}/40 views flipped, expected about half"


def test_colour_noise_and_brightness_change_pixels():
    rng = np.random.default_rng(0)
    image = np.full((64, 64, 3), 100, np.uint8)
    label = np.zeros((64, 64), np.uint8)
    cfg = ds.AugmentConfig(scale_min=1.0, scale_max=1.0, hflip=False)
    means = [ds.augment_pair(image, label, (64, 64), cfg, rng)[0].mean(axis=(0, 1)) for _ in range(10)]
    spread = np.ptp(np.array(means), axis=0)
    assert spread.min() > 2.0, f"per-channel means hardly vary over draws: spread {spread}"
    json.dumps(ds.summarize_meta({"a": 1, "b": list(range(1000))}))


def test_split_by_world_keeps_worlds_apart():
    pairs = [(f"i{k}", f"l{k}") for k in range(100)]
    groups = [f"random:{k // 10}" for k in range(100)]  # 10 worlds of 10 views
    train, val = ds.split_pairs(pairs, 0.1, seed=0, groups=groups)
    world = dict(zip(pairs, groups, strict=True))
    assert len(val) == 10 and len({world[p] for p in val}) == 1, (
        f"val worlds {sorted({world[p] for p in val})}"
    )
    assert not {world[p] for p in val} & {world[p] for p in train}, "a world is in both train and val"
    # two worlds only: one world would be 50 % val, so it falls back to a per-image split
    train, val = ds.split_pairs(pairs, 0.1, seed=0, groups=[f"w{k % 2}" for k in range(100)])
    assert len(val) == 10 and len(train) == 90


def test_sim_meta_groups_and_class_table_check(tmp_path):
    root = ds.write_synthetic_sim_dataset(tmp_path / "sim", 4, (64, 96), seed=1)
    pairs, _ = ds.sim_dataset_pairs(root)
    meta = {
        "items": [
            {"image": f"images/{p[0].stem}.png", "scenario": "s", "seed": k // 2} for k, p in enumerate(pairs)
        ]
    }
    assert ds.sim_groups(pairs, meta) == ["s:0", "s:0", "s:1", "s:1"]
    assert ds.sim_groups(pairs, {}) is None
    (root / "meta.json").write_text(json.dumps({"class_table_digest": "ffffffffffffffff", "classes": ["a"]}))
    with pytest.raises(ds.DatasetError, match="class table digest"):
        ds.sim_dataset_pairs(root)
