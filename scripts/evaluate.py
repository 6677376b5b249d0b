#!/usr/bin/env python
"""Evaluate a fitted run against a collection's ground truth (SPEC 7 metrics).

    python scripts/evaluate.py RUN COLLECTION [--split test|train|all] [--out metrics.json]

Reads RUN/cameras.json and RUN/instances/<id>.obj, the collection's cameras.json (or CUB SfM), masks,
keypoints (keypoints.json or CUB parts: keypoint-transfer PCK) and gt/<id>.obj; prints a summary and
optionally writes every number as JSON. See fitter/evaluate.py.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fitter.collection import CollectionError
from fitter.evaluate import EvaluationError, evaluate_run, format_report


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
    args = ap.parse_args(argv)
    try:
        result = evaluate_run(args.run, args.collection, args.split, render_size=args.render_size,
                              n_samples=args.samples, progress=not args.quiet, pck_alpha=args.pck_alpha)
    except (EvaluationError, CollectionError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_report(result))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
