"""SoftRas-style soft rasteriser in pure torch (SPEC 6), fast on CPU.

Conventions follow :mod:`deformable.cameras`: vertices come in NDC with x right, y *down* and z the depth
(larger z is farther). Pixel ``[i, j]`` of an ``S x S`` render has its centre at
``((2j + 1 - S) / S, (2i + 1 - S) / S)``.

Per pixel p and face f (SPEC 6, adapted to this NDC):

* ``d^2`` is the squared distance from p to the closest point of the triangle's boundary, ``delta = +1``
  strictly inside and ``-1`` otherwise, and the coverage is ``D = sigmoid(delta * d^2 / sigma)``;
  ``D = 0`` exactly beyond the cull radius ``sqrt(sigma * ln(1/eps - 1))`` (where ``D < eps``).
* Silhouette ``A = 1 - prod_f (1 - D_f)``, accumulated as ``log(1 - A) = sum_f logsigmoid(-delta d^2 / sigma)``.
* Colour: barycentrics clipped to ``[0, 1]`` and renormalised, depth ``z_f`` interpolated linearly (weak
  perspective), weights ``w_f = D_f exp((z_min - z_f) / gamma)`` with ``z_min`` the detached nearest depth
  among the pairs kept at that pixel, ``c_f`` the nearest texel of :mod:`deformable.texels`, and
  ``rgb = sum_f w_f c_f / (sum_f w_f + tiny)``; pixels without any pair are 0 (black background).
* Both sides of every face render; zero-area faces are never "inside" and only add their boundary's blur.

Speed: pixels are enumerated per face inside its bounding box grown by the cull radius. Faces are bucketed by
box size so that each bucket is a dense ``(kh, kw)`` box per face; every per-pair quantity that is linear in
the pixel position (signed edge distances, positions along the edges, barycentrics) is a broadcast sum of a
per-row and a per-column term, so the pair list is never materialised as index tensors. Tensors are laid out
``(quantity, row, column, face)`` with faces innermost, which keeps torch's CPU kernels vectorised. A custom
:class:`torch.autograd.Function` recomputes the per-pair terms in backward chunk by chunk (small enough to stay
in cache) and reduces the gradients onto per-face linear coefficients; ordinary autograd then carries them to
the vertices. Memory grows with the number of pairs in the boxes, not with pixels x faces.

:func:`soft_rasterize_reference` evaluates every pixel-face pair with plain autograd; it is for tests only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F


__all__ = ["RenderOutput", "soft_rasterize", "soft_rasterize_reference", "cull_radius"]

# Faces x box pixels handled per chunk: small enough that a chunk's per-pair tensors stay in cache.
_CHUNK_PAIRS = 32768
# Denominator floor of the colour softmax (the background has zero weight).
_RGB_TINY = 1e-10


@dataclass
class RenderOutput:
    """What :func:`soft_rasterize` returns.

    Attributes:
        alpha: (B, S, S) soft silhouette ``A = 1 - prod_f (1 - D_f)``.
        rgb: (B, S, S, C) softmax-over-depth colour, or None when no textures were given.
        pairs: pixel-face pairs kept after culling (``D > 0``), summed over the batch.
    """

    alpha: torch.Tensor
    rgb: torch.Tensor | None
    pairs: int


def cull_radius(sigma: float, eps: float = 1e-4) -> float:
    """NDC distance outside a face beyond which ``D = sigmoid(-d^2 / sigma) < eps`` is treated as 0."""
    return math.sqrt(sigma * math.log(1.0 / eps - 1.0))


# ----------------------------------------------------------------------------------------------------------------
# Input checks (shared by the fast and the reference path)
# ----------------------------------------------------------------------------------------------------------------
def _check_inputs(verts, faces, image_size, sigma, gamma, face_textures, eps, name):
    if not isinstance(verts, torch.Tensor) or verts.dim() != 3 or verts.shape[-1] != 3:
        raise ValueError(f"{name}: verts must be a (B, V, 3) tensor, got {getattr(verts, 'shape', type(verts))}")
    if not verts.is_floating_point():
        raise ValueError(f"{name}: verts must be floating point, got {verts.dtype}")
    if not isinstance(faces, torch.Tensor) or faces.dim() != 2 or faces.shape[-1] != 3:
        raise ValueError(f"{name}: faces must be an (F, 3) tensor, got {getattr(faces, 'shape', type(faces))}")
    if faces.is_floating_point() or faces.dtype == torch.bool:
        raise ValueError(f"{name}: faces must be an integer tensor, got {faces.dtype}")
    faces = faces.to(device=verts.device, dtype=torch.long)
    V = verts.shape[1]
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= V):
        raise ValueError(f"{name}: face indices must lie in [0, {V}), got range [{int(faces.min())}, {int(faces.max())}]")
    bad = ~torch.isfinite(verts.detach()).all(dim=-1).all(dim=-1)
    if bool(bad.any()):
        raise ValueError(f"{name}: verts contain non-finite values (NaN or inf) in batch element(s) "
                         f"{bad.nonzero().flatten().tolist()[:10]}")
    if not (isinstance(image_size, int) and image_size > 0):
        raise ValueError(f"{name}: image_size must be a positive int, got {image_size!r}")
    if not (sigma > 0 and math.isfinite(sigma)):
        raise ValueError(f"{name}: sigma must be positive and finite, got {sigma}")
    if not (gamma > 0 and math.isfinite(gamma)):
        raise ValueError(f"{name}: gamma must be positive and finite, got {gamma}")
    if not (0 < eps < 0.5):
        raise ValueError(f"{name}: eps must lie in (0, 0.5), got {eps}")
    T = 0
    if face_textures is not None:
        B, Fn = verts.shape[0], faces.shape[0]
        if face_textures.dim() != 4 or face_textures.shape[0] not in (1, B) or face_textures.shape[1] != Fn:
            raise ValueError(f"{name}: face_textures must be (B, F, T*T, C) or (1, F, T*T, C) with B={B}, F={Fn}, "
                             f"got {tuple(face_textures.shape)}")
        T = math.isqrt(face_textures.shape[2])
        if T * T != face_textures.shape[2] or T == 0:
            raise ValueError(f"{name}: face_textures' third dimension must be T*T texels, got {face_textures.shape[2]}")
        if face_textures.dtype != verts.dtype or face_textures.device != verts.device:
            raise ValueError(f"{name}: face_textures ({face_textures.dtype}, {face_textures.device}) must match "
                             f"verts ({verts.dtype}, {verts.device})")
    return faces, T


# ----------------------------------------------------------------------------------------------------------------
# Per-face edge frames (shared by both paths so that degenerate faces follow one convention)
# ----------------------------------------------------------------------------------------------------------------
def _edge_frames(px: torch.Tensor, py: torch.Tensor):
    """Edges ``k: P_k -> P_{k+1}`` of triangles given as vertex coordinates.

    Args:
        px, py: (3, ...) vertex x and y (any unit).
    Returns:
        ex, ey: (3, ...) edge vectors; L: (3, ...) lengths (0 for zero-length edges);
        ux, uy: (3, ...) unit directions ((1, 0) for zero-length edges);
        nx, ny: (3, ...) unit normals pointing into the triangle;
        area2: (...) twice the signed area; degenerate: (...) bool, faces treated as having no interior.
    """
    ex = px.roll(-1, 0) - px
    ey = py.roll(-1, 0) - py
    L2 = ex * ex + ey * ey
    tiny = torch.finfo(px.dtype).tiny ** 0.5
    zero = L2 <= tiny
    L = torch.where(zero, 0.0, L2.clamp_min(tiny).sqrt())
    Ls = L.clamp_min(tiny)
    ux = torch.where(zero, 1.0, ex / Ls)
    uy = torch.where(zero, 0.0, ey / Ls)
    area2 = ey[0] * ex[2] - ex[0] * ey[2]
    # Faces whose area is at the rounding level of their edge lengths have no reliable interior.
    degenerate = area2.abs() <= 4 * torch.finfo(px.dtype).eps * L2.amax(0)
    orient = torch.where(area2 < 0, -1.0, 1.0).to(px.dtype)
    nx = -orient * uy
    ny = orient * ux
    return ex, ey, L, ux, uy, nx, ny, area2, degenerate


# ----------------------------------------------------------------------------------------------------------------
# Dense reference (every pixel x face pair, plain autograd; tests only)
# ----------------------------------------------------------------------------------------------------------------
def soft_rasterize_reference(
    verts: torch.Tensor,
    faces: torch.Tensor,
    image_size: int,
    sigma: float = 1e-4,
    gamma: float = 1e-2,
    face_textures: torch.Tensor | None = None,
    eps: float = 1e-4,
) -> RenderOutput:
    """Readable dense version of :func:`soft_rasterize` (same arguments and result), O(B * S^2 * F) memory."""
    faces, T = _check_inputs(verts, faces, image_size, sigma, gamma, face_textures, eps, "soft_rasterize_reference")
    B, S = verts.shape[0], image_size
    dtype, device = verts.dtype, verts.device
    c = (2 * torch.arange(S, dtype=dtype, device=device) + 1 - S) / S
    py, px = torch.meshgrid(c, c, indexing="ij")
    p = torch.stack((px.reshape(-1), py.reshape(-1)), -1)[None, :, None, :]  # (1, P, 1, 2)
    fv = verts[:, faces]  # (B, F, 3, 3)
    xy = fv[..., :2]
    _, _, L, _, _, _, _, area2, degenerate = _edge_frames(xy[..., 0].movedim(-1, 0), xy[..., 1].movedim(-1, 0))

    # Squared distance to each edge segment, closest point parameter clamped to the segment.
    d2 = []
    for k in range(3):
        a = xy[:, None, :, k, :]  # (B, 1, F, 2)
        e = xy[:, None, :, (k + 1) % 3, :] - a
        ee = (e * e).sum(-1)
        t = (((p - a) * e).sum(-1) / ee.clamp_min(torch.finfo(dtype).tiny)).clamp(0, 1)
        t = torch.where(L[k][:, None, :] > 0, t, 0.0)
        d2.append(((p - a - t[..., None] * e) ** 2).sum(-1))
    d2 = torch.stack(d2, -1).amin(-1)  # (B, P, F)

    # Barycentrics: w_v is the edge function of the opposite edge over twice the area.
    inv_area = torch.where(degenerate, 0.0, 1.0 / torch.where(degenerate, 1.0, area2))[:, None, :]
    bary = []
    for v in range(3):
        a, b = xy[:, None, :, (v + 1) % 3, :], xy[:, None, :, (v + 2) % 3, :]
        cross = (b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (p[..., 0] - a[..., 0])
        bary.append(torch.where(degenerate[:, None, :], 1.0 / 3.0, cross * inv_area))
    bary = torch.stack(bary, -1)  # (B, P, F, 3)
    inside = (bary > 0).all(-1) & ~degenerate[:, None, :]
    x = torch.where(inside, d2, -d2) / sigma
    kept = x > -math.log(1.0 / eps - 1.0)
    log_transmit = torch.where(kept, -F.softplus(x), 0.0).sum(-1)
    alpha = -torch.expm1(log_transmit).reshape(B, S, S)

    rgb = None
    if face_textures is not None:
        D = torch.where(kept, torch.sigmoid(x), 0.0)
        bc = bary.clamp(0, 1)
        bc = bc / bc.sum(-1, keepdim=True)
        z = (bc * fv[:, None, :, :, 2]).sum(-1)  # (B, P, F)
        zmin = torch.where(kept, z, math.inf).amin(-1, keepdim=True).detach()
        w = D * torch.exp((torch.where(kept, zmin, z) - z) / gamma)
        tid = _texel(bc[..., 1].detach(), bc[..., 2].detach(), T).long()  # (B, P, F)
        tex = face_textures.expand(B, -1, -1, -1)
        col = torch.gather(tex[:, None].expand(-1, S * S, -1, -1, -1), 3,
                           tid[..., None, None].expand(-1, -1, -1, 1, tex.shape[-1]))[..., 0, :]  # (B, P, F, C)
        rgb = (w[..., None] * col).sum(2) / (w.sum(2, keepdim=True) + _RGB_TINY)
        rgb = rgb.reshape(B, S, S, -1)
    return RenderOutput(alpha=alpha, rgb=rgb, pairs=int(kept.sum()))


# ----------------------------------------------------------------------------------------------------------------
# Fast path: the plan (which pixel boxes belong to which faces), built without gradients
# ----------------------------------------------------------------------------------------------------------------
def _size_class(n: torch.Tensor, S: int) -> torch.Tensor:
    """Round box sizes up to a ladder 1..8, then steps of 2, 4, 8, ... (at most 25 % padding), capped at S."""
    n = n.clamp(min=1)
    step = torch.clamp(2 ** (torch.floor(torch.log2(n.to(torch.float64))) - 2), min=1).to(n.dtype)
    return torch.minimum((n + step - 1) // step * step, torch.full_like(n, S))


@dataclass
class _Plan:
    """Which faces are drawn and where their pixel boxes lie (integer bookkeeping, no gradients).

    Selected faces are sorted by box bucket and, within a bucket, by image position.
    """

    S: int
    B: int
    sel: torch.Tensor  # (Fs,) long: index into the flattened (B * F) faces
    row0: torch.Tensor  # (Fs,) long: first box row
    col0: torch.Tensor  # (Fs,) long: first box column
    base: torch.Tensor  # (Fs,) long: flat pixel index b * S * S + row0 * S + col0
    chunks: list  # [(start, end, kh, kw)] ranges of the selection, each one dense box size


def _make_plan(xy: torch.Tensor, S: int, radius: float, chunk_pairs: int) -> _Plan:
    """Grown bounding boxes of all faces, bucketed by size.

    Args:
        xy: (B, F, 3, 2) NDC vertex positions of every face.
    """
    B, Fn = xy.shape[:2]
    device = xy.device
    with torch.no_grad():
        xy = xy.reshape(B * Fn, 3, 2)
        lo = xy.amin(1) - radius
        hi = xy.amax(1) + radius
        # Pixel centre k sits at (2k + 1 - S) / S; a small slack keeps the box conservative under rounding
        # (pixels beyond the true radius are dropped by the exact distance test).
        first = torch.ceil((lo * S + (S - 1)) / 2 - 1e-3).clamp(0, S).long()
        last = torch.floor((hi * S + (S - 1)) / 2 + 1e-3).clamp(-1, S - 1).long()
        size = last - first + 1  # (B F, 2): (columns, rows)
        drawn = (size > 0).all(-1)
        sel = drawn.nonzero().flatten()
        size, first = size[sel], first[sel]
        kw, kh = _size_class(size[:, 0], S), _size_class(size[:, 1], S)
        # Shift boxes that would stick out of the image back inside; the extra pixels are real pixels
        # beyond the cull radius, so the exact test drops them.
        col0 = torch.minimum(first[:, 0], S - kw)
        row0 = torch.minimum(first[:, 1], S - kh)
        base = (sel // Fn) * (S * S) + row0 * S + col0
        key = (kh * (S + 1) + kw) * (B * S * S) + base
        order = torch.argsort(key)
        sel, col0, row0, base, kh, kw = sel[order], col0[order], row0[order], base[order], kh[order], kw[order]
        bucket = kh * (S + 1) + kw
        ukeys, counts = torch.unique_consecutive(bucket, return_counts=True)
    chunks = []
    start = 0
    for key_, cnt in zip(ukeys.tolist(), counts.tolist()):
        h, w = divmod(key_, S + 1)
        per = max(1, chunk_pairs // (h * w))
        # Split evenly so that no chunk is a tiny remainder.
        n_chunks = -(-cnt // per)
        per = -(-cnt // n_chunks)
        for a in range(start, start + cnt, per):
            chunks.append((a, min(a + per, start + cnt), h, w))
        start += cnt
    return _Plan(S=S, B=B, sel=sel, row0=row0, col0=col0, base=base, chunks=chunks)


def _face_coefficients(xy: torch.Tensor, z: torch.Tensor | None, plan: _Plan, sigma: float, textured: bool):
    """Per-face linear coefficients of every per-pair quantity (differentiable w.r.t. the vertices).

    A quantity q at box pixel (i, j) of a face is ``q0 + i * qi + j * qj``. Distances are in units of
    sqrt(sigma), so that ``d^2`` is already ``d^2 / sigma``.

    Args:
        xy: (B, F, 3, 2) NDC vertex positions of every face; z: (B, F, 3) depths or None.
    Returns:
        q0, qi, qj: (Q, Fs) with rows l_0..2 (signed distances to the edge lines, positive inside),
            s_0..2 (positions along the edges) and, when textured, w_0..2 (barycentrics);
        L: (3, Fs) edge lengths; inside_cap: (Fs,) 0-or-inf cap (a negative value forbids "inside");
        zv: (3, Fs) vertex depths or None.
    """
    S = plan.S
    P = xy.reshape(-1, 3, 2)[plan.sel]  # (Fs, 3, 2)
    px, py = P[..., 0].t(), P[..., 1].t()  # (3, Fs)
    ex, ey, L, ux, uy, nx, ny, area2, degenerate = _edge_frames(px, py)
    k = 1.0 / math.sqrt(sigma)
    step = 2.0 / S
    x0 = ((2 * plan.col0 + 1 - S).to(xy.dtype) / S)[None]  # (1, Fs) box origin pixel centre
    y0 = ((2 * plan.row0 + 1 - S).to(xy.dtype) / S)[None]
    dx, dy = x0 - px, y0 - py
    q0 = [k * (nx * dx + ny * dy), k * (ux * dx + uy * dy)]
    qi = [(k * step) * ny, (k * step) * uy]
    qj = [(k * step) * nx, (k * step) * ux]
    if textured:
        # w_v = cross(P_{v+2} - P_{v+1}, p - P_{v+1}) / area2: edge v+1 is the one opposite vertex v.
        inv = torch.where(degenerate, 0.0, 1.0 / torch.where(degenerate, 1.0, area2))
        ax, ay = ex.roll(-1, 0), ey.roll(-1, 0)
        bx, by = dx.roll(-1, 0), dy.roll(-1, 0)
        q0.append((ax * by - ay * bx) * inv + torch.where(degenerate, 1.0 / 3.0, 0.0))
        qi.append(ax * (step * inv))
        qj.append(-ay * (step * inv))
    q0, qi, qj = torch.cat(q0), torch.cat(qi), torch.cat(qj)
    inside_cap = torch.where(degenerate, -1.0, math.inf).to(xy.dtype)
    zv = None
    if z is not None:
        zv = z.reshape(-1, 3)[plan.sel].t()
    return q0, qi, qj, k * L, inside_cap, zv


# ----------------------------------------------------------------------------------------------------------------
# Fast path: per-chunk kernels and the autograd Function
# ----------------------------------------------------------------------------------------------------------------
def _texel(w1: torch.Tensor, w2: torch.Tensor, T: int, scratch: torch.Tensor | None = None) -> torch.Tensor:
    """Texel read at barycentrics (., w1, w2): :func:`deformable.texels.texel_index`, robust on the boundary.

    Clipped barycentrics of pixels outside a face lie exactly on its edge ``w0 = 0``, where the lower/upper test
    of the diagonal cells (``a + b = T - 1``, whose upper half lies outside the face) is decided by rounding.
    Here those cells always read their lower texel, and a point rounded past the edge reads the neighbouring
    diagonal cell. Strictly inside the face this equals ``texel_index``.

    Args:
        w1, w2: (...) clipped barycentrics.
        scratch: optional (4, ...) buffer for the temporaries (the fast path reuses one).
    Returns:
        (...) texel indices in [0, T * T) as floats of w1's dtype (a view of scratch when given).
    """
    if scratch is None:
        scratch = w1.new_empty((4,) + tuple(w1.shape))
    a, b, f, t = scratch.unbind(0)
    torch.mul(w1, T, out=f)
    torch.floor(f, out=a).clamp_(0, T - 1)
    torch.mul(w2, T, out=t)
    torch.floor(t, out=b).clamp_(0, T - 1)
    f.add_(t)
    # Cells with a + b > T - 1 only occur past the edge w0 = 0: step back onto the diagonal cell.
    a.sub_(torch.add(a, b, out=t).sub_(T - 1).clamp_(min=0))
    f.sub_(a).sub_(b).gt_(1.0)  # fractional parts sum past 1 ...
    f.mul_(torch.add(a, b, out=t).lt_(T - 1))  # ... off the diagonal: the upper sub-triangle (1.0)
    # (i, j) = (a, b) in a lower sub-triangle and (T-1-a, T-1-b) in an upper one; index i * T + j.
    torch.mul(a, -2, out=t).add_(T - 1).mul_(f).add_(a)
    a.copy_(t)
    torch.mul(b, -2, out=t).add_(T - 1).mul_(f).add_(b)
    return torch.add(t, a, alpha=T, out=f)


def _shading(lin, zv, T):
    """Clipped barycentrics, depth and texel of pairs (readable version; the fast path inlines it).

    Args:
        lin: (9, ...) with raw barycentrics in rows 6..8; zv: (3, ...) vertex depths, broadcastable.
    Returns:
        wt: (3, ...) clipped renormalised barycentrics; z: (...) depth; tid: (...) long texel index.
    """
    wt = lin[6:9].clamp(0.0, 1.0)
    wt = wt / (wt[0] + wt[1] + wt[2])
    z = wt[0] * zv[0] + wt[1] * zv[1] + wt[2] * zv[2]
    return wt, z, _texel(wt[1], wt[2], T).long()


class _Workspace:
    """Scratch buffers reused by every chunk of a call.

    Fresh tensors of a few hundred kB per op would each be page-faulted in by the CPU allocator, which costs
    more than the arithmetic; so every per-pair tensor is a view of one of these.
    """

    def __init__(self, n: int, dtype: torch.dtype, device: torch.device):
        self.n, self.dtype, self.device = n, dtype, device
        self._bufs: dict = {}

    def get(self, name: str, shape: tuple, dtype: torch.dtype | None = None) -> torch.Tensor:
        """A (shape) view of buffer ``name``; shape's last three dims are (kh, kw, Fc) with kh kw Fc <= n."""
        dtype = dtype or self.dtype
        channels = math.prod(shape[:-3]) if len(shape) > 3 else 1
        buf = self._bufs.get(name)
        if buf is None:
            buf = self._bufs[name] = torch.empty(channels * self.n, dtype=dtype, device=self.device)
        return buf[: math.prod(shape)].view(shape)


