"""Site-search evaluation (tools/bench/eval_sites.py): a smoke run on two small worlds (60 m),
one of them trivially safe (a flat 20 x 20 m paved pad and nothing else), and its helpers."""

from __future__ import annotations

import json
import math

import numpy as np

from tools.bench.eval_sites import DEFAULT_MODES, METHODS, WorldSpec, choose_area, flip_labels, main

FLAT_PAD = """
name = "flat_pad"
description = "one flat paved pad, nothing else"
seed = 1

[world]
size_m = 60.0
relief_m = 0.0
patch_fraction = 0.0

[search]
radius_m = 20.0

[[features]]
type = "pad"
center_m = [0.0, 0.0]
size_m = [20.0, 20.0]
"""


def test_smoke_two_small_worlds(tmp_path, capsys):
    pad = tmp_path / "flat_pad.toml"
    pad.write_text(FLAT_PAD)
    out = tmp_path / "eval.json"
    rc = main(["--world", "random:7", "--world", str(pad), "--size-m", "60", "--poses", "4", "--no-bench",
               "--json", str(out)])
    stdout = capsys.readouterr().out
    assert rc == 0
    assert "| method | labels | safe where one exists" in stdout and "| flat_pad:file |" in stdout
    rep = json.loads(out.read_text())
    assert set(rep) == {"meta", "summary", "worlds", "bench"} and rep["bench"] is None
    assert len(rep["worlds"]) == 2 and rep["meta"]["n_worlds"] == 2
    assert set(rep["summary"]) == {f"{m}/{mode}" for m in METHODS for mode in DEFAULT_MODES}
    for s in rep["summary"].values():
        for key in ("safe_rate", "no_site_rate", "unsafe_picks", "missed", "d_best_median_m", "ms_median"):
            assert key in s, f"summary lacks {key}"
    for row in rep["worlds"]:
        assert {"truth", "area", "gt", "noisy", "seconds"} <= set(row)
        for mode in DEFAULT_MODES:
            assert row[mode]["n_points"] > 1000, f"{row['world']}: tiny map in mode {mode}"
            for m in METHODS:
                j = row[mode][m]
                assert {"site", "safe", "no_site", "d_best_m", "ms"} <= set(j)
                assert (j["site"] is None) == (j["safe"] is None)
    flat = next(r for r in rep["worlds"] if r["scenario"] == "flat_pad")
    assert flat["truth"]["safe_exists"], flat["truth"]
    for mode in DEFAULT_MODES:
        j = flat[mode]["sites"]
        assert j["site"] is not None, f"{mode}: no site on a flat pad: {j['no_site']} {j['rejected']}"
        assert j["safe"], f"{mode}: site {j['site']} on a flat pad judged unsafe: {j['why']}"
        assert j["d_best_m"] is not None and j["d_best_m"] < 10.0
        assert max(abs(j["site"][0]), abs(j["site"][1])) < 10.0, f"{mode}: site {j['site']} off the pad"


def test_area_choice_is_the_pad(tmp_path):
    from tools.sim.scenario import load_scenario
    from tools.sim.world import SimWorld

    pad = tmp_path / "flat_pad.toml"
    pad.write_text(FLAT_PAD)
    scn = load_scenario(pad)
    a = choose_area(SimWorld.from_scenario(scn), scn)
    assert a["class"] == "paved" and abs(a["area_m2"] - 400.0) < 30.0, a
    assert math.hypot(*a["xy"]) < 1.0, f"area point {a['xy']} is not the pad's middle"


def test_flip_labels_fraction_and_classes():
    rng = np.random.default_rng(0)
    lab = rng.integers(1, 11, 200_000).astype(np.int16)
    lab[:1000] = -1
    out = flip_labels(lab, 0.07, np.random.default_rng(1))
    changed = out != lab
    assert np.all(out[:1000] == -1), "unlabelled points got a label"
    assert abs(changed.mean() - 0.07 * 0.995) < 0.005, f"flipped {changed.mean():.4f}, want ~0.07"
    assert out.min() >= -1 and out[1000:].min() >= 1 and out.max() <= 10


def test_world_spec_parsing():
    assert WorldSpec.parse("random:3") == WorldSpec("random", 3)
    assert WorldSpec.parse("sloped_ramp") == WorldSpec("sloped_ramp", None)
    assert WorldSpec.parse("/tmp/a.toml:5") == WorldSpec("/tmp/a.toml", 5)
    assert WorldSpec("/tmp/a.toml", None).label == "a:file"


def chosen_site(tmp_path, world, mode, name, extra):
    """eval_sites on one world and label mode: our search's row for it."""
    out = tmp_path / f"{name}.json"
    assert main(["--world", world, "--modes", mode, "--no-bench", "--json", str(out), *extra]) == 0
    return json.loads(out.read_text())["worlds"][0][mode]["sites"]


def test_flat_roof_labelled_paved_is_not_chosen(tmp_path):
    # flat_roofs seed 2: with every roof labelled paved (the shipped model's commonest
    # confusion) and the elevated test off, the search lands on the 3 m roof of a building; with
    # the test (the default) it chooses the ground. The first half checks the world still
    # tempts the search; if a simulator change makes it stop, pick another seed.
    off = tmp_path / "off.toml"
    off.write_text("drop_height_m = inf\n")
    rows = {name: chosen_site(tmp_path, "flat_roofs:2", "roofs_paved", name, extra)
            for name, extra in (("on", []), ("off", ["--search-config", str(off)]))}
    assert rows["off"]["safe"] is False and rows["off"]["site"][2] > 2.0, f"without the test: {rows['off']}"
    j = rows["on"]
    assert j["safe"] is True, f"with the test the site is unsafe: {j}"
    assert abs(j["site"][2]) < 0.5, f"site {j['site']} is not on the ground"
    assert j["rejected"]["elevated"] > 0


def test_rough_paved_rubble_is_not_chosen(tmp_path):
    # rough_paved seed 1100, ground-truth labels: the area of interest is the 14 x 12 m rough
    # patch (paved, bumps and rocks of 5-15 cm, kerbs). With the roughness limits of session 12
    # (sigma_z 5 cm, bumps 10 cm, no rough-area test) the search picks a disc there that looks
    # smooth in the sparse map and is rough in truth; with the defaults it does not. The first
    # half checks the world still tempts the search; if a simulator change makes it stop, pick
    # another seed.
    old = tmp_path / "old.toml"
    old.write_text("max_sigma_z_m = 0.05\nbump_height_m = 0.10\nrough_area_radius_m = 0.0\n")
    rows = {name: chosen_site(tmp_path, "rough_paved:1100", "gt", name, extra)
            for name, extra in (("new", []), ("old", ["--search-config", str(old)]))}
    assert rows["old"]["safe"] is False and rows["old"]["why"].startswith("rough"), f"old limits: {rows['old']}"
    j = rows["new"]
    assert j["safe"] is not False, f"a rough site chosen: {j}"
    assert j["rejected"]["rough"] + j["rejected"]["rough_area"] > rows["old"]["rejected"]["rough"]
