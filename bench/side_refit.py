#!/usr/bin/env python
"""Whether a finished fit's wrong sides are held by the instances' own codes (not a test).

    OMP_NUM_THREADS=1 python bench/side_refit.py COLLECTION RUN [--rounds 8] [--template MESH]

From RUN's final checkpoint, every instance gets two hypotheses: its winner and the winner's front-back turn
(aligned to the mask under the mean shape, as the side check aligns it), each with its own shape and texture codes
started from zero, refined for ``--rounds`` rounds under the RUN's shared model, frozen (the fitter's test-time fit
with ``hypothesis_codes``; no restarts, no side checks). An instance whose turn ends with the lower objective
(``w_mask`` mask + ``w_pixel`` pixel loss) would be turned by a check that refits both sides; with the truth in
cameras.json the script says which of those turns are right. The margin is ``1 - turn / winner``.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.suite_run import load_run  # noqa: E402
from deformable.cameras import NDCCameras, rotation_error_deg  # noqa: E402
from fitter.model import InstanceState  # noqa: E402
from fitter.multiplex import Multiplex  # noqa: E402
from fitter.optimize import CollectionFitter  # noqa: E402
from fitter.sides import align_to_masks, front_back_turn  # noqa: E402
from fitter.state import FitState  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("collection", type=Path)
    p.add_argument("run", type=Path)
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--template", default=None, help="the template the fit was given (default: the collection's)")
    args = p.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))

    run = load_run(args.collection, args.run, args.run / "checkpoint.pt", args.template)
    base, done, gt = run.cfg, run.state, run.gt_q
    cfg = dataclasses.replace(base, freeze_shared=True, hypothesis_codes=True, rounds=args.rounds, prune_round=0,
                              prune_to=2, restarts=False, side_checks=(), refit_rounds=0)
    fitter = CollectionFitter(run.template, run.data, cfg, progress=False, gt_q=gt)
    mp0 = done.multiplex
    rows, best = torch.arange(mp0.n), mp0.best()
    winners = mp0.best_cameras().detach()
    mean = fitter.sym.to_full(done.model.mean.detach()[None]).expand(mp0.n, -1, -1).contiguous()
    turns = align_to_masks(mean, fitter.faces, front_back_turn(winners)[:, None], fitter.at_size(base.coarse_size),
                           base, base.side_check_align_steps)[:, 0]
    mp = Multiplex.from_cameras(NDCCameras.cat([winners[:, None], turns[:, None]], dim=1))
    mp.light = mp0.light[rows, best][:, None].expand(-1, 2, -1).clone()
    inst = InstanceState.zeros(mp0.n, done.model, free_texture=cfg.free_texture, proportions=cfg.proportions)
    t0 = time.time()
    out = fitter.fit(FitState(round=0, model=done.model, instances=inst, multiplex=mp), initialise=False)
    objective = cfg.w_mask * out.multiplex.mask_loss + cfg.w_pixel * out.multiplex.pixel_loss     # (N, 2)
    margin = 1.0 - objective[:, 1] / objective[:, 0]
    print(f"{args.run}: {mp0.n} instances, both sides refitted for {args.rounds} rounds in {time.time() - t0:.0f} s")
    turned = torch.nonzero(margin > 0).flatten().tolist()
    if gt is None:
        print("turns scoring lower:", [(run.ids[n], round(float(margin[n]), 3)) for n in turned])
        return
    e_win = rotation_error_deg(winners.q, gt)
    e_turn = rotation_error_deg(out.multiplex.q[:, 1], gt)
    wrong = e_win > 90
    print(f"turns scoring lower: {len(turned)}; right (winner beyond 90 degrees, turn within): "
          f"{[(run.ids[n], round(float(margin[n]), 3)) for n in turned if wrong[n] and e_turn[n] < 90]}; "
          f"wrong: {[(run.ids[n], round(float(margin[n]), 3)) for n in turned if not wrong[n] and e_turn[n] > 90]}")
    far = torch.nonzero(wrong).flatten().tolist()
    print(f"winners beyond 90 degrees: {[(run.ids[n], round(float(margin[n]), 3)) for n in far]}")
    print(f"largest margin of a winner within 90 degrees: {float(margin[~wrong].max()):.3f}")


if __name__ == "__main__":
    main()