class _Grid:
    """Box offsets of one (kh, kw) box size."""

    def __init__(self, kh: int, kw: int, S: int, dtype, device, index_dtype):
        self.kh, self.kw = kh, kw
        self.I = torch.arange(kh, dtype=dtype, device=device)[:, None]  # (kh, 1)
        self.J = torch.arange(kw, dtype=dtype, device=device)[:, None]  # (kw, 1)
        self.offs = (torch.arange(kh, device=device)[:, None, None] * S
                     + torch.arange(kw, device=device)[None, :, None]).to(index_dtype)  # (kh, kw, 1)


@dataclass
class _Config:
    """Everything the Function needs besides its differentiable inputs."""

    plan: _Plan
    cap: torch.Tensor  # (Fs,) inside cap of _face_coefficients
    trow: torch.Tensor | None  # (Fs,) first row of each face's texels in the flattened texture table
    theta: float  # cull threshold on -delta d^2 / sigma
    gamma: float
    T: int
    pairs: int = 0

    def setup(self, dtype, device):
        """Index tensors, grids and a workspace for one pass over the chunks."""
        plan = self.plan
        P = plan.B * plan.S * plan.S
        self.index_dtype = torch.int32 if P < 2 ** 31 else torch.long
        self.base = plan.base.to(self.index_dtype)
        if self.trow is not None:
            self.trow_idx = self.trow.to(self.index_dtype)
        self.grids = {(h, w): _Grid(h, w, plan.S, dtype, device, self.index_dtype)
                      for h, w in {(c[2], c[3]) for c in plan.chunks}}
        self.offsets = [0]
        for a, b, h, w in plan.chunks:
            self.offsets.append(self.offsets[-1] + (b - a) * h * w)
        n = max(((b - a) * h * w for a, b, h, w in plan.chunks), default=1)
        return _Workspace(n, dtype, device)


