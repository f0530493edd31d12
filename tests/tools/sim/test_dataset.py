"""Dataset mode: labelled image pairs and UAV123-like tracking sequences, via the CLI entry."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from shared_schema.classes import LANDABLE, NUM_CLASSES, PAVED
from tools.sim import dataset
from tools.sim.scenario import parse_scenario
from tools.sim.world import SimWorld

SMALL = ["--world-size", "60", "--width", "160", "--height", "96"]


def test_images_mode_writes_pairs_and_meta(tmp_path):
    out = tmp_path / "ds"
    rc = dataset.main(["images", str(out), "--scenario", "default", "--seeds", "0:2", "--per-world", "3", *SMALL])
    assert rc == 0
    meta = json.loads((out / "meta.json").read_text())
    assert len(meta["items"]) == 6 and meta["classes"][PAVED] == "paved"
    assert meta["camera"]["width"] == 160 and len(meta["camera"]["K"]) == 3
    for it in meta["items"]:
        img = cv2.imread(str(out / it["image"]), cv2.IMREAD_UNCHANGED)
        lab = cv2.imread(str(out / it["label"]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (96, 160, 3) and img.dtype == np.uint8
        assert lab.shape == (96, 160) and lab.dtype == np.uint8
        assert lab.max() < NUM_CLASSES
        assert 5.0 <= it["altitude_m"] <= 60.0
        counts = np.bincount(lab.ravel(), minlength=NUM_CLASSES)
        assert {meta["classes"][i]: int(c) for i, c in enumerate(counts) if c} == it["class_pixels"]
    # the same arguments give byte-identical files
    out2 = tmp_path / "ds2"
    dataset.main(["images", str(out2), "--scenario", "default", "--seeds", "0:2", "--per-world", "3", *SMALL])
    for it in meta["items"]:
        assert (out / it["image"]).read_bytes() == (out2 / it["image"]).read_bytes()
        assert (out / it["label"]).read_bytes() == (out2 / it["label"]).read_bytes()


def test_tracking_mode_writes_uav123_layout(tmp_path):
    out = tmp_path / "trk"
    rc = dataset.main(["tracking", str(out), "--scenario", "default", "--seeds", "3", "--frames", "6",
                       "--width", "160", "--height", "96", "--world-size", "80"])
    assert rc == 0
    meta = json.loads((out / "meta.json").read_text())
    assert len(meta["sequences"]) == 1
    seq = meta["sequences"][0]
    sd = out / seq["dir"]
    assert sd.name == "seq_000"
    lines = (sd / "groundtruth_rect.txt").read_text().strip().split("\n")
    assert len(lines) == 6
    assert seq["area_class"] in ("paved", "hard_land", "grass", "sand")
    for f, line in enumerate(lines, start=1):
        assert (sd / "img" / f"{f:04d}.png").exists()
        mask = cv2.imread(str(sd / "masks" / f"{f:04d}.png"), cv2.IMREAD_UNCHANGED)
        assert mask.shape == (96, 160) and set(np.unique(mask)) <= {0, 255}
        x, y, w, h = (int(v) for v in line.split(","))
        ys, xs = np.nonzero(mask)
        assert (x, y, w, h) == (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1), \
            f"frame {f}: box {line} does not match the mask"
    # the camera descends: the area grows in the image
    first = [int(v) for v in lines[0].split(",")]
    last = [int(v) for v in lines[-1].split(",")]
    assert last[2] * last[3] > first[2] * first[3]
    alts = [fm["T_map_camera"][2][3] for fm in seq["frames_meta"]]
    assert alts[0] > alts[-1] + 20


def test_landing_area_choice_is_landable_and_safe(world_dicts, layout):
    make, _ = world_dicts
    w = SimWorld(parse_scenario(make()))
    area = dataset.choose_landing_area(w, np.random.default_rng(0))
    assert area.class_id in LANDABLE
    ok, why = w.is_safe_landing(*area.center_xy)
    assert ok, f"chosen centre {area.center_xy} unsafe: {why}"
    ix = int((area.center_xy[0] - w.x0) // w.resolution_m)
    iy = int((area.center_xy[1] - w.y0) // w.resolution_m)
    assert area.cells[iy, ix], "centre outside its own area"
    assert math.isfinite(area.area_m2) and area.area_m2 >= 16.0


def test_bad_arguments_fail_cleanly(tmp_path):
    assert dataset.main(["images", str(tmp_path / "x"), "--scenario", "nope", "--seeds", "0"]) == 2
    with pytest.raises(dataset.DatasetError):
        dataset.parse_seeds("a:b")
    assert dataset.parse_seeds("2:5") == [2, 3, 4] and dataset.parse_seeds("1,7") == [1, 7]
