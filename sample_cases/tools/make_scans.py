"""Deterministic example inputs for `margin tre` and `margin scanner` (README worked examples).

* fiducials.csv / targets.csv: the four bone-implanted fiducials of the sample temporal bone
  (sample_cases/temporal_bone/fiducials.mrk.json) and three targets (the mastoid, the facial nerve's
  second genu, and a point far away on the other side of the head).
* phantom.csv: the seed's 4 x 4 x 4 sphere phantom; scan1-3.csv: three simulated CT scans of it by a
  scanner that stretches by A (below), each in a random pose, with 0.15 mm localisation noise.
"""

from pathlib import Path

import numpy as np

from margins.characterise.scanner import phantom_points, random_rotation, simulate_scan
from margins.core.points import write_points_csv

HERE = Path(__file__).resolve().parent
A = np.array([[1.0012, 0.0002, -0.0001], [0.0002, 0.9991, 0.0003], [-0.0001, 0.0003, 1.0020]])

if __name__ == "__main__":
    rng = np.random.default_rng(2016)
    write_points_csv(HERE / "fiducials.csv",
                     [[-18.0, -32.0, 26.0], [-21.0, 30.0, 30.0], [-17.0, 34.0, -27.0], [-23.0, -28.0, -31.0]],
                     ["anterosuperior", "posterosuperior", "posteroinferior", "anteroinferior"])
    write_points_csv(HERE / "targets.csv", [[-8.0, 0.0, 0.0], [-3.9, 0.6, 2.4], [120.0, 0.0, 0.0]],
                     ["mastoid", "second_genu", "far_side"])
    names, pts = phantom_points()
    write_points_csv(HERE / "phantom.csv", pts, names)
    for k in range(3):
        scan = simulate_scan(pts, A, rng, 0.15, rotation=random_rotation(rng), offset_mm=rng.normal(0, 20, 3))
        write_points_csv(HERE / f"scan{k + 1}.csv", scan, names)
