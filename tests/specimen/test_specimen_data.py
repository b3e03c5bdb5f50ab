"""Compression-test files: the database layout, other CSV files, and every bad input named."""

import numpy as np
import pytest
from specimen_files import COLUMNS, HEADER, database_file

from itkbiomech.errors import InputError
from itkbiomech.specimen.data import read_phantom, read_test, series_curve


def test_database_file_is_read_with_its_specimen_and_signs(tmp_path):
    t = read_test(database_file(tmp_path / "P_A3.csv"))
    assert t.series == "A" and t.name == "P_A3"
    assert t.specimen.diameter_mm == 50.0 and t.specimen.height_mm == 30.0
    assert t.compression_mm[-1] == pytest.approx(20.0)
    assert np.all(t.force_n >= 0) and t.stress_kpa[-1] == pytest.approx(7.0 * (2 / 3) * (1 + 3 * (2 / 3) ** 2),
                                                                        rel=1e-5)


def test_other_csv_with_named_columns_and_units(tmp_path):
    p = tmp_path / "machine.csv"
    c = np.linspace(0, 0.012, 50)                            # m
    f = 0.001 * np.linspace(0, 40, 50)                       # kN
    p.write_text("disp [m],force [kN],temp\n" + "\n".join(f"{a},{b},21" for a, b in zip(c, f)))
    t = read_test(p, displacement_column="disp", force_column="force", diameter_mm=20, height_mm=15, series="B")
    assert t.compression_mm[-1] == pytest.approx(12.0) and t.force_n[-1] == pytest.approx(40.0)
    assert t.series == "B"


@pytest.mark.parametrize("make,match", [
    (lambda p: p.write_text("Compression (mm),Load (N)\n1,2\n"), "1 data rows"),
    (lambda p: database_file(p, columns=COLUMNS.replace("Load (N)", "Weight (N)")), "no force column"),
    (lambda p: database_file(p, columns=COLUMNS.replace("Load (N)", "Load")), "names no unit"),
    (lambda p: database_file(p, columns=COLUMNS.replace("Load (N)", "Load (lbf)")), "unit 'lbf'"),
    (lambda p: database_file(p, stress_factor=1e-3), "mixed units"),
    (lambda p: database_file(p, compression=np.r_[np.linspace(0, 10, 100), np.linspace(9, 12, 100)]),
     "decreases by"),
    (lambda p: database_file(p, compression=np.linspace(0, 31, 200)), "does not fit between the plates"),
    (lambda p: database_file(p, header=HEADER[:2] + HEADER[3:]), "no cylinder diameter"),
    (lambda p: p.write_text("\n".join(["Compression (mm),Load (N)"] + [f"{i},{i}" for i in range(20)]
                                      + ["3,abc"])), "is not numbers"),
    (lambda p: p.write_text("\n".join(["Compression (mm),Load (N)"] + [f"{i},{i}" for i in range(20)]
                                      + ["21,nan"])), "non-finite"),
])
def test_bad_files_are_refused_with_the_file_and_value(tmp_path, make, match):
    p = tmp_path / "X_A1.csv"
    make(p)
    with pytest.raises(InputError, match=match) as err:
        read_test(p, **({} if "Cylinder" in p.read_text() else {"diameter_mm": 50, "height_mm": 30}))
    assert str(p) in str(err.value) or "rows" in str(err.value)


def test_phantom_folder_groups_series_and_averages_them(tmp_path):
    for s, scale in (("A", 1.0), ("B", 1.1)):
        for k in (1, 2):
            database_file(tmp_path / f"P_{s}{k}.csv", scale=scale * (1 + 0.01 * k))
    tests = read_phantom(tmp_path)
    assert sorted(tests) == ["A", "B"] and [t.name for t in tests["A"]] == ["P_A1", "P_A2"]
    grid = np.linspace(0, 0.6, 31)
    a, b = series_curve(tests["A"], grid), series_curve(tests["B"], grid)
    assert b.stress_kpa[-1] / a.stress_kpa[-1] == pytest.approx(1.1, rel=1e-3)
    assert a.spread_kpa[-1] > 0
    with pytest.raises(InputError, match="beyond the shortest"):
        series_curve(tests["A"], np.linspace(0, 0.9, 10))


def test_the_database_reads(silicone_data):
    tests = read_phantom(silicone_data / "EF10_100T")
    assert {s: len(v) for s, v in tests.items()} == {"A": 5, "B": 5}
    for t in tests["A"] + tests["B"]:
        assert t.specimen.diameter_mm == 50.0 and t.specimen.height_mm == 30.0
        assert t.compression_mm[-1] == pytest.approx(20.0, abs=0.01)
