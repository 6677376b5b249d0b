"""Evaluation metrics against ground truth: rotation error, viewpoint distribution, mask IoU, shape error
(docs/conventions.md#metrics).

Everything here is a pure function over arrays (numpy, or torch where the input is torch); loading a run,
rendering and aggregating over a collection live in :mod:`fitter.results.evaluate`.

Viewpoint-distribution binning (recorded explicitly: results depend on it)
---------------------------------------------------------------------
Cameras are mapped to viewing-sphere coordinates with :func:`deformable.cameras.viewpoint_azel`,
then normalised to ``u = az / 180`` and ``v = el / 90``. The joint histogram is
``numpy.histogram2d(u, v, bins=100, range=[[-1.0001, 1.0001]] * 2, density=True)``: row ``i`` is an azimuth bin
(about 3.6 degrees), column ``j`` an elevation bin (about 1.8 degrees). The azimuth marginal sums over
columns, the elevation marginal over rows.

* Entropy: ``-sum_b p_b ln p_b`` (nats) of that histogram normalised to sum 1 (the reference code does not
  compute it; this is the reading that matches the paper's Table 2; ground-truth CUB is about 7.44 nats).
* Wasserstein, as the reference: ``scipy.stats.wasserstein_distance`` between the marginals' masses placed on
  the endpoint-inclusive supports ``linspace(-180, 180, 100)`` (azimuth) and ``linspace(-90, 90, 100)``
  (elevation), in degrees. Azimuth wrap-around is not handled there.
* Wrap-aware azimuth distance (ours): W1 on the circle of circumference 360 degrees with the 100 azimuth bins
  as 100 equal arcs of 3.6 degrees. For 1-D circular distributions
  ``W1 = min_c integral |F(x) - G(x) - c| dx`` (F, G the CDFs from any cut point), and the minimising ``c``
  is a median of ``F - G`` over the circle. On the bin grid the integral is ``3.6 * sum_i |F_i - G_i - c|``.
  Because it uses 3.6 degree arcs where the reference support is spaced 360 / 99 degrees,
  ``az_wrap <= 0.99 * az`` always, with equality up to that factor when no mass needs to cross +-180.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
import scipy.stats
import torch
from scipy.spatial import cKDTree

from deformable.cameras import PixelCamera, matrix_to_quat, rotation_error_deg, viewpoint_azel
from deformable.laplacian import unique_edges
from deformable.template import closest_points_on_triangles
from deformable.template import sample_surface as _sample_surface

__all__ = [
    "HIST_BINS",
    "HIST_RANGE",
    "rotation_errors",
    "summarize_errors",
    "azel_from_rotations",
    "azel_histogram",
    "histogram_entropy",
    "viewpoint_entropy",
    "circular_wasserstein",
    "circular_wasserstein_reference",
    "wasserstein_azel",
    "soft_iou_per_image",
    "hard_iou_per_image",
    "mask_iou",
    "sample_surface",
    "point_mesh_distance",
    "point_mesh_distance_reference",
    "shape_error",
    "edge_stretch",
    "evaluate_cameras",
]

HIST_BINS = 100
HIST_RANGE = 1.0001  # the reference's histogram2d range, [-1.0001, 1.0001]^2 in (u, v) = (az / 180, el / 90)


# ----------------------------------------------------------------------------------------------------------------
# Rotations
# ----------------------------------------------------------------------------------------------------------------
def rotation_errors(R_pred, R_gt):
    """Geodesic angle between predicted and ground-truth rotations, no symmetry handling (as the reference).

    Computed in float64 through quaternions, so the q / -q double cover is handled and identical rotations give
    exactly 0 (the reference clamps ``|w| <= 1 - 1e-6``, which floors its errors at about 0.16 degrees).

    Args:
        R_pred: (N, 3, 3) rotation matrices, numpy or torch.
        R_gt: (N, 3, 3) rotation matrices.
    Returns:
        (N,) degrees in [0, 180]: a float64 numpy array for numpy input, or a torch tensor of R_pred's dtype and
        device for torch input.
    """
    is_torch = isinstance(R_pred, torch.Tensor)
    device = R_pred.device if is_torch else None
    out_dtype = R_pred.dtype if is_torch and R_pred.is_floating_point() else torch.float64
    a = torch.as_tensor(R_pred, dtype=torch.float64, device=device)
    b = torch.as_tensor(R_gt, dtype=torch.float64, device=device)
    if a.dim() != 3 or a.shape[1:] != (3, 3) or a.shape != b.shape:
        raise ValueError(f"rotation_errors expects two (N, 3, 3) arrays, got {tuple(a.shape)} and {tuple(b.shape)}")
    if a.shape[0] == 0:
        err = a.new_zeros(0)
    else:
        err = rotation_error_deg(matrix_to_quat(a), matrix_to_quat(b))
    return err.to(out_dtype) if is_torch else err.cpu().numpy()


def summarize_errors(errors) -> dict:
    """Mean, median and count of a set of per-instance errors.

    Args:
        errors: (N,) numpy or torch.
    Returns:
        ``{"mean": float, "median": float, "n": int}``; mean and median are None when N = 0.
    """
    e = np.asarray(errors.detach().cpu() if isinstance(errors, torch.Tensor) else errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        return {"mean": None, "median": None, "n": 0}
    return {"mean": float(e.mean()), "median": float(np.median(e)), "n": int(e.size)}


def azel_from_rotations(R) -> np.ndarray:
    """Viewing-sphere coordinates of camera rotations (docs/conventions.md#viewing-sphere), for the distribution metrics.

    Args:
        R: (N, 3, 3) rotation matrices, numpy or torch.
    Returns:
        (N, 2) float64 degrees: azimuth in [-180, 180], elevation in [-90, 90].
    """
    R = torch.as_tensor(R.detach().cpu() if isinstance(R, torch.Tensor) else R, dtype=torch.float64)
    if R.dim() != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"azel_from_rotations expects (N, 3, 3) rotations, got {tuple(R.shape)}")
    if R.shape[0] == 0:
        return np.zeros((0, 2))
    return viewpoint_azel(matrix_to_quat(R)).numpy()


# ----------------------------------------------------------------------------------------------------------------
# Viewpoint distribution: histogram, entropy, Wasserstein
# ----------------------------------------------------------------------------------------------------------------
def _as_azel(azel_deg, name: str) -> np.ndarray:
    a = np.asarray(azel_deg.detach().cpu() if isinstance(azel_deg, torch.Tensor) else azel_deg, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must be (N, 2) (azimuth, elevation) degrees, got shape {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{name} is empty: a viewpoint distribution needs at least one camera")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite entries")
    return a


def azel_histogram(azel_deg, bins: int = HIST_BINS) -> np.ndarray:
    """The reference's joint azimuth-elevation histogram (see the module docstring for the binning).

    ``numpy.histogram2d(az / 180, el / 90, bins=bins, range=[[-1.0001, 1.0001]] * 2, density=True)``.

    Args:
        azel_deg: (N, 2) degrees (azimuth in [-180, 180], elevation in [-90, 90]), N >= 1.
        bins: bins per axis (100 in the reference).
    Returns:
        (bins, bins) float64 density; axis 0 is azimuth, axis 1 elevation.
    """
    a = _as_azel(azel_deg, "azel_deg")
    H, _, _ = np.histogram2d(a[:, 0] / 180.0, a[:, 1] / 90.0, bins=bins,
                             range=[[-HIST_RANGE, HIST_RANGE], [-HIST_RANGE, HIST_RANGE]], density=True)
    return H


def histogram_entropy(H) -> float:
    """Shannon entropy (nats) of a histogram normalised to sum 1, ``-sum_b p_b ln p_b`` with ``0 ln 0 = 0``.

    Args:
        H: (...) non-negative counts or densities over equal-size bins, not all zero.
    Returns:
        float in [0, ln(#bins)].
    """
    p = np.asarray(H, dtype=np.float64).reshape(-1)
    total = p.sum()
    if not total > 0 or np.any(p < 0):
        raise ValueError("histogram_entropy needs non-negative bins with a positive total")
    p = p[p > 0] / total
    return float(-(p * np.log(p)).sum())


def viewpoint_entropy(azel_deg, bins: int = HIST_BINS) -> float:
    """Entropy (nats) of the ``bins x bins`` joint azimuth-elevation histogram (ground-truth CUB: about 7.44).

    Args:
        azel_deg: (N, 2) degrees, N >= 1.
    Returns:
        float, at most ``min(ln N, 2 ln bins)``.
    """
    return histogram_entropy(azel_histogram(azel_deg, bins))


def circular_wasserstein(p, q, period: float = 360.0) -> float:
    """W1 between two distributions on a circle discretised into equal arcs.

    Mass ``p[i]`` sits at ``i * period / n``; the distance is ``min_c sum_i |F_i - G_i - c| * period / n`` with
    F, G the cumulative sums, minimised by the median of ``F - G``.

    Args:
        p, q: (n,) non-negative weights (normalised here), both with positive totals.
        period: circumference (360 degrees for azimuth).
    Returns:
        float in [0, period / 2].
    """
    p, q = _normalised_pair(p, q)
    d = np.cumsum(p) - np.cumsum(q)
    return float(np.abs(d - np.median(d)).sum() * period / p.size)


def circular_wasserstein_reference(p, q, period: float = 360.0) -> float:
    """Slow reference for :func:`circular_wasserstein`: the objective is convex and piecewise linear in ``c``, so its
    minimum is at one of the breakpoints ``c = F_j - G_j``; evaluate them all (O(n^2))."""
    p, q = _normalised_pair(p, q)
    d = np.cumsum(p) - np.cumsum(q)
    costs = np.abs(d[None, :] - d[:, None]).sum(axis=1)
    return float(costs.min() * period / p.size)


def _normalised_pair(p, q) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(p, dtype=np.float64).reshape(-1)
    q = np.asarray(q, dtype=np.float64).reshape(-1)
    if p.shape != q.shape:
        raise ValueError(f"weights must have the same number of bins, got {p.size} and {q.size}")
    if np.any(p < 0) or np.any(q < 0) or not p.sum() > 0 or not q.sum() > 0:
        raise ValueError("weights must be non-negative with positive totals")
    return p / p.sum(), q / q.sum()


def wasserstein_azel(azel_pred, azel_gt, bins: int = HIST_BINS) -> dict:
    """1-D Wasserstein distances between the azimuth and elevation marginals, in degrees.

    Args:
        azel_pred: (N, 2) degrees, N >= 1.
        azel_gt: (M, 2) degrees, M >= 1.
        bins: histogram bins per axis.
    Returns:
        ``{"az": float, "el": float, "az_wrap": float}``: ``az`` and ``el`` exactly as the reference
        (``scipy.stats.wasserstein_distance`` on the endpoint-inclusive supports ``linspace(-180, 180, bins)`` and
        ``linspace(-90, 90, bins)``, no wrap-around); ``az_wrap`` the circular W1 of the azimuth marginals
        (module docstring).
    """
    Hp = azel_histogram(azel_pred, bins)
    Hg = azel_histogram(azel_gt, bins)
    az_support = np.linspace(-180.0, 180.0, bins)
    el_support = np.linspace(-90.0, 90.0, bins)
    az_p, az_g = Hp.sum(axis=1), Hg.sum(axis=1)
    el_p, el_g = Hp.sum(axis=0), Hg.sum(axis=0)
    return {
        "az": float(scipy.stats.wasserstein_distance(az_support, az_support, az_p, az_g)),
        "el": float(scipy.stats.wasserstein_distance(el_support, el_support, el_p, el_g)),
        "az_wrap": circular_wasserstein(az_p, az_g, 360.0),
    }


# ----------------------------------------------------------------------------------------------------------------
# Masks
# ----------------------------------------------------------------------------------------------------------------
def _mask_float(m, name: str) -> np.ndarray:
    """A mask as float64 in [0, 1]: bool and float are taken as is, integers as object where > 127."""
    a = np.asarray(m.detach().cpu() if isinstance(m, torch.Tensor) else m)
    if a.dtype == bool:
        return a.astype(np.float64)
    if np.issubdtype(a.dtype, np.integer):
        return (a > 127).astype(np.float64)
    a = a.astype(np.float64)
    if a.size and (np.nanmin(a) < -1e-6 or np.nanmax(a) > 1 + 1e-6 or not np.all(np.isfinite(a))):
        raise ValueError(f"{name} must lie in [0, 1] (got range [{np.nanmin(a)}, {np.nanmax(a)}])")
    return a


def _mask_pairs(pred_alpha, gt_mask) -> list[tuple[np.ndarray, np.ndarray]]:
    preds = list(pred_alpha) if not (hasattr(pred_alpha, "ndim") and pred_alpha.ndim == 2) else [pred_alpha]
    gts = list(gt_mask) if not (hasattr(gt_mask, "ndim") and gt_mask.ndim == 2) else [gt_mask]
    if len(preds) != len(gts):
        raise ValueError(f"{len(preds)} predicted masks but {len(gts)} ground-truth masks")
    pairs = []
    for i, (p, g) in enumerate(zip(preds, gts)):
        p, g = _mask_float(p, f"pred_alpha[{i}]"), _mask_float(g, f"gt_mask[{i}]")
        if p.shape != g.shape or p.ndim != 2:
            raise ValueError(f"mask {i}: predicted shape {p.shape} differs from ground truth {g.shape} (need (H, W))")
        pairs.append((p, g))
    return pairs


def soft_iou_per_image(pred_alpha, gt_mask) -> np.ndarray:
    """Per-image soft IoU ``sum(S * Sh) / sum(S + Sh - S * Sh)`` as the reference evaluates it, no thresholding.

    Args:
        pred_alpha: (N, H, W) array, or a list of N (H_i, W_i) arrays, rendered alpha Sh in [0, 1].
        gt_mask: same layout, ground truth S (bool, float in [0, 1], or uint8 with object > 127).
    Returns:
        (N,) float64; 1 where both masks are empty.
    """
    out = []
    for p, g in _mask_pairs(pred_alpha, gt_mask):
        inter = (p * g).sum()
        union = (p + g - p * g).sum()
        out.append(inter / union if union > 0 else 1.0)
    return np.asarray(out, dtype=np.float64)


def hard_iou_per_image(pred_alpha, gt_mask, threshold: float = 0.5) -> np.ndarray:
    """Per-image IoU of the masks thresholded at ``threshold`` (object where ``value > threshold``).

    Args: as :func:`soft_iou_per_image`.
    Returns:
        (N,) float64; 1 where both thresholded masks are empty.
    """
    out = []
    for p, g in _mask_pairs(pred_alpha, gt_mask):
        a, b = p > threshold, g > threshold
        union = np.logical_or(a, b).sum()
        out.append(np.logical_and(a, b).sum() / union if union > 0 else 1.0)
    return np.asarray(out, dtype=np.float64)


def mask_iou(pred_alpha, gt_mask, threshold: float = 0.5) -> dict:
    """Mean soft IoU (the paper's metric) and mean thresholded IoU over images.

    Args: as :func:`soft_iou_per_image`.
    Returns:
        ``{"soft": float, "hard": float, "n": int}`` (soft and hard None when N = 0).
    """
    soft = soft_iou_per_image(pred_alpha, gt_mask)
    hard = hard_iou_per_image(pred_alpha, gt_mask, threshold)
    if soft.size == 0:
        return {"soft": None, "hard": None, "n": 0}
    return {"soft": float(soft.mean()), "hard": float(hard.mean()), "n": int(soft.size)}


# ----------------------------------------------------------------------------------------------------------------
# Shapes: symmetric mean surface distance
# ----------------------------------------------------------------------------------------------------------------
def _mesh_arrays(verts, faces, name: str) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(verts.detach().cpu() if isinstance(verts, torch.Tensor) else verts, dtype=np.float64)
    f = np.asarray(faces.detach().cpu() if isinstance(faces, torch.Tensor) else faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"{name}: need (V, 3) vertices and (F >= 1, 3) faces, got {v.shape} and {f.shape}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"{name}: face indices out of range [0, {len(v)})")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: non-finite vertices")
    return v, f


def sample_surface(verts, faces, n: int, seed: int = 0) -> np.ndarray:
    """Points uniformly distributed over a triangle mesh's area (deterministic given ``seed``):
    :func:`deformable.template.sample_surface` of a checked mesh.

    Args:
        verts: (V, 3), faces: (F, 3).
        n: number of samples.
    Returns:
        (n, 3) float64.
    """
    v, f = _mesh_arrays(verts, faces, "mesh")
    return _sample_surface(v, f, n, np.random.default_rng(seed))[0]


def point_mesh_distance_reference(points, verts, faces, chunk: int = 256) -> np.ndarray:
    """Slow reference: distance from each point to every triangle, minimum over triangles.

    Args:
        points: (P, 3); verts: (V, 3); faces: (F, 3).
    Returns:
        (P,) float64 distances to the surface.
    """
    v, f = _mesh_arrays(verts, faces, "mesh")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tri = v[f]
    out = np.empty(len(pts))
    for i in range(0, len(pts), chunk):
        p = pts[i:i + chunk, None, :]
        out[i:i + chunk] = np.linalg.norm(p - closest_points_on_triangles(p, tri[None]), axis=-1).min(axis=1)
    return out


@dataclass(frozen=True)
class _Triangles:
    """Per-face constants of the point-to-triangle distance, computed once per mesh.

    For ``ap = p - a``: barycentrics ``w1 = ap . g1``, ``w2 = ap . g2``, plane distance ``|ap . n_hat|``; the edges
    start at ``e0`` with directions ``ed`` and squared lengths ``el``.
    """

    a: np.ndarray  # (F, 3)
    ok: np.ndarray  # (F,) non-degenerate
    g1: np.ndarray  # (F, 3)
    g2: np.ndarray  # (F, 3)
    n_hat: np.ndarray  # (F, 3)
    e0: np.ndarray  # (F, 3 edges, 3)
    ed: np.ndarray  # (F, 3 edges, 3)
    el: np.ndarray  # (F, 3 edges)

    @staticmethod
    def of(tri: np.ndarray) -> "_Triangles":
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        ab, ac = b - a, c - a
        n = np.cross(ab, ac)
        nn = np.einsum("fi,fi->f", n, n)
        ok = nn > 1e-300
        safe = np.where(ok, nn, 1.0)[:, None]
        ed = np.stack((ab, c - b, a - c), axis=1)
        return _Triangles(a=a, ok=ok, g1=np.cross(ac, n) / safe, g2=np.cross(n, ab) / safe, n_hat=n / np.sqrt(safe),
                          e0=tri, ed=ed, el=np.maximum(np.einsum("fei,fei->fe", ed, ed), 1e-300))

    def distance(self, p: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """(P, 3) points, (P, k) face indices -> (P, k) exact distances."""
        ap = p[:, None, :] - self.a[idx]
        w1 = np.einsum("pki,pki->pk", ap, self.g1[idx])
        w2 = np.einsum("pki,pki->pk", ap, self.g2[idx])
        inside = self.ok[idx] & (w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)
        plane = np.abs(np.einsum("pki,pki->pk", ap, self.n_hat[idx]))
        ed = self.ed[idx]
        q = p[:, None, None, :] - self.e0[idx]
        t = np.clip(np.einsum("pkei,pkei->pke", q, ed) / self.el[idx], 0.0, 1.0)
        e = q - t[..., None] * ed
        edges = np.sqrt(np.einsum("pkei,pkei->pke", e, e).min(axis=-1))
        return np.where(inside, np.minimum(plane, edges), edges)


def point_mesh_distance(points, verts, faces, k: int = 16) -> np.ndarray:
    """Exact distance from points to a triangle mesh's surface, accelerated with a KD-tree over face centroids.

    The exact distance to the ``k`` faces with the nearest centroids is an upper bound ``d``. Every point of a
    face lies within ``rho`` (the largest centroid-to-vertex distance) of its centroid, so a closer face has its
    centroid within ``d + rho``: when the k-th centroid is farther than that, the k candidates hold the answer;
    otherwise every face with its centroid in that ball is checked. The result equals
    :func:`point_mesh_distance_reference`.

    Args:
        points: (P, 3); verts: (V, 3); faces: (F, 3).
        k: candidate faces per point in the first pass.
    Returns:
        (P,) float64 distances.
    """
    v, f = _mesh_arrays(verts, faces, "mesh")
    pts = np.asarray(points.detach().cpu() if isinstance(points, torch.Tensor) else points, dtype=np.float64)
    pts = pts.reshape(-1, 3)
    tri = v[f]
    table = _Triangles.of(tri)
    cent = tri.mean(axis=1)
    rho = np.sqrt(((tri - cent[:, None]) ** 2).sum(-1)).max()
    tree = cKDTree(cent)
    k = min(k, len(f))
    r, idx = tree.query(pts, k=k)
    r, idx = r.reshape(len(pts), k), idx.reshape(len(pts), k)
    d = np.empty(len(pts))
    for s in range(0, len(pts), 4096):
        d[s:s + 4096] = table.distance(pts[s:s + 4096], idx[s:s + 4096]).min(axis=1)
    unsure = np.flatnonzero(d > r[:, -1] - rho)
    if unsure.size:
        balls = tree.query_ball_point(pts[unsure], d[unsure] * (1 + 1e-12) + rho)
        sizes = np.array([len(b) for b in balls])
        order = np.argsort(sizes)
        for s in range(0, len(order), 256):
            sel = order[s:s + 256]
            width = max(1, sizes[sel].max())
            # Pad each ball with its own first face; repeats do not change the minimum.
            cand = np.array([b + [b[0]] * (width - len(b)) for b in (balls[i] for i in sel)], dtype=np.int64)
            d[unsure[sel]] = np.minimum(d[unsure[sel]], table.distance(pts[unsure[sel]], cand).min(axis=1))
    return d


def shape_error(verts_a, faces_a, verts_b, faces_b, n_samples: int = 4000, seed: int = 0,
                extent: float | None = None) -> float:
    """Symmetric mean surface distance between two meshes, in units of an extent.

    ``0.5 * (mean_{x ~ A} d(x, B) + mean_{y ~ B} d(y, A))`` with ``n_samples`` area-uniform samples on each
    surface and exact point-to-surface distances, divided by ``extent``.

    Args:
        verts_a, faces_a: (Va, 3), (Fa, 3) the fitted mesh.
        verts_b, faces_b: (Vb, 3), (Fb, 3) the ground-truth mesh.
        n_samples: samples per surface.
        seed: sampling seed (the same seed gives the same value).
        extent: length unit; default the largest axis-aligned extent of mesh b.
    Returns:
        float >= 0.
    """
    va, fa = _mesh_arrays(verts_a, faces_a, "mesh a")
    vb, fb = _mesh_arrays(verts_b, faces_b, "mesh b")
    if extent is None:
        extent = float((vb[np.unique(fb)].max(axis=0) - vb[np.unique(fb)].min(axis=0)).max())
    if not extent > 0:
        raise ValueError(f"extent must be positive, got {extent}")
    pa = sample_surface(va, fa, n_samples, seed)
    pb = sample_surface(vb, fb, n_samples, seed + 1)
    d_ab = point_mesh_distance(pa, vb, fb).mean()
    d_ba = point_mesh_distance(pb, va, fa).mean()
    return float(0.5 * (d_ab + d_ba) / extent)


def edge_stretch(verts, faces, rest_verts) -> np.ndarray:
    """How far a mesh's edges are drawn out from a rest mesh of the same topology: each unique edge's length over
    its rest length, divided by the median of those ratios (so the mesh's own scale drops out). A spike, a few
    vertices drawn far out to cover a thin part of an outline, shows as a few ratios of several; a smooth
    deformation of the rest shape keeps them near 1.

    Args:
        verts: (V, 3) the mesh; faces: (F, 3); rest_verts: (V, 3) the rest mesh (e.g. a fit's template).
    Returns:
        (E,) float64 ratios.
    """
    v, r = np.asarray(verts, dtype=np.float64), np.asarray(rest_verts, dtype=np.float64)
    e = unique_edges(np.asarray(faces))
    ratio = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1) / np.maximum(
        np.linalg.norm(r[e[:, 0]] - r[e[:, 1]], axis=1), 1e-12)
    return ratio / np.median(ratio)


# ----------------------------------------------------------------------------------------------------------------
# Camera metrics bundled
# ----------------------------------------------------------------------------------------------------------------
def evaluate_cameras(pred: Mapping[str, PixelCamera], gt: Mapping[str, PixelCamera], frame=None) -> dict:
    """All camera metrics (docs/conventions.md#metrics) over the instances present in both ``pred`` and ``gt``.

    The distribution metrics (entropies, Wasserstein) use the same common instances for both sides, so the
    entropy of the prediction and of the ground truth are comparable.

    Args:
        pred: id -> fitted camera.
        gt: id -> ground-truth camera, in the same frame as ``pred``.
        frame: the :class:`deformable.frame.TemplateFrame` both are in (None: cmfit's own). Rotation errors do
            not depend on it; azimuth and elevation are taken in cmfit's frame (z up).
    Returns:
        dict with ``n`` (common instances), ``missing`` (ids in gt without a prediction), ``extra`` (predictions
        without ground truth), ``rotation_mean``, ``rotation_median`` (degrees), ``entropy_pred``, ``entropy_gt``
        (nats), ``w_az``, ``w_el``, ``w_az_wrap`` (degrees). Metric values are None when ``n == 0``.
    """
    ids = sorted(set(pred) & set(gt))
    out = {"n": len(ids), "missing": len(set(gt) - set(pred)), "extra": len(set(pred) - set(gt)),
           "rotation_mean": None, "rotation_median": None, "entropy_pred": None, "entropy_gt": None,
           "w_az": None, "w_el": None, "w_az_wrap": None}
    if not ids:
        return out
    Rp = np.stack([np.asarray(pred[i].R, dtype=np.float64) for i in ids])
    Rg = np.stack([np.asarray(gt[i].R, dtype=np.float64) for i in ids])
    summary = summarize_errors(rotation_errors(Rp, Rg))
    if frame is not None:
        Rp, Rg = frame.rotation_from_file(Rp), frame.rotation_from_file(Rg)
    azel_p, azel_g = azel_from_rotations(Rp), azel_from_rotations(Rg)
    w = wasserstein_azel(azel_p, azel_g)
    out.update(rotation_mean=summary["mean"], rotation_median=summary["median"],
               entropy_pred=viewpoint_entropy(azel_p), entropy_gt=viewpoint_entropy(azel_g),
               w_az=w["az"], w_el=w["el"], w_az_wrap=w["az_wrap"])
    return out
