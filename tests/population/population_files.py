"""Landmark tables for the population tests: written row by row in the shared data set's columns."""

from __future__ import annotations

import csv

import numpy as np

from itkbiomech.population.data import _XYZ, COLUMNS

VECTOR = "Landmark displacement vector v{}"


def landmark_row(volunteer="1", name="cyst_1", side="LB", clock="2:00", quadrant="UO", rib=20.0, skin=15.0,
                 nipple=60.0, depth=120.0, displacement=(20.0, 60.0, -10.0), alignment=5.0):
    """One row: a landmark of the ``side`` breast, its nipple ``depth`` mm in front of the sternum (mm)."""
    sx = 1.0 if side == "LB" else -1.0
    sternum = np.array([0.0, -15.0, 95.0])
    nipple_p = np.array([sx * 80.0, sternum[1] - depth, 0.0])
    nipple_s = nipple_p + np.array([sx * 50.0, 85.0, -20.0])
    prone = nipple_p + np.array([sx * 20.0, 70.0, -20.0])
    supine = prone + np.asarray(displacement, float)
    r = {"VL_ID": volunteer, "Landmark name": name, "Landmark type": name.split("_")[0],
         "landmark side (prone)": side, "Time (prone)": clock, "Quadrant (prone)": quadrant,
         "Distance to nipple (prone) [mm]": nipple, "Distance to rib cage (prone) [mm]": rib,
         "Distance to skin (prone) [mm]": skin, "Distance to rib cage (supine) [mm]": rib,
         "Distance to skin (supine) [mm]": skin, "BMI": 24.0, "ribcage error mean": alignment}
    pos = {"prone": prone, "supine": supine, "sternum_prone": sternum, "sternum_supine": sternum,
           "left_nipple_prone": nipple_p * [sx, 1, 1], "right_nipple_prone": nipple_p * [-sx, 1, 1],
           "left_nipple_supine": nipple_s * [sx, 1, 1], "right_nipple_supine": nipple_s * [-sx, 1, 1]}
    for key, pattern in _XYZ.items():
        for a, v in zip("xyz", pos[key]):
            r[pattern.format(a)] = v
    for a, v in zip("xyz", np.asarray(displacement, float)):
        r[VECTOR.format(a)] = v
    assert set(COLUMNS) <= set(r)
    return r


def write_table(path, rows):
    """Write rows (dicts) as a CSV with the union of their columns, in order of appearance."""
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow(r)
    return path


def three_volunteers():
    """Six rows of three volunteers, both breasts, one central landmark."""
    return [landmark_row("1", "cyst_1"), landmark_row("1", "lymph_1", side="RB", clock="10:00"),
            landmark_row("2", "other_1", clock="central", quadrant="central", rib=40.0, skin=30.0),
            landmark_row("2", "cyst_2", clock="4:00", quadrant="LO", depth=100.0),
            landmark_row("3", "cyst_1", side="RB", clock="8:00", quadrant="LO", depth=140.0),
            landmark_row("3", "lymph_1", side="RB", clock="7:30", quadrant="LO", depth=140.0, rib=8.0)]
