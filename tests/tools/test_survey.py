"""`lars survey` (tools/survey.py) on clouds the tests write in every format.

The scene: a flat paved disc of radius 1.1 m at the origin, a 15 deg paved slope 1 m east of it
and a flat water area 1 m west of it (dense, so only its class can reject it; sparse, as LiDAR
sees water, where the file has no classes). With the default search (candidate radius 0.7 m,
edge distance 0.7 m) a site fits only within 0.4 m of the disc's centre: the centre area.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.mapping.sites import SiteSearchConfig
from shared_schema.classes import PAVED, WATER
from tools.survey import ASPRS_CLASS_MAP, SurveyInputError, main, parse_class_map

DISC_R_M = 1.1
SLOPE_DEG = 15.0
UTM = np.array([500_000.0, 5_000_000.0, 200.0])
ASPRS = {PAVED: 11, WATER: 9}  # road surface, water


def scene(seed: int = 0, water_density: float = 150.0, density: float = 150.0, noise_m: float = 0.01):
    """(pts (N,3) float64 m, labels (N,) int64 our classes): disc, slope (x > 2.1), water (x < -2.1)."""
    rng = np.random.default_rng(seed)

    def rect(x0, x1, y0, y1, dens):
        n = int((x1 - x0) * (y1 - y0) * dens)
        return np.c_[rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)]

    disc = rect(-DISC_R_M, DISC_R_M, -DISC_R_M, DISC_R_M, density)
    disc = disc[np.hypot(disc[:, 0], disc[:, 1]) <= DISC_R_M]
    slope = rect(DISC_R_M + 1, 8.0, -3.0, 3.0, density)
    water = rect(-8.0, -DISC_R_M - 1, -3.0, 3.0, water_density)
    z_slope = math.tan(math.radians(SLOPE_DEG)) * (slope[:, 0] - DISC_R_M - 1)
    pts = np.concatenate([np.c_[disc, np.zeros(len(disc))], np.c_[slope, z_slope], np.c_[water, np.full(len(water), -0.2)]])
    pts[:, 2] += rng.normal(0.0, noise_m, len(pts))
    labels = np.concatenate([np.full(len(disc) + len(slope), PAVED), np.full(len(water), WATER)])
    return pts, labels


def write_o3d(path: Path, pts: np.ndarray, labels: np.ndarray | None = None, field: str = "label") -> Path:
    import open3d as o3d

    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(np.ascontiguousarray(pts, dtype=np.float64))
    if labels is not None:
        pc.point[field] = o3d.core.Tensor(labels.astype(np.int32).reshape(-1, 1))
    assert o3d.t.io.write_point_cloud(str(path), pc), f"could not write {path}"
    return path


def write_las(path: Path, pts: np.ndarray, codes: np.ndarray) -> Path:
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets = np.floor(pts.min(axis=0))
    header.scales = np.array([0.001, 0.001, 0.001])
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    las.classification = codes.astype(np.uint8)
    las.write(str(path))  # .laz: compressed by lazrs
    return path


def run(tmp_path: Path, cloud: Path, *extra: str, out: str = "out") -> tuple[int, dict | None, Path]:
    d = tmp_path / out
    rc = main([str(cloud), "--out", str(d), *extra])
    rep = json.loads((d / "report.json").read_text()) if (d / "report.json").exists() else None
    return rc, rep, d


def write_case(kind: str, tmp_path: Path, offset: np.ndarray) -> tuple[Path, list[str]]:
    """One scene file per format; returns (path, extra CLI args)."""
    if kind == "ply_unlabelled":
        pts, _ = scene(water_density=2.0)  # no classes: water is rejected by its few echoes
        return write_o3d(tmp_path / "s.ply", pts + offset), []
    pts, lab = scene()
    pts = pts + offset
    if kind == "ply_label_map":  # a label field with its own values, mapped by a class-map file
        own = np.where(lab == PAVED, 7, 3)
        cmap = tmp_path / "map.toml"
        cmap.write_text('[classes]\n7 = "paved"\n3 = "water"\n')
        return write_o3d(tmp_path / "s.ply", pts, own, field="class"), ["--class-map", str(cmap)]
    if kind == "pcd_label":  # a label field holding our class indices
        return write_o3d(tmp_path / "s.pcd", pts, lab), []
    codes = np.vectorize(ASPRS.get)(lab)
    return write_las(tmp_path / f"s.{kind}", pts, codes), []


KINDS = ["ply_unlabelled", "ply_label_map", "pcd_label", "las", "laz"]


@pytest.mark.parametrize("kind", KINDS)
def test_best_site_on_the_flat_disc(kind, tmp_path):
    cloud, extra = write_case(kind, tmp_path, np.zeros(3))
    rc, rep, out = run(tmp_path, cloud, *extra)
    assert rc == 0 and rep is not None, f"{kind}: exit {rc}"
    assert rep["sites"], f"{kind}: no site: {rep['result']}"
    best = rep["sites"][0]
    d = math.hypot(*best["position_m"][:2])
    assert d <= 0.5, f"{kind}: best site {d:.2f} m from the disc centre (centre area: 0.4 m)"
    for s in rep["sites"]:  # no site on the slope or the water
        d = math.hypot(*s["position_m"][:2])
        assert d <= DISC_R_M, f"{kind}: site {s['rank']} at {s['position_m']} is off the flat disc"
        assert s["slope_deg"] < 3.0 and s["class"] == ("hard_land" if kind == "ply_unlabelled" else "paved")
    for key in ("score", "sigma_z_m", "slope_deg", "torque_nm", "yaw_deg", "n_points", "edge_distance_m"):
        assert best[key] is not None, f"{kind}: site term {key} missing"
    rej = rep["result"]["rejected"]
    assert rej["slope"] > 20, f"{kind}: the 15 deg slope was not rejected for slope: {rej}"
    if kind == "ply_unlabelled":
        assert rej["too_few_points"] > 5, f"sparse water not rejected for too few points: {rej}"
        assert "assumed" in rep["classes"]["source"] and rep["notes"], "the report must say classes were assumed"
    else:
        assert rep["classes"]["points_per_class"].get("water", 0) > 1000, rep["classes"]
        assert rep["result"]["classes_searched"] == ["paved"]
    assert (out / "report.md").read_text().startswith("# Landing-site survey")
    img = cv2.imread(str(out / "score_map.png"))
    assert img is not None and img.shape[:2] == (rep["score_map"]["height_px"], rep["score_map"]["width_px"])


@pytest.mark.parametrize("kind", ["las", "ply_label_map"])
def test_utm_offsets_give_the_same_site(kind, tmp_path):
    local_dir, utm_dir = tmp_path / "local", tmp_path / "utm"
    local_dir.mkdir()
    utm_dir.mkdir()
    c0, e0 = write_case(kind, local_dir, np.zeros(3))
    c1, e1 = write_case(kind, utm_dir, UTM)
    _, r0, _ = run(local_dir, c0, *e0)
    _, r1, _ = run(utm_dir, c1, *e1)
    p0 = np.array(r0["sites"][0]["position_m"])
    p1 = np.array(r1["sites"][0]["position_m"])
    err = float(np.linalg.norm(p1 - UTM - p0))
    assert err <= 0.05, f"{kind}: site moved {err:.3f} m under a UTM offset ({p0} vs {p1 - UTM})"
    assert r1["input"]["origin_m"][0] > 4e5, "no local origin was subtracted"
    assert abs(r1["sites"][0]["position_local_m"][0]) < 1e3, "local position not local"


def test_score_map_png_size(tmp_path):
    pts, lab = scene()
    cloud = write_o3d(tmp_path / "s.pcd", pts, lab)
    rc, rep, out = run(tmp_path, cloud, "--px-m", "0.05")
    assert rc == 0
    pad = SiteSearchConfig().candidate_radius_m
    span = pts[:, :2].max(axis=0) - pts[:, :2].min(axis=0) + 2 * pad
    w, h = (int(math.ceil(v / 0.05)) for v in span)
    img = cv2.imread(str(out / "score_map.png"))
    assert img.shape[1] == w, f"png width {img.shape[1]} px, want {w} ({span[0]:.2f} m at 0.05 m/px)"
    assert img.shape[0] == h + (rep["score_map"]["height_px"] - rep["score_map"]["map_height_px"])
    assert rep["score_map"]["map_height_px"] == h
    # the best site is marked: white ring pixels around its centre
    s = rep["sites"][0]["position_m"]
    u = int((s[0] - rep["score_map"]["x_min_m"]) / 0.05)
    v = int((rep["score_map"]["y_max_m"] - s[1]) / 0.05)
    r = int(round(pad / 0.05))
    ring = img[max(v - r - 2, 0):v + r + 3, max(u - r - 2, 0):u + r + 3]
    assert (ring.min(axis=2) > 240).sum() > 20, "no white ring drawn around the best site"


def test_no_site_report(tmp_path):
    pts, lab = scene()
    slope = pts[:, 0] > DISC_R_M + 0.5  # only the slope
    cloud = write_o3d(tmp_path / "slope.ply", pts[slope], lab[slope])
    rc, rep, out = run(tmp_path, cloud)
    assert rc == 0 and rep["sites"] == [], rep["sites"]
    assert rep["result"]["no_site"] == "all_candidates_rejected" and rep["result"]["rejected"]["slope"] > 0
    assert "No site" in (out / "report.md").read_text() and (out / "score_map.png").is_file()


def test_nan_rows_are_dropped(tmp_path):
    pts, lab = scene()
    pts[::50, 1] = np.nan
    rc, rep, _ = run(tmp_path, write_o3d(tmp_path / "n.ply", pts, lab))
    assert rc == 0 and rep["input"]["n_dropped_nonfinite"] == len(pts[::50])
    assert rep["sites"] and math.hypot(*rep["sites"][0]["position_m"][:2]) <= 0.5


def _bad_inputs(tmp_path: Path) -> dict[str, tuple[Path, list[str], str]]:
    pts, lab = scene()
    rng = np.random.default_rng(1)
    cases: dict[str, tuple[Path, list[str], str]] = {}
    p = tmp_path / "garbage.ply"
    p.write_bytes(rng.bytes(5000))
    cases["garbage ply"] = (p, [], "not a PLY")
    p = tmp_path / "garbage.las"
    p.write_bytes(b"hello, this is not a LAS file\n" * 20)
    cases["garbage las"] = (p, [], "not a LAS")
    p = tmp_path / "text.pcd"
    p.write_text("just some words\n" * 30)
    cases["text pcd"] = (p, [], "PCD")
    p = tmp_path / "empty.ply"
    p.write_bytes(b"")
    cases["empty file"] = (p, [], "empty")
    full = write_o3d(tmp_path / "full.ply", pts, lab).read_bytes()
    p = tmp_path / "truncated.ply"
    p.write_bytes(full[: len(full) // 2])
    cases["truncated ply"] = (p, [], "truncated")
    p = tmp_path / "t.laz"
    p.write_bytes(write_las(tmp_path / "full.laz", pts, np.full(len(pts), 2)).read_bytes()[:3000])
    cases["truncated laz"] = (p, [], "cannot read")
    p = tmp_path / "none.ply"
    p.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
    cases["no points"] = (p, [], "no points")
    nan = np.full((50, 3), np.nan)
    cases["all nan"] = (write_o3d(tmp_path / "nan.ply", nan), [], "no finite points")
    p = tmp_path / "cloud.xyzw"
    p.write_text("1 2 3\n")
    cases["unknown format"] = (p, [], "unknown point-cloud format")
    cases["missing file"] = (tmp_path / "nope.las", [], "no such file")
    good = write_o3d(tmp_path / "good.ply", pts, lab)
    m = tmp_path / "badmap.toml"
    m.write_text('1 = "paved"\n5 = "lava"\n')
    cases["unknown class name"] = (good, ["--class-map", str(m)], "unknown class 'lava'")
    c = tmp_path / "badcfg.toml"
    c.write_text("footprint_radius_m = 0.5\nwarp_drive = true\n")
    cases["unknown config key"] = (good, ["--config", str(c)], "warp_drive")
    cases["missing label field"] = (good, ["--label-field", "semantics"], "no per-point field 'semantics'")
    cases["assume non-landable"] = (good, ["--no-labels", "--assume-class", "water"], "landable")
    return cases


def test_bad_inputs_exit_2_with_a_message(tmp_path, capsys):
    for name, (path, extra, needle) in _bad_inputs(tmp_path).items():
        out = tmp_path / f"out_{name.replace(' ', '_')}"
        rc = main([str(path), "--out", str(out), *extra])
        err = capsys.readouterr().err
        assert rc == 2, f"{name}: exit code {rc}, want 2 (stderr: {err!r})"
        assert needle.lower() in err.lower(), f"{name}: message {err!r} does not mention {needle!r}"
        assert "Traceback" not in err, f"{name}: traceback on stderr"
        assert not (out / "report.json").exists(), f"{name}: a report was written for bad input"


def test_class_map_parsing_and_asprs_default():
    cmap, default = parse_class_map({"classes": {"2": "hard_land", "7": "drop", "default": "void"}})
    assert cmap == {2: 2, 7: -2} and default == 0
    with pytest.raises(SurveyInputError, match="not an integer"):
        parse_class_map({"ground": "hard_land"})
    assert ASPRS_CLASS_MAP[2] == "hard_land" and ASPRS_CLASS_MAP[11] == "paved" and ASPRS_CLASS_MAP[9] == "water"
    assert all(ASPRS_CLASS_MAP[c] == "vegetation" for c in (3, 4, 5)) and ASPRS_CLASS_MAP[6] == "building"


def test_lars_cli_routes_to_survey(tmp_path):
    from services.runtime.cli import main as lars

    pts, lab = scene()
    cloud = write_las(tmp_path / "s.las", pts, np.vectorize(ASPRS.get)(lab))
    assert lars(["survey", str(cloud), "--out", str(tmp_path / "cli")]) == 0
    rep = json.loads((tmp_path / "cli" / "report.json").read_text())
    assert rep["sites"] and rep["classes"]["source"].endswith("default ASPRS map")
