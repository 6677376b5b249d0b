"""Output textures: every instance's own colours, painted under its final camera.

The fit's textures are low-rank on purpose (``FitConfig.n_tex_modes``): while the cameras are being chosen, a
texture free to follow one image could explain a wrong camera as well as the right one. The price is that each
instance's texture is the category's, nudged by two codes, so a collection of birds comes out in one muddy
average of their colours. Once the fit is done that reason is gone, so the textures written to
``RUN/instances/<id>.png`` are *baked*: each instance's UV image is fitted on its own to its own image at its
winning camera, shape and light, starting from its low-rank texture. Nothing of the fit changes (the cameras,
shapes, codes and ``model/model.npz`` are the fit's); only the written textures do.

The baked texture is an albedo, as the fit's: the render shades it with the winner's light, so the shading is
not painted in. The flip-camera loss (docs/conventions.md#reflection) paints the hidden side as the mirror of the
visible one, as the fit does, and a texel seen from neither side gets no gradient and keeps its low-rank colour,
the category's best guess.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from deformable.cameras import NDCCameras
from deformable.shading import Lighting
from deformable.uv import sample_face_textures
from fitter.config import FitConfig
from fitter.inputs.preprocess import PreparedBatch
from fitter.multiplex import hypothesis_losses

__all__ = ["bake_textures"]


def bake_textures(verts: torch.Tensor, faces: torch.Tensor, cameras: NDCCameras, light: torch.Tensor | None,
                  normals: torch.Tensor | None, init_logits: torch.Tensor, data: PreparedBatch, cfg: FitConfig,
                  texel_uv: torch.Tensor, steps: int | None = None, size: tuple[int, int] | None = None,
                  mirrored: tuple[torch.Tensor, torch.Tensor | None] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Each instance's UV texture fitted to its own image (module doc).

    Args:
        verts: (N, V, 3) the instances' final shapes (full meshes); faces: (F, 3).
        cameras: (N,) each instance's winning camera.
        light: (N, 3) each winner's light ``(a, l_x, l_y)`` (the collection's ambient in place where the model
            has one), or None when the fit does not shade; normals: (N, F, T*T, 3) the shapes' texel normals,
            or None.
        init_logits: (N, 3, h, w) the instances' low-rank texture logits: where the bake starts (upsampled).
        data: the instances' crops (rows 0..N-1) at the render size to bake at.
        cfg: the fit's settings (``w_ssim``, the rasteriser's, ``bake_steps``, ``bake_uv_size``, ``lr_tex``).
        texel_uv: (F, T*T, 2) the texel centres' UV coordinates.
        steps: Adam steps (default ``cfg.bake_steps``); size: (H, W) of the baked UV images (default
            ``cfg.bake_uv_size``).
        mirrored: the instances' mirror images and their texel normals, ``((N, V, 3), (N, F, T*T, 3) or None)``,
            for the flip-camera term when their shapes are not symmetric (``FitConfig.asymmetry``); None: each
            shape is its own mirror image.
    Returns:
        (N, 3, H, W) textures in [0, 1], and (N, 2) each instance's pixel loss (the fit's, flip included) under
        its low-rank texture and under the baked one.
    """
    steps = cfg.bake_steps if steps is None else steps
    H, W = cfg.bake_uv_size if size is None else size
    init = F.interpolate(init_logits.detach(), size=(H, W), mode="bilinear", align_corners=False)
    settings = cfg.render_settings(data.size)
    cams = cameras[:, None]
    out = init.clone()
    losses = init.new_zeros(verts.shape[0], 2)
    # instances are independent (Adam is elementwise, the loss a sum over them): bake a chunk at a time
    for rows in torch.arange(verts.shape[0], device=verts.device).split(max(1, cfg.batch_renders // 2)):
        logits = init[rows].clone().requires_grad_(True)
        opt = torch.optim.Adam([logits], lr=cfg.lr_tex)
        lighting = None if light is None else Lighting(light[rows, None], normals[rows])
        flip_shapes = None
        if mirrored is not None:
            flip_shapes = (mirrored[0][rows], None if light is None else Lighting(light[rows, None], mirrored[1][rows]))
        args = (verts[rows], faces, cams[rows], settings, data, rows, cfg.w_ssim, texel_uv, lighting, flip_shapes)
        with torch.enable_grad():
            for step in range(steps):
                opt.zero_grad()
                pixel = _pixel_losses(logits, *args)
                if step == 0:
                    losses[rows, 0] = pixel.detach()
                pixel.sum().backward()
                opt.step()
        with torch.no_grad():
            losses[rows, 1] = _pixel_losses(logits, *args)
        if steps <= 0:
            losses[rows, 0] = losses[rows, 1]
        out[rows] = logits.detach()
    return torch.sigmoid(out), losses


def _pixel_losses(logits, verts, faces, cams, settings, data, rows, w_ssim, texel_uv, lighting,
                  flip_shapes) -> torch.Tensor:
    """(B,) the fit's pixel loss, flip included, of UV logits (B, 3, H, W) on shapes (B, V, 3) under cameras (B, 1)."""
    face_tex = sample_face_textures(torch.sigmoid(logits), texel_uv)
    return hypothesis_losses(verts, faces, cams, settings, face_tex, data, rows, w_ssim, True, lighting,
                             flip_shapes)[1][:, 0]
