"""From morphable-model codes to meshes, UV textures and soft renders (what f's outputs mean).

    full shape  V = mirror( mean + coef @ basis + residual )                 (B, V, 3), exactly symmetric
    texture     T = sigmoid( tex_mean + code @ tex_basis [+ residual] )      (B, 3, H, W), UV image in [0, 1]

Renders go through :func:`fitter.multiplex.render_hypotheses` (the fitter's own path, one hypothesis per instance),
with the fitter's blur: ``sigma`` fixed in pixels, ``fit_sigma * (128 / size)^2`` in NDC.
"""
from __future__ import annotations

import torch

from deformable.cameras import NDCCameras
from deformable.rasterizer import RenderSettings
from deformable.template import Template
from deformable.uv import face_texel_uv, sample_face_textures
from fitter.config import blur_sigma
from fitter.model import MorphableModel, instance_shapes, instance_textures, texture_logits
from fitter.multiplex import render_hypotheses

__all__ = ["MeshDecoder"]


class MeshDecoder:
    """Decodes instance codes of one morphable model.

    Args:
        model: the RUN's learned model (``basis`` holds only its active modes).
        template: the RUN's template (faces, symmetry, UV sphere).
        texels: texels per face edge T (the RUN's ``FitConfig.texels``).
        sigma, gamma: the RUN's rasteriser settings at 128 px (``FitConfig.sigma`` / ``gamma``). No defaults: a
            decoder renders as the fit it decodes did, so these come from the RUN's config.
    """

    def __init__(self, model: MorphableModel, template: Template, texels: int, sigma: float, gamma: float,
                 device="cpu"):
        self.device = torch.device(device)
        self.model = model.to(self.device)
        self.template = template
        self.sym = template.symmetry
        self.faces = torch.as_tensor(template.faces, dtype=torch.long, device=self.device)
        self.sphere = template.sphere
        self.texels = int(texels)
        self.texel_uv = face_texel_uv(torch.as_tensor(template.sphere, dtype=torch.float32, device=self.device),
                                      self.faces, self.texels)
        self.sigma0, self.gamma = float(sigma), float(gamma)
        if model.mean.shape[0] != self.sym.n_free:
            raise ValueError(f"model has {model.mean.shape[0]} free vertices but the template has {self.sym.n_free}")

    @property
    def n_modes(self) -> int:
        return int(self.model.basis.shape[0])

    def settings(self, size: int, sigma: float | None = None, cull_backfaces: bool = True) -> RenderSettings:
        """Render settings at ``size`` px: the fit's blur (fixed in pixels) unless ``sigma`` (NDC^2) is given.

        ``cull_backfaces`` is True by default, unlike the fit (``FitConfig.cull_backfaces``): the training's render
        losses and inference's silhouette box take the path at half the cost, where the seams only blur what they
        compare; pictures with a blur much below a pixel should keep the back faces, or the seams between front
        faces show (D = 1/2 on each side).
        """
        return RenderSettings(size, blur_sigma(self.sigma0, size) if sigma is None else sigma, self.gamma,
                              cull_backfaces)

    def free_verts(self, coef: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        """(B, M), (B, P+L, 3) -> (B, P+L, 3) free vertices."""
        m = self.model
        return instance_shapes(m.mean, m.basis, coef, residual)

    def full_verts(self, coef: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        """(B, M), (B, P+L, 3) -> (B, V, 3) mirror-completed shapes."""
        return self.sym.to_full(self.free_verts(coef, residual))

    def texture_logits(self, code: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        """(B, Mt) codes [+ (B, 3, H, W) logit residual] -> (B, 3, H, W) UV logits."""
        x = texture_logits(self.model.tex_mean, self.model.tex_basis, code)
        return x if residual is None else x + residual

    def textures(self, code: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        """(B, Mt) codes -> (B, 3, H, W) UV images in [0, 1]."""
        return instance_textures(self.model.tex_mean, self.model.tex_basis, code, residual=residual)

    def render(self, verts: torch.Tensor, uv: torch.Tensor | None, cameras: NDCCameras,
               settings: RenderSettings, face_textures: torch.Tensor | None = None):
        """Soft renders of instances under NDC cameras of square crops.

        Args:
            verts: (B, V, 3); uv: (B, 3, H, W) or None (silhouette only); cameras: (B,).
            settings: from :meth:`settings` (the RUN's blur at a size, or another).
            face_textures: (B, F, T*T, 3) texel colours to render instead of ``uv``'s.
        Returns:
            alpha (B, S, S), rgb (B, S, S, 3) or None (black background).
        """
        ft = face_textures
        if ft is None and uv is not None:
            ft = sample_face_textures(uv, self.texel_uv)
        alpha, rgb = render_hypotheses(verts, self.faces, cameras.reshape(-1, 1), settings, ft)
        return alpha[:, 0], None if rgb is None else rgb[:, 0]
