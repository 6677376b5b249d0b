#!/usr/bin/env python
"""The multiplex initialisation alone (not a test): seconds, and how near the truth its hypotheses are.

    .venv/bin/python bench/init.py demo/collection
    .venv/bin/python bench/init.py COLLECTION --config A.json --config B.json --up y --forward z

For each configuration (the defaults when none is given): prepares the collection, runs
``CollectionFitter.initialise_multiplex`` (the mask-only descent of all K hypotheses, coarse to fine) and its
prune to ``prune_init_to``, and prints the seconds and, with ground-truth cameras, the mean / median error of
each instance's best hypothesis before and after that prune (the oracle: what the fit can still find). Appends a
dated line per configuration to ``bench/results/init.md`` unless ``--no-save``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import provenance  # noqa: E402


def run_init(collection: str, overrides: dict, up: str | None, forward: str | None,
             template: str | None = None) -> dict:
    import numpy as np
    import torch

    from deformable.template import load_template
    from fitter.inputs.collection import load_collection
    from fitter.config import FitConfig
    from fitter.optimize import CollectionFitter
    from fitter.inputs.preprocess import prepare
    from fitter.run import default_split, ground_truth_quats

    cfg = FitConfig.from_json({**overrides, **({"up": up} if up else {}), **({"forward": forward} if forward else {})})
    col = load_collection(collection, ground_truth="warn")
    ids = col.subset(default_split(col, None))
    tmpl = load_template(template or col.template_path, subdivisions=cfg.template_subdivisions,
                         max_verts=cfg.template_max_verts, frame=cfg.template_frame)
    data, _ = prepare(col, ids, size=cfg.size, padding=cfg.padding, progress=False)
    gt_q = ground_truth_quats(col, data.ids, cfg.template_frame)
    fitter = CollectionFitter(tmpl, data, cfg, progress=False, gt_q=gt_q)
    for size in cfg.init_sizes:
        fitter.at_size(size)  # resizing the crops is preparation, not initialisation
    torch.manual_seed(cfg.seed)
    state = fitter.initial_state()
    t0 = time.time()
    fitter.initialise_multiplex(state)
    seconds = time.time() - t0
    out = {"n": fitter.n, "K": state.multiplex.k, "seconds": round(seconds, 2), "template_verts": tmpl.n_verts,
           "faces": {s: int(fitter.init_faces(s).shape[0]) for s in cfg.init_sizes}}
    if gt_q is not None:
        grid = np.array(fitter._oracle_each(state))
        state.multiplex = state.multiplex.prune(cfg.prune_init_to, cfg.prune_min_angle)
        kept = np.array(fitter._oracle_each(state))
        out.update(oracle_all=[round(float(grid.mean()), 2), round(float(np.median(grid)), 2)],
                   oracle_kept=[round(float(kept.mean()), 2), round(float(np.median(kept)), 2)],
                   kept_within_30=round(float((kept < 30).mean()), 3))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("collection")
    p.add_argument("--config", action="append", default=None, help="JSON of FitConfig fields (repeatable)")
    p.add_argument("--template", default=None, help="template mesh (default: the collection's)")
    p.add_argument("--up", default=None)
    p.add_argument("--forward", default=None)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--no-save", action="store_true")
    a = p.parse_args(argv)
    import torch

    if a.threads:
        torch.set_num_threads(a.threads)
    from deformable.rasterizer import backend

    for path in a.config or [None]:
        overrides = json.loads(Path(path).read_text()) if path else {}
        res = run_init(a.collection, overrides, a.up, a.forward, a.template)
        print(json.dumps({"config": overrides, **res}))
        if not a.no_save:
            provenance.append("init.md", "bench/init.py results (the multiplex initialisation alone)",
                              f"- {time.strftime('%Y-%m-%d')}, commit {provenance.commit()}, `bench/init.py "
                              f"{a.collection}{' --template ' + a.template if a.template else ''}"
                              f"{' --config ' + path if path else ''}` "
                              f"({json.dumps(overrides) if overrides else 'defaults'}), {provenance.machine()}, "
                              f"{torch.get_num_threads()} threads, {provenance.load()}, {backend()}: {json.dumps(res)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
