"""Where the fit goes when it starts at the true cameras (not a test): the objective's own precision.

For each category of a finished ``bench/categories.py --work`` folder, the collection is fitted again with one
hypothesis per instance placed at the instance's true rotation (its scale and translation fitted to the mask by the
usual initialisation with the rotation held), no restarts, and otherwise the given configuration (the defaults
unless ``--config``). The rotation then moves only as the objective and the co-learned shape pull it, so the final
error splits a category's median into two parts:

* the fit's median minus this one: the search (the multiplex, the pruning, a shared model learned under wrong
  cameras);
* this one: the objective (data terms, priors and shape family), which no search can get below.

It prints, per category, the median and mean rotation error after the first round and at the end, and the final
losses of the fit, beside the standard fit's (``CATEGORY_run``) when the folder has it. ``--hold`` keeps the
rotations at the truth (learning rate 0): the shape the model learns under correct cameras. ``--release R`` then
frees them for R more rounds (with ``--release-config``'s overrides, e.g. a frozen shape or another camera learning
rate) and prints their error after each: whether the truth is where the objective keeps a camera once its shape
was learned there. It also prints how much of the instances' proportions the final shapes hold
(``bench/shape_aspect.py``).

    .venv/bin/python bench/from_truth.py WORK/full bird car --threads 1
    .venv/bin/python bench/from_truth.py WORK/full bird --config C.json    # a variant of the objective
    .venv/bin/python bench/from_truth.py WORK/full bird --hold --release 8 --release-config R.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deformable.cameras import rotation_error_deg  # noqa: E402
from deformable.template import load_template  # noqa: E402
from fitter.config import FitConfig  # noqa: E402
from fitter.inputs.collection import load_collection  # noqa: E402
from fitter.inputs.preprocess import prepare  # noqa: E402
from fitter.optimize import CollectionFitter  # noqa: E402
from fitter.run import default_split, ground_truth_quats  # noqa: E402
from fitter.synthetic.category_suite import FULL, QUICK, SUITE, make_category_collection  # noqa: E402
from bench.shape_aspect import aspect_capture, format_capture  # noqa: E402

# One hypothesis per instance, held at the truth through the initialisation (which fits its scale and translation).
FROM_TRUTH = {"grid": [1, 1], "prune_init_to": 1, "prune_to": 1, "restarts": False, "lr_init_rot": 0.0}


def fit_from_truth(col_dir: Path, overrides: dict, hold: bool, release: int = 0, release_overrides: dict | None = None
                   ) -> dict:
    """Fit ``col_dir`` from its true cameras; returns the errors after the first round and at the end, and the
    final round's mean mask and pixel losses; with ``release`` (after ``hold``) the schedule goes on for that many
    rounds with the rotations free (at the configured learning rate) and ``release_overrides`` applied, and
    ``released`` holds the (median, mean) error after each; ``aspect``: how much of the instances' proportions
    the final shapes hold (:func:`bench.shape_aspect.aspect_capture`)."""
    cat = next(c for c in SUITE if c.name == col_dir.name)
    if not (col_dir / "meta.json").is_file():      # the suite's generator is seeded: the same collection
        make_category_collection(cat, col_dir, QUICK if col_dir.parent.name == "quick" else FULL)
    free = {**overrides, **FROM_TRUTH, "up": cat.up, "forward": cat.forward}     # the configuration without the hold
    cfg = FitConfig.from_json({**free, **({"lr_cam_rot": 0.0} if hold else {})})
    col = load_collection(col_dir, ground_truth="warn")
    template = load_template(col.template_path, subdivisions=cfg.template_subdivisions,
                             max_verts=cfg.template_max_verts, frame=cfg.template_frame)
    data, _ = prepare(col, col.subset(default_split(col, None)), size=cfg.size, padding=cfg.padding, progress=False,
                      plausibility="skip")
    gt_q = ground_truth_quats(col, list(data.ids), cfg.template_frame)
    torch.manual_seed(cfg.seed)
    fitter = CollectionFitter(template, data, cfg, progress=False, gt_q=gt_q)
    state = fitter.initial_state()
    state.multiplex.q[:] = gt_q[:, None].to(state.multiplex.q)
    first = {}

    def errors(st) -> np.ndarray:
        return rotation_error_deg(st.multiplex.q[:, 0], gt_q).numpy()

    def on_round(st):
        if st.round == 1:
            first["err"] = errors(st)

    state = fitter.fit(state, on_round=on_round)
    released = []
    if release > 0:
        fitter.cfg = FitConfig.from_json({**free, **(release_overrides or {}), "rounds": cfg.rounds + release})

        def on_release(st):
            e = errors(st)
            released.append((float(np.median(e)), float(e.mean())))

        state = fitter.fit(state, on_round=on_release)
    err = errors(state)
    last = state.history[-1]
    return {"first": first["err"], "final": err, "mask": last.get("mask"), "pixel": last.get("pixel"),
            "released": released, "aspect": aspect_capture(state, template, col_dir, list(data.ids))}


def standard_fit(work: Path, category: str) -> str:
    """The standard fit's median / mean and final losses, from its RUN's log, or '' when there is none."""
    log = work / f"{category}_run" / "log.jsonl"
    if not log.is_file():
        return ""
    last = [json.loads(line) for line in log.read_text().splitlines() if line.strip()][-1]
    return (f" | standard fit {last['rot_err_median']:5.2f} / {last['rot_err_mean']:5.2f}, "
            f"mask {last['mask']:.4f} pixel {last['pixel']:.4f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("work", type=Path, help="a bench/categories.py --work mode folder (CATEGORY inside; built when "
                    "missing)")
    ap.add_argument("categories", nargs="+")
    ap.add_argument("--config", type=Path, help="JSON of FitConfig overrides (default: the defaults)")
    ap.add_argument("--hold", action="store_true", help="keep the rotations at the truth")
    ap.add_argument("--release", type=int, default=0, metavar="R",
                    help="with --hold: R more rounds with the rotations free")
    ap.add_argument("--release-config", type=Path, help="JSON of FitConfig overrides for the released rounds")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    if a.release and not a.hold:
        ap.error("--release needs --hold")
    torch.set_num_threads(a.threads)
    overrides = json.loads(a.config.read_text()) if a.config else {}
    release_overrides = json.loads(a.release_config.read_text()) if a.release_config else {}
    for category in a.categories:
        r = fit_from_truth(a.work / category, overrides, a.hold, a.release, release_overrides)
        print(f"{category:10s} from the truth: round 1 {np.median(r['first']):5.2f} / {r['first'].mean():5.2f}, "
              f"final {np.median(r['final']):5.2f} / {r['final'].mean():5.2f}, "
              f"mask {r['mask']:.4f} pixel {r['pixel']:.4f}" + standard_fit(a.work, category)
              + "  (median / mean degrees)", flush=True)
        print(f"{'':10s} proportions: {format_capture(r['aspect'])}", flush=True)
        if r["released"]:
            print(f"{'':10s} released, after each round: "
                  + ", ".join(f"{med:.2f} / {mean:.2f}" for med, mean in r["released"]), flush=True)


if __name__ == "__main__":
    main()
