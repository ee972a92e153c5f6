"""The stand table (products/stand.py): known answers per hectare, classes, the CSV files."""
import csv

import numpy as np
import pytest

from forestseg.products.stand import stand_classes, stand_row, write_stand


def _trees():
    # four trees on 0.04 ha (20 x 20 m); two with a DBH
    return {"treeID": np.array([1, 2, 3, 4], np.int32), "height": np.array([30.0, 20.0, 12.5, 4.0]),
            "dbh": np.array([0.40, np.nan, 0.12, np.nan])}


def test_stand_row_known_answers():
    chm = np.array([[np.nan, 1.0], [2.5, 30.0], [0.0, 2.0]])  # 5 cells with a value, 2 above 2 m
    row = stand_row(_trees(), 400.0, chm)
    assert row["area_ha"] == 0.04 and row["trees"] == 4 and row["stems_per_ha"] == 100.0
    assert row["trees_with_dbh"] == 2
    assert row["basal_area_m2_per_ha"] == round((np.pi * 0.2 ** 2 + np.pi * 0.06 ** 2) / 0.04, 2)
    assert row["mean_dbh_cm"] == 26.0
    assert row["mean_height_m"] == 16.62  # 16.625, to the centimetre
    assert row["top_height_m"] == 16.62  # 100 per ha on 0.04 ha: the 4 tallest, all of them
    assert row["max_height_m"] == 30.0
    assert row["canopy_cover_percent"] == 40.0


def test_top_height_is_the_mean_of_the_100_tallest_per_hectare():
    heights = np.arange(1.0, 501.0) / 10.0  # 500 trees on 2 ha: the 200 tallest count
    row = stand_row({"treeID": np.arange(500), "height": heights, "dbh": np.full(500, np.nan)}, 20_000.0, None)
    assert row["top_height_m"] == round(heights[-200:].mean(), 2)
    assert row["trees_with_dbh"] == 0 and np.isnan(row["basal_area_m2_per_ha"])
    assert np.isnan(row["canopy_cover_percent"])


def test_stand_classes_count_every_tree_once():
    classes = stand_classes(_trees(), 400.0)
    dbh = classes["quantity"] == "dbh_cm"
    assert classes["from"][dbh].tolist() == [0, 5, 10, 15, 20, 25, 30, 35, 40]  # the 40 cm tree is in 40-45
    assert classes["trees"][dbh].sum() == 2 and classes["trees"][dbh][2] == 1 and classes["trees"][dbh][-1] == 1
    height = classes["quantity"] == "height_m"
    assert classes["trees"][height].sum() == 4 and classes["from"][height][-1] == 30.0
    assert np.allclose(classes["stems_per_ha"][height].sum(), 100.0)
    assert np.isclose(np.nansum(classes["basal_area_m2_per_ha"][dbh]), stand_row(_trees(), 400.0, None)
                      ["basal_area_m2_per_ha"], atol=0.01)


def test_write_stand_writes_one_row_with_units_in_the_names(tmp_path):
    write_stand(tmp_path, _trees(), 400.0, None)
    rows = list(csv.DictReader((tmp_path / "stand.csv").open()))
    assert len(rows) == 1
    assert {"area_ha", "trees", "stems_per_ha", "basal_area_m2_per_ha", "trees_with_dbh", "mean_height_m",
            "top_height_m", "canopy_cover_percent"} <= set(rows[0])
    classes = list(csv.DictReader((tmp_path / "stand_classes.csv").open()))
    assert {r["quantity"] for r in classes} == {"dbh_cm", "height_m"}


def test_area_from_the_derived_values():
    from forestseg.products.stand import area_of

    assert area_of({"area_m2": 812.5, "points": 1, "density_per_m2": 1.0}) == 812.5
    assert area_of({"points": 4000, "density_per_m2": 5.0}) == 800.0


def test_the_written_column_names_give_the_same_stand():
    trees = _trees()
    written = {"treeID": trees["treeID"], "height_m": trees["height"], "dbh_cm": trees["dbh"] * 100.0}
    assert stand_row(written, 400.0, None) == pytest.approx(stand_row(trees, 400.0, None), nan_ok=True)


@pytest.mark.parametrize("density, said", [(13.46, "als (13.5 points/m²)"), (0.12, "als (0.1 points/m²)"),
                                           (0.006, "als (0.006 points/m²)")])
def test_the_run_facts_give_a_sparse_stand_its_density_not_zero(density, said):
    from forestseg.products.summary import run_facts

    facts = run_facts({"platform": "als", "density_per_m2": density}, {"ground": {"use_existing": True},
                                                                        "raster": {"cell": 2.0}}, None, {})
    assert facts["platform"] == said
