"""Lambertian shading of face textures: one directional light and an ambient term, in the camera frame.

A photograph is albedo times shading. A render without shading makes the texture bake the shading in, and the
shading is also what tells a camera from its depth-reversed twin: the twin has the same silhouette but shows the
other side of the surface, whose normals, and so whose shading, differ (docs/conventions.md#shading).

The light of a camera is three numbers ``(a, l_x, l_y)``: the ambient fraction ``sigmoid(a)`` and the direction
``normalise(l_x, l_y, -1)`` in the camera frame, pointing at the viewer's side; zeros are a frontal light with half
ambient. The surface is lit on the side that faces the viewer (two-sided), so the shading does not depend on the
mesh's winding::

    shade = ambient + (1 - ambient) * max(0, n_v . l)      n_v: the normal turned towards the viewer

This is the shading model of unsupervised 3D reconstruction from single images (e.g. Wu et al. 2020).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from deformable.texels import texel_barycentrics

__all__ = ["Lighting", "SurfaceNormals", "texel_normals", "light_directions", "lambertian_shading", "mirror_lights"]


@dataclass(frozen=True)
class Lighting:
    """What a shaded render of B objects under K cameras each needs besides their face textures.

    Attributes:
        light: (B, K, 3) each camera's light ``(a, l_x, l_y)`` (module docstring).
        normals: (B, F, T*T, 3) the objects' texel normals (:func:`texel_normals`), (B, K, F, T*T, 3) one object per
            camera, or None: computed from the rendered shapes.
        normal_weights: (B, K) the weight of each camera's gradient on the normals, or None (see
            :func:`lambertian_shading`).
    """

    light: torch.Tensor
    normals: torch.Tensor | None = None
    normal_weights: torch.Tensor | None = None

    def detach(self) -> "Lighting":
        def d(x):
            return None if x is None else x.detach()
        return Lighting(self.light.detach(), d(self.normals), d(self.normal_weights))


class SurfaceNormals:
    """Unit texel normals of meshes with one topology, as sparse linear maps of the vertices.

    The face corners, the sum of face normals at each vertex and the interpolation at the texel centroids
    (:func:`deformable.texels.texel_barycentrics`) are sparse products built once: their gradients are
    deterministic, where indexing's scatter-adds sum in an order that varies between multi-threaded runs.

    Args:
        faces: (F, 3); n_verts: V; T: texels per face edge.
    """

    def __init__(self, faces: torch.Tensor, n_verts: int, T: int, dtype=torch.float32, device=None):
        faces = faces.to(device=device, dtype=torch.long)
        F, V, TT = len(faces), n_verts, T * T
        self.n_verts, self.n_faces, self.T = V, F, T
        ar = torch.arange(F, device=device)

        def sparse(rows, cols, vals, shape):
            return torch.sparse_coo_tensor(torch.stack((rows, cols)), vals.to(dtype), shape, check_invariants=True).coalesce()

        ones = torch.ones(F, dtype=dtype, device=device)
        self.corners = [sparse(ar, faces[:, i], ones, (F, V)) for i in range(3)]
        self.incidence = sparse(faces.reshape(-1), ar.repeat_interleave(3), ones.repeat(3), (V, F))
        bary = texel_barycentrics(T, dtype=dtype).to(device)                           # (TT, 3)
        self.interpolation = sparse(torch.arange(F * TT, device=device).repeat_interleave(3),
                                    faces[:, None, :].expand(F, TT, 3).reshape(-1),
                                    bary[None].expand(F, TT, 3).reshape(-1), (F * TT, V))

    @staticmethod
    def _apply(m: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """(R, C) sparse times (C, B, 3) -> (R, B, 3)."""
        C, B, _ = x.shape
        return torch.sparse.mm(m, x.reshape(C, B * 3)).reshape(-1, B, 3)

    def _vertex_normals(self, verts: torch.Tensor) -> torch.Tensor:
        x = verts.transpose(0, 1)                                                       # (V, B, 3)
        a, b, c = (self._apply(m, x) for m in self.corners)
        n = self._apply(self.incidence, torch.cross(b - a, c - a, dim=-1))              # area-weighted sums
        return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def texel_normals(self, verts: torch.Tensor) -> torch.Tensor:
        """(B, V, 3) -> (B, F, T*T, 3): the vertex normals interpolated at the texel centroids (smooth shading)."""
        n = self._apply(self.interpolation, self._vertex_normals(verts))                # (F*TT, B, 3)
        n = n.reshape(self.n_faces, self.T * self.T, -1, 3).permute(2, 0, 1, 3)
        return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def texel_normals(verts: torch.Tensor, faces: torch.Tensor, T: int) -> torch.Tensor:
    """Unit normals at the texel centroids of every face (:class:`SurfaceNormals`, built for this call).

    Args:
        verts: (B, V, 3); faces: (F, 3); T: texels per face edge.
    Returns:
        (B, F, T*T, 3)
    """
    return SurfaceNormals(faces, verts.shape[1], T, verts.dtype, verts.device).texel_normals(verts)


def light_directions(light: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ambient fractions and unit directions of lights ``(a, l_x, l_y)`` (module docstring).

    Args:
        light: (..., 3)
    Returns:
        ambient (...) in (0, 1) and direction (..., 3).
    """
    d = torch.cat((light[..., 1:], -torch.ones_like(light[..., :1])), dim=-1)
    return torch.sigmoid(light[..., 0]), d / d.norm(dim=-1, keepdim=True)


def mirror_lights(light: torch.Tensor) -> torch.Tensor:
    """The lights of the left-right mirrored image (``l_x -> -l_x``), for the reflection cameras'
    renders (docs/conventions.md#reflection).

    Args:
        light: (..., 3)
    Returns:
        (..., 3)
    """
    return light * light.new_tensor([1.0, -1.0, 1.0])


def lambertian_shading(normals: torch.Tensor, rotations: torch.Tensor, light: torch.Tensor,
                       normal_weights: torch.Tensor | None = None) -> torch.Tensor:
    """The shading factor of every texel of an object seen by each of its cameras (module docstring).

    Args:
        normals: (B, F, TT, 3) object-frame unit normals (:func:`texel_normals`).
        rotations: (B, K, 3, 3) the cameras' rotations (object to camera).
        light: (B, K, 3) the cameras' lights ``(a, l_x, l_y)``.
        normal_weights: (B, K) or None: the gradient that reaches ``normals`` from camera k is scaled by its weight
            (the values are unchanged; the multiplex's softmin-weighted shape gradient).
    Returns:
        (B, K, F, TT) in [ambient, 1].
    """
    B, F, TT, _ = normals.shape
    ambient, d = light_directions(light)
    # the light and the viewing axis in the object frame (R^T l and R's third row), against every normal at once
    axes = torch.cat((torch.einsum("bkij,bki->bkj", rotations, d), rotations[:, :, 2, :]), dim=1)   # (B, 2K, 3)
    n = normals.reshape(B, F * TT, 3).transpose(1, 2)                                                # (B, 3, FT)
    if normal_weights is None:
        dots = torch.bmm(axes, n)
    else:
        w = torch.cat((normal_weights, normal_weights), dim=1)[..., None]
        dots = torch.bmm(axes, n.detach()) + torch.bmm((w * axes).detach(), n - n.detach())
    K = rotations.shape[1]
    lam = torch.relu(-torch.sign(dots[:, K:]) * dots[:, :K])       # lit on the side facing the viewer
    a = ambient[..., None]
    return (a + (1.0 - a) * lam).reshape(B, K, F, TT)
