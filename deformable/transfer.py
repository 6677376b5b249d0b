"""Carrying a deformation of the working mesh over to another surface near it (the template file's own mesh).

The fitter works on a mesh of bounded size (the template, or its icosphere shrink-wrap when the file is dense or
not a closed genus-0 surface). To give a user their own mesh back, deformed, each point of the file's surface is
bound to the working mesh: its closest face, the barycentric coordinates of the closest point on that face, and
its offset from that point written in the face's local frame (edge, in-plane normal to it, face normal). Moving
the working mesh moves each bound point with its face: position by the barycentric coordinates, offset turned
with the face's frame. Rigid motions of the working mesh are reproduced exactly; offsets keep their length (a
face that grows does not push its bound points further out), which suits the small offsets of a close wrap.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SurfaceBinding:
    """Points bound to the faces of a mesh (:func:`bind_to_surface`).

    Attributes:
        face: (P,) index of each point's closest face.
        bary: (P, 3) barycentric coordinates of the closest point on that face.
        offset: (P, 3) point minus closest point, in the face's frame (:func:`face_frames`).
    """

    face: np.ndarray
    bary: np.ndarray
    offset: np.ndarray

    def __len__(self) -> int:
        return len(self.face)


def face_frames(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Orthonormal frame of every face: rows (first edge, in-plane normal to it, face normal).

    Args:
        verts: (..., V, 3) vertex positions (a leading batch is allowed).
        faces: (F, 3) vertex indices.
    Returns:
        (..., F, 3, 3) frames; a degenerate face gets a frame that is still orthonormal (from a fallback axis).
    """
    tri = verts[..., faces, :]                                   # (..., F, 3, 3)
    e1 = tri[..., 1, :] - tri[..., 0, :]
    n = np.cross(e1, tri[..., 2, :] - tri[..., 0, :])
    e1 = _unit(e1, fallback=np.array([1.0, 0.0, 0.0]))
    n = n - (n * e1).sum(-1, keepdims=True) * e1
    n = _unit(n, fallback=np.array([0.0, 0.0, 1.0]) - e1[..., 2:3] * e1)
    e2 = np.cross(n, e1)
    return np.stack((e1, e2, n), axis=-2)


def _unit(x: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    fb = np.broadcast_to(fallback, x.shape)
    fb = fb / np.maximum(np.linalg.norm(fb, axis=-1, keepdims=True), 1e-12)
    return np.where(norm > 1e-12, x / np.maximum(norm, 1e-300), fb)


def bind_to_surface(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> SurfaceBinding:
    """Bind points to their closest faces of a mesh (module docstring).

    Args:
        points: (P, 3) points to carry along (e.g. the template file's vertices, in the working mesh's frame).
        verts: (V, 3) working mesh vertices; faces: (F, 3).
    Returns:
        :class:`SurfaceBinding` of the P points.
    """
    import trimesh

    points = np.asarray(points, dtype=np.float64)
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    closest, _, face = trimesh.proximity.closest_point(mesh, points)
    face = np.asarray(face, dtype=np.int64)
    bary = trimesh.triangles.points_to_barycentric(verts[faces[face]], closest)
    bary = np.clip(bary, 0.0, 1.0)
    bary = bary / bary.sum(1, keepdims=True)
    frames = face_frames(verts, faces)[face]                     # (P, 3, 3)
    foot = np.einsum("pk,pkc->pc", bary, verts[faces[face]])
    offset = np.einsum("prc,pc->pr", frames, points - foot)
    return SurfaceBinding(face=face, bary=bary, offset=offset)


def transfer(binding: SurfaceBinding, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Where the bound points go when the working mesh takes new vertex positions.

    Args:
        binding: from :func:`bind_to_surface` on the same ``faces``.
        verts: (..., V, 3) new vertex positions (a leading batch is allowed).
        faces: (F, 3).
    Returns:
        (..., P, 3) the carried points.
    """
    tri = verts[..., faces[binding.face], :]                     # (..., P, 3, 3)
    foot = np.einsum("pk,...pkc->...pc", binding.bary, tri)
    frames = face_frames(verts, faces)[..., binding.face, :, :]  # (..., P, 3, 3)
    return foot + np.einsum("...prc,pr->...pc", frames, binding.offset)


def interpolate(binding: SurfaceBinding, values: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-vertex values of the working mesh (e.g. its UV sphere points) at the bound points' feet.

    Args:
        values: (V, C); faces: (F, 3).
    Returns:
        (P, C)
    """
    return np.einsum("pk,pkc->pc", binding.bary, np.asarray(values)[faces[binding.face]])
