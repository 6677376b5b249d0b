"""How much the shading of a camera and of its depth-reversed twin differ (not a test).

For every instance of a category-suite collection (``bench/categories.py``'s ``WORK/MODE/CATEGORY``): its
ground-truth mesh rendered with a uniform albedo and the suite's Lambertian shading (one fixed light from above,
ambient 0.3) under the true camera and under the twin ``D R M``, which gives a mirror-symmetric shape the same
silhouette. Prints per instance the silhouettes' difference and the mean and 90th percentile of the shading's
absolute difference where both cover the pixel, and, over the collection, that mean against the spread of the
shading within one render: the cue that an unshaded fitter does not see.

    .venv/bin/python bench/twin_shading.py WORK/quick/cow WORK/quick/bird
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deformable.cameras import PixelCamera  # noqa: E402
from deformable.frame import TemplateFrame  # noqa: E402
from deformable.io import load_mesh  # noqa: E402
from fitter.inputs.collection import read_cameras_json  # noqa: E402
from fitter.synthetic.category_suite import _shade  # noqa: E402


def twin_shading(folder: Path, light=(0.3, -0.6, -1.0), ambient: float = 0.3) -> list[tuple]:
    meta = json.loads((folder / "meta.json").read_text())
    frame = TemplateFrame.from_json(meta["frame"])
    cams = read_cameras_json(folder / "cameras.json")
    light = np.asarray(light) / np.linalg.norm(light)
    out = []
    for inst in meta["instances"]:
        iid = inst["id"]
        H, W = inst["image_hw"]
        V, F = load_mesh(folder / "gt" / f"{iid}.obj")
        V = frame.points_from_file(V)
        c = cams[iid]
        cam = PixelCamera(frame.rotation_from_file(c.R), c.s, c.t)
        renders = [_shade(V, V, F, k, H, W, lambda P: np.ones((len(P), 3)), light, ambient, np.zeros(3))
                   for k in (cam, cam.depth_reversed())]
        (a, alpha_a), (b, alpha_b) = renders
        both = (alpha_a > 0.99) & (alpha_b > 0.99)
        d = np.abs(a[..., 0] - b[..., 0])[both]
        out.append((iid, float(np.abs(alpha_a - alpha_b).mean()), float(d.mean()), float(np.percentile(d, 90)),
                    float(a[..., 0][both].std())))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folders", nargs="+", type=Path)
    for folder in ap.parse_args().folders:
        rows = twin_shading(folder)
        for r in rows:
            print("%s: silhouettes differ by %.4f, shading by %.3f mean, %.3f at the 90th percentile (spread %.3f)" % r)
        print(f"{folder}: shading difference {np.mean([r[2] for r in rows]):.3f} mean against a spread of "
              f"{np.mean([r[4] for r in rows]):.3f} within one render")


if __name__ == "__main__":
    main()
