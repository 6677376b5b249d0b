"""The morphable model of a category (shared) and the per-instance state (sharded over instances).

Shapes live in the symmetric parametrisation of :mod:`deformable.symmetry`: only [on-plane; left] vertices
are stored ("free" vertices, ``P + L`` of them) and the right half is their mirror, so every mean shape and basis
shape is exactly bilaterally symmetric by construction; an instance is too, unless it has an asymmetric pose
(``asym``): the basis shapes applied with one sign on the left half and the other on the right (``odd``, the
antisymmetric completion, ``r`` a smooth ramp from 0 on the plane to 1 on each side), so a category that
articulates (a quadruped's legs swung each on its own) is not explained by a turned camera.

    instance shape   V_i = mirror( diag(exp(stretch_i)) (V_mean + sum_m coef_im B_m + residual_i) )
                           + odd( r * sum_m asym_im B_m )                    (FitConfig.asymmetry)
    instance texture T_i = sigmoid( T_mean + sum_m code_im T_m )      (UV image, logit space)

Shared state (:class:`MorphableModel`) steps on gradients a distributed run all-reduces; per-instance state
(:class:`InstanceState`) is indexed by instance, only ever touched a mini-batch at a time, and sharded over the
ranks (:mod:`fitter.distributed`).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch

__all__ = ["MorphableModel", "InstanceState", "instance_shapes", "asymmetric_pose", "state_verts",
           "state_verts_and_mirror", "proportion_scales", "with_proportions", "state_shapes", "fold_proportions",
           "texture_logits", "instance_textures", "grow_basis", "smooth_modes", "split_gradient"]


def split_gradient(own: torch.Tensor, shared: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The value of ``own`` (equal to ``shared``'s) with ``own``'s gradient plus ``weights`` times ``shared``'s.

    Each hypothesis's own unknowns are refined by its own loss while the quantities the hypotheses share learn
    from their softmin-weighted mixture: ``own`` is computed with the shared quantities detached, ``shared`` with
    the hypothesis's own detached.

    Args:
        own, shared: (B K, ...) the same values; weights: broadcastable to them, e.g. (B K, 1, 1).
    """
    return own + weights * (shared - shared.detach())


