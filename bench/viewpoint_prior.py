"""Would a viewpoint prior learned from the collection pick the right hypotheses? (offline, not a test)

For each category RUN of a ``bench/categories.py --work`` folder: every kept hypothesis is scored by its log
softmin weight plus ``lambda`` times the log of a leave-one-out density of viewing directions, a von Mises-Fisher
kernel (concentration ``kappa``) over the *other* instances' hypotheses weighted by their softmin weights (the
collection's own viewpoint distribution, the one whose entropy U-CMR reports). Prints the mean / median rotation
error and the fraction beyond 45 degrees of the highest-scoring hypotheses for each (kappa, lambda); lambda 0 is
the fit's own choice.

    .venv/bin/python bench/viewpoint_prior.py WORK/full --kappa 4 8 16 --lam 0 1 4 8 16 32 64
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deformable.cameras import PixelCamera  # noqa: E402
from deformable.frame import TemplateFrame  # noqa: E402
from fitter.inputs.collection import read_cameras_json  # noqa: E402
from fitter.results.metrics import rotation_errors  # noqa: E402
from fitter.results.outputs import camera_from_file  # noqa: E402
from fitter.synthetic.category_suite import SUITE  # noqa: E402


def hypotheses(work: Path, category) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(N, K) rotation errors, (N, K) softmin weights and (N, K, 3) unit directions towards the cameras (template
    frame) of a finished RUN's multiplex, or None when the RUN is missing."""
    run, col = work / f"{category.name}_run", work / category.name
    if not (run / "multiplex.json").is_file():
        return None
    frame = TemplateFrame(category.up, category.forward)
    gt = {k: camera_from_file(v, frame) for k, v in read_cameras_json(col / "cameras.json").items()}
    mp = json.loads((run / "multiplex.json").read_text())
    ids = sorted(set(gt) & set(mp))
    R = np.stack([np.stack([camera_from_file(PixelCamera.from_json(h), frame).R for h in mp[i]]) for i in ids])
    W = np.array([[h["weight"] for h in mp[i]] for i in ids])
    Rg = np.repeat(np.stack([gt[i].R for i in ids]), R.shape[1], 0)
    err = rotation_errors(R.reshape(-1, 3, 3), Rg).reshape(R.shape[:2])
    return err, W, -R[..., 2, :]          # R^T (0, 0, -1): the direction from the object towards the camera


def leave_one_out_density(W: np.ndarray, d: np.ndarray, kappa: float) -> np.ndarray:
    """(N, K) density at each hypothesis's direction of the other instances' weighted hypotheses."""
    N, K = W.shape
    flat = d.reshape(-1, 3)
    k = np.exp(kappa * (flat @ flat.T - 1.0)) * W.reshape(-1)[None, :]
    owner = np.repeat(np.arange(N), K)
    k[owner[:, None] == owner[None, :]] = 0.0
    return k.sum(1).reshape(N, K) / max(N - 1, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("work", type=Path, help="a bench/categories.py --work folder (full/ or quick/ inside it)")
    ap.add_argument("--kappa", type=float, nargs="+", default=[4.0, 8.0, 16.0])
    ap.add_argument("--lam", type=float, nargs="+", default=[0.0, 1.0, 4.0, 8.0, 16.0, 32.0, 64.0])
    a = ap.parse_args()
    data = {c.name: h for c in SUITE if (h := hypotheses(a.work, c)) is not None}
    for kappa in a.kappa:
        dens = {name: leave_one_out_density(W, d, kappa) for name, (_, W, d) in data.items()}
        for lam in a.lam:
            cells = []
            for name, (err, W, _) in data.items():
                score = np.log(np.maximum(W, 1e-12)) + lam * np.log(np.maximum(dens[name], 1e-12))
                sel = err[np.arange(len(err)), score.argmax(1)]
                cells.append(f"{name} {sel.mean():.1f}/{np.median(sel):.1f}/{(sel > 45).mean():.2f}")
            print(f"kappa {kappa:g} lambda {lam:g}: " + "  ".join(cells))


if __name__ == "__main__":
    main()
