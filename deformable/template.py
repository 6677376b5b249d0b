"""The category template: loading, homogenising (icosphere shrink-wrap), centring, scaling, symmetrising.

:func:`load_template` turns any mesh file into a :class:`Template`: a closed genus-0 surface, centred, scaled to a
fixed extent and exactly mirror-symmetric about ``x[axis] = 0``, with each vertex's point on the unit sphere for
the spherical UV map (:mod:`deformable.uv`).

A file mesh is kept as it is when it is a closed genus-0 surface, not denser than ``max_verts`` and has a
one-to-one mirror pairing of its vertices (:func:`deformable.symmetry.find_symmetry`). Otherwise it is
*homogenised* as the paper does: an icosphere (642 vertices / 1280 faces for 3 subdivisions) is shrink-wrapped
onto it (:func:`shrink_wrap`). The icosphere is exactly symmetric about the three coordinate planes, so the wrap
inherits an exact pairing, its sphere points are the icosphere's own vertices and its topology is genus 0 whatever
the input's (a genus-12 boot comes out as a genus-0 hull that closes the lace holes). A wrap cannot enter narrow
concavities, though (it webs a quadruped's legs together), so a closed genus-0 mesh whose only fault is the missing
pairing (a nearly symmetric shape with an asymmetric triangulation, as the CSM templates are) is instead replaced by
its :func:`mirror_weld`: one half, reflected and welded on the plane.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import torch
from scipy.optimize import minimize_scalar
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .frame import TemplateFrame
from .io import MeshFileError, load_mesh_with_sphere
from .laplacian import graph_laplacian
from .symmetry import Symmetry, find_symmetry

__all__ = [
    "Template",
    "TemplateError",
    "ShrinkWrap",
    "load_template",
    "icosphere",
    "homogenise",
    "shrink_wrap",
    "mirror_weld",
    "mesh_stats",
    "symmetry_plane_offset",
    "sample_surface",
    "closest_points_on_triangles",
]


class TemplateError(ValueError):
    """A template file that cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True, eq=False)
class ShrinkWrap:
    """Result and quality report of :func:`shrink_wrap` (distances in the input's units).

    Attributes:
        verts: (V, 3) wrapped vertices, exactly symmetric about ``x[axis] = 0``.
        faces: (F, 3) the icosphere's faces, oriented outward.
        sphere: (V, 3) the unit icosphere vertices (the spherical UV map).
        symmetry: the exact pairing of the icosphere.
        mean_dist, max_dist: distance from the wrap's vertices to the input surface.
        mean_dist_back, max_dist_back: distance from points on the input surface to the wrap surface (large where
            the wrap bridges a hole, a concavity or misses a thin part).
        area_cv: coefficient of variation (std / mean) of the face areas.
        n_iter: iterations run.
    """

    verts: np.ndarray
    faces: np.ndarray
    sphere: np.ndarray
    symmetry: Symmetry
    mean_dist: float
    max_dist: float
    mean_dist_back: float
    max_dist_back: float
    area_cv: float
    n_iter: int


