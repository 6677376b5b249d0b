"""SoftRas-style soft rasteriser in pure torch (docs/conventions.md#rasteriser), fast on CPU.

Conventions follow :mod:`deformable.cameras`: vertices come in NDC with x right, y *down* and z the depth
(larger z is farther). Pixel ``[i, j]`` of an ``S x S`` render has its centre at
``((2j + 1 - S) / S, (2i + 1 - S) / S)``.

Per pixel p and face f (SoftRas's definitions in this NDC):

* ``d^2`` is the squared distance from p to the closest point of the triangle's boundary, ``delta = +1``
  strictly inside and ``-1`` otherwise, and the coverage is ``D = sigmoid(delta * d^2 / sigma)``;
  ``D = 0`` exactly beyond the cull radius ``sqrt(sigma * ln(1/eps - 1))`` (where ``D < eps``).
* Silhouette ``A = 1 - prod_f (1 - D_f)``, accumulated as ``log(1 - A) = sum_f logsigmoid(-delta d^2 / sigma)``.
* Colour: barycentrics clipped to ``[0, 1]`` and renormalised, depth ``z_f`` interpolated linearly (weak
  perspective), weights ``w_f = D_f exp((z_min - z_f) / gamma)`` with ``z_min`` the detached nearest depth
  among the pairs kept at that pixel, ``c_f`` the nearest texel of :mod:`deformable.texels`, and
  ``rgb = sum_f w_f c_f / (sum_f w_f + tiny)``; pixels without any pair are 0 (black background).
* Both sides of every face render; zero-area faces are never "inside" and only add their boundary's blur.

Speed (the pair list is the expensive part, so it is never built as index tensors):

* Pixels are enumerated per face inside its bounding box grown by the cull radius. Faces are bucketed by box
  size (rounded up by at most 25 %) so that a bucket is a dense ``(K = kh * kw, faces)`` block. Every per-pair
  quantity that is linear in the pixel position (signed distances to the edge lines, positions along the
  edges, barycentrics) is ``q0 + i qi + j qj`` of per-face coefficients: one small matmul per chunk.
* Faces are the innermost dimension, so torch's CPU kernels stay vectorised, and chunks of ~32k pairs reuse
  one set of scratch buffers (fresh allocations would be page-faulted in and cost more than the maths).
* A custom :class:`torch.autograd.Function` recomputes the per-pair terms in backward and reduces their
  gradients onto the coefficients with one matmul per chunk (sums of g, g i, g j over the box); the
  coefficients' own (small, per-face) gradient is taken with autograd inside that backward.
* Colour is evaluated only for pairs whose softmax weight is not 0 (about a third of them).
* Chunks are spread over worker threads whose torch ops are single-threaded, and the calling thread's own
  per-face ops run single-threaded too: with intra-op threads each of the thousands of small ops of a call
  meets a barrier, which on a loaded machine made renders ten times slower than one thread.

Memory grows with the pairs in the boxes (about 1.6 x the pairs kept), not with pixels x faces.

:func:`soft_rasterize_reference` evaluates every pixel-face pair with plain autograd; it is for tests only.

On CPU (float32 / float64), :func:`soft_rasterize` runs the compiled kernel of :mod:`deformable.rasterizer_compiled`
when it builds here (same results to rounding, several times faster); the pure-torch path below is the
fallback (CUDA, no compiler) and what the tests compare it with. ``CMFIT_RASTERIZER=torch`` forces the pure-torch
path, ``CMFIT_RASTERIZER=compiled`` the kernel; :func:`backend` says which one runs.
"""
from __future__ import annotations

import bisect
import contextlib
import functools
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from deformable.texels import texels_per_edge

__all__ = ["RenderOutput", "soft_rasterize", "soft_rasterize_reference", "cull_radius", "backend"]

# Faces x box pixels handled per chunk: small enough that a chunk's per-pair tensors stay in cache.
_CHUNK_PAIRS = 32768
# ... but at least this many faces, the innermost (vectorised) dimension of the chunk's tensors.
_MIN_CHUNK_FACES = 64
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


@dataclass(frozen=True)
class RenderSettings:
    """How one soft render is made, for the renderers above :func:`soft_rasterize` (the fitter's and the decoder's).

    Attributes:
        image_size: S, the square render's side in pixels.
        sigma: blur of the silhouette edges, NDC^2 (``D = sigmoid(-d^2 / sigma)``).
        gamma: softness of the colour's softmax over depth.
        cull_backfaces: skip faces turned away from the camera (closed, outward-oriented meshes only).
    """

    image_size: int
    sigma: float
    gamma: float
    cull_backfaces: bool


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
        raise ValueError(f"{name}: face indices must lie in [0, {V}), "
                         f"got range [{int(faces.min())}, {int(faces.max())}]")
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
        try:
            T = texels_per_edge(face_textures.shape[2])
        except ValueError:
            raise ValueError(f"{name}: face_textures' third dimension must be T*T texels, got {face_textures.shape[2]}"
                             ) from None
        if face_textures.dtype != verts.dtype or face_textures.device != verts.device:
            raise ValueError(f"{name}: face_textures ({face_textures.dtype}, {face_textures.device}) must match "
                             f"verts ({verts.dtype}, {verts.device})")
    return faces, T


