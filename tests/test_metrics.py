"""Metrics (docs/conventions.md#metrics) on hand-made cases with known answers."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats
import torch
import trimesh

from deformable.cameras import (PixelCamera, multiplex_grid, quat_from_axis_angle, quat_to_matrix,
                                random_rotation_quats, rotation_error_deg)
from deformable.template import closest_points_on_triangles
from fitter.results import metrics as M


def _rot(axis, deg) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return quat_to_matrix(quat_from_axis_angle(axis, torch.tensor(math.radians(deg), dtype=torch.float64))).numpy()


def _random_R(n: int, seed: int = 0) -> np.ndarray:
    g = torch.Generator().manual_seed(seed)
    return quat_to_matrix(random_rotation_quats(n, g, dtype=torch.float64)).numpy()


def _bin_centres(bins: int = 100) -> np.ndarray:
    """(bins,) centres of the reference histogram's bins in u (or v) units."""
    w = 2 * M.HIST_RANGE / bins
    return -M.HIST_RANGE + w * (np.arange(bins) + 0.5)


# ----------------------------------------------------------------------------------------------------------------
# Rotations
# ----------------------------------------------------------------------------------------------------------------
def test_identical_rotations_have_zero_error():
    R = _random_R(50)
    err = M.rotation_errors(R, R.copy())
    assert err.shape == (50,)
    assert np.abs(err).max() < 1e-5


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0.3, -0.5, 0.8)])
def test_known_30_degree_rotation(axis):
    Rg = _random_R(20, seed=1)
    Rd = _rot(axis, 30.0)
    # Left (camera axes) and right (object axes) perturbations are both 30 degrees away.
    np.testing.assert_allclose(M.rotation_errors(Rd @ Rg, Rg), 30.0, atol=1e-6)
    np.testing.assert_allclose(M.rotation_errors(Rg @ Rd, Rg), 30.0, atol=1e-6)


def test_rotation_error_matches_trace_formula():
    Ra, Rb = _random_R(200, 2), _random_R(200, 3)
    tr = np.einsum("nji,nji->n", Ra, Rb)  # tr(Ra^T Rb)
    expected = np.degrees(np.arccos(np.clip((tr - 1) / 2, -1, 1)))
    np.testing.assert_allclose(M.rotation_errors(Ra, Rb), expected, atol=1e-6)


def test_double_cover_q_and_minus_q():
    q = random_rotation_quats(10, torch.Generator().manual_seed(4), dtype=torch.float64)
    assert rotation_error_deg(q, -q).abs().max() < 1e-6
    # Near 180 degrees the canonical (w >= 0) quaternions of two close rotations have opposite signs.
    a = _rot((0.2, 0.9, -0.4), 179.9)[None]
    b = _rot((0.2, 0.9, -0.4), 180.1)[None]
    np.testing.assert_allclose(M.rotation_errors(a, b), 0.2, atol=1e-6)


def test_rotation_errors_torch_in_torch_out():
    R = torch.as_tensor(_random_R(5), dtype=torch.float32)
    Rd = torch.as_tensor(_rot((0, 0, 1), 90.0), dtype=torch.float32)
    err = M.rotation_errors(Rd @ R, R)
    assert isinstance(err, torch.Tensor) and err.dtype == torch.float32
    torch.testing.assert_close(err, torch.full((5,), 90.0), atol=1e-3, rtol=0)


def test_rotation_errors_bad_shape():
    with pytest.raises(ValueError, match="N, 3, 3"):
        M.rotation_errors(np.eye(3), np.eye(3))


def test_summarize_errors():
    s = M.summarize_errors(np.array([1.0, 2.0, 10.0]))
    assert s == {"mean": pytest.approx(13 / 3), "median": 2.0, "n": 3}
    assert M.summarize_errors(np.zeros(0))["mean"] is None


def test_azel_of_grid_cameras():
    q = multiplex_grid(8, 5, dtype=torch.float64)
    azel = M.azel_from_rotations(quat_to_matrix(q))
    az = np.repeat(np.arange(8) * 45.0, 5)
    el = np.tile([-60.0, -30.0, 0.0, 30.0, 60.0], 8)
    dz = (azel[:, 0] + az + 180.0) % 360.0 - 180.0  # az_plot = -az_k mod 360
    np.testing.assert_allclose(dz, 0.0, atol=1e-6)
    np.testing.assert_allclose(azel[:, 1], el, atol=1e-6)


