"""nlopt global restarts of camera hypotheses that collapse onto a better one or stay poor.

A multiplex only helps while its hypotheses cover different explanations of the image. Gradient refinement
pulls hypotheses into the same basins, so a hypothesis that has come within ``restart_collapse_deg`` of a
better one, or whose normalised loss stays above ``restart_poor_r`` for ``restart_patience`` checks, is
re-seeded by a global search (nlopt's deterministic DIRECT-L) over the viewing sphere: azimuth, elevation
and a bounded cyclo-rotation, with scale and translation matched to the mask's moments for each candidate
rotation, and a penalty for landing near the instance's other hypotheses. The best point is then polished by
``restart_polish_steps`` Adam steps of the camera on the same loss with torch gradients (the local stage of a
global-local search, as in MLSL).
"""
from __future__ import annotations

import math

import nlopt
import numpy as np
import torch

from deformable.cameras import (NDCCameras, base_quaternion, quat_from_azelcr, quat_mul, quat_normalize,
                                rotation_error_deg)
from deformable.shading import Lighting, texel_normals
from deformable.symmetry import Symmetry
from deformable.texels import texels_per_edge
from deformable.uv import sample_face_textures
from fitter.config import FitConfig
from fitter.distributed import DistContext
from fitter.inputs.preprocess import PreparedBatch
from fitter.model import instance_textures, state_verts
from fitter.multiplex import (Multiplex, hypothesis_losses, moment_matched_scale_translation, normalised_losses,
                              offset_cameras, zero_offsets)
from fitter.state import FitState

__all__ = ["restart_candidates", "restart_hypotheses"]


@torch.no_grad()
def restart_candidates(mp: Multiplex, collapse_deg: float, poor_r: float, patience: int, use_texture: bool,
                       max_restarts: int | None = None, dist: DistContext | None = None, offset: int = 0):
    """Which hypothesis of each instance to re-seed, if any.

    Updates ``mp.poor_rounds``. At most one hypothesis per instance per check (the worst offender), and at most
    ``max_restarts`` in all (poor ones first, then collapsed ones, worst first), keep the search cost bounded.

    Args:
        dist: a :class:`fitter.distributed.DistContext` when ``mp`` is one rank's block of instances: the budget
            is the whole collection's, so every rank's candidates are all-gathered (rank order is the global
            instance order) and ranked together; every rank gets the same list.
        offset: the global index of ``mp``'s first instance.
    Returns:
        list of (global instance, hypothesis, reason).
    """
    r = normalised_losses(mp.mask_loss, mp.pixel_loss if use_texture else None)  # (N, K), 0 = best
    ang = mp.pairwise_angles()                                        # (N, K, K)
    better = r[:, None, :] < r[:, :, None]                            # [n, k, j]: j better than k
    collapsed = ((ang < collapse_deg) & better).any(-1)               # (N, K)
    poor = r > poor_r
    mp.poor_rounds = torch.where(poor, mp.poor_rounds + 1, torch.zeros_like(mp.poor_rounds))
    stale = mp.poor_rounds >= patience
    out = []
    for n in range(mp.n):
        if collapsed[n].any():
            k = int(torch.where(collapsed[n], r[n], torch.full_like(r[n], -1)).argmax())
            out.append((n + offset, k, "collapsed", float(r[n, k])))
        elif stale[n].any():
            k = int(torch.where(stale[n], r[n], torch.full_like(r[n], -1)).argmax())
            out.append((n + offset, k, "poor", float(r[n, k])))
    if dist is not None:
        out = [c for part in dist.gather_objects(out) for c in part]
    out.sort(key=lambda c: (c[2] != "poor", -c[3]))  # stable: ties keep the instance order
    out = [c[:3] for c in out]
    return out if max_restarts is None else out[:max_restarts]