# ----------------------------------------------------------------------------------------------------------------
# Per-face edge frames (shared by both paths so that degenerate faces follow one convention)
# ----------------------------------------------------------------------------------------------------------------
def _edge_frames(p: torch.Tensor):
    """Edges ``k: P_k -> P_{k+1}`` of triangles.

    Args:
        p: (2, 3, ...) vertex coordinates: (x or y, vertex, ...).
    Returns:
        e: (2, 3, ...) edge vectors; L: (3, ...) lengths (0 for zero-length edges);
        ux, uy: (3, ...) unit directions ((1, 0) for zero-length edges); orient: (...) +-1, the sign of the
        area (1 for zero area), so that ``orient * (-uy, ux)`` points into the triangle;
        area2: (...) twice the signed area; degenerate: (...) bool, faces treated as having no interior.
    """
    e = p.index_select(1, torch.tensor([1, 2, 0], device=p.device)) - p
    L2 = e[0] * e[0] + e[1] * e[1]
    tiny = torch.finfo(p.dtype).tiny ** 0.5
    zero = L2 <= tiny
    L = torch.where(zero, 0.0, L2.clamp_min(tiny).sqrt())
    inv = 1.0 / L.clamp_min(tiny)
    ux = torch.where(zero, 1.0, e[0] * inv)
    uy = torch.where(zero, 0.0, e[1] * inv)
    area2 = e[1, 0] * e[0, 2] - e[0, 0] * e[1, 2]
    # Faces whose area is at the rounding level of their edge lengths have no reliable interior.
    longest = torch.maximum(torch.maximum(L2[0], L2[1]), L2[2])
    degenerate = area2.abs() <= 4 * torch.finfo(p.dtype).eps * longest
    orient = torch.where(area2 < 0, -1.0, 1.0).to(p.dtype)
    return e, L, ux, uy, orient, area2, degenerate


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
    cull_backfaces: bool = False,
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
    _, L, _, _, _, area2, degenerate = _edge_frames(xy.permute(3, 2, 0, 1))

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
    if cull_backfaces:
        e1, e2 = xy[..., 1, :] - xy[..., 0, :], xy[..., 2, :] - xy[..., 0, :]
        kept = kept & ((e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]) < 0)[:, None, :]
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
def _size_classes(S: int, device) -> torch.Tensor:
    """(S + 1,) box size -> its bucket size: 1..8, then steps of 2, 4, 8, ... (at most 25 % padding), capped at S."""
    n = torch.arange(S + 1, device=device).clamp(min=1)
    step = (2 ** (torch.floor(torch.log2(n.double())) - 2)).clamp(min=1).long()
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


