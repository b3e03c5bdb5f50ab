"""The docs' results tables are generated from the diagnoses' records, and the records from summary.json."""

import importlib.util
from pathlib import Path

import pytest

from itkbiomech.report.tables import TABLE_COLUMNS, diagnosis_record, diagnosis_table

ROOT = Path(__file__).resolve().parents[2]


def _tables_script():
    spec = importlib.util.spec_from_file_location("docs_tables", ROOT / "docs" / "tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _summary(status="complete"):
    return {
        "study": "phantom-x-1", "status": status, "seconds": 61.4, "noise_floor_mm": 0.181,
        "discretisation_floor": {"mean_mm": 0.284},
        "causes": [{"effect": "chest_wall_sliding", "claimed": True, "parameters": {"ct_pa_per_m": 45779.1}},
                   {"effect": "plate_pose", "claimed": False, "parameters": {}}],
        "models": [{"block_matching": {"mean_mm": 15.13}}, {"block_matching": {"mean_mm": 0.504}}],
        "gain": {"block_matching": {"baseline_mean_mm": 15.187, "model_mean_mm": 0.4788, "p": 0.0, "n": 1658}},
        "rounds": [{"threshold_mm": 3.026}],
    }


def test_a_record_keeps_the_claim_the_gain_and_the_floors():
    truth = {"effects": ["chest_wall_sliding"], "parameters": {"chest_wall_ct_pa_per_m": 45036.4}, "seed": 3}
    r = diagnosis_record(_summary(), truth, command="itkbiomech demo", version="abc1234")
    assert r["claimed"] == [{"effect": "chest_wall_sliding", "parameters": {"ct_pa_per_m": 45779.1}}]
    assert r["block_matching"] == {"baseline_mm": 15.187, "final_mm": 0.4788, "p": 0.0, "n": 1658}
    assert (r["noise_floor_mm"], r["discretisation_floor_mm"], r["threshold_mm"]) == (0.181, 0.284, 3.026)
    table = diagnosis_table([r]).splitlines()
    assert table[0] == "| " + " | ".join(TABLE_COLUMNS) + " |"
    assert table[2] == ("| phantom-x-1 | chest_wall_sliding (CT 45.0 kPa/m) | chest_wall_sliding, CT "
                        "45.8 kPa/m | 15.19 -> 0.48 mm (p = 0, n = 1658) | 0.18 / 0.28 / -; 3.03 mm | 61 s | "
                        "`itkbiomech demo` at abc1234 |")


def test_without_a_claim_the_models_own_mean_is_the_result():
    s = _summary()
    s["causes"] = [dict(s["causes"][0], claimed=False)]
    s["models"], s["gain"] = s["models"][:1], {"block_matching": None}
    r = diagnosis_record(s)
    assert r["claimed"] == [] and r["block_matching"] == {"baseline_mm": 15.13, "final_mm": 15.13, "p": None,
                                                          "n": None}
    assert "| - | nothing | 15.13 -> 15.13 mm |" in diagnosis_table([r])


def test_an_unfinished_diagnosis_is_not_a_result():
    with pytest.raises(ValueError, match="not complete"):
        diagnosis_record(_summary(status="failed"))


@pytest.mark.parametrize("page", sorted((ROOT / "docs").glob("*.md")), ids=lambda p: p.name)
def test_the_docs_tables_are_what_their_records_give(page):
    """Regenerating a page's table blocks from docs/data changes nothing: no number was retyped."""
    text = page.read_text()
    assert _tables_script().updated(text) == text, f"run: python docs/tables.py update docs/{page.name}"


def test_the_silicone_table_is_generated_from_the_validation_json():
    from itkbiomech.report.tables import silicone_record, silicone_table

    row = {"name": "P", "peak_kpa": 38.1, "baseline": {"law": "neo-hookean", "heldout_rms_kpa": 4.92},
           "refit": {"heldout_rms_kpa": 2.64}, "claimed": ["material_law"],
           "claims": [{"name": "material_law:yeoh-3", "heldout_rms_kpa": 0.917, "gain": 0.65, "p_value": 1e-5,
                       "aic_drop": 500.0, "notes": [], "effect": "material_law"}],
           "final": {"law": "yeoh-3", "parameters": [0.88, 0.056, 0.037], "parameter_names": ["c10", "c20", "c30"],
                     "mu": 0.0, "heldout_rms_kpa": 0.917, "intervals": {}},
           "p_value": 0.0016, "wall_s": 61.0,
           "rungs": [{"claimed": None, "candidates": [{"name": "plate_friction", "passes": False, "gain": 0.001,
                                                       "notes": ["... but not significantly: not identifiable"]}]}],
           "authors": {"best_by_aic": "Yeoh_o3", "best_S_kpa": 0.066,
                       "fits": {"Yeoh_o3": {"rms_kpa": 0.065, "authors_S_kpa": 0.066}}}}
    record = silicone_record({"phantoms": [row], "wall_s": 61.0}, command="itkbiomech validate silicone",
                             version="abc1234")
    table = silicone_table(record)
    assert "| P | 38.1 | 4.920 | material_law:yeoh-3 | yeoh-3: c10 0.88, c20 0.056, c30 0.037 | 0.917 |" in table
    assert "Yeoh_o3, 0.066 | 0.98 - 0.98 | not identifiable (held-out +0%) |" in table
    assert "at commit abc1234" in table


def test_the_ladder_tables_are_generated_from_the_register_summary():
    from itkbiomech.report.tables import ladder_orders_table, ladder_record, ladder_table

    def row(name, bm, cent, truth):
        return {"name": name, "block_matching": {"mean": bm, "se": 0.01, "n": 900},
                "cent_mm": {"mean": cent, "se": 0.1, "n": 4}, "smad_mm": {"mean": 0.5, "se": 0.05, "n": 4},
                "dice": {"mean": 0.85, "se": 0.02, "n": 4}, "folded_voxels": 0, "wall_s": 12.4, "elastix_s": 11.9,
                "truth_mean_mm": truth, "block_matching_regions": {"chest_wall": {"mean": 0.3, "se": 0.01, "n": 80}}}

    summary = {"study": "s", "seconds": 50.0, "models": {"baseline": {"spec": {"chest_wall": "fixed"}}},
               "table": [row("fem", 0.62, 0.9, 0.64), row("ffd", 0.29, 0.7, 0.41), row("fem+ffd", 0.28, 0.8, 0.30)],
               "targets": [{"hybrid_vs_fem": [{"hybrid": "fem+ffd", "worse_in": ["skin"],
                                               "truth_worse_in": ["chest_wall", "skin"]}]}]}
    rec = ladder_record(summary, name="twin", command="itkbiomech register", version="abc1234")
    table = ladder_table([rec]).splitlines()
    assert table[2] == ("| twin | fem | 0.62 +- 0.01 | 0.30 +- 0.01 | 0.90 +- 0.10 | 0.50 +- 0.05 | 85.0 +- 2.0 | "
                        "0.64 | 0 | 12 (12) |")
    orders = ladder_orders_table([rec]).splitlines()[2]
    assert orders == ("| twin | fem+ffd < ffd < fem | ffd < fem+ffd < fem | fem+ffd < ffd < fem | "
                      "fem+ffd: skin | fem+ffd: chest_wall, skin |")
    with pytest.raises(ValueError, match="itkbiomech register"):
        ladder_record({"study": "s"}, name="x")
