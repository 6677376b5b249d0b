#!/usr/bin/env python
"""Fit the four real CUB photos of ../shared/data/photos and measure what a user sees: spikes and colours.

    OMP_NUM_THREADS=1 python bench/cub_photos.py --out OUT [--data ../shared/data] [--config C.json] [--json F]

The photos (``bird_img1.jpg``, ``bird_img2.jpg``, ``birdie1.png``, ``birdie2.png``: CUB-200-2011 images from the
CMR and U-CMR demos) come without masks, so the collection's masks are GrabCut's (``fitter.inputs.masks``, the
default central box, and for ``birdie2`` a box inside its white letterbox bands, where the default box takes the
bands for the bird). The collection goes to OUT/collection (derived files, never into the repository) and is
fitted with ``bird_ucmr555.obj`` into OUT/run, report included (OUT/run/report/instances.png).

Printed per photo (``--json`` adds the median largest stretch):
* **spikes**: each fitted mesh's edge lengths against the fitted template's, as ratios divided by their median
  (so a mesh's own scale drops out); the largest ratio and the fraction of edges beyond 3 times the median. A
  spike is a few vertices drawn far out, so a few edges stretched many times;
* **colours**: the fit's pixel loss (L1 + SSIM with the flip term, at the final resolution) of each photo under
  its low-rank texture and under its baked texture (``fitter.bake``; RUN/summary.json's ``bake``);
* the fitted azimuth and elevation (no ground truth: judge them on the report's pictures).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PHOTOS = {"bird_img1": ("bird_img1.jpg", None), "bird_img2": ("bird_img2.jpg", None),
          "birdie1": ("birdie1.png", None), "birdie2": ("birdie2.png", (8, 50, 252, 200))}


def make_collection(data: Path, out: Path) -> Path:
    import cv2

    from fitter.inputs.masks import grabcut_mask

    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(exist_ok=True)
    for name, (file, box) in PHOTOS.items():
        bgr = cv2.imread(str(data / "photos" / file), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SystemExit(f"{data / 'photos' / file}: not readable")
        cv2.imwrite(str(out / "images" / f"{name}.png"), bgr)
        mask = grabcut_mask(bgr[:, :, ::-1], box=box, iters=8 if box else 5)
        cv2.imwrite(str(out / "masks" / f"{name}.png"), mask.astype(np.uint8) * 255)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    p.add_argument("--config", default=None, help="JSON of FitConfig fields")
    p.add_argument("--json", default=None, help="also write the numbers here")
    args = p.parse_args(argv)
    data, out = Path(args.data), Path(args.out)
    if not (data / "photos").is_dir():
        print(f"skipped: {data / 'photos'} is absent (the third-party data folder)")
        return 0
    from fitter.config import FitConfig
    from fitter.results.metrics import azel_from_rotations
    from fitter.results.outputs import read_run_cameras, read_run_edge_stretch
    from fitter.run import fit_collection

    col = make_collection(data, out / "collection")
    cfg = FitConfig.load(args.config) if args.config else FitConfig()
    run = out / "run"
    summary = fit_collection(col, run, cfg, template=data / "templates" / "bird_ucmr555.obj", progress=False)
    stretch = read_run_edge_stretch(run, list(PHOTOS))
    cams = read_run_cameras(run)
    rows = {}
    for name in PHOTOS:
        r = stretch[name]
        az, el = azel_from_rotations(np.asarray(cams[name].R)[None])[0]
        rows[name] = {"max_stretch": round(float(r.max()), 2), "edges_beyond_3": round(float((r > 3).mean()), 4),
                      "azimuth": round(float(az), 1), "elevation": round(float(el), 1)}
    bake = summary.get("bake") or {}
    result = {"photos": rows, "bake": bake, "seconds": summary["seconds"],
              "median_max_stretch": float(np.median([r["max_stretch"] for r in rows.values()])),
              "config": cfg.to_json() if args.config else "defaults"}
    print(f"{'photo':10s} {'max stretch':>11s} {'edges > 3x':>10s} {'azimuth':>8s} {'elevation':>9s}")
    for name, r in rows.items():
        print(f"{name:10s} {r['max_stretch']:11.2f} {r['edges_beyond_3']:10.4f} {r['azimuth']:8.1f} "
              f"{r['elevation']:9.1f}")
    print(f"pixel loss, median: low-rank textures {bake.get('pixel_low_rank')}, baked {bake.get('pixel_baked')}; "
          f"{summary['seconds']} s; pictures: {run / 'report' / 'instances.png'}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