def _make_plan(xy: torch.Tensor, S: int, radius: float, chunk_pairs: int, cull_backfaces: bool = False) -> _Plan:
    """Grown bounding boxes of all faces, bucketed by size.

    Args:
        xy: (B, F, 3, 2) NDC vertex positions of every face.
        cull_backfaces: drop faces wound clockwise on screen (facing away, for outward-oriented meshes).
    """
    B, Fn = xy.shape[:2]
    with torch.no_grad():
        P = xy.reshape(B * Fn, 3, 2)
        lo = torch.minimum(torch.minimum(P[:, 0], P[:, 1]), P[:, 2])  # (B F, 2)
        hi = torch.maximum(torch.maximum(P[:, 0], P[:, 1]), P[:, 2])
        # Pixel centre k sits at (2k + 1 - S) / S; a small slack keeps the box conservative under rounding
        # (pixels beyond the true radius are dropped by the exact distance test).
        first = lo.sub(radius).mul_(S / 2).add_((S - 1) / 2 - 1e-3).ceil_().clamp_(0, S)
        last = hi.add(radius).mul_(S / 2).add_((S - 1) / 2 + 1e-3).floor_().clamp_(-1, S - 1)
        size = last.sub_(first).add_(1)  # (B F, 2): (columns, rows)
        drawn = torch.minimum(size[:, 0], size[:, 1]) > 0
        if cull_backfaces:
            # With x right and y down (z away), a face whose outward normal points at the viewer has a
            # negative screen-space cross product.
            e1, e2 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
            drawn &= (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) < 0
        if bool(drawn.all()):
            sel = torch.arange(B * Fn, device=xy.device)
        else:
            sel = drawn.nonzero().flatten()
            size, first = size.index_select(0, sel), first.index_select(0, sel)
        size, first = size.long(), first.long()
        classes = _size_classes(S, xy.device)
        kw, kh = classes.index_select(0, size[:, 0]), classes.index_select(0, size[:, 1])
        # Shift boxes that would stick out of the image back inside; the extra pixels are real pixels
        # beyond the cull radius, so the exact test drops them.
        col0 = torch.minimum(first[:, 0], S - kw)
        row0 = torch.minimum(first[:, 1], S - kh)
        base = (sel // Fn) * (S * S) + row0 * S + col0
        bucket = kh * (S + 1) + kw
        key, order = torch.sort(bucket * (B * S * S) + base)
        sel, col0, row0, base = (t.index_select(0, order) for t in (sel, col0, row0, base))
        ukeys, counts = torch.unique_consecutive(key // (B * S * S), return_counts=True)
    chunks = []
    start = 0
    for key_, cnt in zip(ukeys.tolist(), counts.tolist()):
        h, w = divmod(key_, S + 1)
        per = max(_MIN_CHUNK_FACES, chunk_pairs // (h * w))
        # Split evenly so that no chunk is a tiny remainder.
        n_chunks = -(-cnt // per)
        per = -(-cnt // n_chunks)
        for a in range(start, start + cnt, per):
            chunks.append((a, min(a + per, start + cnt), h, w))
        start += cnt
    return _Plan(S=S, B=B, sel=sel, row0=row0, col0=col0, base=base, chunks=chunks)


def _face_coefficients(P: torch.Tensor, plan: _Plan, sigma: float, textured: bool):
    """Per-face linear coefficients of every per-pair quantity (differentiable w.r.t. the vertices).

    A quantity q at pixel (row0 + i, col0 + j) of a face's box is ``q0 + i qi + j qj``. Distances are in
    units of sqrt(sigma), so that squared distances are already ``d^2 / sigma``.

    Args:
        P: (Fs, 3, 2) NDC vertex positions of the drawn faces (plan.sel).
    Returns:
        coef: (3, Q, Fs) ``(q0, qi, qj)`` of the quantities l_0..2 (signed distances to the edge lines,
            positive inside), s_0..2 (positions along the edges) and, when textured, w_0..2 (barycentrics);
        L: (3, Fs) edge lengths; inside_cap: (Fs,) +inf, or -1 for faces that have no inside.
    """
    S = plan.S
    p = P.permute(2, 1, 0).contiguous()  # (2, 3, Fs)
    e, L, ux, uy, orient, area2, degenerate = _edge_frames(p)
    k = 1.0 / math.sqrt(sigma)
    ks = k * 2.0 / S  # per pixel step
    origin = torch.stack((plan.col0, plan.row0)).to(P.dtype).mul_(2.0 / S).add_((1 - S) / S)  # (2, Fs) box origin
    d = origin[:, None, :] - p  # (2, 3, Fs)
    # l = n . (p - P_k) with the inward normal n = orient (-uy, ux); s = u . (p - P_k).
    oux, ouy = orient * ux, orient * uy
    q0 = [k * (oux * d[1] - ouy * d[0]), k * (ux * d[0] + uy * d[1])]
    qi = [ks * oux, ks * uy]
    qj = [-ks * ouy, ks * ux]
    if textured:
        # w_v = cross(P_{v+2} - P_{v+1}, p - P_{v+1}) / area2: edge v+1 is the one opposite vertex v.
        inv = torch.where(degenerate, 0.0, 1.0 / torch.where(degenerate, 1.0, area2))
        nxt = torch.tensor([1, 2, 0], device=P.device)
        a, b = e.index_select(1, nxt), d.index_select(1, nxt)
        q0.append(torch.where(degenerate, 1.0 / 3.0, (a[0] * b[1] - a[1] * b[0]) * inv))
        step_inv = (2.0 / S) * inv
        qi.append(a[0] * step_inv)
        qj.append(-a[1] * step_inv)
    coef = torch.stack((torch.cat(q0), torch.cat(qi), torch.cat(qj)))  # (3, Q, Fs)
    inside_cap = torch.where(degenerate, -1.0, math.inf).to(P.dtype)
    return coef, k * L, inside_cap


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


def _softplus(x: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """softplus(x) written into ``out`` (the public functional has no ``out=``)."""
    try:
        return torch._C._nn.softplus(x, 1, 20, out=out)
    except (AttributeError, TypeError, RuntimeError):  # pragma: no cover - other torch builds
        return out.copy_(F.softplus(x))


class _Workspace:
    """Scratch buffers reused by every chunk of a call.

    Fresh tensors of a few hundred kB per op would each be page-faulted in by the CPU allocator, which costs
    more than the arithmetic; so every per-pair tensor is a view of one of these.
    """

    def __init__(self, n: int, dtype: torch.dtype, device: torch.device):
        self.n, self.dtype, self.device = n, dtype, device
        self._bufs: dict = {}
        self._views: dict = {}

    def get(self, name: str, shape: tuple, dtype: torch.dtype | None = None) -> torch.Tensor:
        """A view of buffer ``name``: shape (n_pairs,), (K, Fc) or (channels, K, Fc) with K Fc <= n."""
        key = (name, shape)
        view = self._views.get(key)
        if view is None:
            buf = self._bufs.get(name)
            if buf is None:
                channels = shape[0] if len(shape) == 3 else 1
                buf = torch.empty(channels * self.n, dtype=dtype or self.dtype, device=self.device)
                self._bufs[name] = buf
            view = self._views[key] = buf[: math.prod(shape)].view(shape)
        return view


class _Grid:
    """Pixel offsets inside a (kh, kw) box, flattened row-major to K = kh kw."""

    def __init__(self, kh: int, kw: int, S: int, dtype, device, index_dtype):
        i, j = torch.meshgrid(torch.arange(kh, device=device), torch.arange(kw, device=device), indexing="ij")
        i, j = i.reshape(-1), j.reshape(-1)
        self.K = kh * kw
        self.M = torch.stack((torch.ones_like(i), i, j)).to(dtype)  # (3, K): q = (q0, qi, qj) . M[:, k]
        self.MT = self.M.t().contiguous()
        self.offs = (i * S + j).to(index_dtype)[:, None]  # (K, 1) flat pixel offsets


@dataclass
class _Config:
    """A call's settings; forward() adds the plan and the index tensors the passes over the chunks use."""

    faces: torch.Tensor  # (F, 3) long
    S: int
    sigma: float
    gamma: float
    theta: float  # cull threshold on -delta d^2 / sigma: ln(1/eps - 1)
    radius: float  # cull radius in NDC
    T: int  # texels per face edge (0: no texture)
    workers: int  # worker threads for the chunk loops (CPU)
    texture_shared: bool = False  # one texture for the whole batch: faces of different renders share rows
    cull_backfaces: bool = False
    pairs: int = 0

    def setup(self, verts: torch.Tensor, n_tex: int) -> torch.Tensor:
        """Plan the boxes and index tensors from the vertices. Returns P (Fs, 3, 2): the drawn faces' xy."""
        B, Fn = verts.shape[0], self.faces.shape[0]
        S = self.S
        fv = verts.index_select(1, self.faces.reshape(-1)).view(B, Fn, 3, 3)
        self.plan = plan = _make_plan(fv[..., :2], S, self.radius, _CHUNK_PAIRS, self.cull_backfaces)
        fv = fv.view(B * Fn, 3, 3).index_select(0, plan.sel)
        P = fv[..., :2]
        self.z = fv[..., 2].t().contiguous() if self.T else None  # (3, Fs)
        self.trow = None
        n_index = B * S * S
        if self.T:
            self.trow = (plan.sel if n_tex == B else plan.sel % Fn) * (self.T * self.T)
            n_index = max(n_index, n_tex * Fn * self.T * self.T)
        self.index_dtype = torch.int32 if n_index < 2 ** 31 else torch.long
        self.base = plan.base.to(self.index_dtype)
        self.trow_idx = None if self.trow is None else self.trow.to(self.index_dtype)
        self.grids = {(h, w): _Grid(h, w, S, verts.dtype, verts.device, self.index_dtype)
                      for h, w in {(c[2], c[3]) for c in plan.chunks}}
        self.offsets = [0]
        for a, b, h, w in plan.chunks:
            self.offsets.append(self.offsets[-1] + (b - a) * h * w)
        self.chunk_max = max(((b - a) * h * w for a, b, h, w in plan.chunks), default=1)
        # Vertex rows of the drawn faces, for scattering their gradients back: (Fs, 3) into (B V).
        self.vrows = (plan.sel // Fn * verts.shape[1])[:, None] + self.faces[plan.sel % Fn]
        return P

    def workspace(self, dtype, device) -> _Workspace:
        return _Workspace(self.chunk_max, dtype, device)


def _coverage(ws: _Workspace, coef, L, cap, sl: slice, g: _Grid, Q: int, theta: float):
    """Silhouette terms of a chunk's pairs, laid out (K, Fc): box pixel, face.

    Args:
        coef: (3, >= Q, Fs) coefficients; L: (3, Fs); cap: (Fs,).
    Returns (views of the workspace):
        lin: (Q, K, Fc) the linear quantities, with rows 3..5 (positions s along the edges) replaced by the
            signed overshoot r of the closest point beyond the edge's ends;
        d2: (3, K, Fc) squared distances to the edges / sigma; u: (K, Fc) their minimum;
        m: (K, Fc) the smallest signed edge distance (> 0 strictly inside);
        x: (K, Fc) ``delta d^2 / sigma``, -inf where culled.
    """
    shp = (g.K, sl.stop - sl.start)
    lin = torch.matmul(g.MT, coef[:, :Q, sl].transpose(0, 1), out=ws.get("lin", (Q,) + shp))
    l, s = lin[0:3], lin[3:6]
    d2 = torch.clamp(s, min=0.0, out=ws.get("d2", (3,) + shp))
    torch.minimum(d2, L[:, None, sl], out=d2)
    r = s.sub_(d2)
    torch.mul(l, l, out=d2).addcmul_(r, r)
    d0, d1, d2_ = d2.unbind(0)
    u = torch.minimum(d0, d1, out=ws.get("u", shp))
    torch.minimum(u, d2_, out=u)
    l0, l1, l2 = l.unbind(0)
    m = torch.minimum(l0, l1, out=ws.get("m", shp))
    torch.minimum(m, l2, out=m)
    torch.minimum(m, cap[sl], out=m)
    x = torch.copysign(u, m, out=ws.get("x", shp))
    F.threshold_(x, -theta, -math.inf)
    return lin, d2, u, m, x


def _clipped_barycentrics(ws: _Workspace, lin, zv, sl: slice):
    """wt (3, K, Fc) clipped renormalised barycentrics, ssum (K, Fc) their sum before renormalising, z depth."""
    shp = lin.shape[1:]
    wt = torch.clamp(lin[6:9], 0.0, 1.0, out=ws.get("wt", (3,) + shp))
    ssum = torch.add(wt[0], wt[1], out=ws.get("ssum", shp)).add_(wt[2])
    wt.div_(ssum)
    zc = zv[:, None, sl]
    z = torch.mul(wt[0], zc[0], out=ws.get("z", shp))
    z.addcmul_(wt[1], zc[1]).addcmul_(wt[2], zc[2])
    return wt, ssum, z


# Softmax exponents below this are set to exactly 0: such a pair's weight is below 1e-13 of the pixel's
# nearest kept pair's (whose coverage is at least eps), so it cannot change a colour, and skipping it both
# avoids slow denormal floats and lets the colour stage run on the few pairs that matter.
_EXP_CUTOFF = -30.0


def _softmax_weight(zmin_pix, z, D, gamma: float, out_E, out_w):
    """E = exp((z_min - z) / gamma) and the colour weight D * E of pairs.

    Args:
        zmin_pix: (...) the nearest kept depth at each pair's pixel (+inf where none: then E = 1 and D = 0).
        z, D: (...) the pairs' depths and coverages; out_E, out_w: (...) where to write E and D * E.
    """
    E = torch.sub(zmin_pix, z, out=out_E).mul_(1.0 / gamma).clamp_(max=0.0)
    F.threshold_(E, _EXP_CUTOFF, -math.inf).exp_()
    return E, torch.mul(D, E, out=out_w)


def _geometry_grads(gx, gl, lin, d2, u, m, g_coef, g_L, sl: slice, g: _Grid, Q: int):
    """Chain dL/dx (x = delta d^2 / sigma) onto the coefficient gradients.

    Args:
        gx: (K, Fc) dL/dx, overwritten. gl: (Q + 3, K, Fc) workspace; when Q = 9, rows 6..8 must already hold
            dL/dw (the raw barycentrics). g_coef: (3, >= Q, Fs) and g_L: (3, Fs) accumulate the result.
    """
    l, r = lin[0:3], lin[3:6]
    gx.mul_(m.sign_())  # dL/du (x = delta u), u = min_k (l_k^2 + r_k^2)
    # The closest edge, without boolean kernels; ties (the closest point is a shared vertex) give the same
    # gradient from either edge, so they share it.
    mask = d2.eq_(u)
    m0, m1, m2 = mask.unbind(0)
    gx.div_(torch.add(m0, m1, out=u).add_(m2))
    h = mask.mul_(gx)  # (3, K, Fc) dL/du on the closest edge, 0 on the others
    torch.mul(h, l, out=gl[0:3])  # dL/dl_k / 2
    torch.mul(h, r, out=gl[3:6])  # dL/ds_k / 2
    torch.mul(r.clamp_(min=0.0), h, out=gl[Q:Q + 3])  # -dL/dL_k / 2: r grows with s beyond the far end
    # (q0, qi, qj) . M: one matmul reduces every row over the box (sum, sum * i, sum * j).
    red = torch.matmul(g.M, gl.view(Q + 3, g.K, -1))  # (Q + 3, 3, Fc)
    red = red.transpose(0, 1)  # (3, Q + 3, Fc)
    g_coef[:, :6, sl] += red[:, :6] * 2.0
    if Q == 9:
        g_coef[:, 6:9, sl] += red[:, 6:9]
    g_L[:, sl] -= red[0, Q:Q + 3] * 2.0


# ----------------------------------------------------------------------------------------------------------------
# Fast path: the passes over the chunks, and how they are spread over CPU threads
# ----------------------------------------------------------------------------------------------------------------
# The chunk loops run in worker threads whose torch ops are single-threaded, each worker on its own chunks.
# torch's intra-op threads would meet at a barrier in every one of the thousands of small ops of a call,
# which is cheap on an idle machine but far slower than one thread on a loaded one.
_MAX_WORKERS = 4
_WORKERS: int | None = None  # fixed worker count (tests); None: torch.get_num_threads(), at most _MAX_WORKERS
_POOL: ThreadPoolExecutor | None = None
_POOL_SIZE = 0
_POOL_PID = 0
_POOL_LOCK = threading.Lock()


def _pool(workers: int) -> ThreadPoolExecutor:
    global _POOL, _POOL_SIZE, _POOL_PID
    with _POOL_LOCK:
        # A forked child inherits the pool object but not its threads: start a new one there.
        if _POOL is None or _POOL_SIZE < workers or _POOL_PID != os.getpid():
            if _POOL is not None and _POOL_PID == os.getpid():
                _POOL.shutdown(wait=False)
            _POOL = ThreadPoolExecutor(workers, initializer=torch.set_num_threads, initargs=(1,),
                                       thread_name_prefix="cmfit-rasterizer")
            _POOL_SIZE, _POOL_PID = workers, os.getpid()
        return _POOL


def _split(offsets: list, parts: int) -> list:
    """Cut chunk indices 0..len(offsets)-1 into `parts` contiguous ranges of about equal pair counts."""
    n = len(offsets) - 1
    bounds = [0]
    for p in range(1, parts):
        target = offsets[-1] * p / parts
        k = min(max(bisect.bisect_left(offsets, target), bounds[-1]), n)
        bounds.append(k)
    bounds.append(n)
    return [range(bounds[p], bounds[p + 1]) for p in range(parts) if bounds[p + 1] > bounds[p]] or [range(0)]


def _no_grad(job):
    with torch.no_grad():  # grad mode is per thread
        return job()


def _run(jobs: list, device: torch.device) -> list:
    """Run callables: one job in this (already single-threaded) thread, several in the worker pool on CPU."""
    if device.type != "cpu" or len(jobs) == 1:
        return [_no_grad(job) for job in jobs]
    return [f.result() for f in [_pool(len(jobs)).submit(_no_grad, job) for job in jobs]]


def _forward_coverage(cfg, coef, L, zv, ks, logt, zmin, store):
    """Coverage of chunks ``ks``: adds log(1 - D) into logt; when textured also fills this range of the
    per-pair arrays ``store = (D, z, pix, rows)`` and lowers zmin. Returns the pairs kept."""
    plan, ws = cfg.plan, cfg.workspace(coef.dtype, coef.device)
    textured = store is not None
    Q = 9 if textured else 6
    pairs = torch.zeros((), dtype=torch.float64, device=coef.device)
    for k in ks:
        a, b, kh, kw = plan.chunks[k]
        g, sl = cfg.grids[kh, kw], slice(a, b)
        lin, d2, u, m, x = _coverage(ws, coef, L, cfg.cap, sl, g, Q, cfg.theta)
        shp = x.shape
        part = slice(cfg.offsets[k], cfg.offsets[k + 1])
        pix = ws.get("pix", shp, cfg.index_dtype) if not textured else store[2][part].view(shp)
        pix = torch.add(g.offs, cfg.base[sl], out=pix).view(-1)
        term = _softplus(x, out=u)  # -log(1 - D)
        logt.index_add_(0, pix, term.view(-1), alpha=-1)
        pairs += torch.sign(term, out=ws.get("sign", shp)).sum()  # term > 0 exactly for kept pairs
        if textured:
            torch.sigmoid(x, out=store[0][part].view(shp))
            wt, _, z = _clipped_barycentrics(ws, lin, zv, sl)
            store[1][part].view(shp).copy_(z)
            tid = _texel(wt[1], wt[2], cfg.T, ws.get("texel", (4,) + shp))
            store[3][part].view(shp).copy_(tid).add_(cfg.trow_idx[sl])
            # Culled pairs (x = -inf) get depth +inf so that they never set a pixel's nearest depth.
            zk = F.threshold_(torch.neg(x, out=m), cfg.theta, -math.inf)
            zmin.scatter_reduce_(0, pix, torch.maximum(z, zk, out=zk).view(-1), "amin")
    return pairs


def _forward_weights(cfg, zmin, store, lo: int, hi: int):
    """Softmax weights D * exp((z_min - z) / gamma) of pairs lo..hi, written over their depths."""
    D_all, z_all, pix_all, _ = store
    ws = cfg.workspace(z_all.dtype, z_all.device)
    for a in range(lo, hi, ws.n):
        sl = slice(a, min(a + ws.n, hi))
        zp = torch.index_select(zmin, 0, pix_all[sl], out=ws.get("zp", (sl.stop - a,)))
        _softmax_weight(zp, z_all[sl], D_all[sl], cfg.gamma, ws.get("E", (sl.stop - a,)), z_all[sl])


def _forward_colour(cfg, tex, pix_k, rows_k, wgt_k, lo: int, hi: int, acc):
    """Adds the weighted texels of the colour pairs lo..hi into acc (C + 1, P): numerators, denominator."""
    ws = cfg.workspace(wgt_k.dtype, wgt_k.device)
    C = tex.shape[1]
    for a in range(lo, hi, ws.n):
        sl = slice(a, min(a + ws.n, hi))
        pk, rk, wk = pix_k[sl], rows_k[sl], wgt_k[sl]
        col = ws.get("col", (sl.stop - a,))
        for c in range(C):
            torch.index_select(tex[:, c], 0, rk, out=col).mul_(wk)
            acc[c].index_add_(0, pk, col)
        acc[C].index_add_(0, pk, wk)


def _backward_colour(cfg, tex, q, o, sel, pix_k, rows_k, wgt_k, lo: int, hi: int, gtex, dw_all):
    """Colour pairs lo..hi: dL/dwgt = sum_c q_c col_c - o into dw_all, and texel gradients wgt q_c into gtex."""
    ws = cfg.workspace(wgt_k.dtype, wgt_k.device)
    for a in range(lo, hi, ws.n):
        sl = slice(a, min(a + ws.n, hi))
        pk, rk, wk = pix_k[sl], rows_k[sl], wgt_k[sl]
        dw = torch.index_select(o, 0, pk, out=ws.get("dwk", (sl.stop - a,))).neg_()
        qk = ws.get("qk", (sl.stop - a,))
        col = ws.get("col", (sl.stop - a,))
        for c in range(tex.shape[1]):
            torch.index_select(q[c], 0, pk, out=qk)
            dw.addcmul_(qk, torch.index_select(tex[:, c], 0, rk, out=col))
            gtex[:, c].index_add_(0, rk, qk.mul_(wk))
        dw_all.index_copy_(0, sel[sl], dw)


def _backward_geometry(cfg, coef, L, zv, g_logt, zmin, dw_all, ks, Q, g_coef, g_L, gzv):
    """Chunks ``ks``: gradients of the per-face coefficients (and vertex depths when dw_all is given)."""
    plan, ws = cfg.plan, cfg.workspace(coef.dtype, coef.device)
    for k in ks:
        a, b, kh, kw = plan.chunks[k]
        g, sl = cfg.grids[kh, kw], slice(a, b)
        lin, d2, u, m, x = _coverage(ws, coef, L, cfg.cap, sl, g, Q, cfg.theta)
        shp = x.shape
        pix = torch.add(g.offs, cfg.base[sl], out=ws.get("pix", shp, cfg.index_dtype)).view(-1)
        D = torch.sigmoid(x, out=ws.get("D", shp))
        gx = torch.index_select(g_logt, 0, pix, out=ws.get("gx", shp).view(-1)).view(shp)
        gl = ws.get("gl", (Q + 3,) + shp)
        if dw_all is None:
            gx.mul_(D).neg_()  # d logt / dx = -D
            if Q == 9:
                gl[6:9].zero_()
            _geometry_grads(gx, gl, lin, d2, u, m, g_coef, g_L, sl, g, Q)
            continue
        wt, ssum, z = _clipped_barycentrics(ws, lin, zv, sl)
        zp = torch.index_select(zmin, 0, pix, out=ws.get("zp", shp).view(-1)).view(shp)
        E, wgt = _softmax_weight(zp, z, D, cfg.gamma, ws.get("E", shp), ws.get("wgt", shp))
        dw = dw_all[cfg.offsets[k]:cfg.offsets[k + 1]].view(shp)
        # dL/dx = -g_logt D + dL/dwgt E dD/dx, with dD/dx = D (1 - D)
        t = torch.neg(D, out=ws.get("t", shp)).add_(1.0).mul_(E).mul_(dw)
        gx = t.sub_(gx).mul_(D)
        gz = dw.mul_(wgt).mul_(-1.0 / cfg.gamma)  # dL/dz (z_min is held fixed)
        g3 = ws.get("g3", (3,) + shp)
        gzv[:, sl] += torch.mul(wt, gz, out=g3).sum(1)
        # Through the renormalisation wt = clip(w) / ssum and the clipping to [0, 1].
        gs = torch.div(gz, ssum, out=ssum)
        gw = torch.sub(zv[:, None, sl], z, out=gl[6:9]).mul_(gs)
        w = lin[6:9]
        gw.mul_(torch.clamp(w, 0.0, 1.0, out=g3).eq_(w))
        _geometry_grads(gx, gl, lin, d2, u, m, g_coef, g_L, sl, g, Q)


@contextlib.contextmanager
def _single_threaded(device: torch.device):
    """Run this thread's torch ops on one intra-op thread (per thread with OpenMP; restored afterwards).

    The per-face bookkeeping is hundreds of small ops; with intra-op threads each one waits at a barrier,
    which on a loaded machine costs more than the op.
    """
    n = torch.get_num_threads()
    if device.type != "cpu" or n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


class _SoftRasterFunction(torch.autograd.Function):
    """The fast path: forward and hand-written backward, from the vertices to the images.

    Inputs: verts (B, V, 3), face_textures (B or 1, F, T*T, C) or None, and the call's _Config. Outputs: alpha
    (B, S, S) and, if textured, rgb (B, S, S, C).

    Coverage runs chunk by chunk over every pair in the boxes. Colour runs only on the pairs whose softmax
    weight is not 0 (covered, and within -_EXP_CUTOFF * gamma of the nearest depth): about a third of them.
    Work is split into contiguous runs of chunks, one per worker; each worker accumulates into its own pixel
    buffers, while per-face results are written to disjoint slices. The per-face coefficients' own gradient
    is taken with autograd inside backward, so that all of it runs under _single_threaded.
    """

    @staticmethod
    def forward(ctx, verts, face_textures, cfg: _Config):
        device, dtype = verts.device, verts.dtype
        with _single_threaded(device):
            textured = face_textures is not None
            P_face = cfg.setup(verts, face_textures.shape[0] if textured else 0)
            plan = cfg.plan
            coef, L, cap = _face_coefficients(P_face, plan, cfg.sigma, textured)
            cfg.cap = cap
            zv = cfg.z
            tex = face_textures.reshape(-1, face_textures.shape[-1]) if textured else None
            P = plan.B * plan.S * plan.S
            groups = _split(cfg.offsets, min(cfg.workers, max(len(plan.chunks), 1)))
            W = len(groups)
            logt = torch.zeros(W, P, dtype=dtype, device=device)
            zmin = store = None
            if textured:
                n_all = cfg.offsets[-1]
                zmin = torch.full((W, P), math.inf, dtype=dtype, device=device)
                store = (torch.empty(n_all, dtype=dtype, device=device),
                         torch.empty(n_all, dtype=dtype, device=device),
                         torch.empty(n_all, dtype=cfg.index_dtype, device=device),
                         torch.empty(n_all, dtype=cfg.index_dtype, device=device))
            pairs = _run([functools.partial(_forward_coverage, cfg, coef, L, zv, ks, logt[w],
                                            None if zmin is None else zmin[w], store)
                          for w, ks in enumerate(groups)], device)
            cfg.pairs = int(sum(int(p) for p in pairs))
            logt = logt.sum(0)
            alpha = torch.expm1(logt).neg_().view(plan.B, plan.S, plan.S)
            ctx.cfg, ctx.groups, ctx.textured = cfg, groups, textured
            if not textured:
                ctx.save_for_backward(verts, coef, L, logt)
                return alpha
            zmin = zmin.amin(0)
            cut = [cfg.offsets[ks.start] for ks in groups] + [n_all]
            _run([functools.partial(_forward_weights, cfg, zmin, store, cut[w], cut[w + 1]) for w in range(W)],
                 device)
            wgt_all = store[1]
            sel = wgt_all.nonzero().view(-1)
            pix_k, rows_k, wgt_k = (t.index_select(0, sel) for t in (store[2], store[3], wgt_all))
            del store, wgt_all
            C = tex.shape[1]
            kcut = torch.searchsorted(sel, torch.tensor(cut, device=device)).tolist()
            acc = torch.zeros(W, C + 1, P, dtype=dtype, device=device)  # numerators, denominator
            _run([functools.partial(_forward_colour, cfg, tex, pix_k, rows_k, wgt_k, kcut[w], kcut[w + 1], acc[w])
                  for w in range(W)], device)
            acc = acc.sum(0)
            den = acc[C].add_(_RGB_TINY)
            rgb = torch.empty(P, C, dtype=dtype, device=device)
            for c in range(C):
                torch.div(acc[c], den, out=rgb[:, c])
            ctx.kcut = kcut
            ctx.save_for_backward(verts, coef, L, logt, face_textures, zmin, sel, pix_k, rows_k, wgt_k, den, rgb)
            return alpha, rgb.view(plan.B, plan.S, plan.S, C)

    @staticmethod
    def backward(ctx, g_alpha, g_rgb=None):
        cfg, groups = ctx.cfg, ctx.groups
        plan = cfg.plan
        if ctx.textured:
            verts, coef, L, logt, face_textures, zmin, sel, pix_k, rows_k, wgt_k, den, rgb = ctx.saved_tensors
            tex = face_textures.reshape(-1, face_textures.shape[-1])
        else:
            verts, coef, L, logt = ctx.saved_tensors
            face_textures = tex = zmin = None
        device = verts.device
        with _single_threaded(device):
            Q = 9 if ctx.textured else 6
            W = len(groups)
            g_coef, g_L = torch.zeros_like(coef), torch.zeros_like(L)
            # alpha = 1 - exp(logt)
            g_logt = (torch.zeros_like(logt) if g_alpha is None
                      else (g_alpha.reshape(-1) * torch.exp(logt)).neg_())
            gzv = gtex = dw_all = None
            if ctx.textured and g_rgb is not None:
                # Colour stage on the pairs with non-zero weight: dL/dwgt = sum_c q_c (col_c - rgb_c) with
                # q = dL/drgb / den, and the texel gradients wgt q_c.
                g_rgb = g_rgb.reshape(-1, tex.shape[1])
                C = tex.shape[1]
                q = torch.empty(C, g_rgb.shape[0], dtype=verts.dtype, device=device)
                for c in range(C):
                    torch.div(g_rgb[:, c], den, out=q[c])
                o = (q.t() * rgb).sum(1)  # (P,) sum_c q_c rgb_c
                # Workers touch disjoint faces, hence disjoint texel rows, unless the batch shares one texture.
                shared = cfg.texture_shared and W > 1
                gtex = torch.zeros((W,) + tex.shape if shared else tex.shape, dtype=tex.dtype, device=device)
                dw_all = torch.zeros(cfg.offsets[-1], dtype=verts.dtype, device=device)
                kcut = ctx.kcut
                _run([functools.partial(_backward_colour, cfg, tex, q, o, sel, pix_k, rows_k, wgt_k, kcut[w],
                                        kcut[w + 1], gtex[w] if shared else gtex, dw_all) for w in range(W)],
                     device)
                if shared:
                    gtex = gtex.sum(0)
                gtex = gtex.view_as(face_textures)
                gzv = torch.zeros_like(cfg.z)
            _run([functools.partial(_backward_geometry, cfg, coef, L, cfg.z, g_logt, zmin, dw_all, ks, Q, g_coef,
                                    g_L, gzv) for ks in groups], device)
            # Per-face coefficients -> the drawn faces' vertices (small, plain autograd) -> verts.
            with torch.enable_grad():
                P_face = verts.detach().reshape(-1, 3).index_select(0, cfg.vrows.view(-1))[:, :2]
                P_face = P_face.reshape(-1, 3, 2).requires_grad_()
                coef_, L_, _ = _face_coefficients(P_face, plan, cfg.sigma, ctx.textured)
                g_face, = torch.autograd.grad((coef_, L_), P_face, (g_coef, g_L))
            g_verts = torch.zeros(verts.shape[0] * verts.shape[1], 3, dtype=verts.dtype, device=device)
            rows = cfg.vrows.reshape(-1)
            g_verts[:, :2].index_add_(0, rows, g_face.reshape(-1, 2))
            if gzv is not None:
                g_verts[:, 2].index_add_(0, rows, gzv.t().reshape(-1))
            return g_verts.view_as(verts), gtex, None


def soft_rasterize(
    verts: torch.Tensor,
    faces: torch.Tensor,
    image_size: int,
    sigma: float = 1e-4,
    gamma: float = 1e-2,
    face_textures: torch.Tensor | None = None,
    eps: float = 1e-4,
    cull_backfaces: bool = False,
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
        cull_backfaces: skip faces turned away from the viewer. For a closed mesh with outward-oriented faces
            the front faces alone cover its silhouette and hold its visible colour, so this halves the work;
            only the blur band just outside the silhouette differs (fewer faces blur into it).
    Returns:
        RenderOutput with alpha (B, S, S), rgb (B, S, S, C) or None, and the number of pairs kept.
        Differentiable w.r.t. verts and face_textures.
    """
    # The checks are a few small reductions: on one thread, since an intra-op barrier each costs far more than
    # the work when the machine is loaded.
    with _single_threaded(verts.device):
        faces, T = _check_inputs(verts, faces, image_size, sigma, gamma, face_textures, eps, "soft_rasterize")
    B, S = verts.shape[0], image_size
    textured = face_textures is not None
    if faces.shape[0] == 0:
        alpha = verts.new_zeros(B, S, S) + 0.0 * verts.sum()
        rgb = verts.new_zeros(B, S, S, face_textures.shape[-1]) if textured else None
        return RenderOutput(alpha=alpha, rgb=rgb, pairs=0)
    if _use_compiled(verts):
        from deformable import rasterizer_compiled
        return rasterizer_compiled.soft_rasterize_compiled(verts, faces, S, sigma, gamma, face_textures, eps,
                                                           cull_backfaces, T)
    workers = 1 if verts.device.type != "cpu" else (_WORKERS or max(1, min(torch.get_num_threads(), _MAX_WORKERS)))
    cfg = _Config(faces=faces, S=S, sigma=sigma, gamma=gamma, theta=math.log(1.0 / eps - 1.0),
                  radius=cull_radius(sigma, eps), T=T, workers=workers,
                  texture_shared=textured and face_textures.shape[0] == 1 and B > 1, cull_backfaces=cull_backfaces)
    out = _SoftRasterFunction.apply(verts, face_textures, cfg)
    alpha, rgb = out if textured else (out, None)
    return RenderOutput(alpha=alpha, rgb=rgb, pairs=cfg.pairs)


# ----------------------------------------------------------------------------------------------------------------
# Which path runs: the compiled CPU kernel (deformable.rasterizer_compiled) or the pure-torch fast path above
# ----------------------------------------------------------------------------------------------------------------
def _backend_choice() -> str:
    """``CMFIT_RASTERIZER``: "torch" (always pure torch), "compiled" (CPU tensors must use the kernel) or auto."""
    choice = os.environ.get("CMFIT_RASTERIZER", "auto").strip().lower() or "auto"
    if choice not in ("auto", "torch", "compiled"):
        raise ValueError(f"CMFIT_RASTERIZER must be 'auto', 'torch' or 'compiled', got {choice!r}")
    return choice


def _use_compiled(verts: torch.Tensor) -> bool:
    choice = _backend_choice()
    if choice == "torch":
        return False
    from deformable import rasterizer_compiled
    if not rasterizer_compiled.supports(verts):
        if choice == "compiled":
            raise RuntimeError(f"CMFIT_RASTERIZER=compiled, but the compiled rasterizer only takes CPU float32 / "
                               f"float64 tensors (got {verts.device.type} {verts.dtype})")
        return False
    return rasterizer_compiled.load(raise_errors=choice == "compiled") is not None


def backend(device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> str:
    """Which implementation :func:`soft_rasterize` runs for tensors on ``device`` (builds the kernel if needed).

    Returns:
        e.g. "compiled C++ (OpenMP, 2 threads)" or "pure torch".
    """
    device = torch.device(device)
    choice = _backend_choice()
    if choice != "torch" and device.type == "cpu" and dtype in (torch.float32, torch.float64):
        from deformable import rasterizer_compiled
        if rasterizer_compiled.load(raise_errors=choice == "compiled") is not None:
            return f"compiled C++ (OpenMP, {max(1, torch.get_num_threads())} threads)"
    return "pure torch"
