"""How precise a camera can be under a given shape (not a test): the category suite's "right side but imprecise" class.

For the instances of a finished category-suite RUN (``bench/categories.py``), the camera is refined from the true
rotation by the mask loss alone (Adam on the rotation, translation and log-scale offsets the fitter uses, starting
from the fitted winner's scale and translation), under five shapes of each instance:

* ``gt``: the generator's own mesh of the instance (the renderers differ, so this is the measurement's own floor);
* ``gt_sym``: that mesh averaged with its mirror image, the best a bilaterally symmetric model could do;
* ``template``: the category's template as it is, the floor of a fit that learns no shape at all;
* ``template_stretched``: the template stretched along its three axes by the least-squares factors that best match
  the instance's mesh (vertex to vertex), the floor of a model whose only shape variation is an aspect ratio;
* ``fitted``: the fit's own mesh of the instance (mean shape, basis coefficients and residual): whether the learned
  shape holds the true camera (a shape fitted under a wrong camera holds the wrong one instead).

It prints, per shape, the median and mean angle between the refined and the true rotation, beside the fitted
winner's own error for the same instances: a winner far above ``gt_sym`` and near ``template`` has learned no
shape that helps its camera.

    .venv/bin/python bench/precision_floor.py WORK/full cow horse --limit 60   # WORK: a bench/categories.py --work
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deformable.cameras import NDCCameras, rotation_error_deg  # noqa: E402
from fitter.config import FitConfig  # noqa: E402
from fitter.inputs.preprocess import PreparedBatch  # noqa: E402
from fitter.losses import mask_loss  # noqa: E402
from fitter.model import state_shapes  # noqa: E402
from fitter.multiplex import offset_cameras, render_hypotheses  # noqa: E402
from bench.suite_run import load_suite_run  # noqa: E402

SHAPES = ("gt", "gt_sym", "template", "template_stretched")


def instance_shapes_of_collection(col_dir: Path, ids: list[str], template, template_file_verts: np.ndarray
                                  ) -> dict[str, np.ndarray]:
    """(N, V, 3) each instance's four shapes (module doc) in the fit's normalised frame, on the file mesh's vertices.

    Args:
        col_dir: the suite collection (its ``gt/<id>.obj`` share ``template.obj``'s faces).
        template: the fit's :class:`deformable.template.Template` (normalises the meshes as it did its file's).
        template_file_verts: (V, 3) the vertices of the collection's ``template.obj``.
    """
    X = template.points_from_file(template_file_verts)
    mirror = cKDTree(X).query(X * np.array([-1.0, 1.0, 1.0]))[1]      # vertex pairing of the undeformed template
    out = {k: [] for k in SHAPES}
    for i in ids:
        V = template.points_from_file(np.asarray(trimesh.load(col_dir / "gt" / f"{i}.obj", process=False).vertices))
        out["gt"].append(V)
        out["gt_sym"].append(0.5 * (V + V[mirror] * np.array([-1.0, 1.0, 1.0])))
        out["template"].append(X)
        Xc, Vc = X - X.mean(0), V - V.mean(0)
        out["template_stretched"].append(Xc * ((Xc * Vc).sum(0) / (Xc * Xc).sum(0)) + V.mean(0))
    return {k: np.stack(v) for k, v in out.items()}


def fitted_meshes(run, n: int) -> torch.Tensor:
    """(n, V, 3) the first ``n`` instances' fitted meshes (on the fit's template mesh, not the file's)."""
    model, inst = run.state.model, run.state.instances
    free = state_shapes(model, inst, torch.arange(n))
    return run.template.symmetry.to_full(free.detach().float())


def refine_from_truth(verts: torch.Tensor, faces: torch.Tensor, start: NDCCameras, data, cfg: FitConfig,
                      steps: int, lr: float) -> torch.Tensor:
    """(N, 4) the rotations the mask loss descends to from ``start`` (N, 1) under shapes ``verts`` (N, V, 3)."""
    settings = cfg.render_settings(cfg.size)
    masks, dts = data.masks[:, None], data.dts[:, None]
    n = verts.shape[0]
    offsets = [torch.zeros(n, 1, 3, requires_grad=True), torch.zeros(n, 1, 2, requires_grad=True),
               torch.zeros(n, 1, requires_grad=True)]
    opt = torch.optim.Adam(offsets, lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        alpha, _ = render_hypotheses(verts, faces, offset_cameras(start, *offsets), settings, None)
        mask_loss(alpha, masks, dts).sum().backward()
        opt.step()
    with torch.no_grad():
        q = offset_cameras(start, *offsets).q[:, 0]
        return q / q.norm(dim=-1, keepdim=True)


def analyse(work: Path, category: str, limit: int, steps: int, lr: float) -> None:
    run = load_suite_run(work, category)
    n = min(limit, len(run.ids))
    ids, gt_q, mp = run.ids[:n], run.gt_q[:n], run.state.multiplex
    data = PreparedBatch(ids, run.data.images[:n], run.data.masks[:n], run.data.dts[:n], run.data.crops[:n])
    rows = torch.arange(n)
    best = mp.weights.argmax(1)[:n]
    start = NDCCameras(mp.s[rows, best][:, None], mp.t[rows, best][:, None], gt_q[:, None])
    winner = rotation_error_deg(mp.q[rows, best], gt_q).numpy()
    mesh = trimesh.load(run.col_dir / "template.obj", process=False)
    faces = torch.as_tensor(np.asarray(mesh.faces), dtype=torch.long)
    shapes = instance_shapes_of_collection(run.col_dir, ids, run.template, np.asarray(mesh.vertices))
    line = [f"{category:10s} winner {np.median(winner):5.2f} / {winner.mean():5.2f}"]
    for name in SHAPES:
        verts = torch.as_tensor(shapes[name], dtype=torch.float32)
        err = rotation_error_deg(refine_from_truth(verts, faces, start, data, run.cfg, steps, lr), gt_q).numpy()
        line.append(f"{name} {np.median(err):5.2f} / {err.mean():5.2f}")
    err = rotation_error_deg(refine_from_truth(fitted_meshes(run, n), torch.as_tensor(run.template.faces, dtype=torch.long),
                                               start, data, run.cfg, steps, lr), gt_q).numpy()
    line.append(f"fitted {np.median(err):5.2f} / {err.mean():5.2f}")
    print(" | ".join(line) + f"  (median / mean degrees, {n} instances)", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("work", type=Path, help="a bench/categories.py --work folder (CATEGORY and CATEGORY_run inside)")
    ap.add_argument("categories", nargs="+")
    ap.add_argument("--limit", type=int, default=60, help="the first LIMIT fitted instances of each category")
    ap.add_argument("--steps", type=int, default=80, help="Adam steps of the camera refinement")
    ap.add_argument("--lr", type=float, default=0.01)
    a = ap.parse_args()
    torch.set_num_threads(1)
    for category in a.categories:
        analyse(a.work, category, a.limit, a.steps, a.lr)


if __name__ == "__main__":
    main()
