"""Bilateral symmetry of the template and the symmetric shape parametrisation (docs/conventions.md#symmetry).

The template's vertices split into *on-plane* vertices (coordinate 0 on the mirror axis), *left* vertices
(positive coordinate; +X is the object's anatomical left) and their *right* mirror partners. Shapes and
deformations are stored only for ``[plane; left]`` (the *free* vertices, in that order) and
:meth:`Symmetry.to_full` rebuilds the full vertex array, so every shape is exactly symmetric by construction.
Unlike the reference code, on-plane vertices are kept on the plane (their mirror-axis coordinate is set to 0),
so a symmetric shape never has a crease or gap along the plane.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

__all__ = ["Symmetry", "find_symmetry", "mirror_points"]


def mirror_points(x: torch.Tensor | np.ndarray, axis: int = 0):
    """Reflect points in the plane ``x[..., axis] = 0``.

    Args:
        x: (..., 3) tensor or array.
    Returns:
        (..., 3) of the same type.
    """
    if isinstance(x, torch.Tensor):
        sign = torch.ones(3, dtype=x.dtype, device=x.device)
    else:
        x = np.asarray(x)
        sign = np.ones(3, dtype=x.dtype if np.issubdtype(x.dtype, np.floating) else np.float64)
    sign[axis] = -1
    return x * sign


@dataclass(frozen=True, eq=False)
class Symmetry:
    """An exact mirror pairing of a template's vertices.

    Attributes:
        axis: mirror axis (0 = x).
        n_verts: V.
        plane: (P,) int64 indices of on-plane vertices.
        left: (L,) int64 vertices with positive coordinate on the axis.
        right: (L,) int64, ``right[i]`` is the mirror partner of ``left[i]``.
    """

    axis: int
    n_verts: int
    plane: np.ndarray
    left: np.ndarray
    right: np.ndarray

    def __post_init__(self):
        allv = np.concatenate((self.plane, self.left, self.right))
        if self.left.shape != self.right.shape or allv.shape[0] != self.n_verts or \
                not np.array_equal(np.sort(allv), np.arange(self.n_verts)):
            raise ValueError("Symmetry: plane, left and right must partition range(n_verts) with len(left) == len(right)")
        if self.axis not in (0, 1, 2):
            raise ValueError(f"Symmetry: axis must be 0, 1 or 2, got {self.axis}")

    @property
    def n_free(self) -> int:
        """P + L: the number of free (stored) vertices."""
        return int(self.plane.shape[0] + self.left.shape[0])

    # index maps, cached lazily per device and dtype: the dataclass is frozen, so bypass __setattr__
    def _maps(self, device: torch.device, dtype: torch.dtype):
        cache = self.__dict__.get("_cache")
        if cache is None:
            cache = {}
            object.__setattr__(self, "_cache", cache)
        key = (str(device), dtype)
        if key not in cache:
            P = self.plane.shape[0]
            src = np.empty(self.n_verts, dtype=np.int64)  # free index each full vertex is read from
            src[self.plane] = np.arange(P)
            src[self.left] = P + np.arange(self.left.shape[0])
            src[self.right] = P + np.arange(self.left.shape[0])
            sign = np.ones((self.n_verts, 3))
            sign[self.plane, self.axis] = 0.0  # keeps on-plane vertices exactly on the plane
            sign[self.right, self.axis] = -1.0
            own = np.concatenate((self.plane, self.left))
            partner = np.concatenate((self.plane, self.right))  # for to_free: each free vertex's mirror partner
            mirror = np.ones(3)
            mirror[self.axis] = -1.0
            # the antisymmetric completion: a right vertex takes minus its partner's mirror, an on-plane vertex
            # keeps only its component along the axis (the rest of it would not be antisymmetric)
            odd = np.zeros((self.n_verts, 3))
            odd[self.plane, self.axis] = 1.0
            odd[self.left] = 1.0
            odd[self.right] = -1.0
            odd[self.right, self.axis] = 1.0
            cache[key] = tuple(torch.from_numpy(a).to(device) for a in (src, own, partner)) + tuple(
                torch.from_numpy(a).to(device=device, dtype=dtype) for a in (sign, mirror, odd))
        return cache[key]

    def to_full(self, free: torch.Tensor) -> torch.Tensor:
        """Full symmetric shape from free vertices; differentiable.

        Args:
            free: (..., P+L, 3), rows ordered ``[plane; left]``.
        Returns:
            (..., V, 3): plane vertices with axis coordinate 0, ``full[left] = free[P:]``,
            ``full[right] = mirror(free[P:])``.
        """
        if free.shape[-2] != self.n_free or free.shape[-1] != 3:
            raise ValueError(f"to_full expects (..., {self.n_free}, 3), got {tuple(free.shape)}")
        src, _, _, sign, _, _ = self._maps(free.device, free.dtype)
        return free[..., src, :] * sign

    def to_full_odd(self, free: torch.Tensor) -> torch.Tensor:
        """Full *antisymmetric* displacement field from free vertices; differentiable.

        The mirror image of ``to_full(S) + to_full_odd(A)`` is ``to_full(S) - to_full_odd(A)``
        (:meth:`mirror_shape`): a left leg swung forward with its right partner swung back, a turn of the head to
        one side.

        Args:
            free: (..., P+L, 3), rows ordered ``[plane; left]``.
        Returns:
            (..., V, 3): ``full[left] = free[P:]``, ``full[right] = -mirror(free[P:])``, on-plane vertices keep
            only their axis component.
        """
        if free.shape[-2] != self.n_free or free.shape[-1] != 3:
            raise ValueError(f"to_full_odd expects (..., {self.n_free}, 3), got {tuple(free.shape)}")
        src, _, _, _, _, odd = self._maps(free.device, free.dtype)
        return free[..., src, :] * odd

    def to_free(self, full: torch.Tensor) -> torch.Tensor:
        """Symmetric projection of a full shape onto the free vertices; differentiable.

        Each free vertex is the average of itself and its partner's mirror image, so on-plane vertices get axis
        coordinate 0 and ``to_full(to_free(X))`` is the nearest symmetric shape to X (in the least-squares sense).

        Args:
            full: (..., V, 3).
        Returns:
            (..., P+L, 3).
        """
        if full.shape[-2] != self.n_verts or full.shape[-1] != 3:
            raise ValueError(f"to_free expects (..., {self.n_verts}, 3), got {tuple(full.shape)}")
        _, own, partner, _, m, _ = self._maps(full.device, full.dtype)
        return 0.5 * (full[..., own, :] + full[..., partner, :] * m)

    def symmetrize(self, full: torch.Tensor) -> torch.Tensor:
        """(..., V, 3) -> (..., V, 3): ``to_full(to_free(full))``, the nearest exactly symmetric shape."""
        return self.to_full(self.to_free(full))

    def mirror_vertex_map(self) -> np.ndarray:
        """(V,) int64: the index of each vertex's mirror (on-plane vertices map to themselves)."""
        m = np.arange(self.n_verts, dtype=np.int64)
        m[self.left] = self.right
        m[self.right] = self.left
        return m

    def mirror_shape(self, full: torch.Tensor) -> torch.Tensor:
        """The mirror image of a full shape, re-indexed so vertex i stays vertex i's role.

        Args:
            full: (..., V, 3).
        Returns:
            (..., V, 3) with ``out[i] = mirror(full[mirror_vertex_map()[i]])``; equals ``full`` iff full is symmetric.
        """
        idx = torch.from_numpy(self.mirror_vertex_map()).to(full.device)
        return mirror_points(full[..., idx, :], self.axis)

    def max_asymmetry(self, full: np.ndarray | torch.Tensor) -> float:
        """Largest distance between a vertex and its partner's mirror image (0 for an exactly symmetric shape)."""
        x = torch.as_tensor(np.asarray(full) if not isinstance(full, torch.Tensor) else full)
        return float((self.mirror_shape(x) - x).norm(dim=-1).max())


