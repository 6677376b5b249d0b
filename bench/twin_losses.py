"""Why the depth-reversed twin wins (not a test): the per-term losses of a finished category-suite RUN's hypotheses.

For every instance of a RUN written by ``bench/categories.py``, from its final checkpoint: the mask, L1 and
1 - SSIM losses and their flip-camera halves (and the combined pixel loss the softmin weighs) of every kept
hypothesis and of its exact depth-reversed twin (``NDCCameras.depth_reversed``: the same silhouette for a symmetric
shape), under the instance's own texture and under the category's mean texture (codes 0). Prints, for the instances
beyond 45 degrees whose winner is the truth's twin while a kept hypothesis is right, the terms of the winner, the
right hypothesis and the winner's twin, their mean differences, and how often the pixel loss prefers each correctly
posed winner to its twin (whether the texture simply agrees with whatever was chosen).

``--pair front_back`` does the same for the front-back turn (``R Rz(180)``: the object facing the other way, the
car's failure) in place of the twin.

    .venv/bin/python bench/twin_losses.py WORK/quick bird cow       # WORK: a bench/categories.py --work folder
    .venv/bin/python bench/twin_losses.py WORK/full car --pair front_back
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deformable.cameras import NDCCameras, rotation_error_deg  # noqa: E402
from deformable.shading import Lighting, texel_normals  # noqa: E402
from deformable.uv import face_texel_uv, sample_face_textures  # noqa: E402
from fitter.config import FitConfig  # noqa: E402
from fitter.losses import mask_loss, pixel_l1_loss, ssim_loss  # noqa: E402
from fitter.model import instance_textures, state_shapes  # noqa: E402
from fitter.multiplex import render_hypotheses  # noqa: E402
from fitter.sides import front_back_turn  # noqa: E402
from bench.suite_run import load_suite_run  # noqa: E402

TERMS = ("mask", "l1", "ssim", "l1_flip", "ssim_flip", "pixel")


def loss_terms(cfg: FitConfig, verts, faces, cams: NDCCameras, face_tex, data, size: int,
               light: torch.Tensor | None = None) -> dict[str, np.ndarray]:
    """(N, C) arrays of each term for verts (N, V, 3) under cameras (N, C) and face textures (N, F, T*T, 3), shaded
    under lights (N, C, 3) when given (a RUN fitted with ``shading``)."""
    settings = cfg.render_settings(size)
    lighting = None if light is None else Lighting(light, texel_normals(verts, faces, cfg.texels))
    alpha, rgb = render_hypotheses(verts, faces, cams, settings, face_tex, lighting=lighting)
    _, rgb_f = render_hypotheses(verts, faces, cams, settings, face_tex, flip=True, lighting=lighting)
    masks, dts = data.masks[:, None], data.dts[:, None]
    images = data.images.permute(0, 2, 3, 1)[:, None]
    out = {"mask": mask_loss(alpha, masks, dts), "l1": pixel_l1_loss(rgb, images, masks),
           "ssim": ssim_loss(rgb, images, masks), "l1_flip": pixel_l1_loss(rgb_f, images.flip(-2), masks.flip(-1)),
           "ssim_flip": ssim_loss(rgb_f, images.flip(-2), masks.flip(-1))}
    out["pixel"] = 0.5 * (out["l1"] + cfg.w_ssim * out["ssim"] + out["l1_flip"] + cfg.w_ssim * out["ssim_flip"])
    return {k: x.numpy() for k, x in out.items()}


def partner(cams: NDCCameras, pair: str) -> NDCCameras:
    """The cameras' depth-reversed twins (``pair="twin"``) or front-back turns (``"front_back"``: ``R Rz(180)``, a
    half-turn about cmfit's up axis z before the camera's rotation)."""
    return cams.depth_reversed() if pair == "twin" else front_back_turn(cams)


@torch.no_grad()
def analyse(work: Path, category: str, pair: str = "twin") -> None:
    run = load_suite_run(work, category)
    cfg, template, data, ids, gt_q = run.cfg, run.template, run.data, run.ids, run.gt_q
    mp, model, inst = run.state.multiplex, run.state.model, run.state.instances
    N, K = mp.s.shape
    faces = torch.as_tensor(template.faces, dtype=torch.long)
    texel_uv = face_texel_uv(torch.as_tensor(template.sphere, dtype=torch.float32), faces, cfg.texels)
    verts = template.symmetry.to_full(state_shapes(model, inst))
    cams = NDCCameras.cat([mp.cameras, partner(mp.cameras, pair)], dim=1)      # (N, 2K): hypotheses, then partners
    err = rotation_error_deg(cams.q, gt_q[:, None].expand_as(cams.q)).numpy()
    light = model.lights(torch.cat((mp.light, mp.light), dim=1)) if cfg.shading else None   # a partner: its hypothesis's light
    terms = {}
    for name, codes in (("instance", inst.tex_code), ("mean", torch.zeros_like(inst.tex_code))):
        ft = sample_face_textures(instance_textures(model.tex_mean, model.tex_basis, codes), texel_uv)
        terms[name] = loss_terms(cfg, verts, faces, cams, ft, data, cfg.size, light)
    w = mp.weights.numpy()
    best = w.argmax(1)
    rows = torch.arange(N)
    partner_of_truth = rotation_error_deg(mp.q[rows, best], partner(NDCCameras(mp.s[rows, best], mp.t[rows, best],
                                                                            gt_q), pair).q).numpy()
    beaten = [n for n in range(N) if err[n, best[n]] > 45 and partner_of_truth[n] < 30 and (err[n, :K] < 30).any()]
    far = int((err[rows, best] > 45).sum())
    print(f"\n=== {category}: {far} of {N} beyond 45 degrees; the winner is the truth's {pair} while a kept "
          f"hypothesis is right: {len(beaten)}")
    diffs = {tex: {k: [] for k in TERMS} for tex in terms}
    for n in beaten:
        r = int(np.argmin(np.where(err[n, :K] < 30, err[n, :K], np.inf)))
        b = int(best[n])
        print(f" {ids[n]}: winner {b} ({err[n, b]:.0f} deg), right {r} ({err[n, r]:.0f} deg), weights {w[n].round(2)}")
        for tex, R in terms.items():
            print(f"   {tex} texture, winner / right / winner's {pair}: "
                  + "  ".join(f"{k} {R[k][n, b]:.4f}/{R[k][n, r]:.4f}/{R[k][n, K + b]:.4f}" for k in TERMS))
            for k in TERMS:
                diffs[tex][k].append(R[k][n, r] - R[k][n, b])
    for tex, R in terms.items():
        if beaten:
            wins = int((np.array(diffs[tex]["pixel"]) < 0).sum())
            print(f" right - winner, {tex} texture: " + ", ".join(f"{k} {np.mean(v):+.4f}" for k, v in diffs[tex].items())
                  + f"; the right one has the lower pixel loss in {wins} of {len(beaten)}")
        posed = [n for n in range(N) if err[n, best[n]] < 30]
        prefers = sum(int(R["pixel"][n, best[n]] < R["pixel"][n, K + best[n]]) for n in posed)
        print(f" correctly posed winners preferred to their {pair} under the {tex} texture: {prefers} of {len(posed)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("work", type=Path, help="a bench/categories.py --work folder (CATEGORY and CATEGORY_run inside)")
    ap.add_argument("categories", nargs="+")
    ap.add_argument("--pair", choices=("twin", "front_back"), default="twin",
                    help="the rival of each hypothesis: its depth-reversed twin or its front-back turn")
    a = ap.parse_args()
    torch.set_num_threads(1)
    for category in a.categories:
        analyse(a.work, category, a.pair)


if __name__ == "__main__":
    main()
