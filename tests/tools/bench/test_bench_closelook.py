"""The close-look benchmark renders descents over truly rough and truly safe sites."""

import json

from tools.bench.bench_closelook import default_config, main


def test_the_bench_calls_rubble_rough_and_the_pad_smooth(tmp_path, capsys):
    # two sites of each kind in rough_paved 128 (the world of session 16's unsafe landing),
    # a sweep every 0.3 m: rough ones called rough, safe ones not, all before 3.5 m
    out = tmp_path / "cl.json"
    assert main(["--world", "rough_paved:128", "--per-kind", "2", "--step-m", "0.3", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["config"]["min_cell_points"] == default_config().min_cell_points == 16
    s = rep["summary"]
    assert s["rough"]["n"] == 2 and s["rough"]["rough"] == 2, rep["rows"]
    assert s["safe"]["n"] == 2 and s["safe"]["rough"] == 0 and s["safe"]["smooth"] == 2, rep["rows"]
    assert all(r["first_verdict_height_m"] >= 3.5 for r in rep["rows"]), rep["rows"]
    assert all(r["true_roughness_m"] > 0.03 for r in rep["rows"] if r["kind"] == "rough")
    j = s["judge_ms"]  # a safe site's look judges every sweep in the band (4.5-1.5 m at 0.3 m); a rough one stops at rough
    assert j["n"] == sum(len(r["judge_ms"]) for r in rep["rows"])
    assert all(len(r["judge_ms"]) >= (8 if r["kind"] == "safe" else 1) for r in rep["rows"]), rep["rows"]
    assert 0 < j["median"] <= j["p95"] <= j["max"]
    text = capsys.readouterr().out
    assert "| truly rough | 2 | 2 |" in text and "per sweep judged" in text
