#!/usr/bin/env python
"""Amortised vs test-time optimisation vs amortised + refinement on held-out images:
``compare.py COLLECTION --run RUN [--split test] [--out DIR]``. See learn/compare.py for what is written.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fitter import cli  # noqa: E402
from learn.compare import METHODS, CompareConfig, compare  # noqa: E402


@cli.entry
def main(argv=None) -> int:
    d = CompareConfig()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("collection")
    p.add_argument("--run", required=True, help="fit RUN with amortized/weights.pt (scripts/amortize.py)")
    p.add_argument("--split", default=d.split)
    p.add_argument("--out", default=None, help="output folder (default RUN/compare)")
    p.add_argument("--methods", nargs="+", default=list(d.methods), choices=METHODS)
    p.add_argument("--refine-rounds", type=int, default=d.refine_rounds)
    p.add_argument("--refine-passes", type=int, default=d.refine_passes)
    p.add_argument("--hypotheses", type=int, default=d.hypotheses, help="camera hypotheses the refinement starts from")
    p.add_argument("--predicted", type=int, default=d.predicted,
                   help="how many of those come from g (its camera, its twin, ...); the rest from a grid")
    p.add_argument("--refine-codes", choices=("mean", "predicted"), default=d.refine_codes,
                   help="the refinement's shape and texture codes start from the mean or from f's prediction")
    p.add_argument("--optimize-rounds", type=int, default=None, help="rounds of the test-time optimisation "
                   "(default: the RUN's)")
    p.add_argument("--render-size", type=int, default=None, help="mask-IoU render side (default: original size)")
    p.add_argument("--weights", default=None, help="amortised weights (default RUN/amortized/weights.pt)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--quiet", action="store_true")
    cli.add_common(p)
    a = p.parse_args(argv)
    cli.setup_logging(a.debug)
    cfg = CompareConfig(split=a.split, methods=tuple(a.methods), refine_rounds=a.refine_rounds,
                        refine_passes=a.refine_passes, hypotheses=a.hypotheses, predicted=a.predicted,
                        refine_codes=a.refine_codes, render_size=a.render_size,
                        optimize_overrides={} if a.optimize_rounds is None else {"rounds": a.optimize_rounds})
    result = compare(a.collection, a.run, a.out, cfg, device=a.device, progress=not a.quiet, weights=a.weights)
    from learn.compare import format_table

    print(format_table(result))
    print(json.dumps({m: r for m, r in result["methods"].items()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