def _default_tol(verts: np.ndarray, faces: np.ndarray | None) -> float:
    if faces is not None and len(faces):
        f = np.asarray(faces, dtype=np.int64)
        e = np.concatenate((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]))
        lengths = np.linalg.norm(verts[e[:, 0]] - verts[e[:, 1]], axis=1)
        return 0.25 * float(np.median(lengths))
    # without faces the six nearest neighbours stand in for a vertex's one-ring (valence ~6)
    k = min(7, verts.shape[0])
    d, _ = cKDTree(verts).query(verts, k=k)
    return 0.25 * float(np.median(d[:, 1:])) if k > 1 else 0.0


def find_symmetry(
    verts: np.ndarray,
    axis: int = 0,
    tol: float | None = None,
    faces: np.ndarray | None = None,
    require_topology: bool = False,
    max_ambiguous: int = 2000,
) -> Symmetry | None:
    """Find an exact one-to-one mirror pairing of vertices about the plane ``verts[:, axis] = 0``.

    Each vertex is paired with the vertex nearest its mirror image (an on-plane vertex with itself). Pairs that
    are not mutual nearest neighbours are resolved by a minimum-cost assignment among the ambiguous vertices.
    The pairing must be an involution with every pair within ``tol``; with ``require_topology`` it must also map
    the face set onto itself.

    Args:
        verts: (V, 3) vertices, already centred so that the plane is at 0.
        axis: mirror axis.
        tol: largest accepted distance between a vertex's mirror image and its partner (absolute units). ``None``:
            a quarter of the median edge length (of ``faces``, or of the distances to the six nearest vertices).
            Real templates are only nearly symmetric (the bird template's near-plane vertices are up to 0.01 off
            the plane), hence the loose default; use a tiny value (e.g. 1e-6 times the extent) to
            accept only exactly symmetric input.
        faces: (F, 3) optional: sets the default ``tol`` and is needed by ``require_topology``.
        require_topology: also require that the pairing maps the triangulation onto itself.
        max_ambiguous: give up (return None) when more vertices than this need the assignment step.
    Returns:
        A :class:`Symmetry`, or None when no such pairing exists.
    """
    v = np.asarray(verts, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0 or not np.all(np.isfinite(v)):
        raise ValueError(f"find_symmetry expects finite (V, 3) vertices, got shape {v.shape}")
    V = v.shape[0]
    if tol is None:
        tol = _default_tol(v, faces)
    m = mirror_points(v, axis)
    tree = cKDTree(v)
    d, j = tree.query(m)
    partner = np.where(d <= tol, j, -1)
    ok = partner >= 0
    mutual = ok.copy()
    mutual[ok] = partner[partner[ok]] == np.nonzero(ok)[0]
    amb = np.nonzero(~mutual)[0]
    if amb.size:
        # The true partner of an ambiguous vertex may sit in a mutual pair (e.g. a near-plane vertex that
        # pairs with itself), so release every pair within reach of the ambiguous set, until it is closed.
        S = np.zeros(V, dtype=bool)
        S[amb] = True
        while True:
            near = tree.query_ball_point(m[S], tol)
            grow = S.copy()
            for lst in near:
                grow[lst] = True
            rel = np.nonzero(grow & (partner >= 0))[0]
            grow[partner[rel]] = True
            if grow.sum() == S.sum() or grow.sum() > max_ambiguous:
                S = grow
                break
            S = grow
        sel = np.nonzero(S)[0]
        if sel.size > max_ambiguous:
            return None
        sub = v[sel]
        cost = np.linalg.norm(mirror_points(sub, axis)[:, None, :] - sub[None, :, :], axis=-1)
        big = 1e6 * (tol + 1.0) + cost.max()
        cost_c = np.where(cost <= tol, cost, big)
        r, c = linear_sum_assignment(cost_c)
        if np.any(cost_c[r, c] >= big):
            return None
        partner[sel[r]] = sel[c]
    if not np.array_equal(partner[partner], np.arange(V)):
        return None
    if require_topology:
        if faces is None:
            raise ValueError("find_symmetry: require_topology needs faces")
        f = np.sort(np.asarray(faces, dtype=np.int64), axis=1)
        mf = np.sort(partner[f], axis=1)
        if not np.array_equal(np.unique(f, axis=0), np.unique(mf, axis=0)):
            return None
    idx = np.arange(V)
    plane = idx[partner == idx]
    i = idx[partner > idx]
    k = partner[i]
    xi, xk = v[i, axis], v[k, axis]
    if np.any(xi == xk):  # two distinct vertices paired with equal axis coordinate: no left/right to tell apart
        return None
    left = np.where(xi > xk, i, k)
    right = np.where(xi > xk, k, i)
    order = np.argsort(left)
    return Symmetry(axis=axis, n_verts=V, plane=plane.astype(np.int64), left=left[order].astype(np.int64),
                    right=right[order].astype(np.int64))