def _coverage(ws: _Workspace, q0, qi, qj, L, cap, sl: slice, g: _Grid, Q: int, theta: float):
    """Silhouette terms of a chunk's pairs.

    Args:
        q0, qi, qj: (>= Q, Fs) coefficients; L: (3, Fs); cap: (Fs,).
    Returns (views of the workspace):
        lin: (Q, kh, kw, Fc) the linear quantities, with rows 3..5 (positions s along the edges) replaced by the
            signed overshoot r of the closest point beyond the edge's ends;
        d2: (3, kh, kw, Fc) squared distances to the edges / sigma; u: (kh, kw, Fc) their minimum;
        m: (kh, kw, Fc) the smallest signed edge distance (> 0 strictly inside);
        x: (kh, kw, Fc) ``delta d^2 / sigma``, -inf where culled.
    """
    shp = (g.kh, g.kw, sl.stop - sl.start)
    R = torch.addcmul(q0[:Q, None, sl], qi[:Q, None, sl], g.I)  # (Q, kh, Fc)
    C = qj[:Q, None, sl] * g.J  # (Q, kw, Fc)
    lin = torch.add(R[:, :, None, :], C[:, None, :, :], out=ws.get("lin", (Q,) + shp))
    l, s = lin[0:3], lin[3:6]
    d2 = ws.get("d2", (3,) + shp)
    torch.clamp(s, min=0.0, out=d2)
    torch.minimum(d2, L[:, None, None, sl], out=d2)
    r = s.sub_(d2)
    torch.mul(l, l, out=d2).addcmul_(r, r)
    u = torch.minimum(d2[0], d2[1], out=ws.get("u", shp))
    torch.minimum(u, d2[2], out=u)
    m = torch.minimum(l[0], l[1], out=ws.get("m", shp))
    torch.minimum(m, l[2], out=m)
    torch.minimum(m, cap[sl], out=m)
    x = torch.copysign(u, m, out=ws.get("x", shp))
    F.threshold_(x, -theta, -math.inf)
    return lin, d2, u, m, x


