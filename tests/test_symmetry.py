import numpy as np
import pytest
import torch

from deformable.symmetry import Symmetry, find_symmetry, mirror_points
from deformable.template import icosphere



def _sym(axis=0, k=2):
    v, f = icosphere(k)
    s = find_symmetry(v, axis=axis, tol=1e-12)
    assert s is not None
    return v, f, s


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_icosphere_pairing_is_exact_partition(axis):
    v, f, s = _sym(axis)
    assert s.axis == axis and s.n_verts == v.shape[0]
    assert s.n_free == len(s.plane) + len(s.left)
    assert np.all(v[s.plane, axis] == 0)
    assert np.all(v[s.left, axis] > 0) and np.all(v[s.right, axis] < 0)
    np.testing.assert_array_equal(mirror_points(v[s.left], axis), v[s.right])  # bit-exact
    m = s.mirror_vertex_map()
    np.testing.assert_array_equal(m[m], np.arange(v.shape[0]))
    # the pairing is also a symmetry of the triangulation
    assert find_symmetry(v, axis=axis, faces=f, require_topology=True) is not None


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_to_full_is_exactly_symmetric_and_round_trips(dtype):
    _, _, s = _sym()
    g = torch.Generator().manual_seed(0)
    free = torch.randn(5, 2, s.n_free, 3, generator=g, dtype=dtype)
    full = s.to_full(free)
    assert full.shape == (5, 2, s.n_verts, 3) and full.dtype == dtype
    assert torch.equal(s.mirror_shape(full), full)  # exact, not approximate
    assert torch.all(full[..., s.plane, 0] == 0)
    assert s.max_asymmetry(full[0, 0]) == 0.0
    # round trip is exact once on-plane vertices sit on the plane (to_full puts them there)
    free_on_plane = free.clone()
    free_on_plane[..., : len(s.plane), 0] = 0
    assert torch.equal(s.to_free(s.to_full(free_on_plane)), free_on_plane)
    assert torch.equal(s.to_full(s.to_free(full)), full)


def test_to_free_is_the_orthogonal_symmetric_projection():
    _, _, s = _sym()
    g = torch.Generator().manual_seed(1)
    y = torch.randn(s.n_verts, 3, generator=g, dtype=torch.float64)
    p = s.symmetrize(y)
    assert torch.allclose(s.symmetrize(p), p, atol=0)  # idempotent
    assert s.max_asymmetry(p) == 0.0 and s.max_asymmetry(y) > 0.1
    z = s.to_full(torch.randn(s.n_free, 3, generator=g, dtype=torch.float64))  # any symmetric shape
    assert abs(float(((y - p) * z).sum())) < 1e-10


def test_to_full_odd_is_antisymmetric_and_completes_any_shape():
    """Every full shape is one symmetric and one antisymmetric part; mirroring negates the antisymmetric one."""
    _, _, s = _sym()
    g = torch.Generator().manual_seed(2)
    S = s.to_full(torch.randn(3, s.n_free, 3, generator=g, dtype=torch.float64))
    A = s.to_full_odd(torch.randn(3, s.n_free, 3, generator=g, dtype=torch.float64))
    assert torch.allclose(s.mirror_shape(S + A), S - A, atol=1e-12)
    assert torch.all(A[:, s.plane, 1:] == 0)        # an on-plane vertex only moves across the plane
    assert torch.allclose(s.symmetrize(A), torch.zeros_like(A), atol=1e-12)   # orthogonal to the symmetric shapes
    # a turn about the vertical axis is antisymmetric: the odd completion of its left half rebuilds it exactly
    v = torch.as_tensor(_sym()[0], dtype=torch.float64)
    yaw = torch.stack((-v[:, 1], v[:, 0], torch.zeros_like(v[:, 0])), dim=-1)
    free_rows = torch.as_tensor(np.concatenate((s.plane, s.left)))
    assert torch.allclose(s.to_full_odd(yaw[free_rows]), yaw, atol=1e-12)
    with pytest.raises(ValueError, match="to_full_odd expects"):
        s.to_full_odd(torch.zeros(s.n_verts, 3))


