"""The side check: every instance's winner weighed against its front-back turn.

A wrong side chosen early wins for good: the instance's shape and texture code adapt to it (a car seen from the
back, taken for its front, grows a bonnet where its boot is), and so does the shared texture, painted by every
instance at its own winner. Under the mean shape the two sides' silhouettes are a tie, so only the category's
appearance can tell them apart (the colour of a car's front, of a bird's breast), and the fit's own texture has
learnt to agree with each instance's choice. The check therefore fits a *fresh* texture, one UV image with no
codes, to the whole collection at its winners: it cannot follow any one instance, so it paints what the majority
sees from each side. Every winner and its turn are then aligned to the mask under the mean shape and scored by
the fit's objective there (the mask loss, which the mean shape has not adapted to either side, and the pixel loss
under that texture); an instance whose turn scores lower takes the turn in its winner's place and starts its own
shape and texture again from the mean (they were fitted to the side it leaves).

The depth-reversed twin (``NDCCameras.depth_reversed``) is not a rival here: under a symmetric mean shape its mask
is the winner's exactly, and the fresh texture alone, weighed so on four categories' finished fits, swapped 12 right
winners to it for 4 wrong ones back.
"""
from __future__ import annotations

import torch

from deformable.cameras import NDCCameras, quat_mul, quat_normalize
from deformable.shading import Lighting, texel_normals
from deformable.symmetry import Symmetry
from deformable.uv import sample_face_textures
from fitter.config import FitConfig
from fitter.distributed import DistContext
from fitter.inputs.preprocess import PreparedBatch
from fitter.losses import mask_loss
from fitter.model import state_verts
from fitter.multiplex import hypothesis_losses, offset_cameras, render_hypotheses, zero_offsets
from fitter.state import FitState

__all__ = ["front_back_turn", "collection_texture", "align_to_masks", "side_objectives", "turn_wins", "side_check"]


def front_back_turn(cameras: NDCCameras) -> NDCCameras:
    """The cameras of the object facing the other way: ``R Rz(180)``, a half-turn about cmfit's up axis z before
    each camera's rotation (the same scale and translation)."""
    half_turn = cameras.q.new_tensor([0.0, 0.0, 0.0, 1.0]).expand_as(cameras.q)
    return cameras.with_poses(cameras.s, cameras.t, quat_mul(cameras.q, half_turn))


