"""How much of each instance's proportions a fit recovers (not a test): the category suite's shape-camera trade.

The suite's generator stretches every instance along the template's three axes by its own factors
(``pose.axis_scale`` in the collection's ``meta.json``, about 6% apart after the uniform part is removed). A uniform
scale is the weak-perspective camera's, so only the anisotropic part is a shape's to explain. For every fitted
instance the log of its mesh's per-axis extent, relative to the mean shape's, minus its mean over the three axes,
is regressed on the same quantity of the generator's factors. Per axis it prints the spread of the fitted and the
true log-aspects (standard deviation, in %), their correlation, and the slope: 1 when the fit recovers the
instance's proportions, 0 when it leaves them all to the camera (a turn out of the image plane foreshortens a
silhouette as a shorter body would).

    .venv/bin/python bench/shape_aspect.py WORK/full bird boot     # WORK: a bench/categories.py --work mode folder

``bench/from_truth.py`` prints the same for its fit from the true cameras (``--hold``: the cameras held there).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deformable.template import Template  # noqa: E402
from fitter.model import state_shapes  # noqa: E402
from fitter.state import FitState  # noqa: E402


def log_aspects(extents: np.ndarray) -> np.ndarray:
    """(N, 3) per-axis log extents with each row's mean removed (the part a uniform scale cannot explain)."""
    logs = np.log(extents)
    return logs - logs.mean(1, keepdims=True)


def aspect_capture(state: FitState, template: Template, col_dir: Path, ids: list[str]) -> list[dict]:
    """Per template axis (x, y, z): ``fit_sd`` and ``true_sd`` (%), ``corr`` and ``slope`` of the fitted instances'
    log-aspects against the generator's (module doc).

    Args:
        state: a fit of the instances ``ids`` of the suite collection ``col_dir``.
    """
    meta = json.loads((col_dir / "meta.json").read_text())
    scale = {d["id"]: d["pose"]["axis_scale"] for d in meta["instances"]}
    m, s = state.model, state.instances
    with torch.no_grad():
        full = template.symmetry.to_full(state_shapes(m, s))
        mean = template.symmetry.to_full(m.mean[None])[0]
    ext = (full.amax(1) - full.amin(1)).numpy() / (mean.amax(0) - mean.amin(0)).numpy()
    fit = log_aspects(ext)
    true = log_aspects(np.asarray([scale[i] for i in ids]))
    true -= true.mean(0)
    out = []
    for a in range(3):
        out.append({"fit_sd": 100 * float(fit[:, a].std()), "true_sd": 100 * float(true[:, a].std()),
                    "corr": float(np.corrcoef(fit[:, a], true[:, a])[0, 1]),
                    "slope": float(np.polyfit(true[:, a], fit[:, a], 1)[0])})
    return out


def format_capture(capture: list[dict]) -> str:
    return "; ".join(f"{axis}: sd {c['fit_sd']:.1f}% of {c['true_sd']:.1f}%, corr {c['corr']:.2f}, slope "
                     f"{c['slope']:.2f}" for axis, c in zip("xyz", capture))


def main() -> None:
    from bench.suite_run import load_suite_run

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("work", type=Path, help="a bench/categories.py --work mode folder (CATEGORY and CATEGORY_run)")
    ap.add_argument("categories", nargs="+")
    a = ap.parse_args()
    for category in a.categories:
        run = load_suite_run(a.work, category)
        print(f"{category:10s} {format_capture(aspect_capture(run.state, run.template, run.col_dir, run.ids))}")


if __name__ == "__main__":
    main()
