"""The morphable model of a category (shared) and the per-instance state (sharded over instances).

Shapes live in the symmetric parametrisation of :mod:`deformable.symmetry`: only [on-plane; left] vertices
are stored ("free" vertices, ``P + L`` of them) and the right half is their mirror, so every mean shape, basis
shape and instance is exactly bilaterally symmetric by construction.

    instance shape   V_i = mirror( V_mean + sum_m coef_im B_m + residual_i )
    instance texture T_i = sigmoid( T_mean + sum_m code_im T_m )      (UV image, logit space)

Shared state (:class:`MorphableModel`) is what a distributed run would all-reduce; per-instance state
(:class:`InstanceState`) is indexed by instance and only ever touched a mini-batch at a time.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch

__all__ = ["MorphableModel", "InstanceState", "instance_shapes", "instance_textures", "grow_basis"]


@dataclass
class MorphableModel:
    """Shared category model.

    Attributes:
        mean: (P+L, 3) free vertices of the mean shape V_mean (initialised from the template).
        basis: (M, P+L, 3) deformation basis; only the first ``n_active`` modes are in use.
        n_active: modes grown so far.
        tex_mean: (3, H, W) mean UV texture in logit space.
        tex_basis: (Mt, 3, H, W) texture basis in logit space.
    """

    mean: torch.Tensor
    basis: torch.Tensor
    n_active: int
    tex_mean: torch.Tensor
    tex_basis: torch.Tensor

    @classmethod
    def from_template(cls, free_verts: torch.Tensor, n_modes: int, uv_size: tuple[int, int], n_tex_modes: int,
                      mean_colour: torch.Tensor, generator: torch.Generator | None = None) -> "MorphableModel":
        """A model whose mean shape is the template and whose mean texture is one colour.

        Args:
            free_verts: (P+L, 3) template free vertices.
            mean_colour: (3,) initial colour in [0, 1].
        """
        dtype, device = free_verts.dtype, free_verts.device
        H, W = uv_size
        logit = torch.logit(mean_colour.clamp(0.02, 0.98)).to(dtype)
        tex_basis = 0.01 * torch.randn(n_tex_modes, 3, H, W, generator=generator, dtype=dtype)
        return cls(
            mean=free_verts.clone(),
            basis=torch.zeros(n_modes, *free_verts.shape, dtype=dtype, device=device),
            n_active=0,
            tex_mean=logit.view(3, 1, 1).expand(3, H, W).clone().to(device),
            tex_basis=tex_basis.to(device),
        )

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if isinstance(getattr(self, f.name), torch.Tensor)}

    def to(self, device) -> "MorphableModel":
        return MorphableModel(self.mean.to(device), self.basis.to(device), self.n_active, self.tex_mean.to(device),
                              self.tex_basis.to(device))


@dataclass
class InstanceState:
    """Per-instance unknowns other than the cameras, stacked over the N instances.

    Attributes:
        coef: (N, M) shape-basis coefficients.
        residual: (N, P+L, 3) small per-instance free-vertex residuals.
        tex_code: (N, Mt) texture-basis codes.
        tex_free: (N, 3, H, W) per-instance UV logits (only for the ``free_texture`` ablation) or None.
    """

    coef: torch.Tensor
    residual: torch.Tensor
    tex_code: torch.Tensor
    tex_free: torch.Tensor | None = None

    @classmethod
    def zeros(cls, n: int, model: MorphableModel, free_texture: bool = False) -> "InstanceState":
        dtype, device = model.mean.dtype, model.mean.device
        tex_free = None
        if free_texture:
            tex_free = model.tex_mean.expand(n, -1, -1, -1).clone()
        return cls(
            coef=torch.zeros(n, model.basis.shape[0], dtype=dtype, device=device),
            residual=torch.zeros(n, *model.mean.shape, dtype=dtype, device=device),
            tex_code=torch.zeros(n, model.tex_basis.shape[0], dtype=dtype, device=device),
            tex_free=tex_free,
        )

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}


def instance_shapes(mean: torch.Tensor, basis: torch.Tensor, coef: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
    """Free vertices of instances.

    Args:
        mean: (P+L, 3), basis: (M, P+L, 3), coef: (B, M), residual: (B, P+L, 3)
    Returns:
        (B, P+L, 3) ``mean + coef @ basis + residual``.
    """
    return mean + torch.einsum("bm,mvc->bvc", coef, basis) + residual


def instance_textures(tex_mean: torch.Tensor, tex_basis: torch.Tensor, code: torch.Tensor,
                      tex_free: torch.Tensor | None = None) -> torch.Tensor:
    """UV textures of instances in [0, 1].

    Args:
        tex_mean: (3, H, W), tex_basis: (Mt, 3, H, W), code: (B, Mt)
        tex_free: (B, 3, H, W) per-instance logits that replace the low-rank model, or None.
    Returns:
        (B, 3, H, W)
    """
    if tex_free is not None:
        return torch.sigmoid(tex_free)
    return torch.sigmoid(tex_mean + torch.einsum("bm,mchw->bchw", code, tex_basis))


@torch.no_grad()
def grow_basis(model: MorphableModel, state: InstanceState) -> float:
    """Add one basis shape: the principal direction of the current residuals (Cashman & Fitzgibbon).

    The instances' shapes are unchanged: each residual loses its component along the new mode, which moves
    into the coefficient. The new mode is scaled so its coefficients have unit variance.

    Returns:
        The fraction of residual energy the new mode explains (0 when the basis is full).
    """
    m = model.n_active
    if m >= model.basis.shape[0]:
        return 0.0
    R = state.residual.reshape(state.residual.shape[0], -1)
    total = R.pow(2).sum()
    if total <= 0:
        return 0.0
    _, S, Vh = torch.linalg.svd(R, full_matrices=False)
    u = Vh[0]
    c = R @ u                                           # (N,)
    scale = c.std().clamp_min(1e-6) if c.numel() > 1 else c.abs().clamp_min(1e-6)
    model.basis[m] = (u * scale).reshape(model.mean.shape)
    state.coef[:, m] = c / scale
    state.residual -= (c[:, None] * u).reshape(state.residual.shape)
    model.n_active = m + 1
    return float(S[0] ** 2 / total)
