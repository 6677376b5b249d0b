"""Per-face texel layout shared by the UV sampler and the rasteriser (SoftRas "surface" layout, docs/conventions.md#uv-map).

Each face carries ``T * T`` texels. Split the face into ``T^2`` sub-triangles on a regular grid over the
barycentric coordinates ``(w1, w2)`` (``w0 = 1 - w1 - w2``). A point with cell ``(a, b) = floor(T * (w1, w2))``
lies in the *lower* sub-triangle of that cell if the fractional parts sum to at most 1 and reads texel
``a * T + b``; otherwise it lies in the *upper* sub-triangle and reads texel ``(T-1-a) * T + (T-1-b)``.
Lower cells have ``a + b <= T - 1`` and upper cells map to indices with ``i + j >= T``, so the ``T^2`` slots
are used exactly once. A texel's colour is the texture at its sub-triangle's centroid.
"""
from __future__ import annotations

import math

import torch

__all__ = ["texels_per_edge", "texel_barycentrics", "texel_index"]


def texels_per_edge(tt: int) -> int:
    """T of a face texture with ``tt = T*T`` texels (T >= 1).

    Raises:
        ValueError when ``tt`` is not a positive square.
    """
    T = math.isqrt(tt)
    if T == 0 or T * T != tt:
        raise ValueError(f"a face texture has T*T texels, got {tt}")
    return T


def texel_barycentrics(T: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Barycentric coordinates of every texel's centroid.

    Args:
        T: texels per face edge.
    Returns:
        (T * T, 3) barycentrics ``(w0, w1, w2)``; row ``i * T + j`` is texel (i, j).
    """
    i, j = torch.meshgrid(torch.arange(T, dtype=dtype), torch.arange(T, dtype=dtype), indexing="ij")
    lower = (i + j) <= T - 1
    w1 = torch.where(lower, (i + 1.0 / 3.0) / T, (T - 1 - i + 2.0 / 3.0) / T)
    w2 = torch.where(lower, (j + 1.0 / 3.0) / T, (T - 1 - j + 2.0 / 3.0) / T)
    w1, w2 = w1.reshape(-1), w2.reshape(-1)
    return torch.stack((1.0 - w1 - w2, w1, w2), dim=-1)


def texel_index(bary: torch.Tensor, T: int) -> torch.Tensor:
    """The texel a point of a face reads (nearest texel within the face).

    Args:
        bary: (..., 3) barycentrics (w0, w1, w2), clipped to the face (each in [0, 1], summing to 1).
        T: texels per face edge.
    Returns:
        (...) long indices in ``[0, T * T)``.
    """
    g1 = bary[..., 1] * T
    g2 = bary[..., 2] * T
    a = g1.floor().clamp(0, T - 1)
    b = g2.floor().clamp(0, T - 1)
    upper = (g1 - a) + (g2 - b) > 1.0
    i = torch.where(upper, T - 1 - a, a)
    j = torch.where(upper, T - 1 - b, b)
    return (i * T + j).long()
