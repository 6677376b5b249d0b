#!/usr/bin/env python
"""Where on the viewing sphere a category suite's fits err (not a test).

    .venv/bin/python bench/view_classes.py WORK/full bird horse ... [--seed 1]

For each category's RUN of ``bench/categories.py`` (``WORK/full/<cat>_run``, or ``_run_seed<S>``) the instances
within 45 degrees of the truth are grouped by how far their true view is from a front or back view (0: head-on
or from behind, 90: from the side) and, for the side views, by elevation; each group's mean and median rotation
error and median azimuth and elevation errors are printed.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def view_errors(col: Path, run: Path, category: str) -> dict[str, np.ndarray]:
    """Per instance: rotation error, true azimuth and elevation, azimuth and elevation errors (degrees)."""
    import torch

    from deformable.cameras import matrix_to_quat, viewpoint_azel
    from fitter.inputs.collection import read_cameras_json
    from fitter.results.metrics import rotation_errors
    from fitter.synthetic.category_suite import suite_category

    frame = suite_category(category).frame
    gt, pred = read_cameras_json(col / "cameras.json"), read_cameras_json(run / "cameras.json")
    ids = sorted(set(gt) & set(pred))

    def azel(R: np.ndarray) -> np.ndarray:
        q = matrix_to_quat(torch.as_tensor(np.stack([frame.rotation_from_file(r) for r in R])))
        return viewpoint_azel(q).numpy()

    a = azel(np.stack([gt[i].R for i in ids]))
    b = azel(np.stack([pred[i].R for i in ids]))
    return {"error": rotation_errors(np.stack([pred[i].R for i in ids]), np.stack([gt[i].R for i in ids])),
            "az": a[:, 0], "el": a[:, 1], "d_az": (b[:, 0] - a[:, 0] + 180.0) % 360.0 - 180.0,
            "d_el": b[:, 1] - a[:, 1]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("work", type=Path, help="bench/categories.py's WORK/full (or WORK/quick)")
    p.add_argument("categories", nargs="+")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    print("| category | view from front / back | n | mean | median | median abs az error | median abs el error |")
    print("|---|---|---|---|---|---|---|")
    for cat in args.categories:
        run = args.work / (f"{cat}_run" if args.seed == 0 else f"{cat}_run_seed{args.seed}")
        e = view_errors(args.work / cat, run, cat)
        off = np.abs((e["az"] + 90.0) % 180.0 - 90.0)          # 0 head-on or from behind, 90 from the side
        ok = e["error"] < 45.0
        groups = [("0-30", (off < 30)), ("30-60", (off >= 30) & (off < 60)), ("60-90", off >= 60),
                  ("60-90, elevation within 15", (off >= 60) & (np.abs(e["el"]) < 15))]
        for name, g in groups:
            m = g & ok
            if not m.any():
                continue
            print(f"| {cat} | {name} | {int(m.sum())} | {e['error'][m].mean():.1f} | {np.median(e['error'][m]):.1f} | "
                  f"{np.median(np.abs(e['d_az'][m])):.1f} | {np.median(np.abs(e['d_el'][m])):.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
