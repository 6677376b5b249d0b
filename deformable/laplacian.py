"""Mesh Laplacians built once from the template (docs/conventions.md#losses).

Both operators are returned as symmetric ``scipy.sparse.csr_matrix`` with zero row sums, so ``L @ 1 = 0``:

* :func:`graph_laplacian`: the uniform (combinatorial) Laplacian ``L = D - A`` on the unique undirected edges,
  ``(L X)_i = deg(i) * (X_i - centroid of its neighbours)``. Positive semi-definite.
* :func:`cotangent_laplacian`: ``L = W - diag(W 1)`` with ``W_ij = (cot a_ij + cot b_ij) / 2`` and no mass matrix.
  Negative semi-definite (note the opposite sign convention to the graph Laplacian, as in the reference code);
  ``(L X)_i ~ -2 H_i n_i A_i``: it points *inwards* on a convex surface (mean-curvature normal times area).

:func:`to_torch_sparse` and :func:`apply_laplacian` use them from torch on any device and dtype, batched.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

__all__ = [
    "unique_edges",
    "graph_laplacian",
    "cotangent_laplacian",
    "cotangent_laplacian_reference",
    "to_torch_sparse",
    "apply_laplacian",
]


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges of a triangle mesh.

    Args:
        faces: (F, 3) integer vertex indices.
    Returns:
        (E, 2) int64 with ``e[:, 0] < e[:, 1]``, sorted lexicographically.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    e = np.concatenate((faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]), axis=0)
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]  # a degenerate face (repeated index) contributes no edge
    return np.unique(e, axis=0)


def graph_laplacian(faces: np.ndarray, n_verts: int) -> sp.csr_matrix:
    """Uniform graph Laplacian ``L = D - A`` on the unique undirected edges.

    Args:
        faces: (F, 3) integer vertex indices.
        n_verts: V (isolated vertices get an all-zero row).
    Returns:
        (V, V) float64 csr_matrix, symmetric, ``L_ii = deg(i)``, ``L_ij = -1`` for each edge.
    """
    e = unique_edges(faces)
    if e.size and (e.min() < 0 or e.max() >= n_verts):
        raise ValueError(f"faces index vertices outside [0, {n_verts})")
    i = np.concatenate((e[:, 0], e[:, 1]))
    j = np.concatenate((e[:, 1], e[:, 0]))
    A = sp.coo_matrix((np.ones(i.shape[0]), (i, j)), shape=(n_verts, n_verts)).tocsr()
    deg = np.asarray(A.sum(axis=1)).ravel()
    return (sp.diags(deg) - A).tocsr()


def _half_cotangents(verts: np.ndarray, faces: np.ndarray, eps: float) -> np.ndarray:
    """(F, 3) ``cot(angle at corner k) / 2`` per face, zero for degenerate faces.

    Uses the half-cotangent ``(l_a^2 + l_b^2 - l_opp^2) / (4 A)`` with ``A = 2 * area``. A face whose doubled area
    is below ``eps`` times its squared longest edge is treated as having no area: its cotangents would be
    unbounded and carry no geometric meaning, so it contributes nothing.
    """
    p = verts[faces]  # (F, 3 corners, 3)
    # squared length of the edge opposite each corner
    l2 = np.stack(
        (
            ((p[:, 1] - p[:, 2]) ** 2).sum(-1),
            ((p[:, 2] - p[:, 0]) ** 2).sum(-1),
            ((p[:, 0] - p[:, 1]) ** 2).sum(-1),
        ),
        axis=1,
    )
    A = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)  # 2 * area
    ok = A > eps * l2.max(axis=1)
    # corner k: the two adjacent edges are the ones opposite the other two corners
    num = l2.sum(axis=1, keepdims=True) - 2.0 * l2  # l_a^2 + l_b^2 - l_k^2
    out = np.zeros_like(l2)
    out[ok] = num[ok] / (4.0 * A[ok, None])
    return out


def cotangent_laplacian(verts: np.ndarray, faces: np.ndarray, eps: float = 1e-12) -> sp.csr_matrix:
    """Cotangent Laplace-Beltrami operator without mass matrix.

    Args:
        verts: (V, 3) template vertices.
        faces: (F, 3) integer vertex indices.
        eps: relative area below which a face counts as degenerate and is skipped (see ``_half_cotangents``).
    Returns:
        (V, V) float64 csr_matrix ``L = W - diag(W 1)`` with ``W_ij = (cot a_ij + cot b_ij) / 2``.
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    V = verts.shape[0]
    C = _half_cotangents(verts, faces, eps)  # C[f, k] weights the edge opposite corner k
    # the edge opposite corner k joins corners (k+1) % 3 and (k+2) % 3
    i = np.concatenate((faces[:, 1], faces[:, 2], faces[:, 0]))
    j = np.concatenate((faces[:, 2], faces[:, 0], faces[:, 1]))
    w = np.concatenate((C[:, 0], C[:, 1], C[:, 2]))
    W = sp.coo_matrix((np.concatenate((w, w)), (np.concatenate((i, j)), np.concatenate((j, i)))), shape=(V, V)).tocsr()
    W.setdiag(0.0)  # a repeated-index face would otherwise put weight on the diagonal
    W.eliminate_zeros()
    rows = np.asarray(W.sum(axis=1)).ravel()
    return (W - sp.diags(rows)).tocsr()


