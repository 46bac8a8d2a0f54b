"""Why `margin trajectory --search` certifies its choice on trials the choice never saw.

Four tunnels at the same distance from a nerve (a cylinder; 0.05 mm voxels, the tunnels on the
lattice's four symmetric sides, so their true preservation is one number, estimated on 200 000
trials of another seed). For each of N seeds, on 2000 trials: the 95 % lower bound of one fixed
tunnel, and the bound of the tunnel that has the best bound (as choosing finalists by their
certifying figures would). A bound holds at 95 % when it exceeds the truth in at most 5 % of the
seeds; the chosen one's does not.

    python benchmarks/selection_bias.py [N]        # N seeds, default 1000 (about 2 minutes)
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.cases import _write_image, _write_yaml  # noqa: E402

H, SHAPE, R_NERVE, R_DRILL, D = 0.05, (100, 100, 20), 0.4, 0.4, 1.3


def build(folder: Path) -> tuple[Path, float]:
    i, j, _ = np.indices(SHAPE)
    ax = 2.5
    lab = (np.hypot(i * H - ax, j * H - ax) <= R_NERVE + 1e-9).astype(np.uint8)
    _write_image(folder / "ct.nii.gz", np.full(SHAPE, 1000, np.int16), (H, H, H), (0, 0, 0))
    _write_image(folder / "labels.nii.gz", lab, (H, H, H), (0, 0, 0))
    return _write_yaml(folder / "case.yaml", {
        "image": "ct.nii.gz", "labels": "labels.nii.gz",
        "structures": [{"name": "nerve", "label": 1, "preservation": 0.9}],
        "errors": {"sources": [{"type": "gaussian", "sigma_mm": 0.3, "coupling": "shared"}]},
        "simulation": {"trials": 2000, "validation_trials": 2000, "seed": 0}}), ax


def main(n_seeds: int = 1000) -> dict:
    from margins.certify.trajectory import TunnelChecker
    from margins.certify.verify import STREAM
    from margins.engine.plan import error_model
    from margins.service import prepare
    with tempfile.TemporaryDirectory(prefix="margin-selection-") as tmp:
        case_file, ax = build(Path(tmp))
        case = prepare(case_file, Path(tmp) / "out", {"burr_radius_mm": 0.0})
        model = error_model(case)
        tunnels = [(np.array([ax + dx, ax + dy, 0.2]), np.array([ax + dx, ax + dy, 0.75]))
                   for dx, dy in ((D, 0), (-D, 0), (0, D), (0, -D))]
        checker = TunnelChecker(case, model, R_DRILL)
        checker.reseed(987654)
        truth = float(np.mean([checker.check(a, b, STREAM, lambda level: 200000)["structures"][0]["estimate"]
                               for a, b in tunnels]))
        fixed = chosen = 0
        for seed in range(n_seeds):
            checker.reseed(seed)
            bounds = [checker.check(a, b, STREAM, lambda level: 2000)["structures"][0]["lower_bound"] for a, b in tunnels]
            fixed += bounds[0] > truth
            chosen += max(bounds) > truth
    res = {"seeds": n_seeds, "trials": 2000, "confidence": 0.95, "true_preservation": round(truth, 5),
           "fixed_tunnel_bound_above_truth": fixed / n_seeds, "chosen_tunnel_bound_above_truth": chosen / n_seeds}
    print(f"{n_seeds} seeds of 2000 trials, 95 % bounds, true preservation {truth:.5f} (200 000 trials): "
          f"bound above the truth for one fixed tunnel {100 * fixed / n_seeds:.1f} %, for the best of four "
          f"{100 * chosen / n_seeds:.1f} % (a 95 % bound: at most 5 %)")
    return res


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1000)