@dataclass
class MorphableModel:
    """Shared category model.

    Attributes:
        mean: (P+L, 3) free vertices of the mean shape V_mean (initialised from the template).
        basis: (M, P+L, 3) deformation basis; only the first ``n_active`` modes are in use.
        n_active: modes grown so far.
        tex_mean: (3, H, W) mean UV texture in logit space.
        tex_basis: (Mt, 3, H, W) texture basis in logit space.
        ambient: () logit of the collection's ambient fraction of the shading, or None: each hypothesis's light
            has its own (``FitConfig.collection_ambient``, :meth:`lights`).
    """

    mean: torch.Tensor
    basis: torch.Tensor
    n_active: int
    tex_mean: torch.Tensor
    tex_basis: torch.Tensor
    ambient: torch.Tensor | None = None

    @classmethod
    def from_template(cls, free_verts: torch.Tensor, n_modes: int, uv_size: tuple[int, int], n_tex_modes: int,
                      mean_colour: torch.Tensor, generator: torch.Generator | None = None,
                      basis: torch.Tensor | None = None) -> "MorphableModel":
        """A model whose mean shape is the template and whose mean texture is one colour.

        Args:
            free_verts: (P+L, 3) template free vertices.
            mean_colour: (3,) initial colour in [0, 1].
            basis: (M, P+L, 3) initial (inactive) basis shapes, e.g. :func:`smooth_modes`; zeros if None.
        """
        dtype, device = free_verts.dtype, free_verts.device
        H, W = uv_size
        logit = torch.logit(mean_colour.clamp(0.02, 0.98)).to(dtype)
        tex_basis = 0.01 * torch.randn(n_tex_modes, 3, H, W, generator=generator, dtype=dtype)
        return cls(
            mean=free_verts.clone(),
            basis=(torch.zeros(n_modes, *free_verts.shape, dtype=dtype, device=device) if basis is None
                   else basis.to(dtype=dtype, device=device).clone()),
            n_active=0,
            tex_mean=logit.view(3, 1, 1).expand(3, H, W).clone().to(device),
            tex_basis=tex_basis.to(device),
        )

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if isinstance(getattr(self, f.name), torch.Tensor)}

    def to(self, device) -> "MorphableModel":
        return MorphableModel(self.mean.to(device), self.basis.to(device), self.n_active, self.tex_mean.to(device),
                              self.tex_basis.to(device), None if self.ambient is None else self.ambient.to(device))

    def frozen_copy(self, device) -> "MorphableModel":
        """A detached copy with every basis mode active: a learned model for test-time fitting and refinement."""
        copy = {name: x.detach().clone() for name, x in self.tensors().items()}
        return MorphableModel(n_active=self.basis.shape[0], **copy).to(device)

    def lights(self, light: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        """(..., 3) hypotheses' lights ``(a, l_x, l_y)`` (:mod:`deformable.shading`) with the collection's ambient
        logit in place of their own when the model has one.

        Args:
            light: (..., 3); weights: (...) the hypotheses' softmin weights, by which the ambient's gradient is
                scaled (:func:`split_gradient`), or None: the ambient is detached.
        """
        if self.ambient is None:
            return light
        a = self.ambient.expand(light.shape[:-1])
        a = a.detach() if weights is None else split_gradient(a.detach(), a, weights)
        return torch.cat((a[..., None], light[..., 1:]), dim=-1)


@dataclass
class InstanceState:
    """Per-instance unknowns other than the cameras, stacked over the N instances.

    Attributes:
        coef: (N, M) shape-basis coefficients.
        residual: (N, P+L, 3) small per-instance free-vertex residuals.
        tex_code: (N, Mt) texture-basis codes.
        tex_free: (N, 3, H, W) per-instance UV logits (only for the ``free_texture`` ablation) or None.
        stretch: (N, 3) the instances' proportions: log scales along the template's x, y, z axes, of which only
            the part with zero mean is used (a uniform scale is the camera's; ``FitConfig.proportions``), or None.
        asym: (N, M) the instances' asymmetric poses: coefficients of the basis shapes' antisymmetric versions
            (:func:`asymmetric_pose`; ``FitConfig.asymmetry``), or None.
    """

    coef: torch.Tensor
    residual: torch.Tensor
    tex_code: torch.Tensor
    tex_free: torch.Tensor | None = None
    stretch: torch.Tensor | None = None
    asym: torch.Tensor | None = None

    @classmethod
    def zeros(cls, n: int, model: MorphableModel, free_texture: bool = False,
              proportions: bool = False, asymmetry: bool = False) -> "InstanceState":
        dtype, device = model.mean.dtype, model.mean.device
        tex_free = None
        if free_texture:
            tex_free = model.tex_mean.expand(n, -1, -1, -1).clone()
        return cls(
            coef=torch.zeros(n, model.basis.shape[0], dtype=dtype, device=device),
            residual=torch.zeros(n, *model.mean.shape, dtype=dtype, device=device),
            tex_code=torch.zeros(n, model.tex_basis.shape[0], dtype=dtype, device=device),
            tex_free=tex_free,
            stretch=torch.zeros(n, 3, dtype=dtype, device=device) if proportions else None,
            asym=torch.zeros(n, model.basis.shape[0], dtype=dtype, device=device) if asymmetry else None,
        )

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}


def instance_shapes(mean: torch.Tensor, basis: torch.Tensor, coef: torch.Tensor, residual: torch.Tensor,
                    stretch: torch.Tensor | None = None) -> torch.Tensor:
    """Free vertices of instances.

    Args:
        mean: (P+L, 3), basis: (M, P+L, 3), coef: (B, M), residual: (B, P+L, 3)
        stretch: (B, 3) log scales along the template axes (their mean over the axes is ignored), or None.
    Returns:
        (B, P+L, 3) ``mean + coef @ basis + residual``, scaled per axis by ``exp(stretch - mean(stretch))``.
        Scaling the axes keeps a shape mirror-symmetric about x = 0.
    """
    return with_proportions(mean + torch.einsum("bm,mvc->bvc", coef, basis) + residual, stretch)