# ----------------------------------------------------------------------------------------------------------------
# Histogram and entropy
# ----------------------------------------------------------------------------------------------------------------
def test_histogram_binning_and_density():
    c = _bin_centres()
    azel = np.array([[c[3] * 180, c[70] * 90], [c[3] * 180, c[70] * 90], [c[99] * 180, c[0] * 90]])
    H = M.azel_histogram(azel)
    assert H.shape == (100, 100)
    area = (2 * M.HIST_RANGE / 100) ** 2
    assert H.sum() * area == pytest.approx(1.0)
    assert H[3, 70] * area == pytest.approx(2 / 3)
    assert H[99, 0] * area == pytest.approx(1 / 3)
    # The extreme values +-180 / +-90 fall inside the range.
    H = M.azel_histogram(np.array([[180.0, 90.0], [-180.0, -90.0]]))
    assert H[99, 99] > 0 and H[0, 0] > 0


def test_entropy_of_one_point_is_zero():
    assert M.viewpoint_entropy(np.array([[12.0, -7.0]])) == 0.0
    assert M.viewpoint_entropy(np.tile([[12.0, -7.0]], (40, 1))) == 0.0


@pytest.mark.parametrize("k", [2, 7, 100])
def test_entropy_of_uniform_spread_is_ln_k(k):
    c = _bin_centres()
    rng = np.random.default_rng(k)
    cells = rng.choice(100 * 100, size=k, replace=False)
    azel = np.stack((c[cells // 100] * 180, c[cells % 100] * 90), axis=1)
    azel = np.repeat(azel, 3, axis=0)  # three cameras per occupied bin: still uniform over k bins
    assert M.viewpoint_entropy(azel) == pytest.approx(math.log(k), abs=1e-12)


def test_entropy_bounded_by_log_n():
    azel = np.stack((np.random.default_rng(0).uniform(-180, 180, 300), np.random.default_rng(1).uniform(-90, 90, 300)), 1)
    assert M.viewpoint_entropy(azel) <= math.log(300) + 1e-12


def test_empty_viewpoints_rejected():
    with pytest.raises(ValueError, match="empty"):
        M.viewpoint_entropy(np.zeros((0, 2)))


# ----------------------------------------------------------------------------------------------------------------
# Wasserstein
# ----------------------------------------------------------------------------------------------------------------
def _random_azel(n, seed, az_range=(-180, 180), el_range=(-90, 90)):
    rng = np.random.default_rng(seed)
    return np.stack((rng.uniform(*az_range, n), rng.uniform(*el_range, n)), axis=1)


def test_wasserstein_identical_sets_zero():
    a = _random_azel(200, 0)
    w = M.wasserstein_azel(a, a.copy())
    assert w == {"az": 0.0, "el": 0.0, "az_wrap": 0.0}


def test_wasserstein_matches_reference_formula():
    a, b = _random_azel(150, 1), _random_azel(90, 2)
    Ha, Hb = M.azel_histogram(a), M.azel_histogram(b)
    sup = np.linspace(-180, 180, 100)
    expected = scipy.stats.wasserstein_distance(sup, sup, Ha.sum(1), Hb.sum(1))
    assert M.wasserstein_azel(a, b)["az"] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("shift", [10.0, 36.0, 50.0])
def test_wasserstein_of_shifted_set_is_the_shift(shift):
    gt = _random_azel(400, 3, az_range=(-80, 0), el_range=(-40, 20))
    pred = gt + np.array([shift, shift / 2])
    w = M.wasserstein_azel(pred, gt)
    # Within a bin width (3.6 degrees az, 1.8 el), plus the 1% support/bin mismatch of the reference.
    assert abs(w["az"] - shift) < 3.7 + 0.011 * shift
    assert abs(w["el"] - shift / 2) < 1.9 + 0.011 * shift
    # Over half the circle carries no mass on either side (so the median of F - G is 0): the circular distance
    # is then the linear one on 3.6 degree arcs.
    assert w["az_wrap"] == pytest.approx(0.99 * w["az"], rel=1e-9)


def test_wrap_aware_azimuth_at_the_seam():
    rng = np.random.default_rng(5)
    el = rng.uniform(-20, 20, 100)
    for frac in (1.0, 0.5, 0.2):
        n = int(100 * frac)
        gt = np.stack((np.where(np.arange(100) < n, -179.0, 30.0), el), 1)
        pred = np.stack((np.where(np.arange(100) < n, 179.0, 30.0), el), 1)
        w = M.wasserstein_azel(pred, gt)
        # Linear: the moved mass travels across the whole support (bins 0 -> 99, 360 degrees apart).
        assert w["az"] == pytest.approx(360.0 * frac, rel=1e-9)
        assert w["az"] > 358 * frac - 1e-9
        # Circular: the two clusters are in adjacent bins, one 3.6 degree arc apart.
        assert w["az_wrap"] == pytest.approx(3.6 * frac, rel=1e-9)
        assert w["el"] == pytest.approx(0.0, abs=1e-12)


def test_circular_wasserstein_matches_breakpoint_reference():
    rng = np.random.default_rng(6)
    for n in (5, 36, 100):
        for _ in range(20):
            p = rng.random(n) * (rng.random(n) < 0.4)
            q = rng.random(n) * (rng.random(n) < 0.4)
            p[0] += 1e-3
            q[-1] += 1e-3
            assert M.circular_wasserstein(p, q) == pytest.approx(M.circular_wasserstein_reference(p, q), abs=1e-12)


def test_circular_wasserstein_point_masses_shorter_arc():
    n = 100
    for i, j in [(0, 1), (0, 99), (10, 60), (10, 70), (25, 90)]:
        p, q = np.zeros(n), np.zeros(n)
        p[i], q[j] = 1, 1
        k = abs(i - j)
        assert M.circular_wasserstein(p, q) == pytest.approx(3.6 * min(k, n - k), abs=1e-12)


def test_circular_wasserstein_equals_best_cyclic_matching():
    """Equal-count empirical sets on a circle: the optimal plan is a cyclic shift of the sorted order."""
    rng = np.random.default_rng(7)
    n_bins, step = 100, 3.6
    for _ in range(20):
        m = 7
        a, b = np.sort(rng.integers(0, n_bins, m)), np.sort(rng.integers(0, n_bins, m))
        p, q = np.bincount(a, minlength=n_bins), np.bincount(b, minlength=n_bins)
        best = np.inf
        for s in range(m):
            gap = np.abs(a - np.roll(b, s)) * step
            best = min(best, np.minimum(gap, 360.0 - gap).sum() / m)
        assert M.circular_wasserstein(p, q) == pytest.approx(best, abs=1e-9)


def test_wrap_never_exceeds_linear():
    for seed in range(10):
        w = M.wasserstein_azel(_random_azel(80, seed), _random_azel(60, seed + 100))
        assert w["az_wrap"] <= 0.99 * w["az"] + 1e-9


# ----------------------------------------------------------------------------------------------------------------
# Mask IoU
# ----------------------------------------------------------------------------------------------------------------
def test_soft_and_hard_iou_known_values():
    pred = np.array([[1.0, 0.5], [0.0, 0.0]])
    gt = np.array([[1.0, 1.0], [0.0, 0.0]])
    # soft: intersection 1 + 0.5, union (1 + 1 - 1) + (0.5 + 1 - 0.5) = 2
    assert M.soft_iou_per_image(pred[None], gt[None])[0] == pytest.approx(0.75)
    # hard: pred > 0.5 keeps one pixel of the two
    assert M.hard_iou_per_image(pred[None], gt[None])[0] == pytest.approx(0.5)
    pred2 = np.array([[0.2, 0.0, 0.0], [0.0, 0.0, 0.8]])
    gt2 = np.array([[1, 0, 0], [0, 0, 1]], dtype=bool)
    # soft: (0.2 + 0.8) / (1 + 1) = 0.5; hard: {(1,2)} / {(0,0), (1,2)} = 0.5
    r = M.mask_iou([pred, pred2], [gt, gt2])
    assert r == {"soft": pytest.approx((0.75 + 0.5) / 2), "hard": pytest.approx(0.5), "n": 2}


def test_iou_identical_disjoint_and_empty():
    m = np.zeros((4, 5))
    m[1:3, 1:4] = 1
    assert M.soft_iou_per_image(m[None], m[None])[0] == 1.0
    assert M.soft_iou_per_image((1 - m)[None], m[None])[0] == 0.0
    assert M.mask_iou(np.zeros((1, 3, 3)), np.zeros((1, 3, 3))) == {"soft": 1.0, "hard": 1.0, "n": 1}


def test_iou_uint8_gt_and_torch_pred():
    gt = np.array([[255, 0], [200, 100]], dtype=np.uint8)  # object where > 127
    pred = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    assert M.soft_iou_per_image([pred], [gt])[0] == 1.0


def test_iou_bad_input():
    with pytest.raises(ValueError, match="differs"):
        M.mask_iou(np.zeros((1, 3, 3)), np.zeros((1, 3, 4)))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        M.mask_iou(np.full((1, 2, 2), 2.0), np.zeros((1, 2, 2)))
    with pytest.raises(ValueError, match="ground-truth"):
        M.mask_iou(np.zeros((2, 2, 2)), np.zeros((1, 2, 2)))


# ----------------------------------------------------------------------------------------------------------------
# Shape error
# ----------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=3)  # 642 vertices, radius 1
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_sample_surface_uniform_and_deterministic():
    box = trimesh.creation.box(extents=(1.0, 2.0, 4.0))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    p = M.sample_surface(v, f, 20000, seed=3)
    np.testing.assert_array_equal(p, M.sample_surface(v, f, 20000, seed=3))
    # Every sample lies on the surface; the share on the two 2 x 4 faces (|x| = 0.5) is their area share 16 / 28.
    assert M.point_mesh_distance(p, v, f).max() < 1e-12
    share = np.mean(np.isclose(np.abs(p[:, 0]), 0.5))
    assert share == pytest.approx(16 / 28, abs=0.015)


def test_point_mesh_distance_fast_equals_reference_and_trimesh(sphere):
    # A non-convex mesh (a torus) and query points near, inside and far away.
    tor = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3, major_sections=24, minor_sections=12)
    rng = np.random.default_rng(8)
    pts = np.concatenate((rng.normal(size=(300, 3)) * 0.7, rng.normal(size=(100, 3)) * 5.0,
                          M.sample_surface(tor.vertices, tor.faces, 200, 1) + rng.normal(size=(200, 3)) * 0.02))
    for v, f in [(np.asarray(tor.vertices), np.asarray(tor.faces)), sphere]:
        fast = M.point_mesh_distance(pts, v, f)
        ref = M.point_mesh_distance_reference(pts, v, f)
        _, tm, _ = trimesh.proximity.closest_point(trimesh.Trimesh(v, f, process=False), pts)
        np.testing.assert_allclose(fast, ref, atol=1e-12)
        np.testing.assert_allclose(fast, tm, atol=1e-9)


def test_point_triangle_distance_regions():
    tri = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    pts = np.array([[0.2, 0.2, 0.5],     # above the face: plane distance
                    [-1.0, -1.0, 0.0],   # beyond vertex a
                    [0.5, -2.0, 0.0],    # beyond edge ab
                    [1.0, 1.0, 1.0]])    # beyond edge bc: distance to (0.5, 0.5, 0)
    d = np.linalg.norm(pts - closest_points_on_triangles(pts, np.broadcast_to(tri, (4, 3, 3))), axis=-1)
    np.testing.assert_allclose(d, [0.5, math.sqrt(2), 2.0, math.sqrt(0.5 + 1)], atol=1e-12)
    # A degenerate (zero-area) face falls back to its segments.
    flat = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    assert np.linalg.norm(closest_points_on_triangles(np.array([1.0, 1.0, 0.0]), flat) - (1.0, 1.0, 0.0)) == pytest.approx(1.0)
    # collinear corners in any order: the closest point is on the segment they span
    folded = np.array([[0.0, 0, 0], [2, 0, 0], [1, 0, 0]])
    np.testing.assert_allclose(closest_points_on_triangles(np.array([3.0, 1.0, 0.0]), folded), [2.0, 0.0, 0.0])


def test_shape_error_identical_is_zero(sphere):
    v, f = sphere
    assert M.shape_error(v, f, v, f) < 1e-12


def test_shape_error_scaled_sphere(sphere):
    v, f = sphere
    e = M.shape_error(v, f, 1.1 * v, f)
    # Radial gap 0.1 (less near face centres of the polyhedra, by the inradius ratio ~0.99), extent of b 2.2.
    assert e == pytest.approx(0.1 / 2.2, rel=0.015)
    assert M.shape_error(v, f, 1.1 * v, f, extent=1.0) == pytest.approx(0.1, rel=0.015)
    # Torch input is accepted.
    assert M.shape_error(torch.as_tensor(v), torch.as_tensor(f), 1.1 * v, f) == pytest.approx(e)


def test_shape_error_translated_sphere_grows_with_offset(sphere):
    v, f = sphere
    errs = [M.shape_error(v + [d, 0, 0], f, v, f, n_samples=1000) for d in (0.0, 0.05, 0.2, 0.5)]
    assert errs[0] < 1e-12 and errs[1] < errs[2] < errs[3]
    # A small shift d moves the surface normally by d |cos theta|, mean d / 2 over the sphere.
    assert errs[1] == pytest.approx(0.05 / 2 / 2.0, rel=0.1)


def test_shape_error_bad_mesh():
    with pytest.raises(ValueError, match="mesh b"):
        M.shape_error(np.eye(3), np.array([[0, 1, 2]]), np.eye(3), np.array([[0, 1, 5]]))


# ----------------------------------------------------------------------------------------------------------------
# evaluate_cameras
# ----------------------------------------------------------------------------------------------------------------
def _cams(R: np.ndarray, prefix="i") -> dict[str, PixelCamera]:
    return {f"{prefix}{k:03d}": PixelCamera(R[k], 100.0, np.array([50.0, 40.0])) for k in range(len(R))}


def test_evaluate_cameras_identical_and_missing():
    R = _random_R(60, 9)
    gt = _cams(R)
    pred = {k: v for k, v in list(gt.items())[:50]}
    pred["extra"] = gt["i000"]
    r = M.evaluate_cameras(pred, gt)
    assert r["n"] == 50 and r["missing"] == 10 and r["extra"] == 1
    assert r["rotation_mean"] < 1e-5 and r["rotation_median"] < 1e-5
    assert r["entropy_pred"] == r["entropy_gt"] == pytest.approx(math.log(50), abs=0.1)
    assert r["w_az"] == r["w_el"] == r["w_az_wrap"] == 0.0


def test_evaluate_cameras_perturbed():
    R = _random_R(40, 10)
    gt = _cams(R)
    Rd = _rot((0.0, 1.0, 0.0), 30.0)
    pred = {k: PixelCamera(Rd @ c.R, c.s, c.t) for k, c in gt.items()}
    r = M.evaluate_cameras(pred, gt)
    assert r["rotation_mean"] == pytest.approx(30.0, abs=1e-6)
    assert r["rotation_median"] == pytest.approx(30.0, abs=1e-6)
    assert r["w_az"] > 0


def test_evaluate_cameras_disjoint():
    r = M.evaluate_cameras(_cams(_random_R(3), "a"), _cams(_random_R(4), "b"))
    assert r["n"] == 0 and r["missing"] == 4 and r["extra"] == 3 and r["rotation_mean"] is None


def test_edge_stretch_ignores_the_mesh_scale_and_finds_a_spike():
    from deformable.template import icosphere
    from fitter.results.metrics import edge_stretch

    v, f = icosphere(2)
    assert np.allclose(edge_stretch(2.5 * v, f, v), 1.0)
    spiked = v.copy()
    spiked[0] *= 3.0                       # one vertex drawn out to three times the radius
    r = edge_stretch(spiked, f, v)
    assert r.max() > 5.0 and np.median(r) == pytest.approx(1.0)
    degree = len(np.unique(f[(f == 0).any(1)])) - 1
    assert (r > 3).sum() == degree                      # the spike's own edges, and no other


def test_read_run_edge_stretch_reads_each_instance_mesh_against_the_fitted_template(tmp_path):
    from deformable.io import save_obj
    from deformable.template import icosphere
    from fitter.results.metrics import edge_stretch
    from fitter.results.outputs import read_run_edge_stretch

    v, f = icosphere(2)
    assert read_run_edge_stretch(tmp_path, ["a"]) == {}                # no meshes written
    (tmp_path / "model").mkdir()
    (tmp_path / "instances").mkdir()
    save_obj(tmp_path / "model" / "template.obj", v, f)
    spiked = 1.5 * v
    spiked[0] *= 3.0
    save_obj(tmp_path / "instances" / "a.obj", spiked, f)
    got = read_run_edge_stretch(tmp_path, ["a", "missing"])
    assert list(got) == ["a"]
    assert np.allclose(got["a"], edge_stretch(spiked, f, v), atol=1e-5)   # the OBJ's printed precision