def test_to_full_gradients():
    _, _, s = _sym(k=1)
    free = torch.randn(s.n_free, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: s.to_full(x), (free,))
    full = torch.randn(s.n_verts, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: s.to_free(x), (full,))


def test_bad_shapes_and_partitions_are_refused():
    _, _, s = _sym(k=1)
    with pytest.raises(ValueError):
        s.to_full(torch.zeros(s.n_free + 1, 3))
    with pytest.raises(ValueError):
        s.to_free(torch.zeros(s.n_verts, 2))
    with pytest.raises(ValueError):
        Symmetry(axis=0, n_verts=4, plane=np.array([0]), left=np.array([1]), right=np.array([1]))


def test_near_symmetric_vertices_are_paired_and_asymmetric_ones_are_not():
    v, f, s = _sym()
    rng = np.random.default_rng(0)
    noisy = v + rng.normal(scale=1e-3, size=v.shape)  # edges are ~0.3 long
    s2 = find_symmetry(noisy, faces=f)
    assert s2 is not None
    np.testing.assert_array_equal(s2.mirror_vertex_map(), s.mirror_vertex_map())
    # exact tolerance refuses the noisy copy
    assert find_symmetry(noisy, tol=1e-9) is None
    # a vertex moved by a third of an edge has no partner
    bad = v.copy()
    bad[s.left[3]] += np.array([0.0, 0.1, 0.0])
    assert find_symmetry(bad, faces=f) is None
    # a generic cloud has no mirror pairing
    assert find_symmetry(rng.normal(size=(200, 3))) is None
    # odd number of off-plane vertices cannot pair up
    assert find_symmetry(np.concatenate((v, [[0.5, 0.2, 0.1]])), faces=f) is None


def test_ambiguous_near_plane_vertices_are_resolved():
    # a near-plane vertex whose own mirror is close to itself, next to a pair whose nearest-neighbour matches are
    # not mutual: the assignment step must still find the involution
    pts = np.array([
        [0.004, 0.0, 0.0],      # A: near-plane, its mirror is nearest to itself
        [-0.016, 0.002, 0.0],   # B: its mirror is nearest to A, but its partner is C
        [0.024, 0.012, 0.0],    # C
        [1.0, 1.0, 1.0], [-1.0, 1.0, 1.0],
        [0.0, 2.0, 0.0],
    ])
    from scipy.spatial import cKDTree

    _, nn = cKDTree(pts).query(mirror_points(pts))
    assert nn[1] == 0 and nn[nn[1]] != 1  # the nearest-neighbour step alone is not an involution here
    s = find_symmetry(pts, tol=0.02)
    assert s is not None
    m = s.mirror_vertex_map()
    assert m[0] == 0 and m[1] == 2 and m[2] == 1 and m[3] == 4 and m[5] == 5
    assert list(s.left) == [2, 3]


def test_topology_check_catches_an_asymmetric_triangulation():
    v, f, s = _sym(k=1)
    # flip the diagonal of one quad made of two triangles that share an edge off the plane
    e = None
    for i in range(f.shape[0]):
        for j in range(i + 1, f.shape[0]):
            shared = set(f[i]) & set(f[j])
            if len(shared) == 2 and all(v[list(shared), 0] > 0.2):
                e = (i, j, shared)
                break
        if e:
            break
    i, j, shared = e
    a, b = sorted(shared)
    c = (set(f[i]) - shared).pop()
    d = (set(f[j]) - shared).pop()
    g = f.copy()
    g[i], g[j] = [c, a, d], [c, d, b]
    assert find_symmetry(v, faces=g) is not None  # the vertices still pair
    assert find_symmetry(v, faces=g, require_topology=True) is None


def test_real_bird_template_pairs(need_data):
    path = need_data("templates", "bird_ucmr555.obj")
    from deformable.io import load_mesh

    v, f = load_mesh(path)
    v = v - v.mean(0)
    s = find_symmetry(v, faces=f)
    assert s is not None and len(s.plane) + 2 * len(s.left) == 555