def proportion_scales(stretch: torch.Tensor) -> torch.Tensor:
    """(B, 3) per-axis factors of (B, 3) log scales with their uniform part removed: their product is 1."""
    return torch.exp(stretch - stretch.mean(-1, keepdim=True))


def with_proportions(free: torch.Tensor, stretch: torch.Tensor | None) -> torch.Tensor:
    """(B, P+L, 3) free vertices scaled along the template axes by :func:`proportion_scales` of (B, 3) ``stretch``
    (unchanged when None)."""
    return free if stretch is None else free * proportion_scales(stretch)[:, None, :]


def state_shapes(model: MorphableModel, inst: InstanceState, rows: torch.Tensor | None = None) -> torch.Tensor:
    """(B, P+L, 3) free vertices of a fit's instances ``rows`` (default all) under the model's active modes."""
    if rows is None:
        rows = torch.arange(inst.coef.shape[0], device=inst.coef.device)
    nA = model.n_active
    return instance_shapes(model.mean, model.basis[:nA], inst.coef[rows, :nA], inst.residual[rows],
                           None if inst.stretch is None else inst.stretch[rows])


def asymmetric_pose(mean: torch.Tensor, basis: torch.Tensor, asym: torch.Tensor, symmetry) -> torch.Tensor:
    """Antisymmetric displacements of instances: each basis shape applied with ``+asym`` on the left half and
    ``-asym`` (mirrored) on the right.

    The basis shapes are blended across the mirror plane by a smooth ramp of the mean shape's mirror-axis
    coordinate (0 on the plane, 1 from a quarter of the half-width on), so the field is smooth where the two
    halves meet.

    Args:
        mean: (P+L, 3) the mean shape (its mirror-axis coordinate sets the ramp; no gradient reaches it);
        basis: (M, P+L, 3); asym: (B, M); symmetry: the template's :class:`deformable.symmetry.Symmetry`.
    Returns:
        (B, V, 3) full-vertex displacements, antisymmetric (:meth:`~deformable.symmetry.Symmetry.to_full_odd`).
    """
    x = mean.detach()[:, symmetry.axis].abs()
    u = (x / (0.25 * x.max().clamp_min(1e-12))).clamp(0.0, 1.0)
    ramp = u * u * (3.0 - 2.0 * u)
    return symmetry.to_full_odd(torch.einsum("bm,mvc->bvc", asym, basis) * ramp[:, None])


def state_verts(model: MorphableModel, inst: InstanceState, symmetry, rows: torch.Tensor | None = None) -> torch.Tensor:
    """(B, V, 3) full vertices of a fit's instances ``rows`` (default all): :func:`state_shapes` completed by the
    template's symmetry, plus each instance's asymmetric pose when it has one."""
    return state_verts_and_mirror(model, inst, symmetry, rows)[0]