def _clipped_barycentrics(ws: _Workspace, lin, zv, sl: slice, shp):
    """wt (3, ...) clipped renormalised barycentrics, ssum (...) their sum before renormalising, z (...) depth."""
    wt = torch.clamp(lin[6:9], 0.0, 1.0, out=ws.get("wt", (3,) + shp))
    ssum = torch.add(wt[0], wt[1], out=ws.get("ssum", shp)).add_(wt[2])
    wt.div_(ssum)
    zc = zv[:, None, None, sl]
    z = torch.mul(wt[0], zc[0], out=ws.get("z", shp))
    z.addcmul_(wt[1], zc[1]).addcmul_(wt[2], zc[2])
    return wt, ssum, z


# Softmax exponents below this are set to exactly 0: their weight is negligible and denormal floats are slow.
_EXP_CUTOFF = -50.0


def _softmax_weight(ws: _Workspace, zmin_pix, z, D, gamma: float):
    """E = exp((z_min - z) / gamma) and the colour weight D * E of a chunk's pairs.

    Args:
        zmin_pix: (kh, kw, Fc) the nearest kept depth at each pair's pixel (+inf where none: E = 1, D = 0).
    """
    E = torch.sub(zmin_pix, z, out=ws.get("E", z.shape)).mul_(1.0 / gamma).clamp_(max=0.0)
    F.threshold_(E, _EXP_CUTOFF, -math.inf).exp_()
    return E, torch.mul(D, E, out=ws.get("wgt", z.shape))


