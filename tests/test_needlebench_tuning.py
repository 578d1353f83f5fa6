"""benchmarks/needlebench.py's tuned rows: the tuner on needles of its own, scored paired on the table's needles."""

import json

import pytest

from test_needlebench import ROOT, nb  # the benchmark script, loaded once as a module


@pytest.mark.slow
def test_tuned_rows_are_scored_paired_on_the_tables_needles_and_reusable(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    out, first = tmp_path / "out", tmp_path / "first.json"
    flags = ["--quick", "--controllers", "duty", "--plants", "ReducedBicycle", "--sensors", "ideal", "--workers", "1",
             "--out", str(out), "--docs", ""]
    assert nb.main([*flags, "--json", str(first)]) == 0
    results = json.loads(first.read_text())
    tuning = results["tuning"]
    assert results["columns"] == "untuned and tuned" and tuning["settings"] == nb.QUICK_TUNER
    assert tuning["seed_offset"] == nb.TUNING_SEED_OFFSET and tuning["sensor"] == "ideal"
    record = tuning["records"]["duty/ReducedBicycle"]["obstacle"]  # --quick tunes its first scenario
    assert set(record["untuned"]) == {"gain", "lookahead", "heading_gain"} and record["gains"] is not None
    assert record["validation_tuned"] <= record["validation_untuned"]  # selection never ends worse on validation
    cells = {(c["scenario"], c["setting"]): c for c in results["cells"]}
    assert sorted(cells) == [("obstacle", "tuned"), ("obstacle", "untuned"), ("two_obstacles", "untuned")]
    untuned, tuned = cells["obstacle", "untuned"], cells["obstacle", "tuned"]
    assert tuned["gains"] == record["gains"]
    assert tuned["inputs_digest"] == untuned["inputs_digest"]  # the same needles: a paired comparison
    assert tuned["observed_starts_digest"] == untuned["observed_starts_digest"]
    for name in ("rmse", "success", "target_error"):
        entry = tuned["comparison"][name]
        assert entry["low"] <= entry["difference"] <= entry["high"] and entry["needles"] == 8
        assert entry["verdict"] in ("improved", "worse", "no significant change")
    printed = capsys.readouterr().out
    assert "| obstacle | ReducedBicycle | ideal | duty | tuned |" in printed and "RMSE " in printed
    assert "duty on ReducedBicycle: 1 of 1 scenarios tuned" in printed

    # --tuned reuses the parameters without tuning and gives the same rows.
    again = tmp_path / "again.json"
    assert nb.main([*flags, "--json", str(again), "--tuned", str(first)]) == 0
    assert "tuned duty" not in capsys.readouterr().out  # no tuning stage
    reused = {(c["scenario"], c["setting"]): c for c in json.loads(again.read_text())["cells"]}
    for key in ("rmse_median", "success", "target_error_median", "turns_median"):
        assert reused["obstacle", "tuned"][key] == tuned[key]
    # ... but not for other settings (other needles, other horizons).
    with pytest.raises(SystemExit, match=r"made for other settings \(seed: 0 there, 3 here"):
        nb.main([*flags, "--json", str(again), "--tuned", str(first), "--seed", "3"])
    untuned_only = tmp_path / "untuned.json"
    assert nb.main([*flags, "--json", str(untuned_only), "--no-tune"]) == 0
    assert {c["setting"] for c in json.loads(untuned_only.read_text())["cells"]} == {"untuned"}
    with pytest.raises(SystemExit, match="has no tuned parameters"):
        nb.main([*flags, "--json", str(tmp_path / "x.json"), "--tuned", str(untuned_only)])


def test_tuned_text_and_table_rows():
    comparison = {"rmse": dict(difference=-0.0123, low=-0.015, high=-0.009, verdict="improved"),
                  "success": dict(difference=0.03, low=0.0, high=0.06, verdict="no significant change")}
    text = nb.paired_text({"comparison": comparison})
    assert text == "RMSE -0.0123 [-0.015, -0.009] mm better, success +3 [+0, +6] % n.s."
    assert nb.paired_text({}) == "-"


def test_a_default_run_scores_the_stored_tuning_made_for_its_settings():
    common = dict(scenarios=list(nb.DEFAULT_SCENARIOS), planning_path="detour", save_every=10, max_steps=0, seed=0,
                  dtype="float32")
    found = nb.stored_tuning(common, nb.TUNER)
    assert found is not None and found.endswith("-tuning.json")
    record = nb.load_tuned(found, common)  # the same check the table applies
    assert set(nb.ALL_SCENARIOS) <= set(record["scenarios"])
    # Other needles, another precision, another budget or a scenario it never tuned: tune first.
    assert nb.stored_tuning(dict(common, seed=1), nb.TUNER) is None
    assert nb.stored_tuning(dict(common, dtype="float64"), nb.TUNER) is None
    assert nb.stored_tuning(common, dict(nb.TUNER, steps=13)) is None
    assert nb.stored_tuning(dict(common, scenarios=["helix", "elsewhere"]), nb.TUNER) is None
