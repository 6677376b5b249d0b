#!/usr/bin/env python
"""Predict shape, texture and camera from one photo with the amortised f and g:
``predict.py IMAGE [--mask MASK] --run RUN [--out DIR] [--refine STEPS]``.

Writes a textured mesh.obj, camera.json and renders from the predicted and two novel views (learn/inference.py).
Without --mask the predicted silhouette is reported as the object (silhouette.png).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fitter import cli  # noqa: E402
from learn.inference import predict_file  # noqa: E402


@cli.entry
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("image")
    p.add_argument("--mask", default=None, help="object mask (white object); optional")
    p.add_argument("--box", type=float, nargs=4, default=None, metavar=("X1", "Y1", "X2", "Y2"),
                   help="object box in pixels when there is no mask (default: the whole image)")
    p.add_argument("--run", required=True, help="fit RUN with amortized/weights.pt")
    p.add_argument("--out", default=None, help="output folder (default IMAGE_STEM_pred beside the image)")
    p.add_argument("--refine", type=int, default=0, metavar="STEPS", help="test-time optimisation steps after the "
                   "prediction (learned model frozen)")
    p.add_argument("--weights", default=None, help="amortised weights (default RUN/amortized/weights.pt)")
    p.add_argument("--device", default="cpu")
    cli.add_common(p)
    a = p.parse_args(argv)
    summary = predict_file(a.image, a.run, a.mask, a.out, a.refine, a.weights, a.device, box=a.box)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