@torch.no_grad()
def restart_hypotheses(state: FitState, data: PreparedBatch, cfg: FitConfig, faces: torch.Tensor,
                       texel_uv: torch.Tensor, symmetry: Symmetry, seed: int, dist: DistContext | None = None,
                       offset: int = 0) -> list[dict]:
    """Re-seed collapsed or poor hypotheses with an nlopt global search; returns one event per restart.

    Args:
        state: the fit's state; ``state.multiplex`` is changed in place.
        data: the instances' crops at the search's resolution (this rank's block).
        cfg: the fit's settings (the ``restart_*`` fields, the loss weights, the renders').
        faces: (F, 3) the template's faces; texel_uv: (F, T*T, 2) its texel UVs; symmetry: its mirror pairs.
        seed: the round's seed (the search is deterministic given it and the instance's global index).
        dist, offset: a distributed fit's context and this rank's first global instance.
    """
    mp, model, inst = state.multiplex, state.model, state.instances
    todo = restart_candidates(mp, cfg.restart_collapse_deg, cfg.restart_poor_r, cfg.restart_patience, cfg.texture,
                              cfg.restart_max_per_check, dist=dist, offset=offset)
    if not todo:
        return []
    size = data.size
    settings = cfg.render_settings(size)
    dtype, device = mp.q.dtype, mp.q.device
    qbase = base_quaternion(dtype, device)
    events = []
    for pos, (n_global, k, reason) in enumerate(todo):
        n = n_global - offset                                         # this rank's row; the search runs where
        if not 0 <= n < mp.n:                                         # the instance lives
            continue
        rows = torch.tensor([n], device=device)
        verts = state_verts(model, inst, symmetry, rows)              # (1, V, 3)
        face_tex = None
        if cfg.texture:
            tex_free = None if inst.tex_free is None else inst.tex_free[rows]
            uv = instance_textures(model.tex_mean, model.tex_basis, inst.tex_code[rows], tex_free)
            face_tex = sample_face_textures(uv, texel_uv)             # (1, F, TT, 3)
        b = int(mp.weights[n].argmax())
        # the search shades with the instance's best hypothesis's light: a light in the camera frame belongs to
        # the photo, not to one pose
        lighting = None
        if cfg.shading and face_tex is not None:      # the shape is fixed during the search: its normals once
            normals = texel_normals(verts, faces, texels_per_edge(face_tex.shape[2]))
            lighting = Lighting(model.lights(mp.light[n:n + 1, b:b + 1]), normals)
        others = torch.cat((mp.q[n, :k], mp.q[n, k + 1:]))            # (K-1, 4)
        inv_focal = None if mp.inv_focal is None else mp.inv_focal[n:n + 1, k:k + 1]     # (1, 1)
        mask = data.masks[n]

        def search_loss_tensor(cam: NDCCameras) -> torch.Tensor:
            """w_mask L_mask + w_pixel L_pixel of one camera (1, 1), as a scalar: the fit's losses without the
            flip term, which would double the search's renders (it compares like with like)."""
            lm, lp, _ = hypothesis_losses(verts, faces, cam, settings, face_tex, data, rows, cfg.w_ssim, False,
                                          lighting)
            return (cfg.w_mask * lm + cfg.w_pixel * lp)[0, 0]

        def search_loss(cam: NDCCameras) -> float:
            return float(search_loss_tensor(cam))

        def polish(cam: NDCCameras) -> NDCCameras:
            """The local stage: Adam steps of the camera on the same loss, with torch gradients. The hypothesis
            it replaces has been refined for rounds; an unrefined global-search point cannot compete with it."""
            d_rot, d_trans, d_scale = zero_offsets(1, 1, dtype, device)
            opt = torch.optim.Adam([{"params": [d_rot], "lr": cfg.lr_cam_rot},
                                    {"params": [d_scale], "lr": cfg.lr_cam_scale},
                                    {"params": [d_trans], "lr": cfg.lr_cam_trans}])
            with torch.enable_grad():
                for _ in range(cfg.restart_polish_steps):
                    opt.zero_grad()
                    search_loss_tensor(offset_cameras(cam, d_rot, d_trans, d_scale)).backward()
                    opt.step()
            out = offset_cameras(cam, d_rot.detach(), d_trans.detach(), d_scale.detach())
            return out.with_poses(out.s, out.t, quat_normalize(out.q))

        def loss_of(x: np.ndarray):
            az, el, cr = (torch.tensor(float(v), dtype=dtype, device=device) for v in x)
            q = quat_mul(quat_from_azelcr(az, el, cr), qbase)[None]  # (1, 4)
            s, t = moment_matched_scale_translation(verts[0], faces, q, mask[None], image_size=size)
            cam = NDCCameras(s, t, q[None], inv_focal)                # (1, 1)
            near = rotation_error_deg(q, others) if others.shape[0] else torch.zeros(1)
            repel = torch.relu(1.0 - near / (2.0 * cfg.restart_collapse_deg)).pow(2).sum()
            return search_loss(cam), float(repel), cam

        best = {"f": math.inf}

        def objective(x, grad):
            val, repel, cam = loss_of(x)
            f = val * (1.0 + repel)
            if f < best["f"]:
                best.update(f=f, val=val, cam=cam)
            return f

        nlopt.srand(int(seed * 1009 + n_global * 17 + k))  # the global index: the same search on any rank
        opt = nlopt.opt(nlopt.GN_DIRECT_L, 3)
        opt.set_lower_bounds([-math.pi, -math.pi / 2, -math.pi / 6])
        opt.set_upper_bounds([math.pi, math.pi / 2, math.pi / 6])
        opt.set_min_objective(objective)
        opt.set_maxeval(cfg.restart_max_evals)
        try:
            opt.optimize([0.0, 0.0, 0.0])
        except (nlopt.RoundoffLimited, RuntimeError):
            pass  # keep the best point found so far
        if not math.isfinite(best["f"]):
            continue
        if cfg.restart_polish_steps > 0:
            cam = polish(best["cam"])
            val = search_loss(cam)
            if val < best["val"]:
                best.update(val=val, cam=cam)
        # the same loss at the same resolution for the hypothesis being replaced and the instance's best
        before = search_loss(mp.cameras[n:n + 1, k:k + 1])
        best_before = search_loss(mp.cameras[n:n + 1, b:b + 1])
        improved = best["val"] < before
        # a collapsed hypothesis is redundant, so it is always moved; a poor one only for something better
        accepted = reason == "collapsed" or improved
        if accepted:
            cam = best["cam"]
            mp.q[n, k], mp.s[n, k], mp.t[n, k] = cam.q[0, 0], cam.s[0, 0], cam.t[0, 0]
            mp.light[n, k] = mp.light[n, b]
            if mp.coef is not None:         # the search used the best hypothesis's shape and texture
                mp.coef[n, k], mp.tex_code[n, k] = mp.coef[n, b], mp.tex_code[n, b]
        mp.poor_rounds[n, k] = 0
        events.append({"_pos": pos, "instance": n_global, "hypothesis": k, "reason": reason, "loss_before": round(before, 6),
                       "loss_after": round(best["val"], 6), "instance_best_before": round(best_before, 6),
                       "improved": bool(improved), "beats_best": bool(best["val"] < best_before),
                       "accepted": bool(accepted)})
    if dist is not None:  # every rank records every rank's events, in the order one process makes them
        events = sorted((e for part in dist.gather_objects(events) for e in part), key=lambda e: e["_pos"])
    for e in events:
        del e["_pos"]
    return events