def _textured_losses(verts, faces, cams: NDCCameras, logits, light, normals, data: PreparedBatch, rows,
                     cfg: FitConfig, texel_uv, flip: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, C) the fit's mask and pixel losses of the instances ``rows`` of ``data`` with shapes (B, V, 3) under
    cameras (B, C) and one UV texture of logits (3, H, W), shaded by lights (B, C, 3) on the shapes' texel
    normals (B, F, T*T, 3) when the fit shades (``normals`` None otherwise)."""
    face_tex = sample_face_textures(torch.sigmoid(logits).expand(verts.shape[0], *logits.shape), texel_uv)
    lighting = None if normals is None else Lighting(light, normals)
    mask, pixel, _ = hypothesis_losses(verts, faces, cams, cfg.render_settings(data.size), face_tex, data, rows,
                                       cfg.w_ssim, flip, lighting)
    return mask, pixel


def _chunks(n: int, per_chunk: int) -> list[torch.Tensor]:
    return list(torch.arange(n).split(max(1, per_chunk)))


def _normals(verts: torch.Tensor, faces: torch.Tensor, cfg: FitConfig) -> torch.Tensor | None:
    """(N, F, T*T, 3) the texel normals of shapes (N, V, 3) when the fit shades, else None."""
    return texel_normals(verts, faces, cfg.texels) if cfg.shading else None


def collection_texture(verts: torch.Tensor, faces: torch.Tensor, cameras: NDCCameras, light: torch.Tensor,
                       data: PreparedBatch, cfg: FitConfig, texel_uv: torch.Tensor, init: torch.Tensor,
                       steps: int, flip: bool, dist: DistContext | None = None) -> torch.Tensor:
    """One UV texture fitted to every instance's image at its camera, by full-batch Adam on the mean pixel loss.

    Args:
        verts: (N, V, 3) the instances' shapes (fixed); faces: (F, 3); cameras: (N,) one camera each.
        light: (N, 3) each camera's light (used when ``cfg.shading``).
        data: the instances' crops (the render size is theirs); texel_uv: (F, T*T, 2).
        init: (3, H, W) the starting logits (a flat colour: nothing of the fit's own texture).
        flip: average in the flip-camera loss (docs/conventions.md#reflection), as the fit does after pruning.
        dist: a distributed fit's context (``data`` is this rank's block): the gradient is summed over ranks.
    Returns:
        (3, H, W) logits.
    """
    logits = init.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([logits], lr=cfg.lr_tex)
    n_global = verts.shape[0] if dist is None else dist.n_global
    chunks = _chunks(verts.shape[0], cfg.batch_renders // 2)
    cams = cameras[:, None]
    normals = _normals(verts, faces, cfg)                      # the shapes are fixed: their normals once
    with torch.enable_grad():
        for _ in range(steps):
            opt.zero_grad()
            for rows in chunks:
                _, loss = _textured_losses(verts[rows], faces, cams[rows], logits, light[rows, None],
                                           None if normals is None else normals[rows], data, rows, cfg, texel_uv,
                                           flip)
                (loss.sum() / n_global).backward()
            if dist is not None:
                dist.all_reduce_(logits.grad)
            opt.step()
    return logits.detach()


def align_to_masks(verts: torch.Tensor, faces: torch.Tensor, cameras: NDCCameras, data: PreparedBatch,
                   cfg: FitConfig, steps: int) -> NDCCameras:
    """Cameras (N, C) refined by ``steps`` Adam steps on the mask loss of the shapes (N, V, 3), at the fit's camera
    learning rates: a rival starts with its winner's scale and translation, fitted to another view."""
    d_rot, d_trans, d_scale = zero_offsets(*cameras.shape, cameras.q.dtype, cameras.q.device)
    opt = torch.optim.Adam([{"params": [d_rot], "lr": cfg.lr_cam_rot}, {"params": [d_trans], "lr": cfg.lr_cam_trans},
                            {"params": [d_scale], "lr": cfg.lr_cam_scale}])
    settings = cfg.render_settings(data.size)
    chunks = _chunks(verts.shape[0], cfg.batch_renders // cameras.shape[1])
    with torch.enable_grad():
        for _ in range(steps):
            opt.zero_grad()
            for rows in chunks:
                cams = offset_cameras(cameras[rows], d_rot[rows], d_trans[rows], d_scale[rows])
                alpha, _ = render_hypotheses(verts[rows], faces, cams, settings)
                mask_loss(alpha, data.masks[rows, None], data.dts[rows, None]).sum().backward()
            opt.step()
    out = offset_cameras(cameras, d_rot.detach(), d_trans.detach(), d_scale.detach())
    return out.with_poses(out.s, out.t, quat_normalize(out.q))


@torch.no_grad()
def side_objectives(state: FitState, data: PreparedBatch, cfg: FitConfig, faces: torch.Tensor,
                    texel_uv: torch.Tensor, symmetry: Symmetry, flip: bool,
                    dist: DistContext | None = None) -> tuple[NDCCameras, torch.Tensor]:
    """Every instance's winner and its front-back turn, aligned to the mask under the mean shape, and the fit's
    objective of each under a texture fitted afresh (module doc); ``state`` is not changed.

    Args:
        data: the instances' crops at the check's resolution (this rank's block).
        faces: (F, 3); texel_uv: (F, T*T, 2); symmetry: the template's mirror pairs.
        flip: score with the flip-camera loss as well (the fit's rounds after pruning).
        dist: a distributed fit's context (the texture is fitted to every rank's instances).
    Returns:
        the aligned cameras (N, 2) and ``w_mask`` mask + ``w_pixel`` pixel loss (N, 2): the winner's, the turn's.
    """
    mp, model, inst = state.multiplex, state.model, state.instances
    rows, b = torch.arange(mp.n, device=mp.q.device), mp.best()
    winners = mp.best_cameras()
    light = model.lights(mp.light[rows, b])                                   # (N, 3)
    # (N, V, 3); the texture's flip term renders an asymmetric pose as it is, not mirrored: the texture is only
    # the rivals' common reference, and both are scored under the symmetric mean shape below
    own = state_verts(model, inst, symmetry)
    mean = symmetry.to_full(model.mean[None]).expand_as(own).contiguous()
    flat = model.tex_mean.mean(dim=(1, 2), keepdim=True).expand_as(model.tex_mean)
    logits = collection_texture(own, faces, winners, light, data, cfg, texel_uv, flat, cfg.side_check_steps, flip,
                                dist)
    pair = NDCCameras.cat([winners[:, None], front_back_turn(winners)[:, None]], dim=1)     # (N, 2)
    cams = align_to_masks(mean, faces, pair, data, cfg, cfg.side_check_align_steps)
    normals = _normals(mean, faces, cfg)
    objective = []
    for r in _chunks(mp.n, cfg.batch_renders // 2):
        mask, pixel = _textured_losses(mean[r], faces, cams[r], logits, light[r, None].expand(-1, 2, -1),
                                       None if normals is None else normals[r], data, r, cfg, texel_uv, flip)
        objective.append(cfg.w_mask * mask + cfg.w_pixel * pixel)
    return cams, torch.cat(objective)


def turn_wins(objective: torch.Tensor) -> torch.Tensor:
    """(N,) bool: the instances whose front-back turn scores lower than their winner, given
    :func:`side_objectives`' objective (N, 2) (winner, turn)."""
    return objective[:, 1] < objective[:, 0]


@torch.no_grad()
def side_check(state: FitState, data: PreparedBatch, cfg: FitConfig, faces: torch.Tensor, texel_uv: torch.Tensor,
               symmetry: Symmetry, flip: bool, dist: DistContext | None = None, offset: int = 0) -> list[dict]:
    """Weigh every instance's winner against its front-back turn (:func:`side_objectives`) and swap where the
    turn wins.

    ``state`` is changed in place: a swapping instance's winning hypothesis becomes the turn's camera (aligned
    under the mean shape, with the winner's light), and its shape coefficients, residual, proportions and texture
    codes (and its hypothesis's own codes) are reset to the mean's.

    Args:
        data, faces, texel_uv, symmetry, flip, dist: as :func:`side_objectives`.
        offset: this rank's first global instance.
    Returns:
        one event per swap: the global instance, the hypothesis replaced and the two objectives.
    """
    mp, model, inst = state.multiplex, state.model, state.instances
    b = mp.best()
    cams, objective = side_objectives(state, data, cfg, faces, texel_uv, symmetry, flip, dist)
    events = []
    for n in torch.nonzero(turn_wins(objective)).flatten().tolist():
        k = int(b[n])
        mp.q[n, k], mp.s[n, k], mp.t[n, k] = cams.q[n, 1], cams.s[n, 1], cams.t[n, 1]
        mp.poor_rounds[n, k] = 0
        for x in (inst.coef, inst.residual, inst.tex_code, inst.stretch, inst.asym):
            if x is not None:
                x[n] = 0
        if inst.tex_free is not None:
            inst.tex_free[n] = model.tex_mean
        if mp.coef is not None:
            mp.coef[n, k], mp.tex_code[n, k] = 0, 0
        events.append({"instance": n + offset, "hypothesis": k, "objective_winner": round(float(objective[n, 0]), 6),
                       "objective_turn": round(float(objective[n, 1]), 6)})
    if dist is not None:
        events = [e for part in dist.gather_objects(events) for e in part]
    return events