def _pairs_of_channels(x: torch.Tensor) -> torch.Tensor:
    """(..., 2 G) -> (G, ..., 2) contiguous: channel pairs, to be viewed as complex numbers.

    Gathers and scatters cost per element, not per byte, so moving two channels as one complex element halves
    their cost; complex addition is channel-wise, so index_add_ on the complex view adds each channel.
    """
    return x.reshape(x.shape[:-1] + (-1, 2)).movedim(-2, 0).contiguous()


def _geometry_grads(ws: _Workspace, gx, lin, d2, u, m, grads, sl: slice, g: _Grid, Q: int):
    """Chain dL/dx (x = delta d^2 / sigma; gx is overwritten) onto the coefficient gradients ``grads``.

    The workspace's ``gl`` rows Q > 6 (barycentric gradients) must already hold dL/dw when Q = 9.
    """
    gq0, gqi, gqj, gL = grads
    l, r = lin[0:3], lin[3:6]
    gx.mul_(m.sign_()).mul_(2.0)  # dL/du times 2 (d u / d l = 2 l, d u / d s = 2 r)
    # Which edge is closest, without boolean kernels; ties (the closest point is a shared vertex) give the same
    # gradient from either edge, so they share it.
    mask = d2.eq_(u)
    gx.div_(torch.add(mask[0], mask[1], out=u).add_(mask[2]))
    h = mask.mul_(gx)  # (3, kh, kw, Fc) dL/d(d^2_k) / 2... times 2
    gl = ws.get("gl", (Q,) + tuple(gx.shape))
    torch.mul(h, l, out=gl[0:3])
    torch.mul(h, r, out=gl[3:6])
    # d r / d L = -1 where the closest point is the edge's end (r > 0).
    gL[:, sl] -= r.clamp_(min=0.0).mul_(h).sum((1, 2))
    gR = gl.sum(2)  # (Q, kh, Fc)
    gC = gl.sum(1)  # (Q, kw, Fc)
    gq0[:Q, sl] += gR.sum(1)
    gqi[:Q, sl] += (gR * g.I).sum(1)
    gqj[:Q, sl] += (gC * g.J).sum(1)


