import numpy as np
import pytest
import scipy.sparse as sp
import torch

from deformable.laplacian import (
    apply_laplacian,
    cotangent_laplacian,
    cotangent_laplacian_reference,
    graph_laplacian,
    to_torch_sparse,
    unique_edges,
)
from deformable.template import icosphere


def _grid(n=6, seed=0):
    """A flat, irregular (jittered) triangulated grid in the z = 0 plane, and the mask of interior vertices."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    interior = ((x > 0) & (x < n - 1) & (y > 0) & (y < n - 1)).ravel()
    xy = np.stack((x.ravel(), y.ravel()), 1)
    xy[interior] += rng.uniform(-0.25, 0.25, size=(interior.sum(), 2))
    v = np.concatenate((xy, np.zeros((n * n, 1))), 1)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            f += [[a, b, c], [a, c, d]] if (i + j) % 2 else [[a, b, d], [b, c, d]]
    return v, np.array(f), interior


def test_graph_laplacian_degrees_and_rows():
    v, f = icosphere(2)
    L = graph_laplacian(f, v.shape[0])
    assert isinstance(L, sp.csr_matrix)
    assert abs(L - L.T).max() == 0
    np.testing.assert_allclose(L @ np.ones(v.shape[0]), 0.0, atol=0)
    deg = L.diagonal()
    # an icosphere has 12 valence-5 vertices, all others valence 6
    assert (deg == 5).sum() == 12 and (deg == 6).sum() == v.shape[0] - 12
    assert L.nnz == v.shape[0] + 2 * unique_edges(f).shape[0]
    off = L - sp.diags(deg)
    assert set(np.unique(off.data)) == {-1.0}


def test_graph_laplacian_is_degree_times_centroid_offset():
    v, f = icosphere(1)
    L = graph_laplacian(f, v.shape[0])
    X = np.random.default_rng(0).normal(size=v.shape)
    LX = L @ X
    E = unique_edges(f)
    for i in range(0, v.shape[0], 7):
        nb = np.concatenate((E[E[:, 0] == i, 1], E[E[:, 1] == i, 0]))
        np.testing.assert_allclose(LX[i], len(nb) * (X[i] - X[nb].mean(0)), atol=1e-12)


def test_cotangent_matches_dense_reference_and_is_symmetric():
    v, f = icosphere(1)
    v = v * np.array([1.0, 1.7, 0.6]) + np.random.default_rng(1).normal(scale=0.03, size=v.shape)
    L = cotangent_laplacian(v, f)
    np.testing.assert_allclose(L.toarray(), cotangent_laplacian_reference(v, f), atol=1e-12)
    assert abs(L - L.T).max() < 1e-14
    np.testing.assert_allclose(L @ np.ones(v.shape[0]), 0.0, atol=1e-12)


def test_cotangent_kills_linear_functions_on_a_flat_grid():
    v, f, interior = _grid()
    L = cotangent_laplacian(v, f)
    for coeffs in ([1.0, 0.0, 0.0], [0.3, -2.0, 0.0], [0.0, 0.0, 1.0]):
        g = v @ np.array(coeffs) + 0.7
        out = L @ g
        np.testing.assert_allclose(out[interior], 0.0, atol=1e-10)
    # a quadratic is not killed: the test can fail
    q = L @ (v[:, 0] ** 2)
    assert np.abs(q[interior]).min() > 0.1


def test_cotangent_mean_curvature_normal_on_the_sphere():
    v, f = icosphere(4)
    L = cotangent_laplacian(v, f)
    Y = L @ v  # ~ -2 H n A_i with H = 1 and outward n = v on the unit sphere
    cos = (Y * v).sum(1) / np.linalg.norm(Y, axis=1)
    assert cos.max() < -0.9999
    # sum_i |(L X)_i| = 2 H * total area = 8 pi
    assert abs(np.linalg.norm(Y, axis=1).sum() / (8 * np.pi) - 1) < 0.005


def test_cotangent_is_robust_to_degenerate_faces():
    v, f = icosphere(1)
    v = np.concatenate((v, v[f[0, :2]].mean(0, keepdims=True)))  # a new vertex on an edge midpoint
    n = v.shape[0] - 1
    f = np.concatenate((f, [[f[0, 0], n, f[0, 1]]]))  # zero-area sliver
    L = cotangent_laplacian(v, f)
    assert np.all(np.isfinite(L.data))
    np.testing.assert_allclose(L @ np.ones(v.shape[0]), 0.0, atol=1e-12)
    np.testing.assert_allclose(L.toarray(), cotangent_laplacian_reference(v, f), atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_sparse_matches_scipy_batched_and_differentiable(dtype):
    v, f = icosphere(2)
    for L in (graph_laplacian(f, v.shape[0]), cotangent_laplacian(v, f)):
        Lt = to_torch_sparse(L, dtype=dtype)
        assert Lt.is_sparse and Lt.dtype == dtype
        X = torch.randn(4, v.shape[0], 3, dtype=dtype, requires_grad=True)
        Y = apply_laplacian(Lt, X)
        ref = np.stack([L @ x for x in X.detach().double().numpy()])
        np.testing.assert_allclose(Y.detach().double().numpy(), ref, rtol=1e-5, atol=1e-4 if dtype == torch.float32 else 1e-11)
        # L is symmetric, so d(sum(w * L X))/dX = L w
        w = torch.randn_like(X)
        (g,) = torch.autograd.grad((Y * w).sum(), X)
        np.testing.assert_allclose(g.double().numpy(), np.stack([L @ x for x in w.double().numpy()]),
                                   rtol=1e-5, atol=1e-4 if dtype == torch.float32 else 1e-11)
        assert torch.sparse.mm(Lt, X[0].detach()).shape == (v.shape[0], 3)
