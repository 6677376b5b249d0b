"""Where each term of the objective holds a camera (not a test): the mask against the texture, per collection.

For the correctly posed instances of a finished RUN (winner within 20 degrees of the truth), the camera is refined
from the *true* rotation (the winner's scale and translation) by ``w * mask loss + pixel loss`` for each weight
``w`` given, under the fit's own final shape, texture and light of each instance (80 Adam steps on the rotation,
translation and log-scale offsets; lr 0.01 for the rotation, 0.005 for the rest). A large ``w`` shows where the
silhouette holds the camera, ``w = 0`` where the texture does: the term whose camera lands nearer the truth is the
better camera evidence of that collection under that fit (``bench/precision_floor.py`` does the same for the mask
alone under other shapes).

    .venv/bin/python bench/term_floors.py COLLECTION RUN --limit 30 --weights 10 1 0
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.suite_run import load_run  # noqa: E402
from deformable.cameras import NDCCameras, rotation_error_deg  # noqa: E402
from deformable.shading import Lighting, texel_normals  # noqa: E402
from deformable.uv import face_texel_uv, sample_face_textures  # noqa: E402
from fitter.model import instance_textures, state_shapes  # noqa: E402
from fitter.multiplex import hypothesis_losses, offset_cameras  # noqa: E402


def term_floors(col: Path, run_dir: Path, limit: int, weights: list[float], steps: int = 80) -> str:
    """One line: the winners' median error and, per weight, the median / mean error the refinement lands at."""
    run = load_run(col, run_dir)
    cfg, mp, model, inst = run.cfg, run.state.multiplex, run.state.model, run.state.instances
    best = mp.weights.argmax(1)
    winner = rotation_error_deg(mp.q[torch.arange(mp.n), best], run.gt_q).numpy()
    rows = torch.nonzero(torch.as_tensor(winner < 20.0)).flatten()[:limit]
    faces = torch.as_tensor(run.template.faces, dtype=torch.long)
    b = best[rows]
    with torch.no_grad():
        verts = run.template.symmetry.to_full(state_shapes(model, inst, rows).float())     # (B, V, 3)
        sphere = torch.as_tensor(run.template.sphere, dtype=verts.dtype)
        face_tex = sample_face_textures(instance_textures(model.tex_mean, model.tex_basis, inst.tex_code[rows]),
                                        face_texel_uv(sphere, faces, cfg.texels))          # (B, F, T*T, 3)
        light = model.lights(mp.light[rows, b])[:, None]                                    # (B, 1, 3)
        normals = texel_normals(verts, faces, cfg.texels) if cfg.shading else None
    lighting = None if normals is None else Lighting(light, normals)                       # fixed: built once
    start = NDCCameras(mp.s[rows, b][:, None], mp.t[rows, b][:, None], run.gt_q[rows][:, None])
    settings = cfg.render_settings(cfg.size)
    line = [f"{run_dir.name}: {len(rows)} instances, winner {np.median(winner[rows.numpy()]):.2f}"]
    for w in weights:
        offsets = [torch.zeros(len(rows), 1, 3, requires_grad=True), torch.zeros(len(rows), 1, 2, requires_grad=True),
                   torch.zeros(len(rows), 1, requires_grad=True)]
        opt = torch.optim.Adam([{"params": offsets[:1], "lr": 0.01}, {"params": offsets[1:], "lr": 0.005}])
        for _ in range(steps):
            opt.zero_grad()
            lm, lp, _ = hypothesis_losses(verts, faces, offset_cameras(start, *offsets), settings, face_tex, run.data,
                                          rows, cfg.w_ssim, cfg.flip_texture, lighting)
            (w * lm + lp).sum().backward()
            opt.step()
        with torch.no_grad():
            q = offset_cameras(start, *offsets).q[:, 0]
            err = rotation_error_deg(q / q.norm(dim=-1, keepdim=True), run.gt_q[rows]).numpy()
        line.append(f"w {w:g}: {np.median(err):.2f} / {err.mean():.2f}")
    return " | ".join(line) + "  (median / mean degrees)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("collection", type=Path)
    ap.add_argument("run", type=Path)
    ap.add_argument("--limit", type=int, default=30, help="the first LIMIT correctly posed instances")
    ap.add_argument("--weights", type=float, nargs="+", default=[10.0, 1.0, 0.0], help="mask weights to refine with")
    a = ap.parse_args()
    torch.set_num_threads(1)
    print(term_floors(a.collection, a.run, a.limit, a.weights), flush=True)


if __name__ == "__main__":
    main()
