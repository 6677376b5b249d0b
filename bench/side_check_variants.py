#!/usr/bin/env python
"""The side check (fitter/sides.py) of a saved fit state under variants of its settings (not a test).

    OMP_NUM_THREADS=1 python bench/side_check_variants.py COLLECTION RUN CHECKPOINT \\
        --variants '{"default": {}, "steps40": {"side_check_steps": 40}}' [--template MESH] [--out FILE.json]

CHECKPOINT is a ``checkpoint.pt`` of RUN written at the end of the round before a check: a fit overwrites its
``RUN/checkpoint.pt`` every round, so copy it while the fit runs (its ``round`` is the next round's index). For each
variant (FitConfig fields over RUN's config.json) it prints which instances would swap, with their true errors (the
winner's and its unaligned turn's) when the collection has cameras.json; ``--out`` writes every instance's two
objectives (the margin ``1 - turn / winner`` > 0 swaps). The check's swaps are its only effect on the fit (a swapped
camera comes from the mask alignment, which sees no texture), so two settings that swap the same instances at every
check fit identically.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.suite_run import load_run  # noqa: E402
from deformable.cameras import rotation_error_deg  # noqa: E402
from fitter.config import FitConfig  # noqa: E402
from fitter.optimize import CollectionFitter  # noqa: E402
from fitter.sides import front_back_turn, side_objectives, turn_wins  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("collection", type=Path)
    p.add_argument("run", type=Path, help="the RUN folder whose config.json the checkpoint was written under")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--variants", default='{"default": {}}', help="JSON: name -> FitConfig fields")
    p.add_argument("--template", default=None, help="the template the fit was given (default: the collection's)")
    p.add_argument("--out", type=Path, default=None, help="write every instance's objectives here (JSON)")
    args = p.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))

    run = load_run(args.collection, args.run, args.checkpoint, args.template)
    cfg, state, ids, gt = run.cfg, run.state, run.ids, run.gt_q
    base = cfg.to_json()
    fitter = CollectionFitter(run.template, run.data, cfg, progress=False, gt_q=gt)
    flip = cfg.flips_texture(state.round)         # checks never run in the refit, so this is the schedule round
    print(f"{args.checkpoint}: the state at the start of round {state.round} ({len(ids)} instances)")
    winners = state.multiplex.best_cameras()
    err = None if gt is None else (rotation_error_deg(winners.q, gt), rotation_error_deg(front_back_turn(winners).q, gt))
    result = {"round": state.round, "variants": {}}
    if err is not None:
        result["error_winner"], result["error_turn"] = err[0].tolist(), err[1].tolist()
    for name, fields in json.loads(args.variants).items():
        vcfg = FitConfig.from_json({**base, **fields})
        t0 = time.time()
        _, objective = side_objectives(state, fitter.at_size(vcfg.coarse_size), vcfg, fitter.faces, fitter.texel_uv,
                                       fitter.sym, flip)
        seconds = time.time() - t0
        swaps = torch.nonzero(turn_wins(objective)).flatten().tolist()
        where = [ids[n] if err is None else f"{ids[n]} ({err[0][n]:.0f} -> {err[1][n]:.0f} deg)" for n in swaps]
        print(f"{name}: {len(swaps)} swaps in {seconds:.1f} s: " + (", ".join(where) or "none"))
        result["variants"][name] = {"fields": fields, "seconds": seconds, "swaps": swaps,
                                    "objective": objective.tolist()}
    if args.out is not None:
        args.out.write_text(json.dumps(result))


if __name__ == "__main__":
    main()