class _SoftRasterFunction(torch.autograd.Function):
    """The fast path's forward and hand-written backward.

    Inputs: per-face coefficients (q0, qi, qj: (Q, Fs); L: (3, Fs)), vertex depths zv (3, Fs) or None, and
    the texture table or None: (G, rows, 2), channel pairs of ``[c_0 .. c_{C-1}, 1, (0)]`` (the constant
    channel makes the colour denominator ride along with the numerators). Outputs: the log transmittance
    (B S S,) and, if textured, the accumulated numerators and denominator (G, B S S, 2).
    """

    @staticmethod
    def forward(ctx, q0, qi, qj, L, zv, tex, cfg: _Config):
        plan = cfg.plan
        P = plan.B * plan.S * plan.S
        textured = tex is not None
        Q = 9 if textured else 6
        ws = cfg.setup(q0.dtype, q0.device)
        logt = torch.zeros(P, dtype=q0.dtype, device=q0.device)
        pairs = torch.zeros((), dtype=q0.dtype, device=q0.device)
        if textured:
            n_all = cfg.offsets[-1]
            zmin = torch.full((P,), math.inf, dtype=q0.dtype, device=q0.device)
            D_all = torch.empty(n_all, dtype=q0.dtype, device=q0.device)
            z_all = torch.empty(n_all, dtype=q0.dtype, device=q0.device)
            rows_all = torch.empty(n_all, dtype=cfg.index_dtype, device=q0.device)
        for k, (a, b, kh, kw) in enumerate(plan.chunks):
            g, sl = cfg.grids[kh, kw], slice(a, b)
            lin, d2, u, m, x = _coverage(ws, q0, qi, qj, L, cfg.cap, sl, g, Q, cfg.theta)
            pix = torch.add(g.offs, cfg.base[sl], out=ws.get("pix", x.shape, cfg.index_dtype)).view(-1)
            if textured:
                part = slice(cfg.offsets[k], cfg.offsets[k + 1])
                D = torch.sigmoid(x, out=D_all[part].view_as(x))
            else:
                D = torch.sigmoid(x, out=ws.get("D", x.shape))
            term = torch.neg(D, out=u).log1p_()  # log(1 - D)
            logt.index_add_(0, pix, term.view(-1))
            pairs -= torch.sign(term, out=m).sum()
            if textured:
                wt, _, z = _clipped_barycentrics(ws, lin, zv, sl, x.shape)
                z_all[part].view_as(z).copy_(z)
                tid = _texel(wt[1], wt[2], cfg.T, ws.get("texel", (4,) + x.shape))
                rows_all[part].view_as(tid).copy_(tid).add_(cfg.trow_idx[sl])
                # Culled pairs (x = -inf) get depth +inf so that they never set a pixel's nearest depth.
                zk = F.threshold_(torch.neg(x, out=m), cfg.theta, -math.inf)
                zmin.scatter_reduce_(0, pix, torch.maximum(z, zk, out=zk).view(-1), "amin")
        cfg.pairs = int(pairs)
        ctx.cfg = cfg
        ctx.textured = textured
        if not textured:
            ctx.save_for_backward(q0, qi, qj, L, logt)
            return logt
        G = tex.shape[0]
        texc = torch.view_as_complex(tex)
        acc = torch.zeros(G, P, 2, dtype=q0.dtype, device=q0.device)
        accc = torch.view_as_complex(acc)
        for k, (a, b, kh, kw) in enumerate(plan.chunks):
            g, sl = cfg.grids[kh, kw], slice(a, b)
            part = slice(cfg.offsets[k], cfg.offsets[k + 1])
            shp = (kh, kw, b - a)
            pix = torch.add(g.offs, cfg.base[sl], out=ws.get("pix", shp, cfg.index_dtype)).view(-1)
            zp = torch.index_select(zmin, 0, pix, out=ws.get("zp", shp).view(-1)).view(shp)
            _, wgt = _softmax_weight(ws, zp, z_all[part].view(shp), D_all[part].view(shp), cfg.gamma)
            rows = rows_all[part]
            col = ws.get("col", shp, texc.dtype).view(-1)
            for c in range(G):
                torch.index_select(texc[c], 0, rows, out=col)
                torch.view_as_real(col).mul_(wgt.view(-1, 1))
                accc[c].index_add_(0, pix, col)
        del D_all, z_all
        ctx.save_for_backward(q0, qi, qj, L, zv, tex, logt, zmin, acc, rows_all)
        return logt, acc

    @staticmethod
    def backward(ctx, g_logt, g_acc=None):
        cfg = ctx.cfg
        plan = cfg.plan
        if ctx.textured:
            q0, qi, qj, L, zv, tex, logt, zmin, acc, rows_all = ctx.saved_tensors
        else:
            q0, qi, qj, L, logt = ctx.saved_tensors
        Q = 9 if ctx.textured else 6
        ws = cfg.setup(q0.dtype, q0.device)
        grads = (torch.zeros_like(q0), torch.zeros_like(qi), torch.zeros_like(qj), torch.zeros_like(L))
        g_logt = torch.zeros_like(logt) if g_logt is None else g_logt.contiguous()
        textured = ctx.textured and g_acc is not None
        gzv = gtex = None
        if textured:
            G = tex.shape[0]
            # dL/dwgt of a pair = sum over the packed channels of dL/dacc * (c_0 .. c_{C-1}, 1): the colour's
            # numerators and its denominator together. Gathered per pair with g_logt and z_min, two per element.
            texc = torch.view_as_complex(tex)
            table = torch.cat((g_acc, torch.stack((g_logt, zmin), -1)[None]), 0)  # (G + 1, P, 2)
            table = torch.view_as_complex(table)
            gzv = torch.zeros_like(zv)
            gtex = torch.zeros_like(tex)
            gtexc = torch.view_as_complex(gtex)
        for k, (a, b, kh, kw) in enumerate(plan.chunks):
            g, sl = cfg.grids[kh, kw], slice(a, b)
            lin, d2, u, m, x = _coverage(ws, q0, qi, qj, L, cfg.cap, sl, g, Q, cfg.theta)
            shp = x.shape
            pix = torch.add(g.offs, cfg.base[sl], out=ws.get("pix", shp, cfg.index_dtype)).view(-1)
            D = torch.sigmoid(x, out=ws.get("D", shp))
            if not textured:
                gx = torch.index_select(g_logt, 0, pix, out=ws.get("gx", shp).view(-1)).view(shp)
                gx.mul_(D).neg_()  # d logt / dx = -D
                if Q == 9:
                    ws.get("gl", (9,) + shp)[6:9].zero_()
                _geometry_grads(ws, gx, lin, d2, u, m, grads, sl, g, Q)
                continue
            wt, ssum, z = _clipped_barycentrics(ws, lin, zv, sl, shp)
            gathered = ws.get("gathered", (G + 1,) + shp, texc.dtype).view(G + 1, -1)
            for c in range(G + 1):
                torch.index_select(table[c], 0, pix, out=gathered[c])
            tail = torch.view_as_real(gathered[G])  # (N, 2): g_logt, z_min
            E, wgt = _softmax_weight(ws, tail[:, 1].view(shp), z, D, cfg.gamma)
            rows = rows_all[cfg.offsets[k]:cfg.offsets[k + 1]]
            dw = ws.get("dw", shp).view(-1).zero_()
            col = ws.get("col", shp, texc.dtype).view(-1)
            for c in range(G):
                torch.index_select(texc[c], 0, rows, out=col)
                gc, cc = torch.view_as_real(gathered[c]), torch.view_as_real(col)
                dw.addcmul_(gc[:, 0], cc[:, 0]).addcmul_(gc[:, 1], cc[:, 1])
                gc.mul_(wgt.view(-1, 1))
                gtexc[c].index_add_(0, rows, gathered[c])
            dw = dw.view(shp)
            # dL/dx = -g_logt D + dL/dwgt E dD/dx, with dD/dx = D (1 - D)
            t = torch.neg(D, out=ws.get("t", shp)).add_(1.0).mul_(E).mul_(dw)
            gx = t.sub_(tail[:, 0].view(shp)).mul_(D)
            gz = dw.mul_(wgt).mul_(-1.0 / cfg.gamma)  # dL/dz (z_min is held fixed)
            g3 = ws.get("g3", (3,) + shp)
            gzv[:, sl] += torch.mul(wt, gz, out=g3).sum((1, 2))
            # Through the renormalisation wt = clip(w) / ssum and the clipping to [0, 1].
            gs = torch.div(gz, ssum, out=ssum)
            gl = ws.get("gl", (9,) + shp)
            gw = torch.sub(zv[:, None, None, sl], z, out=gl[6:9]).mul_(gs)
            w = lin[6:9]
            gw.mul_(torch.clamp(w, 0.0, 1.0, out=g3).eq_(w))
            _geometry_grads(ws, gx, lin, d2, u, m, grads, sl, g, Q)
        return (*grads, gzv, gtex, None)


