"""Reading measured prone-to-supine landmark tables, and refusing bad ones."""

import math

import numpy as np
import pytest
from population_files import landmark_row, three_volunteers, write_table

from itkbiomech.errors import InputError
from itkbiomech.population.data import read_landmarks
from itkbiomech.population.diagnosis import line_fit


def test_the_shared_table_reads_as_its_readme_describes_it(prone_supine_data):
    d = read_landmarks(prone_supine_data)
    assert len(d) == 84 and len(d.volunteers) == 42
    mag = np.linalg.norm(d.displacement_mm, axis=1)
    # the README's figures: 73.6 +- 30.2 mm, least squares 0.61 mm per mm of depth + 49 mm,
    # 63 mm on average within 15 mm of the rib cage
    assert mag.mean() == pytest.approx(73.6, abs=0.05)
    assert mag.std(ddof=1) == pytest.approx(30.2, abs=0.05)
    line = line_fit(d.prone_rib_mm, mag)
    assert line["slope_mm_per_mm"] == pytest.approx(0.61, abs=0.005)
    assert line["intercept_mm"] == pytest.approx(49.4, abs=0.05)
    assert mag[d.prone_rib_mm < 15].mean() == pytest.approx(63, abs=0.5)
    assert np.isnan(d.clock_hours).sum() == (d.quadrant == "central").sum() == 7
    assert set(d.side) == {"L", "R"}


def test_a_table_in_the_documented_columns_reads(tmp_path):
    d = read_landmarks(write_table(tmp_path / "t.csv", three_volunteers()))
    assert d.volunteers == ["1", "2", "3"]
    assert d.side.tolist() == ["L", "R", "L", "L", "R", "R"]
    assert d.clock_hours[0] == 2.0 and d.clock_hours[4] == 8.0 and d.clock_hours[5] == 7.5
    assert math.isnan(d.clock_hours[2])
    assert np.allclose(d.displacement_mm[0], (20.0, 60.0, -10.0))
    # the folder form finds landmarks.csv
    write_table(tmp_path / "landmarks.csv", three_volunteers())
    assert len(read_landmarks(tmp_path)) == 6


@pytest.mark.parametrize("change, message", [
    (lambda rows: rows[3].update({"Distance to rib cage (prone) [mm]": ""}), "volunteer 2.*rib cage"),
    (lambda rows: rows[0].update({"landmark side (prone)": "left"}), "breast side 'left'"),
    (lambda rows: rows[0].update({"Time (prone)": "25:00"}), "clock position"),
    (lambda rows: rows[0].update({"Quadrant (prone)": "XX"}), "quadrant 'XX'"),
    (lambda rows: rows[1].update({"Landmark displacement vector vy": 0.0}), "disagree with supine - prone"),
    (lambda rows: [r.update({"Distance to skin (prone) [mm]": -3.0}) for r in rows], "distance >= 0"),
])
def test_bad_rows_are_refused_with_the_row_and_the_volunteer(tmp_path, change, message):
    rows = three_volunteers()
    change(rows)
    with pytest.raises(InputError, match=message):
        read_landmarks(write_table(tmp_path / "t.csv", rows))


def test_a_missing_column_is_named(tmp_path):
    rows = three_volunteers()
    for r in rows:
        del r["Distance to rib cage (prone) [mm]"]
    with pytest.raises(InputError, match=r"missing column.*Distance to rib cage \(prone\)"):
        read_landmarks(write_table(tmp_path / "t.csv", rows))


def test_too_few_volunteers_or_landmarks_are_refused(tmp_path):
    with pytest.raises(InputError, match="1 volunteers.*at least 3 landmarks of 2 volunteers"):
        read_landmarks(write_table(tmp_path / "a.csv", [landmark_row("1", f"c_{i}") for i in range(4)]))
    with pytest.raises(InputError, match="2 landmarks of 2 volunteers"):
        read_landmarks(write_table(tmp_path / "b.csv", [landmark_row("1"), landmark_row("2")]))


def test_a_table_in_another_frame_is_refused(tmp_path):
    rows = three_volunteers()
    for r in rows:           # y flipped: the nipples move anterior from prone to supine
        for k in list(r):
            if k.endswith(" y") or k.endswith(" vy"):
                r[k] = -float(r[k])
    with pytest.raises(InputError, match="not in the rib-cage frame.*posterior"):
        read_landmarks(write_table(tmp_path / "t.csv", rows))


def test_a_missing_file_says_where_it_looked(tmp_path):
    with pytest.raises(InputError, match="landmarks.csv does not exist"):
        read_landmarks(tmp_path)
