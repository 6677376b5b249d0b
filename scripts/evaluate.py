#!/usr/bin/env python
"""Evaluate a fitted run against a collection's ground truth (SPEC 7 metrics).

    python scripts/evaluate.py RUN COLLECTION [--split test|train|all] [--out metrics.json]

Reads RUN/cameras.json and RUN/instances/<id>.obj, the collection's cameras.json (or CUB SfM), masks,
keypoints (keypoints.json or CUB parts: keypoint-transfer PCK) and gt/<id>.obj; prints a summary and
optionally writes every number as JSON. See fitter/evaluate.py.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deformable import atomic  # noqa: E402
from fitter import cli  # noqa: E402
from fitter.evaluate import evaluate_run, format_report  # noqa: E402
from fitter.outputs import finite_json  # noqa: E402


@cli.entry
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="run folder written by fit_collection.py (cameras.json, instances/)")
    ap.add_argument("collection", type=Path, help="collection folder with ground truth (cameras.json, masks/, gt/)")
    ap.add_argument("--split", default="all", choices=["test", "train", "all"],
                    help="instances to evaluate (splits.json / CUB split files); default all")
    ap.add_argument("--out", type=Path, default=None, help="write the metrics as JSON here")
    ap.add_argument("--render-size", type=int, default=None,
                    help="silhouette render side for the mask IoU (default: the original image resolution)")
    ap.add_argument("--samples", type=int, default=4000, help="surface samples per mesh for the shape error")
    ap.add_argument("--pck-alpha", type=float, default=0.1,
                    help="keypoint-transfer threshold as a fraction of the target's box size (default 0.1: PCK@0.1)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    cli.add_common(ap)
    args = ap.parse_args(argv)
    result = evaluate_run(args.run, args.collection, args.split, render_size=args.render_size,
                          n_samples=args.samples, progress=not args.quiet, pck_alpha=args.pck_alpha)
    print(format_report(result))
    if args.out is not None:
        atomic.write_json(args.out, finite_json(result), indent=1)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