def soft_rasterize(
    verts: torch.Tensor,
    faces: torch.Tensor,
    image_size: int,
    sigma: float = 1e-4,
    gamma: float = 1e-2,
    face_textures: torch.Tensor | None = None,
    eps: float = 1e-4,
) -> RenderOutput:
    """Soft silhouette (and colour) of B meshes sharing one face list.

    Args:
        verts: (B, V, 3) NDC vertices: x right, y down, z depth (larger is farther); see deformable.cameras.
        faces: (F, 3) integer vertex indices, shared by the batch.
        image_size: S, the side of the square S x S render.
        sigma: blur of the coverage ``D = sigmoid(delta d^2 / sigma)``, in NDC^2.
        gamma: depth-softmax temperature in NDC depth units.
        face_textures: (B, F, T*T, C) or (1, F, T*T, C) per-face texels in the layout of deformable.texels,
            or None for a silhouette only.
        eps: coverage below which a pair is culled (``D = 0``); radius ``sqrt(sigma ln(1/eps - 1))``.
    Returns:
        RenderOutput with alpha (B, S, S), rgb (B, S, S, C) or None, and the number of pairs kept.
        Differentiable w.r.t. verts and face_textures.
    """
    faces, T = _check_inputs(verts, faces, image_size, sigma, gamma, face_textures, eps, "soft_rasterize")
    B, S = verts.shape[0], image_size
    textured = face_textures is not None
    Fn = faces.shape[0]
    if Fn == 0:
        alpha = verts.new_zeros(B, S, S) + 0.0 * verts.sum()
        rgb = verts.new_zeros(B, S, S, face_textures.shape[-1]) if textured else None
        return RenderOutput(alpha=alpha, rgb=rgb, pairs=0)
    fv = verts[:, faces]  # (B, F, 3, 3)
    xy = fv[..., :2]
    plan = _make_plan(xy.detach(), S, cull_radius(sigma, eps), _CHUNK_PAIRS)
    q0, qi, qj, L, cap, zv = _face_coefficients(xy, fv[..., 2] if textured else None, plan, sigma, textured)
    trow = tex = None
    if textured:
        n_tex, C = face_textures.shape[0], face_textures.shape[-1]
        f_idx = plan.sel if n_tex == B else plan.sel % Fn
        trow = f_idx * (T * T)
        rows = face_textures.reshape(-1, C)
        extra = rows.new_zeros(rows.shape[0], 1 + (C + 1) % 2)
        extra[:, 0] = 1.0
        tex = _pairs_of_channels(torch.cat((rows, extra), 1))  # (G, rows, 2)
    cfg = _Config(plan=plan, cap=cap, trow=trow, theta=math.log(1.0 / eps - 1.0), gamma=gamma, T=T)
    out = _SoftRasterFunction.apply(q0, qi, qj, L, zv, tex, cfg)
    logt, acc = (out if textured else (out, None))
    alpha = -torch.expm1(logt).view(B, S, S)
    rgb = None
    if textured:
        acc = acc.movedim(-1, 1).reshape(-1, B * S * S)  # (2 G, P) channels
        rgb = (acc[:C] / (acc[C] + _RGB_TINY)).t().reshape(B, S, S, C)
    return RenderOutput(alpha=alpha, rgb=rgb, pairs=cfg.pairs)