def cotangent_laplacian_reference(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Slow, dense, angle-based reference for :func:`cotangent_laplacian` (tests compare the two).

    Returns:
        (V, V) dense float64.
    """
    verts = np.asarray(verts, dtype=np.float64)
    V = verts.shape[0]
    W = np.zeros((V, V))
    for f in np.asarray(faces, dtype=np.int64):
        for k in range(3):
            a, b, c = f[k], f[(k + 1) % 3], f[(k + 2) % 3]
            u, v = verts[b] - verts[a], verts[c] - verts[a]
            s = np.linalg.norm(np.cross(u, v))
            if s <= 1e-12 * max(u @ u, v @ v, 1e-300):
                continue
            cot = (u @ v) / s  # angle at corner a, opposite edge (b, c)
            W[b, c] += 0.5 * cot
            W[c, b] += 0.5 * cot
    return W - np.diag(W.sum(axis=1))


def to_torch_sparse(
    L: sp.spmatrix, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> torch.Tensor:
    """A scipy sparse matrix as a coalesced torch sparse COO tensor (works with ``torch.sparse.mm`` on CPU and CUDA).

    Args:
        L: (V, V) scipy sparse matrix.
    Returns:
        (V, V) torch sparse COO tensor of the given dtype and device.
    """
    coo = sp.coo_matrix(L)
    idx = torch.from_numpy(np.vstack((coo.row, coo.col)).astype(np.int64))
    val = torch.from_numpy(coo.data.astype(np.float64))
    # built once per template, so the (cheap) invariant check is worth it
    return torch.sparse_coo_tensor(idx, val, coo.shape, check_invariants=True).coalesce().to(dtype=dtype, device=device)


def apply_laplacian(L: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """``L @ X`` for a batch of vertex arrays, differentiable in X.

    Args:
        L: (V, V) torch sparse (from :func:`to_torch_sparse`) or dense tensor.
        X: (..., V, D) per-vertex values.
    Returns:
        (..., V, D)
    """
    V, D = X.shape[-2], X.shape[-1]
    lead = X.shape[:-2]
    Xf = X.reshape(-1, V, D).permute(1, 0, 2).reshape(V, -1)  # (V, N*D): one sparse product for the whole batch
    Y = torch.sparse.mm(L, Xf) if L.is_sparse else L @ Xf
    return Y.reshape(V, -1, D).permute(1, 0, 2).reshape(*lead, V, D)
