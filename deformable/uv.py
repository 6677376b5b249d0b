"""Spherical UV map and the UV texture image (docs/conventions.md#uv-map).

Every template vertex has a point on the unit sphere (``Template.sphere``). A sphere point maps to ``(u, v)`` in
``[-1, 1]^2`` (grid_sample order: u along the image width, v along its height) by the equirectangular map with
the reference code's u-shift:

    phi = atan2(y, x),  theta = acos(z / |p|)        (pole = object +Z, the top row of the UV image)
    u = wrap(phi / pi + 0.5) into [-1, 1),  v = 2 theta / pi - 1

With the shift, mirroring the object (x -> -x, i.e. phi -> pi - phi) is exactly ``u -> -u``: a left-right flip
of the UV image. The u seam (u = +-1) lies on the object's +Y direction (the bird's tail); -Y (the head) is u = 0.

UV image pixels
    An ``H x W`` UV image has pixel ``[i, j]`` centred at ``u = (2j + 1) / W - 1``, ``v = (2i + 1) / H - 1``
    (the align_corners=False convention, like the NDC pixel centres of :mod:`deformable.cameras`), so a
    left-right flip ``j -> W - 1 - j`` is exactly ``u -> -u``. Sampling is bilinear, periodic in u (the image is
    padded circularly by a column on each side, so the seam is continuous) and clamped in v. This differs from
    the reference, which samples with align_corners=True and zero padding, leaving a visible seam.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .texels import texel_barycentrics

__all__ = [
    "uv_image_size",
    "sphere_to_uv",
    "uv_to_sphere",
    "face_texel_uv",
    "sample_face_textures",
    "sample_uv_image",
    "uv_grid_sphere_points",
]


def uv_image_size(n_faces: int, T: int = 6) -> tuple[int, int]:
    """UV image size: ``H = 2^floor(log2(sqrt(F) * T))``, ``W = 2 H`` (128 x 256 for 1280 faces).

    Returns:
        (H_uv, W_uv)
    """
    if n_faces < 1 or T < 1:
        raise ValueError(f"uv_image_size needs n_faces >= 1 and T >= 1, got {n_faces}, {T}")
    H = 2 ** int(math.floor(math.log2(math.sqrt(n_faces) * T)))
    return H, 2 * H


def sphere_to_uv(points: torch.Tensor) -> torch.Tensor:
    """Equirectangular UV of sphere points (need not be unit length; chord points are fine).

    Args:
        points: (..., 3), non-zero.
    Returns:
        (..., 2) ``(u, v)``, u in [-1, 1), v in [-1, 1].
    """
    x, y, z = points.unbind(-1)
    r = points.norm(dim=-1).clamp_min(torch.finfo(points.dtype).tiny)
    u = torch.atan2(y, x) / math.pi + 0.5
    u = torch.remainder(u + 1.0, 2.0) - 1.0
    v = 2.0 * torch.acos((z / r).clamp(-1.0, 1.0)) / math.pi - 1.0
    return torch.stack((u, v), dim=-1)


def uv_to_sphere(uv: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`sphere_to_uv`.

    Args:
        uv: (..., 2).
    Returns:
        (..., 3) unit vectors.
    """
    phi = math.pi * (uv[..., 0] - 0.5)
    theta = 0.5 * math.pi * (uv[..., 1] + 1.0)
    st = torch.sin(theta)
    return torch.stack((st * torch.cos(phi), st * torch.sin(phi), torch.cos(theta)), dim=-1)


def face_texel_uv(sphere: torch.Tensor, faces: torch.Tensor, T: int = 6) -> torch.Tensor:
    """UV of every texel centroid of every face (a constant grid, docs/conventions.md#uv-map).

    The texel's point is its barycentric centroid (:func:`deformable.texels.texel_barycentrics`) on the flat
    triangle between the three sphere points (a chord point, not re-projected), converted to UV.

    Args:
        sphere: (V, 3) sphere points of the template vertices.
        faces: (F, 3) long.
        T: texels per face edge.
    Returns:
        (F, T*T, 2) in the dtype and on the device of ``sphere``.
    """
    faces = torch.as_tensor(faces, device=sphere.device).long()
    bary = texel_barycentrics(T, dtype=sphere.dtype).to(sphere.device)  # (T*T, 3)
    pts = torch.einsum("tk,fkc->ftc", bary, sphere[faces])  # (F, T*T, 3)
    return sphere_to_uv(pts)


def _uv_to_padded_grid(uv: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Map (u, v) to align_corners=True coordinates of the image padded by one column on each side."""
    px = ((uv[..., 0] + 1.0) * W - 1.0) * 0.5 + 1.0  # column in the padded image (pixel-centre units)
    px = torch.remainder(px - 0.5, float(W)) + 0.5  # periodic: the padded columns cover [0.5, W + 0.5]
    py = ((uv[..., 1] + 1.0) * H - 1.0) * 0.5
    gx = 2.0 * px / (W + 1) - 1.0
    gy = 2.0 * py / (H - 1) - 1.0 if H > 1 else torch.zeros_like(py)
    return torch.stack((gx, gy), dim=-1)


def sample_uv_image(uv_image: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of a UV image, periodic in u and clamped in v; differentiable in the image.

    Args:
        uv_image: (B, C, H, W).
        uv: (B, N, M, 2) or (N, M, 2) (shared by the batch).
    Returns:
        (B, C, N, M)
    """
    B, C, H, W = uv_image.shape
    if uv.dim() == 3:
        uv = uv.unsqueeze(0).expand(B, -1, -1, -1)
    padded = torch.cat((uv_image[..., -1:], uv_image, uv_image[..., :1]), dim=-1)  # circular in u
    grid = _uv_to_padded_grid(uv.to(dtype=uv_image.dtype, device=uv_image.device), H, W)
    return F.grid_sample(padded, grid, mode="bilinear", padding_mode="border", align_corners=True)


def sample_face_textures(uv_image: torch.Tensor, texel_uv: torch.Tensor) -> torch.Tensor:
    """Per-face texel colours from a UV image.

    Args:
        uv_image: (B, C, H_uv, W_uv).
        texel_uv: (F, T*T, 2) from :func:`face_texel_uv`, or (B, F, T*T, 2).
    Returns:
        (B, F, T*T, C)
    """
    return sample_uv_image(uv_image, texel_uv).permute(0, 2, 3, 1)


def uv_grid_sphere_points(
    H: int, W: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> torch.Tensor:
    """Sphere point of every UV pixel centre, e.g. to paint procedural textures.

    Returns:
        (H, W, 3) unit vectors; ``[i, j]`` is at ``u = (2j + 1) / W - 1``, ``v = (2i + 1) / H - 1``.
    """
    u = (2.0 * torch.arange(W, dtype=torch.float64) + 1.0) / W - 1.0
    v = (2.0 * torch.arange(H, dtype=torch.float64) + 1.0) / H - 1.0
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return uv_to_sphere(torch.stack((uu, vv), dim=-1)).to(dtype=dtype, device=device)