def state_verts_and_mirror(model: MorphableModel, inst: InstanceState, symmetry,
                           rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The instances' full vertices (:func:`state_verts`) and their mirror images: the symmetric part minus the
    asymmetric pose, as the fit's flip-camera term renders them.

    Returns:
        (B, V, 3) vertices and (B, V, 3) mirror images, or None for the mirror where the instances have no pose
        (a symmetric shape is its own mirror image).
    """
    verts = symmetry.to_full(state_shapes(model, inst, rows))
    if inst.asym is None:
        return verts, None
    if rows is None:
        rows = torch.arange(inst.coef.shape[0], device=inst.coef.device)
    nA = model.n_active
    odd = asymmetric_pose(model.mean, model.basis[:nA], inst.asym[rows, :nA], symmetry)
    return verts + odd, verts - odd


def texture_logits(tex_mean: torch.Tensor, tex_basis: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
    """UV logits of instances under the low-rank texture model: ``tex_mean + code @ tex_basis``.

    Args:
        tex_mean: (3, H, W), tex_basis: (Mt, 3, H, W), code: (B, Mt)
    Returns:
        (B, 3, H, W)
    """
    return tex_mean + torch.einsum("bm,mchw->bchw", code, tex_basis)


def instance_textures(tex_mean: torch.Tensor, tex_basis: torch.Tensor, code: torch.Tensor,
                      tex_free: torch.Tensor | None = None, residual: torch.Tensor | None = None) -> torch.Tensor:
    """UV textures of instances in [0, 1]: the sigmoid of their logits (the one texture decoder).

    Args:
        tex_mean: (3, H, W), tex_basis: (Mt, 3, H, W), code: (B, Mt)
        tex_free: (B, 3, H, W) per-instance logits that replace the low-rank model, or None.
        residual: (B, 3, H, W) logits added to the low-rank model's (the amortised f's residual), or None.
    Returns:
        (B, 3, H, W)
    """
    logits = tex_free if tex_free is not None else texture_logits(tex_mean, tex_basis, code)
    return torch.sigmoid(logits if residual is None else logits + residual)


def smooth_modes(laplacian, symmetry, n_modes: int, amplitude: float, generator: torch.Generator,
                 smoothing: float = 20.0, iterations: int = 3) -> torch.Tensor:
    """Random smooth, bilaterally symmetric deformation fields: the initial basis shapes.

    White noise on the vertices is low-passed by ``iterations`` implicit diffusion steps
    ``(I + smoothing L)^-1``, projected onto the symmetric shapes and scaled to norm ``amplitude``. Starting
    the shared basis from such fields (rather than zeros) lets it learn by gradient from the first round: a
    zero basis has no gradient while the coefficients are zero, and a basis grown from the residuals inherits
    whatever the residuals absorbed of a wrong camera.

    Args:
        laplacian: (V, V) scipy sparse graph Laplacian of the template.
        symmetry: the template's :class:`deformable.symmetry.Symmetry`.
        generator: torch random generator (the fields are reproducible from its seed).
    Returns:
        (n_modes, P+L, 3) float64 free-vertex fields.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    V = laplacian.shape[0]
    noise = torch.randn(V, 3 * n_modes, generator=generator, dtype=torch.float64).numpy()
    solve = splu((sp.identity(V, format="csc") + smoothing * laplacian).tocsc())
    for _ in range(iterations):
        noise = solve.solve(noise)
    fields = torch.from_numpy(noise.reshape(V, n_modes, 3).transpose(1, 0, 2).copy())
    free = symmetry.to_free(fields)
    norm = free.reshape(n_modes, -1).norm(dim=1).clamp_min(1e-12)
    return free * (amplitude / norm)[:, None, None]


@torch.no_grad()
def fold_proportions(model: MorphableModel, inst: InstanceState) -> InstanceState:
    """The same instance shapes with the proportions folded into the residuals (``stretch`` None): for a model
    without proportions of its own, such as the amortised f.

    Returns:
        an InstanceState whose ``state_shapes`` equal ``inst``'s under ``model`` (all of its modes).
    """
    plain = instance_shapes(model.mean, model.basis[:model.n_active], inst.coef[:, :model.n_active],
                            torch.zeros_like(inst.residual))
    return InstanceState(coef=inst.coef, residual=state_shapes(model, inst) - plain, tex_code=inst.tex_code,
                         tex_free=inst.tex_free, asym=inst.asym)


@torch.no_grad()
def grow_basis(model: MorphableModel, state: InstanceState) -> float:
    """Activate one more basis shape (Cashman & Fitzgibbon add basis shapes one at a time).

    When the residuals carry energy, the new mode is their principal direction: the instances' shapes are
    unchanged, each residual loses its component along the mode, which moves into the coefficient, and the mode
    is scaled so its coefficients have unit variance. Otherwise (residuals off or zero) the mode keeps its
    initial value (:func:`smooth_modes`) with zero coefficients, and the gradient shapes it from there.

    Returns:
        The fraction of residual energy the new mode explains (0 when the basis is full or the residuals are 0).
    """
    m = model.n_active
    if m >= model.basis.shape[0]:
        return 0.0
    R = state.residual.reshape(state.residual.shape[0], -1)
    total = R.pow(2).sum()
    if total <= 0:
        model.n_active = m + 1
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