@dataclass(frozen=True, eq=False)
class Template:
    """A category template ready for the deformable model.

    Attributes:
        verts: (V, 3) float64, centred (zero vertex mean off the mirror axis, the mirror plane at 0), scaled and
            exactly symmetric.
        faces: (F, 3) int64, consistently oriented outward (positive volume).
        symmetry: the exact vertex pairing.
        sphere: (V, 3) unit vectors, each vertex's point for the spherical UV map; exactly symmetric too
            (see :func:`load_template` for where it comes from).
        source: the file it came from.
        homogenised: whether the file's mesh was replaced (by its :func:`mirror_weld` or an icosphere shrink-wrap).
        scale: factor applied to the file's coordinates after centring:
            ``verts ~ scale * (P @ file_verts - centre)`` with ``P = frame.rotation`` (exactly so for a kept,
            already-symmetric mesh).
        centre: (3,) the point (in cmfit's axes) that became the origin.
        shrinkwrap: the homogenisation report, or None.
        notes: what was done to the file's mesh and why, for logs.
        frame: the file's frame (:mod:`deformable.frame`); ``verts`` are in cmfit's frame, rotated from it.
    """

    verts: np.ndarray
    faces: np.ndarray
    symmetry: Symmetry
    sphere: np.ndarray
    source: str
    homogenised: bool
    scale: float
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    shrinkwrap: ShrinkWrap | None = None
    notes: tuple[str, ...] = ()
    frame: TemplateFrame = field(default_factory=TemplateFrame)

    @property
    def n_verts(self) -> int:
        return int(self.verts.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def points_from_file(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) points in the template file's coordinates -> (..., 3) in this template's (rotated into cmfit's
        frame, centred and scaled as the file's mesh was: ``scale * (P @ x - centre)``)."""
        return self.scale * (self.frame.points_from_file(points) - self.centre)

    def free_verts(self) -> np.ndarray:
        """(P+L, 3) float64: the template's free vertices ``[plane; left]`` (see :class:`Symmetry`)."""
        return self.symmetry.to_free(torch.from_numpy(self.verts)).numpy()

    def verts_tensor(self, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
        """(V, 3) the vertices as a tensor."""
        return torch.as_tensor(self.verts, dtype=dtype, device=device)

    def faces_tensor(self, device=None) -> torch.Tensor:
        """(F, 3) long."""
        return torch.as_tensor(self.faces, dtype=torch.long, device=device)


# ----------------------------------------------------------------------------------------------------------------
# Mesh helpers
# ----------------------------------------------------------------------------------------------------------------
def _face_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unnormalised normals, length = 2 * area."""
    p = verts[faces]
    return np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def _vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals."""
    fn = _face_normals(verts, faces)
    vn = np.zeros_like(verts)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / np.linalg.norm(vn, axis=1, keepdims=True).clip(1e-300)


def _signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    p = verts[faces]
    return float(np.einsum("fi,fi->f", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def mesh_stats(verts: np.ndarray, faces: np.ndarray) -> dict:
    """Topology and quality of a triangle mesh.

    Returns:
        dict with ``watertight`` (every edge shared by exactly two faces), ``consistent`` (every such edge used
        once in each direction), ``euler`` (V - E + F), ``genus`` (for a closed connected orientable surface),
        ``components``, ``volume`` (signed), ``area_cv``.
    """
    faces = np.asarray(faces, dtype=np.int64)
    V = int(verts.shape[0])
    he = np.concatenate((faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]))
    und = np.sort(he, axis=1)
    uniq, counts = np.unique(und, axis=0, return_counts=True)
    watertight = bool(np.all(counts == 2))
    dir_uniq, dir_counts = np.unique(he, axis=0, return_counts=True)
    consistent = watertight and bool(np.all(dir_counts == 1))
    E = int(uniq.shape[0])
    euler = V - E + int(faces.shape[0])
    adj = sp.coo_matrix((np.ones(E), (uniq[:, 0], uniq[:, 1])), shape=(V, V))
    n_comp = int(connected_components(adj, directed=False)[0])
    areas = 0.5 * np.linalg.norm(_face_normals(verts, faces), axis=1)
    return {
        "watertight": watertight,
        "consistent": consistent,
        "euler": euler,
        "genus": (2 * n_comp - euler) // 2 if n_comp == 1 else None,
        "components": n_comp,
        "volume": _signed_volume(verts, faces),
        "area_cv": float(areas.std() / max(areas.mean(), 1e-300)),
    }


def sample_surface(verts: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Points distributed uniformly over a triangle mesh's area.

    A face is drawn with probability proportional to its area, then a point uniformly inside it (Osada et al.).

    Args:
        verts: (V, 3), faces: (F, 3).
        n: number of samples.
        rng: the random stream (the result is deterministic given its state).
    Returns:
        points (n, 3) float64 and their face indices (n,) int64.
    Raises:
        ValueError when the mesh has no area.
    """
    verts = np.asarray(verts, dtype=np.float64)
    tri = verts[faces]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not areas.sum() > 0:
        raise ValueError("mesh has zero surface area")
    cdf = np.cumsum(areas / areas.sum())
    cdf /= cdf[-1]
    fid = np.minimum(np.searchsorted(cdf, rng.random(n), side="right"), len(cdf) - 1)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack((1 - s, s * (1 - r2), s * r2), axis=1)
    return np.einsum("nk,nkc->nc", w, tri[fid]), fid


def closest_points_on_triangles(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Closest point of each triangle to each point.

    Where a point projects into its triangle the answer is the projection onto the triangle's plane; elsewhere
    it is the nearest point of the three edges, which also makes a zero-area triangle its segments.

    Args:
        points: (..., 3); tri: (..., 3, 3) triangles, broadcast against ``points``.
    Returns:
        (..., 3) float64 closest points; the distances are their norms from ``points``.
    """
    p = np.asarray(points, dtype=np.float64)
    tri = np.asarray(tri, dtype=np.float64)
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    ab, ac, ap = b - a, c - a, p - a
    n = np.cross(ab, ac)
    nn = (n * n).sum(-1)
    # barycentrics of the projection onto the plane; inside when all are non-negative (degenerate faces never are)
    safe = np.where(nn > 1e-300, nn, 1.0)
    w2 = (np.cross(ab, ap) * n).sum(-1) / safe
    w1 = (np.cross(ap, ac) * n).sum(-1) / safe
    inside = (nn > 1e-300) & (w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)
    plane = p - n * ((ap * n).sum(-1) / safe)[..., None]
    best, best_d = None, None
    for x0, x1 in ((a, b), (b, c), (c, a)):
        d = x1 - x0
        t = np.clip(((p - x0) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-300), 0.0, 1.0)
        q = x0 + t[..., None] * d
        dq = ((p - q) ** 2).sum(-1)
        if best is None:
            best, best_d = q, dq
        else:
            closer = dq < best_d
            best, best_d = np.where(closer[..., None], q, best), np.where(closer, dq, best_d)
    return np.where(inside[..., None], plane, best)


class _Surface:
    """Closest-point queries on a target mesh: candidate faces from a dense sample cloud, exact on the candidates."""

    def __init__(self, verts: np.ndarray, faces: np.ndarray, n_samples: int, seed: int, k: int = 8):
        self.verts, self.faces = verts, faces
        rng = np.random.default_rng(seed)
        self.samples, self.sample_face = sample_surface(verts, faces, n_samples, rng)
        # the target's vertices are samples too, so sharp tips are found exactly
        self.samples = np.concatenate((self.samples, verts))
        vf = np.full(verts.shape[0], -1, dtype=np.int64)
        vf[faces[:, 0]] = np.arange(faces.shape[0])
        vf[faces[:, 1]] = np.arange(faces.shape[0])
        vf[faces[:, 2]] = np.arange(faces.shape[0])
        self.sample_face = np.concatenate((self.sample_face, vf))
        keep = self.sample_face >= 0
        self.samples, self.sample_face = self.samples[keep], self.sample_face[keep]
        self.tree = cKDTree(self.samples)
        self.k = k

    def closest(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3) closest surface points (exact unless the true face has no sample among the k nearest)."""
        _, idx = self.tree.query(points, k=self.k)
        cand = self.sample_face[idx]  # (N, k)
        N = points.shape[0]
        P = np.repeat(points, self.k, axis=0)
        Q = closest_points_on_triangles(P, self.verts[self.faces[cand.reshape(-1)]]).reshape(N, self.k, 3)
        d = ((Q - points[:, None]) ** 2).sum(-1)
        return Q[np.arange(N), d.argmin(1)]


# ----------------------------------------------------------------------------------------------------------------
# Icosphere and shrink-wrap
# ----------------------------------------------------------------------------------------------------------------
def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere, exactly mirror-symmetric about the x, y and z planes.

    The icosahedron ``(0, +-1, +-t), (+-1, +-t, 0), (+-t, 0, +-1)`` is symmetric about the three coordinate planes;
    midpoints and normalisation commute exactly with negating a coordinate in floating point, so every level is.

    Args:
        subdivisions: 0 gives 12 vertices / 20 faces; k gives ``10 * 4^k + 2`` vertices (642 for 3).
    Returns:
        verts (V, 3) float64 unit vectors, faces (F, 3) int64 oriented outward.
    """
    if not 0 <= int(subdivisions) <= 7:
        raise ValueError(f"icosphere: subdivisions must be in [0, 7], got {subdivisions}")
    t = (1.0 + 5.0 ** 0.5) / 2.0
    v = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
         [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=np.float64)
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6],
         [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
         [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(int(subdivisions)):
        e = np.sort(np.concatenate((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]])), axis=1)
        uniq, inv = np.unique(e, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        mid = mid / np.linalg.norm(mid, axis=1, keepdims=True)
        F0 = f.shape[0]
        m01, m12, m20 = (v.shape[0] + inv[:F0], v.shape[0] + inv[F0:2 * F0], v.shape[0] + inv[2 * F0:])
        f = np.concatenate(
            (np.stack((f[:, 0], m01, m20), 1), np.stack((f[:, 1], m12, m01), 1),
             np.stack((f[:, 2], m20, m12), 1), np.stack((m01, m12, m20), 1)))
        v = np.concatenate((v, mid))
    if _signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    return v, f


def icosphere_level(faces: np.ndarray) -> int | None:
    """The icosphere level whose faces ``faces`` are (as :func:`icosphere` makes them, either orientation), else None.

    A homogenised template keeps the icosphere's vertex order and faces, so it has every coarser level inside it:
    level ``l``'s vertices are the first ``10 * 4^l + 2`` (subdivision appends the midpoints).
    """
    n = faces.shape[0]
    level = int(round(np.log(max(n, 1) / 20) / np.log(4))) if n >= 20 else -1
    if level < 0 or 20 * 4 ** level != n or level > 7:
        return None
    ref = icosphere(level)[1]
    return level if (np.array_equal(faces, ref) or np.array_equal(faces, ref[:, ::-1])) else None


def coarse_faces(faces: np.ndarray, level: int) -> np.ndarray | None:
    """Faces of icosphere level ``level`` over the first vertices of an icosphere-ordered mesh (same orientation).

    Args:
        faces: (F, 3) faces of an icosphere level ``L >= level`` (:func:`icosphere_level`).
    Returns:
        (20 * 4^level, 3) faces indexing the first ``10 * 4^level + 2`` vertices, or None when ``faces`` are not
        icosphere faces or ``level`` is not coarser.
    """
    full = icosphere_level(faces)
    if full is None or not 0 <= level < full:
        return None
    ref = icosphere(full)[1]
    coarse = icosphere(level)[1]
    return coarse.copy() if np.array_equal(faces, ref) else coarse[:, ::-1].copy()


def shrink_wrap(
    verts: np.ndarray,
    faces: np.ndarray,
    *,
    subdivisions: int = 3,
    axis: int = 0,
    n_iter: int = 80,
    n_samples: int = 20000,
    seed: int = 0,
) -> ShrinkWrap:
    """Shrink-wrap an icosphere onto a mesh, keeping the wrap exactly symmetric about ``x[axis] = 0``.

    Starts from an ellipsoidally stretched icosphere enclosing the input and iterates, with annealed smoothing:

    1. data step: each wrap vertex moves towards the average of (a) its closest point on the input surface
       (closest-point projection) and (b) the centroid of the input surface samples nearest to it (a Lloyd step,
       which pulls vertices into protrusions a pure projection would skip and spreads them evenly by area);
    2. smoothing: the umbrella operator split into its normal part (weight annealed from strong to zero, so the
       early wrap stays smooth and the final one hugs the surface) and its tangential part (constant weight,
       which keeps the faces evenly sized);
    3. symmetrisation: each vertex is averaged with its mirror partner's reflection, plane vertices put on the plane.

    The last iterations are pure projection with tangential relaxation. The input need not be closed, genus 0,
    connected or symmetric (an asymmetric input gets the symmetric wrap nearest to it).

    Args:
        verts: (V, 3) input vertices; the mirror plane is ``verts[:, axis] = 0``.
        faces: (F, 3).
        subdivisions: icosphere level (3: 642 vertices / 1280 faces).
        axis: mirror axis.
        n_iter: iterations.
        n_samples: surface samples of the input used for candidate search and the Lloyd step.
        seed: sampling seed (the result is deterministic given it).
    Returns:
        :class:`ShrinkWrap` in the input's units.
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    lo, hi = verts.min(0), verts.max(0)
    size = float((hi - lo).max())
    if not np.isfinite(size) or size <= 0:
        raise ValueError("shrink_wrap: the mesh has no extent")
    # work at extent 2 about the box centre (off the mirror axis), so the constants below are scale-free
    c = 0.5 * (lo + hi)
    c[axis] = 0.0
    k = 2.0 / size
    X = (verts - c) * k
    surf = _Surface(X, faces, n_samples, seed)
    S, F = icosphere(subdivisions)
    sym = find_symmetry(S, axis=axis, tol=1e-9)
    assert sym is not None, "the icosphere is exactly symmetric by construction"
    half = np.abs(X).max(0)
    W = S * np.maximum(half, 0.05) * 1.8  # an ellipsoid enclosing the bounding box (1.8 > sqrt 3)
    Lg = graph_laplacian(F, S.shape[0])
    deg = Lg.diagonal()
    Mavg = (sp.diags(1.0 / deg) @ (sp.diags(deg) - Lg)).tocsr()  # neighbour average
    tsym = lambda Y: sym.symmetrize(torch.from_numpy(Y)).numpy()  # noqa: E731
    n_polish = max(n_iter // 6, 1)
    rng = np.random.default_rng(seed + 2)
    n_lloyd = max(n_samples // 3, 10 * S.shape[0])
    for it in range(n_iter):
        tau = it / max(n_iter - n_polish - 1, 1)
        polish = it >= n_iter - n_polish
        P = surf.closest(W)
        if polish:
            D = P - W
            alpha, lam_n, lam_t = 1.0, 0.0, 0.3
        else:
            # a fresh random subset each iteration: a stochastic Lloyd step at a third of the cost
            pts = surf.samples[rng.choice(surf.samples.shape[0], min(n_lloyd, surf.samples.shape[0]), replace=False)]
            _, owner = cKDTree(W).query(pts)
            cnt = np.bincount(owner, minlength=W.shape[0])
            R = np.stack([np.bincount(owner, weights=pts[:, d], minlength=W.shape[0]) for d in range(3)], 1)
            has = cnt > 0
            R[has] /= cnt[has, None]
            D = P - W
            D[has] = 0.5 * (P[has] - W[has]) + 0.5 * (R[has] - W[has])
            alpha = 0.5
            lam_n = 0.6 * max(0.0, 1.0 - tau) ** 2
            lam_t = 0.5
        W = W + alpha * D
        U = Mavg @ W - W
        n = _vertex_normals(W, F)
        Un = (U * n).sum(1, keepdims=True) * n
        W = W + lam_n * Un + lam_t * (U - Un)
        W = tsym(W)
    # a last projection, then symmetrise: the wrap lies on the surface up to the input's own asymmetry
    W = tsym(surf.closest(W))
    if _signed_volume(W, F) < 0:  # cannot happen for a sane wrap; keep the contract "outward" regardless
        F = F[:, ::-1].copy()
    d_fwd = _distance_to_mesh(W, X, faces)
    back_pts, _ = sample_surface(X, faces, 4000, np.random.default_rng(seed + 1))
    d_back = _distance_to_mesh(back_pts, W, F)
    areas = 0.5 * np.linalg.norm(_face_normals(W, F), axis=1)
    out = W / k + c
    out[sym.plane, axis] = 0.0
    return ShrinkWrap(
        verts=out, faces=F, sphere=S, symmetry=sym,
        mean_dist=float(d_fwd.mean() / k), max_dist=float(d_fwd.max() / k),
        mean_dist_back=float(d_back.mean() / k), max_dist_back=float(d_back.max() / k),
        area_cv=float(areas.std() / areas.mean()), n_iter=n_iter,
    )


def _distance_to_mesh(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) exact distance from points to a mesh surface (trimesh's rtree-based closest point)."""
    import trimesh

    mesh = trimesh.Trimesh(verts, faces, process=False)
    _, d, _ = trimesh.proximity.closest_point(mesh, points)
    return np.asarray(d)


def homogenise(
    verts: np.ndarray, faces: np.ndarray, *, subdivisions: int = 3, axis: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Replace a mesh by an icosphere shrink-wrapped onto it (:func:`shrink_wrap`).

    Args:
        verts: (V, 3), mirror plane at ``verts[:, axis] = 0``.
        faces: (F, 3).
    Returns:
        verts (V', 3) exactly symmetric, faces (F', 3) outward, sphere (V', 3) unit icosphere points.
    """
    r = shrink_wrap(verts, faces, subdivisions=subdivisions, axis=axis)
    return r.verts, r.faces, r.sphere


# ----------------------------------------------------------------------------------------------------------------
# Mirror weld: one half of a nearly symmetric closed mesh, reflected
# ----------------------------------------------------------------------------------------------------------------
def mirror_weld(
    verts: np.ndarray, faces: np.ndarray, *, axis: int = 0, side: int = -1, snap: float = 0.15
) -> tuple[np.ndarray, np.ndarray]:
    """An exactly symmetric mesh made of one half of the input and its reflection, welded on the mirror plane.

    A shrink-wrap cannot enter a concavity narrower than its smoothing (it webs a quadruped's legs together and
    fills the gap under an aeroplane's wing), while most nearly symmetric closed meshes only lack a one-to-one
    vertex pairing because their triangulation is not symmetric. Cutting such a mesh at ``x[axis] = 0`` and
    reflecting the kept half keeps every concavity of that half.

    Steps: vertices within ``snap`` median edge lengths of the plane are moved onto it (no sliver triangles
    where the plane passes near a vertex); faces are clipped to the kept side (the edges the plane crosses are
    split at the crossing, shared between the two faces of each edge); the kept half is reflected with reversed
    winding and glued along its on-plane vertices.

    Args:
        verts: (V, 3) vertices, the mirror plane at ``verts[:, axis] = 0``.
        faces: (F, 3) a closed, consistently oriented surface.
        axis: mirror axis.
        side: -1 keeps ``x[axis] <= 0``, +1 keeps ``x[axis] >= 0``.
        snap: the on-plane snapping distance, in median edge lengths.
    Returns:
        verts (V', 3), exactly mirror-symmetric (on-plane vertices at exactly 0, pairs exact reflections), and
        faces (F', 3) with the input's orientation. Whether the result is closed and genus 0 depends on how the
        plane cuts the input (one loop for a body): the caller checks (:func:`mesh_stats`).
    Raises:
        ValueError when nothing of the mesh lies on the kept side.
    """
    if side not in (-1, 1):
        raise ValueError(f"mirror_weld: side must be -1 or +1, got {side!r}")
    v = np.array(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    tol = snap * float(np.median(np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)))
    x = -side * v[:, axis]  # the kept side at x <= 0
    x[np.abs(x) <= tol] = 0.0
    v[:, axis] = -side * x
    sgn = np.sign(x).astype(np.int64)
    # faces lying in the plane would be doubled by the reflection: the kept half is only what lies off it
    f = f[~np.all(sgn[f] == 0, axis=1)]
    new_pts: list[np.ndarray] = []
    cut: dict[tuple[int, int], int] = {}

    def crossing(i: int, j: int) -> int:
        key = (min(i, j), max(i, j))
        if key not in cut:
            t = x[i] / (x[i] - x[j])
            p = v[i] + t * (v[j] - v[i])
            p[axis] = 0.0
            cut[key] = len(v) + len(new_pts)
            new_pts.append(p)
        return cut[key]

    kept: list[list[int]] = []
    for tri in f:
        s = sgn[tri]
        if np.all(s <= 0):
            kept.append(list(tri))
            continue
        if np.all(s >= 0):
            continue
        poly = []
        for k in range(3):
            a, b = int(tri[k]), int(tri[(k + 1) % 3])
            if sgn[a] <= 0:
                poly.append(a)
            if sgn[a] * sgn[b] < 0:
                poly.append(crossing(a, b))
        kept.extend([poly[0], poly[m], poly[m + 1]] for m in range(1, len(poly) - 1))
    if not kept:
        raise ValueError("mirror_weld: no face lies on the kept side of the plane")
    v = np.concatenate([v, np.asarray(new_pts).reshape(-1, 3)])
    half = np.asarray(kept, dtype=np.int64)
    used = np.unique(half)
    on_plane = used[v[used, axis] == 0.0]
    off = used[v[used, axis] != 0.0]
    # new order: on-plane vertices, the kept half's others, their reflections
    index = np.full(len(v), -1, dtype=np.int64)
    index[on_plane] = np.arange(len(on_plane))
    index[off] = len(on_plane) + np.arange(len(off))
    mirror = index.copy()
    mirror[off] = len(on_plane) + len(off) + np.arange(len(off))
    reflected = v[off].copy()
    reflected[:, axis] = -reflected[:, axis]
    out_v = np.concatenate([v[on_plane], v[off], reflected])
    out_f = np.concatenate([index[half], mirror[half][:, ::-1]])
    return out_v, np.ascontiguousarray(out_f)


# ----------------------------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------------------------
def symmetry_plane_offset(verts: np.ndarray, faces: np.ndarray, axis: int = 0, n_samples: int = 6000) -> float:
    """Coordinate on ``axis`` of the plane about which a (roughly symmetric) surface is most nearly symmetric.

    Minimises the mean distance between surface samples and their reflections about ``x[axis] = c``, starting
    from the area-weighted centroid and searching within 15% of the extent.

    Returns:
        c (float).
    """
    return _mirror_plane(verts, faces, axis, n_samples)[0]


def _mirror_plane(verts: np.ndarray, faces: np.ndarray, axis: int, n_samples: int = 6000) -> tuple[float, float]:
    """(plane offset, residual asymmetry as a fraction of the extent) about ``axis``."""
    pts, _ = sample_surface(verts, faces, n_samples, np.random.default_rng(0))
    tree = cKDTree(pts)
    c0 = float(pts[:, axis].mean())
    ext = float(np.ptp(verts, axis=0).max())

    def cost(cc: float) -> float:
        m = pts.copy()
        m[:, axis] = 2 * cc - m[:, axis]
        return float(tree.query(m)[0].mean())

    res = minimize_scalar(cost, bounds=(c0 - 0.15 * ext, c0 + 0.15 * ext), method="bounded",
                          options={"xatol": 1e-4 * ext})
    f0 = cost(c0)
    return (float(res.x), float(res.fun) / ext) if res.fun <= f0 else (c0, f0 / ext)


def _symmetrise_is_safe(verts: np.ndarray, faces: np.ndarray, sym: Symmetry) -> tuple[bool, float]:
    """Whether snapping to the pairing keeps every face's orientation and 5% of its area; and the largest move."""
    Y = sym.symmetrize(torch.from_numpy(verts)).numpy()
    n0, n1 = _face_normals(verts, faces), _face_normals(Y, faces)
    a0, a1 = np.linalg.norm(n0, axis=1), np.linalg.norm(n1, axis=1)
    ok = bool(np.all((n0 * n1).sum(1) > 0) and np.all(a1 > 0.05 * a0))
    return ok, float(np.linalg.norm(Y - verts, axis=1).max())


def _valid_file_sphere(sphere: np.ndarray, faces: np.ndarray, sym: Symmetry, tol: float = 1e-6) -> np.ndarray | None:
    """A file's spherical map, made exactly symmetric, if it is a valid one: mirror-symmetric to ``tol`` and an
    embedding (every face positively oriented on the sphere, covering it once)."""
    if sym.max_asymmetry(sphere) > tol:
        return None
    s = sym.symmetrize(torch.from_numpy(sphere)).numpy()
    s = s / np.linalg.norm(s, axis=1, keepdims=True)
    a, b, c = s[faces[:, 0]], s[faces[:, 1]], s[faces[:, 2]]
    det = np.einsum("fi,fi->f", a, np.cross(b, c))
    if np.any(det <= 0):
        return None
    # solid angles (Van Oosterom & Strackee) must add up to one sphere
    den = 1.0 + (a * b).sum(1) + (b * c).sum(1) + (c * a).sum(1)
    if abs(2.0 * np.arctan2(det, den).sum() - 4.0 * np.pi) > 1e-6:
        return None
    return s


def _closed_genus0(st: dict) -> bool:
    """Whether :func:`mesh_stats` describes one closed genus-0 surface (winding aside)."""
    return bool(st["watertight"] and st["components"] == 1 and st["euler"] == 2)


MAX_WELD_ASYMMETRY = 0.03  # mean distance of the surface to its reflection, as a fraction of the extent


def _mirror_welded(X: np.ndarray, faces: np.ndarray, axis: int, max_verts: int, n_faces: int
                   ) -> tuple[np.ndarray, np.ndarray, Symmetry, int, int | None] | None:
    """:func:`mirror_weld` of a closed genus-0 mesh without a usable vertex pairing, on the first side whose result
    is closed, genus 0, paired and within ``max_verts`` (where the plane touches the surface at a single vertex, one
    side's cut can leave a non-manifold point); None when neither is. A mesh denser than ``max_verts`` is first
    decimated to ``n_faces`` faces (quadric error, trimesh with fast-simplification), the wrap's resolution; the
    last element says to how many faces (None: not decimated)."""
    decimated = None
    if X.shape[0] > max_verts:
        import trimesh

        m = trimesh.Trimesh(X, faces, process=False).simplify_quadric_decimation(face_count=n_faces)
        X, faces = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
        st = mesh_stats(X, faces)
        if not (_closed_genus0(st) and st["consistent"]):
            return None
        decimated = int(faces.shape[0])
    for side in (-1, 1):
        try:
            W, G = mirror_weld(X, faces, axis=axis, side=side)
        except ValueError:
            continue
        st = mesh_stats(W, G)
        if not (_closed_genus0(st) and st["consistent"]):
            continue
        if W.shape[0] > max_verts:
            return None
        sym = find_symmetry(W, axis=axis, tol=1e-9 * float(np.ptp(W, axis=0).max()), faces=G, require_topology=True)
        if sym is not None:
            return W, G, sym, side, decimated
    return None


_MODES = ("auto", "always", "never")


def load_template(
    path: str | os.PathLike,
    *,
    axis: int = 0,
    extent: float | None = 2.0,
    homogenise: str = "auto",
    subdivisions: int = 3,
    max_verts: int = 3000,
    frame: TemplateFrame | None = None,
) -> Template:
    """Load a category template from any mesh file trimesh reads.

    Steps: read and merge duplicated vertices; check for a closed genus-0 surface; centre (vertex mean off the
    mirror axis, the symmetry plane on it); find the mirror pairing; homogenise when needed (or asked); scale so the
    largest axis-aligned extent is ``extent``; symmetrise exactly; orient outward.

    Sphere points (the UV map): the icosphere for a homogenised template; for a kept mesh the file's texture
    coordinates when they are a symmetric spherical embedding (as :func:`deformable.io.save_obj` writes them, so a
    saved template keeps its UV map), otherwise the normalised vertex directions (docs/conventions.md#uv-map).

    Args:
        path: mesh file.
        axis: mirror axis (0 = x, the bilateral plane x = 0 in the file's frame after centring).
        extent: largest axis-aligned extent of the result; None keeps the file's scale.
        homogenise: "auto" (when the mesh is not closed genus 0, has more than ``max_verts`` vertices, or has no
            mirror pairing), "always", or "never" (then a mesh that is not closed genus 0 or has no pairing is an
            error; a dense one is kept).
        subdivisions: icosphere level of the shrink-wrap (3: 642 vertices / 1280 faces).
        max_verts: density limit for "auto".
        frame: the file's up and forward axes (:class:`deformable.frame.TemplateFrame`; None: cmfit's own, z up
            and -y forward). The mesh is rotated into cmfit's frame before anything else, so ``axis`` and every
            result refer to that frame.
    Returns:
        :class:`Template`
    Raises:
        TemplateError naming the file: unreadable, empty, NaN coordinates, flat (no volume), bad arguments, or
        not usable with ``homogenise="never"``.
    """
    src = str(path)
    if homogenise not in _MODES:
        raise TemplateError(f"{src}: homogenise must be one of {_MODES}, got {homogenise!r}")
    if axis not in (0, 1, 2):
        raise TemplateError(f"{src}: axis must be 0, 1 or 2, got {axis!r}")
    if extent is not None and not (np.isfinite(extent) and extent > 0):
        raise TemplateError(f"{src}: extent must be positive or None, got {extent!r}")
    if not 0 <= int(subdivisions) <= 6:
        raise TemplateError(f"{src}: subdivisions must be in [0, 6], got {subdivisions!r}")
    try:
        verts, faces, file_sphere = load_mesh_with_sphere(path)
    except MeshFileError as exc:
        raise TemplateError(str(exc)) from exc
    if float(np.ptp(verts, axis=0).max()) <= 0:
        raise TemplateError(f"{src}: all vertices coincide")
    # A flat sheet or a single triangle has no volume: the shrink-wrap would flatten the icosphere onto it and
    # the fit would carve every silhouette out of a plane, with no error anywhere later.
    sv = np.linalg.svd(verts - verts.mean(0), compute_uv=False)
    if sv[-1] <= 1e-6 * sv[0]:
        raise TemplateError(f"{src}: the mesh is flat (all {len(verts)} vertices lie in one "
                            f"{'line' if sv[1] <= 1e-6 * sv[0] else 'plane'}), so it has no volume; a template "
                            "must be a solid shape of the category")
    frame = frame or TemplateFrame()
    notes: list[str] = []
    if not frame.is_default:
        verts = frame.points_from_file(verts)
        if file_sphere is not None:
            file_sphere = frame.points_from_file(file_sphere)
        notes.append(f"rotated from the file's frame (up {frame.up}, forward {frame.forward}) into cmfit's "
                     f"(up z, forward -y)")
    st = mesh_stats(verts, faces)
    closed_g0 = _closed_genus0(st)
    if closed_g0 and not st["consistent"]:
        import trimesh

        m = trimesh.Trimesh(verts, faces, process=False)
        trimesh.repair.fix_winding(m)
        faces = np.asarray(m.faces, dtype=np.int64)
        st = mesh_stats(verts, faces)
        closed_g0 = st["consistent"]
        notes.append("fixed inconsistent face winding" if closed_g0 else "face winding could not be made consistent")

    # centre: vertex mean off the mirror axis; on it the mean, which is the plane of a symmetric vertex set
    centre = verts.mean(0)
    X = verts - centre
    sym = find_symmetry(X, axis=axis, faces=faces) if closed_g0 else None
    if sym is not None:
        safe, move = _symmetrise_is_safe(X, faces, sym)
        if safe:
            notes.append(f"mirror pairing: {len(sym.plane)} on-plane, {len(sym.left)} pairs, "
                         f"largest symmetrising move {move:.3g} (file units)")
        else:
            notes.append("mirror pairing found but snapping to it would fold faces")
            sym = None

    reasons = []
    if not closed_g0:
        reasons.append(f"not a closed genus-0 surface (watertight={st['watertight']}, components={st['components']}, "
                       f"Euler characteristic {st['euler']}, winding consistent={st['consistent']})")
    if verts.shape[0] > max_verts:
        reasons.append(f"{verts.shape[0]} vertices > max_verts={max_verts}")
    if closed_g0 and sym is None:
        reasons.append(f"no one-to-one mirror pairing of vertices about axis {axis}")
    if homogenise == "always":
        reasons.append('homogenise="always"')
    if homogenise == "never":
        fatal = [r for r in reasons if not r.endswith(f"max_verts={max_verts}")]
        if fatal:
            raise TemplateError(f'{src}: cannot be used with homogenise="never": ' + "; ".join(fatal))
        reasons = []

    wrap, welded = None, None
    if reasons:
        # the plane of a mesh without an exact pairing: where the surface best matches its mirror image
        centre = centre.copy()
        scores = [_mirror_plane(verts, faces, a) for a in range(3)]
        centre[axis] = scores[axis][0]
        best = int(np.argmin([sc for _, sc in scores]))
        notes.append("mirror asymmetry of the surface (mean distance to its reflection / extent) about axes "
                     "0, 1, 2: %s" % ", ".join(f"{sc:.4f}" for _, sc in scores))
        if best != axis and scores[best][1] < 0.5 * scores[axis][1]:
            msg = (f"{src}: the mesh is far more symmetric about axis {best} than about axis {axis}; "
                   f"pass axis={best} unless axis {axis} really is its left-right direction")
            notes.append("warning: " + msg)
            warnings.warn(msg, stacklevel=2)
        X = verts - centre
        # a weld copies one half onto the other, so only for a shape that is symmetric but for its triangulation
        # (the residual of an exactly symmetric surface is about 0.006, the sampling's); an asymmetric one gets
        # the symmetric wrap nearest to it, which splits the difference
        candidate = closed_g0 and homogenise == "auto"
        weldable = candidate and scores[axis][1] <= MAX_WELD_ASYMMETRY
        welded = _mirror_welded(X, faces, axis, max_verts, 20 * 4 ** int(subdivisions)) if weldable else None
        if candidate and not weldable:
            notes.append(f"not mirror-welded: the surface is asymmetric ({scores[axis][1]:.4f} of the extent > "
                         f"{MAX_WELD_ASYMMETRY}), so one half would not stand for the other")
        if welded is not None:
            X, faces, sym, side, decimated = welded
            sphere, file_sphere = None, None
            notes.append("mirror-welded (%d V / %d F): %s; %sthe half x[%d] %s 0 of the file's mesh, reflected, "
                         "keeps its concavities (a shrink-wrap webs legs and wings)"
                         % (X.shape[0], faces.shape[0], "; ".join(reasons),
                            f"decimated to {decimated} faces (quadric error), " if decimated else "", axis,
                            "<=" if side < 0 else ">="))
        else:
            try:
                wrap = shrink_wrap(X, faces, subdivisions=subdivisions, axis=axis)
            except Exception as exc:  # a failure here must still name the file
                raise TemplateError(f"{src}: homogenising failed ({type(exc).__name__}: {exc})") from exc
            X, faces, sym, sphere = wrap.verts, wrap.faces, wrap.symmetry, wrap.sphere
            notes.append("homogenised (icosphere shrink-wrap, %d V / %d F): %s; distance to the file's surface "
                         "mean %.3g max %.3g, back %.3g / %.3g, face-area CV %.3f (file units)"
                         % (X.shape[0], faces.shape[0], "; ".join(reasons), wrap.mean_dist, wrap.max_dist,
                            wrap.mean_dist_back, wrap.max_dist_back, wrap.area_cv))
    else:
        sphere = None

    # symmetrise in the file's units, recentre off the mirror axis (a translation along the plane keeps the
    # symmetry exact), then scale (multiplying by a number commutes exactly with the reflection)
    X = sym.symmetrize(torch.from_numpy(X)).numpy()
    shift = X.mean(0)
    shift[axis] = 0.0
    X = X - shift
    centre = centre + shift
    size = float(np.ptp(X, axis=0).max())
    scale = 1.0 if extent is None else float(extent) / size
    X = sym.symmetrize(torch.from_numpy(X * scale)).numpy()
    vol = _signed_volume(X, faces)
    box = float(np.prod(np.ptp(X, axis=0)))
    if abs(vol) <= 1e-4 * box:  # e.g. a wrap collapsed onto crossing sheets: as flat as a sheet for the fit
        raise TemplateError(f"{src}: the {'homogenised ' if wrap is not None else ''}surface encloses no volume "
                            f"({abs(vol):.3g} against a bounding box of {box:.3g}); a template must be a solid "
                            "shape of the category")
    if vol < 0:
        faces = faces[:, ::-1].copy()
        notes.append("flipped faces to face outward")
    if sphere is None and file_sphere is not None:
        sphere = _valid_file_sphere(file_sphere, faces, sym)
        notes.append("spherical UV map read from the file's texture coordinates" if sphere is not None else
                     "the file's spherical texture coordinates are not a symmetric embedding; not used")
    if sphere is None:
        r = np.linalg.norm(X, axis=1, keepdims=True)
        if np.any(r <= 1e-12 * size * scale):
            raise TemplateError(f"{src}: a vertex lies at the centre, so it has no direction for the spherical UV map")
        sphere = X / r
    return Template(verts=X, faces=np.ascontiguousarray(faces, dtype=np.int64), symmetry=sym,
                    sphere=np.ascontiguousarray(sphere, dtype=np.float64), source=src,
                    homogenised=wrap is not None or welded is not None, scale=scale, centre=centre,
                    shrinkwrap=wrap, notes=tuple(notes),
                    frame=frame)
