"""The built-in synthetic category: a procedural bird, a symmetric morphable model, textures, cameras, backgrounds.

:func:`make_collection` (``scripts/make_synthetic.py``) writes a folder-layout collection with full ground truth
(the embedded demo, issue 2):

* ``images/<id>.png`` non-square renders on cluttered backgrounds, ``masks/<id>.png`` (255 object / 0),
* ``template.obj`` the undeformed template the fitter starts from; its ``vt`` are the spherical UV map
  (``template.mtl`` / ``template.png``, a neutral grey texture, come with it),
* ``cameras.json`` ground-truth :class:`deformable.cameras.PixelCamera` s of the original images,
* ``splits.json`` (the last ``n_test`` ids are the test split),
* ``gt/<id>.obj`` each instance's mesh (template vertex order and faces, template frame), ``gt/<id>_uv.png`` its
  UV texture (deformable/uv.py layout), ``gt/morphable.npz`` the shape space (mean, basis, coefficients, sphere),
* ``keypoints.json`` 12 template vertices (:func:`keypoint_vertices`, listed in ``meta.json``) projected with
  each instance's camera, visible where not occluded (fitter/keypoints.py format),
* ``meta.json`` the generator settings and per-instance ground truth, ``README.md``, ``contact_sheet.png``.

The pieces: a smooth union of signed-distance primitives (body, head, beak, tail) meshed by marching cubes and
homogenised by :func:`deformable.template.load_template`; a linear shape space of part-size modes and smooth
random fields, symmetric through the template's :class:`deformable.symmetry.Symmetry`; textures painted as
functions of the surface point (affine in a per-instance palette drawn from a low-rank colour space); cameras
from a realistic distribution or real CUB SfM rotations; the soft rasteriser at sigma -> 0 with back faces culled.

Everything lives in the object frame of CMR's SfM (deformable/cameras.py): +X the bird's left, +Y towards the tail,
+Z up, head at -Y, bilateral plane x = 0. All randomness comes from ``numpy.random.SeedSequence(seed)``: the model
(basis, palette) from child ``(0,)``, instance ``i`` from child ``(1, i)``, so instance ``i`` does not depend on ``n``.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, asdict
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import torch
import trimesh

from deformable.cameras import PixelCamera, base_quaternion, quat_from_azelcr, quat_mul, quat_to_matrix

__all__ = [
    "BirdPart",
    "BIRD_PARTS",
    "ellipsoid_sdf",
    "round_cone_sdf",
    "smooth_union",
    "bird_part_distances",
    "bird_sdf",
    "bird_mesh",
    "CameraDistribution",
    "sample_image_size",
    "sample_rotations",
    "read_sfm_rotations",
    "fit_camera_to_image",
    "random_background",
    "SyntheticShapeModel",
    "build_morphable_model",
    "Palette",
    "build_palette",
    "paint_generic",
    "surface_points_of_directions",
    "SyntheticConfig",
    "SyntheticCategory",
    "Instance",
    "build_category",
    "sample_instance",
    "render_instances",
    "affine_paint_basis",
    "smooth_random_fields",
    "bird_part_modes",
    "paint_bird",
    "REGIONS",
    "make_collection",
    "contact_sheet",
]


# ----------------------------------------------------------------------------------------------------------------
# The procedural bird: a smooth union of signed-distance primitives
# ----------------------------------------------------------------------------------------------------------------
def ellipsoid_sdf(p: np.ndarray, centre: Sequence[float], radii: Sequence[float], pitch_deg: float = 0.0) -> np.ndarray:
    """Approximate signed distance to an ellipsoid (Quilez's k0 (k0 - 1) / k1 bound; exact on the surface).

    Args:
        p: (N, 3) points.
        centre: (3,), radii: (3,) semi-axes along x, y, z before the pitch.
        pitch_deg: rotation about +X (positive tips the +Y end up).
    Returns:
        (N,) negative inside.
    """
    q = p - np.asarray(centre, dtype=np.float64)
    if pitch_deg:
        a = math.radians(pitch_deg)
        c, s = math.cos(a), math.sin(a)
        # rotate the point by -pitch into the ellipsoid's own frame
        q = np.stack((q[:, 0], c * q[:, 1] + s * q[:, 2], -s * q[:, 1] + c * q[:, 2]), axis=1)
    r = np.asarray(radii, dtype=np.float64)
    k0 = np.linalg.norm(q / r, axis=1)
    k1 = np.linalg.norm(q / (r * r), axis=1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def round_cone_sdf(p: np.ndarray, a: Sequence[float], b: Sequence[float], ra: float, rb: float) -> np.ndarray:
    """Exact signed distance to a round cone (the convex hull of two spheres, Quilez).

    Args:
        p: (N, 3) points.
        a, b: (3,) sphere centres; ra, rb: their radii.
    Returns:
        (N,) negative inside.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ba = b - a
    l2 = float(ba @ ba)
    rr = ra - rb
    a2 = l2 - rr * rr
    il2 = 1.0 / l2
    pa = p - a
    y = pa @ ba
    z = y - l2
    x2v = pa * l2 - y[:, None] * ba
    x2 = np.einsum("ij,ij->i", x2v, x2v)
    y2 = y * y * l2
    z2 = z * z * l2
    k = math.copysign(1.0, rr) * rr * rr * x2
    out = (np.sqrt(x2 * a2 * il2) + y * rr) * il2 - ra
    cap_b = np.sign(z) * a2 * z2 > k
    cap_a = np.sign(y) * a2 * y2 < k
    out = np.where(cap_b, np.sqrt(x2 + z2) * il2 - rb, out)
    out = np.where(cap_a & ~cap_b, np.sqrt(x2 + y2) * il2 - ra, out)
    return out


def smooth_union(d: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum over the last axis (pairwise, left to right).

    Args:
        d: (N, P) distances to P primitives.
        k: blend radius; 0 gives the plain minimum.
    Returns:
        (N,)
    """
    out = d[:, 0]
    for j in range(1, d.shape[1]):
        b = d[:, j]
        if k <= 0:
            out = np.minimum(out, b)
            continue
        h = np.clip(0.5 + 0.5 * (b - out) / k, 0.0, 1.0)
        out = b * (1 - h) + out * h - k * h * (1 - h)
    return out


@dataclass(frozen=True)
class BirdPart:
    """One primitive of the procedural bird (raw frame, before the template's centring and scaling)."""

    name: str
    kind: str  # "ellipsoid" or "cone"
    params: tuple
    axis_from: tuple = (0.0, 0.0, 0.0)  # for the length modes: the part grows along axis_from -> axis_to
    axis_to: tuple = (0.0, 0.0, 0.0)


# Proportions follow the CUB SfM mean keypoints (beak at y -0.64 z -0.05, crown z 0.27, back z 0.27, belly z -0.36,
# tail tip y 1.33 z 0.27 for a length of 2), with the parts exaggerated so each reads clearly in silhouette: a long
# tapering beak at -Y, a round head above the front of the body, a wide flat tail at +Y tipped slightly up.
BIRD_PARTS: tuple[BirdPart, ...] = (
    BirdPart("body", "ellipsoid", ((0.0, 0.05, -0.05), (0.40, 0.62, 0.35), 4.0),
             (0.0, 0.05, -0.05), (0.0, 0.05, -0.05)),
    BirdPart("head", "ellipsoid", ((0.0, -0.60, 0.14), (0.25, 0.27, 0.25), 0.0),
             (0.0, -0.60, 0.14), (0.0, -0.60, 0.14)),
    BirdPart("beak", "cone", ((0.0, -0.80, 0.08), (0.0, -1.10, 0.02), 0.10, 0.02),
             (0.0, -0.80, 0.075), (0.0, -1.10, 0.02)),
    BirdPart("tail", "ellipsoid", ((0.0, 0.86, 0.13), (0.26, 0.44, 0.09), 9.0),
             (0.0, 0.46, 0.07), (0.0, 1.30, 0.20)),
)
BIRD_BLEND = 0.07


def bird_part_distances(p: np.ndarray, parts: Sequence[BirdPart] = BIRD_PARTS) -> np.ndarray:
    """Signed distances of points to each bird part.

    Args:
        p: (N, 3) points in the raw bird frame.
    Returns:
        (N, P) one column per part, in ``parts`` order.
    """
    cols = []
    for part in parts:
        if part.kind == "ellipsoid":
            centre, radii, pitch = part.params
            cols.append(ellipsoid_sdf(p, centre, radii, pitch))
        elif part.kind == "cone":
            a, b, ra, rb = part.params
            cols.append(round_cone_sdf(p, a, b, ra, rb))
        else:
            raise ValueError(f"unknown part kind {part.kind!r}")
    return np.stack(cols, axis=1)


def bird_sdf(p: np.ndarray, parts: Sequence[BirdPart] = BIRD_PARTS, blend: float = BIRD_BLEND) -> np.ndarray:
    """(N, 3) -> (N,) the bird's implicit field (negative inside), symmetric in x by construction."""
    return smooth_union(bird_part_distances(p, parts), blend)


def bird_mesh(
    resolution: int = 96, parts: Sequence[BirdPart] = BIRD_PARTS, blend: float = BIRD_BLEND,
) -> trimesh.Trimesh:
    """Marching-cubes surface of the procedural bird in its raw frame.

    The grid is symmetric about x = 0, so the mesh is mirror-symmetric up to the marching-cubes triangulation.

    Args:
        resolution: samples along the longest (y) axis.
    Returns:
        a watertight genus-0 ``trimesh.Trimesh`` (outward normals).
    """
    from skimage.measure import marching_cubes

    lo = np.array([-0.7, -1.45, -0.7])
    hi = -lo
    h = (hi[1] - lo[1]) / (resolution - 1)
    n = np.ceil((hi - lo) / h).astype(int) | 1  # odd counts put a sample plane on x = 0
    axes = [h * (np.arange(n[i]) - (n[i] - 1) / 2) for i in range(3)]  # centred on 0: the box is symmetric
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    f = bird_sdf(np.stack((X.ravel(), Y.ravel(), Z.ravel()), axis=1), parts, blend).reshape(X.shape)
    f = np.pad(f, 1, constant_values=1.0)  # closes the surface even if a part touches the box
    verts, faces, _, _ = marching_cubes(f, level=0.0, spacing=(h, h, h))
    verts = verts + np.array([a[0] - h for a in axes])
    mesh = trimesh.Trimesh(verts, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


# ----------------------------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraDistribution:
    """A realistic distribution of weak-perspective pixel cameras and image sizes.

    Grid-style angles (deformable/cameras.py): ``R = R_z(cr) R_x(el) R_y(az) R_base``; ``az`` is uniform over the
    circle, ``el`` is a normal clipped to ``el_clip`` (positive el looks from above), ``cr`` a small normal.
    ``fill`` is the larger of (object width / image width, object height / image height).
    """

    el_mean_deg: float = 15.0
    el_std_deg: float = 20.0
    el_clip_deg: tuple[float, float] = (-60.0, 85.0)
    cr_std_deg: float = 4.0
    fill: tuple[float, float] = (0.4, 0.8)
    width: tuple[int, int] = (220, 320)
    height: tuple[int, int] = (180, 280)
    margin_px: float = 3.0

    def __post_init__(self):
        for name in ("width", "height", "fill", "el_clip_deg"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"CameraDistribution.{name}: need min <= max, got {(lo, hi)}")
        if not (0 < self.fill[0] and self.fill[1] <= 1):
            raise ValueError(f"CameraDistribution.fill must lie in (0, 1], got {self.fill}")
        if min(self.width[0], self.height[0]) <= 2 * self.margin_px + 4:
            raise ValueError(f"CameraDistribution: images of {self.width[0]} x {self.height[0]} px leave no room "
                             f"inside a {self.margin_px} px margin")


def sample_image_size(rng: np.random.Generator, dist: CameraDistribution) -> tuple[int, int]:
    """(H, W) integers, uniform in the distribution's ranges (inclusive)."""
    W = int(rng.integers(dist.width[0], dist.width[1] + 1))
    H = int(rng.integers(dist.height[0], dist.height[1] + 1))
    return H, W


def sample_rotations(
    n: int, rng: np.random.Generator, dist: CameraDistribution = CameraDistribution(),
    sfm_rotations: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Camera rotations in the object frame.

    Args:
        n: how many.
        sfm_rotations: optional (M, 3, 3) real rotations (e.g. CUB SfM) to draw from with replacement instead.
    Returns:
        R (n, 3, 3) float64 and the grid angles (n, 3) degrees (az, el, cr); NaN where drawn from ``sfm_rotations``.
    """
    if sfm_rotations is not None:
        idx = rng.integers(0, len(sfm_rotations), size=n)
        return np.asarray(sfm_rotations, dtype=np.float64)[idx], np.full((n, 3), np.nan)
    az = rng.uniform(0.0, 360.0, size=n)
    el = np.clip(rng.normal(dist.el_mean_deg, dist.el_std_deg, size=n), *dist.el_clip_deg)
    cr = rng.normal(0.0, dist.cr_std_deg, size=n)
    ang = torch.as_tensor(np.deg2rad(np.stack((az, el, cr), axis=1)), dtype=torch.float64)
    q = quat_mul(quat_from_azelcr(ang[:, 0], ang[:, 1], ang[:, 2]), base_quaternion(torch.float64))
    return quat_to_matrix(q).numpy(), np.stack((az, el, cr), axis=1)


def read_sfm_rotations(path: str | Path) -> np.ndarray:
    """Rotations of a CMR/U-CMR SfM annotation file (``sfm_anno[i].rot``; same pixel convention as ours).

    Returns:
        (M, 3, 3) float64 proper rotations.
    Raises:
        ValueError naming the file when it has no usable rotations.
    """
    import scipy.io as sio

    path = Path(path)
    try:
        mat = sio.loadmat(str(path), struct_as_record=False, squeeze_me=True)
    except Exception as e:  # scipy raises several types for a bad file
        raise ValueError(f"{path}: cannot read as a MATLAB SfM annotation file ({e})") from e
    if "sfm_anno" not in mat:
        raise ValueError(f"{path}: no 'sfm_anno' variable (has {sorted(k for k in mat if not k.startswith('__'))})")
    anno = np.atleast_1d(mat["sfm_anno"])
    rots = []
    for a in anno:
        R = np.asarray(getattr(a, "rot", np.full((3, 3), np.nan)), dtype=np.float64)
        if R.shape == (3, 3) and np.all(np.isfinite(R)) and np.allclose(R @ R.T, np.eye(3), atol=1e-4) \
                and np.linalg.det(R) > 0:
            rots.append(R)
    if not rots:
        raise ValueError(f"{path}: no proper 3x3 rotations in sfm_anno[*].rot")
    return np.stack(rots)


def fit_camera_to_image(
    verts: np.ndarray, R: np.ndarray, H: int, W: int, rng: np.random.Generator,
    dist: CameraDistribution = CameraDistribution(),
) -> PixelCamera:
    """Scale and translation that put the projected mesh at a random size and position, fully inside the image.

    Args:
        verts: (V, 3) the instance's mesh; R: (3, 3).
    Returns:
        the pixel camera; its projected bounding box lies at least ``margin_px`` inside the image.
    """
    xy = verts @ R[:2].T
    lo, hi = xy.min(0), xy.max(0)
    ext = np.maximum(hi - lo, 1e-9)
    fill = rng.uniform(*dist.fill)
    s = fill * min(W / ext[0], H / ext[1])
    m = dist.margin_px
    box = s * ext
    free = np.maximum(np.array([W, H], dtype=np.float64) - box - 2 * m, 0.0)
    corner = m + rng.uniform(0.0, 1.0, size=2) * free  # top-left of the projected box
    t = corner - s * lo
    return PixelCamera(np.asarray(R, dtype=np.float64), float(s), t)


# ----------------------------------------------------------------------------------------------------------------
# Cluttered backgrounds
# ----------------------------------------------------------------------------------------------------------------
def random_background(H: int, W: int, rng: np.random.Generator) -> np.ndarray:
    """A cluttered, non-white background: a smooth random colour field with random shapes and stripes.

    Returns:
        (H, W, 3) float32 RGB in [0, 1].
    """
    gh, gw = int(rng.integers(2, 6)), int(rng.integers(2, 6))
    grid = rng.uniform(0.05, 0.85, size=(gh, gw, 3)).astype(np.float32)
    img = cv2.resize(grid, (W, H), interpolation=cv2.INTER_CUBIC)
    for _ in range(int(rng.integers(5, 14))):
        layer = img.copy()
        colour = tuple(float(c) for c in rng.uniform(0.0, 0.9, size=3))
        kind = rng.integers(0, 4)
        cx, cy = int(rng.integers(0, W)), int(rng.integers(0, H))
        size = int(rng.integers(8, max(9, min(H, W) // 2)))
        if kind == 0:
            cv2.circle(layer, (cx, cy), size, colour, -1, cv2.LINE_AA)
        elif kind == 1:
            axes = (size, int(rng.integers(4, size + 5)))
            cv2.ellipse(layer, (cx, cy), axes, float(rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)
        elif kind == 2:
            w, h = int(rng.integers(6, size + 7)), int(rng.integers(6, size + 7))
            cv2.rectangle(layer, (cx - w, cy - h), (cx + w, cy + h), colour, -1)
        else:  # a band of parallel stripes across the image
            ang = rng.uniform(0, math.pi)
            d = np.array([math.cos(ang), math.sin(ang)])
            nrm = np.array([-d[1], d[0]])
            gap = float(rng.uniform(8, 30))
            thick = int(rng.integers(2, 7))
            L = H + W
            for k in range(-int(rng.integers(1, 5)), int(rng.integers(1, 5)) + 1):
                c = np.array([cx, cy]) + k * gap * nrm
                p0, p1 = (c - L * d).astype(int), (c + L * d).astype(int)
                cv2.line(layer, tuple(int(v) for v in p0), tuple(int(v) for v in p1), colour, thick, cv2.LINE_AA)
        a = float(rng.uniform(0.5, 1.0))
        img = a * layer + (1 - a) * img
    img = img + rng.normal(0.0, 0.015, size=img.shape).astype(np.float32)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


# ----------------------------------------------------------------------------------------------------------------
# The symmetric morphable model (ground-truth shape space)
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SyntheticShapeModel:
    """``shape(c) = mean + sum_k c_k basis_k`` with coefficients ~ N(0, 1) clipped to ``[-clip, clip]``: the
    generator's ground-truth shape space (the fitter learns its own, :class:`fitter.model.MorphableModel`).

    Every mode is mirror-symmetric about x = 0 on the template's vertex pairs, so every instance is too.
    """

    mean: np.ndarray  # (V, 3) the template
    basis: np.ndarray  # (K, V, 3) modes, scaled to their amplitude (coefficient 1 = one standard deviation)
    names: tuple[str, ...]
    clip: float = 2.0

    def sample_coefficients(self, rng: np.random.Generator, n: int = 1) -> np.ndarray:
        """(n, K) clipped standard normals."""
        return np.clip(rng.standard_normal((n, len(self.names))), -self.clip, self.clip)

    def shape(self, coeffs: np.ndarray) -> np.ndarray:
        """(N, K) -> (N, V, 3) instance vertices."""
        coeffs = np.atleast_2d(np.asarray(coeffs, dtype=np.float64))
        return self.mean[None] + np.einsum("nk,kvc->nvc", coeffs, self.basis)


def _unit_max(D: np.ndarray) -> np.ndarray:
    """(V, 3) -> (V, 3) scaled so the largest vertex displacement is 1."""
    m = np.linalg.norm(D, axis=1).max()
    return D / m if m > 0 else D


def smooth_random_fields(
    faces: np.ndarray, n_verts: int, n_fields: int, rng: np.random.Generator, t: float = 3.0, k: int = 2,
) -> np.ndarray:
    """Low-frequency random displacement fields: white noise low-pass filtered by the graph Laplacian.

    Each field is ``(I + t L)^-k`` applied to i.i.d. normal vertex displacements, which scales the component on
    the Laplacian eigenvector of eigenvalue ``lambda`` by ``(1 + t lambda)^-k``: the lowest frequencies dominate.
    (A filter rather than an eigendecomposition: no sign or degenerate-subspace ambiguity, so the fields depend
    only on the random stream, and it is fast.)

    Returns:
        (n_fields, V, 3) (not yet symmetrised), each with maximum vertex norm 1.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    from deformable.laplacian import graph_laplacian

    L = graph_laplacian(faces, n_verts)
    solve = splu((sp.identity(n_verts, format="csc") + t * L).tocsc()).solve
    out = []
    for _ in range(n_fields):
        x = rng.standard_normal((n_verts, 3))
        for _ in range(k):
            x = solve(x)
        x = x - x.mean(0)  # no rigid translation: the camera owns that
        out.append(_unit_max(x))
    return np.stack(out)


def bird_part_modes(
    raw_points: np.ndarray, to_template_scale: float, tau: float = 0.03,
) -> tuple[list[str], np.ndarray]:
    """Part-size modes of the procedural bird evaluated at template vertices.

    Args:
        raw_points: (V, 3) the template's vertices mapped into the raw bird frame (where BIRD_PARTS live).
        to_template_scale: template units per raw unit (displacements are returned in template units).
        tau: softness of the part assignment (raw units).
    Returns:
        names and (4, V, 3) modes with maximum vertex norm 1: beak length, tail length, head size, body fatness.
    """
    d = bird_part_distances(raw_points)
    w = np.exp(-(d - d.min(1, keepdims=True)) / tau)
    w = w / w.sum(1, keepdims=True)
    idx = {p.name: i for i, p in enumerate(BIRD_PARTS)}

    def length_mode(name: str) -> np.ndarray:
        part = BIRD_PARTS[idx[name]]
        a, b = np.asarray(part.axis_from), np.asarray(part.axis_to)
        u = (b - a) / np.linalg.norm(b - a)
        frac = np.clip((raw_points - a) @ u / np.linalg.norm(b - a), 0.0, 1.0)
        return w[:, idx[name], None] * frac[:, None] * u[None]

    def radial_mode(name: str, axes_mask: Sequence[float]) -> np.ndarray:
        c = np.asarray(BIRD_PARTS[idx[name]].axis_from)
        return w[:, idx[name], None] * (raw_points - c) * np.asarray(axes_mask)

    modes = [length_mode("beak"), length_mode("tail"), radial_mode("head", (1, 1, 1)), radial_mode("body", (1, 0, 1))]
    names = ["beak_length", "tail_length", "head_size", "body_fatness"]
    return names, np.stack([_unit_max(m * to_template_scale) for m in modes])


# Amplitudes in template units (extent 2): one standard deviation moves the mode's most displaced vertex this far.
BIRD_MODE_AMPLITUDE = {"beak_length": 0.08, "tail_length": 0.14, "head_size": 0.035, "body_fatness": 0.05}
SMOOTH_MODE_AMPLITUDE = 0.05


def build_morphable_model(
    verts: np.ndarray,
    faces: np.ndarray,
    symmetrize: Callable[[np.ndarray], np.ndarray],
    rng: np.random.Generator,
    raw_points: np.ndarray | None = None,
    to_template_scale: float = 1.0,
    n_modes: int = 6,
) -> SyntheticShapeModel:
    """The ground-truth shape space of the synthetic category.

    Args:
        verts: (V, 3) template; faces: (F, 3).
        symmetrize: maps a (V, 3) displacement field to its mirror-symmetric version (via the template's symmetry).
        raw_points: (V, 3) template vertices in the raw bird frame, or None for a generic template
            (then all modes are smooth random fields).
        n_modes: total number of modes (part modes first, then smooth fields).
    Returns:
        a :class:`SyntheticShapeModel` whose basis is symmetric and scaled to the amplitudes above.
    """
    names: list[str] = []
    modes: list[np.ndarray] = []
    if raw_points is not None:
        pn, pm = bird_part_modes(raw_points, to_template_scale)
        for name, m in zip(pn[:n_modes], pm[:n_modes]):
            names.append(name)
            modes.append(BIRD_MODE_AMPLITUDE[name] * _unit_max(symmetrize(m)))
    n_smooth = n_modes - len(modes)
    if n_smooth > 0:
        for k, m in enumerate(smooth_random_fields(faces, len(verts), n_smooth, rng)):
            names.append(f"smooth_{k}")
            modes.append(SMOOTH_MODE_AMPLITUDE * _unit_max(symmetrize(m)))
    return SyntheticShapeModel(np.asarray(verts, dtype=np.float64), np.stack(modes), tuple(names))


# ----------------------------------------------------------------------------------------------------------------
# Textures: a shared low-rank palette and symmetric painting functions of the surface point
# ----------------------------------------------------------------------------------------------------------------
REGIONS = ("back", "belly", "breast", "wing", "wingbar", "cap", "throat", "beak", "tail", "tailtip", "eyering")
_BASE_PALETTE = np.array(
    [
        [0.35, 0.27, 0.20],  # back: brown
        [0.88, 0.85, 0.78],  # belly: off-white
        [0.80, 0.55, 0.30],  # breast: rufous
        [0.22, 0.20, 0.22],  # wing: dark
        [0.92, 0.92, 0.88],  # wingbar: white
        [0.15, 0.25, 0.55],  # cap: blue
        [0.95, 0.85, 0.35],  # throat: yellow
        [0.95, 0.60, 0.10],  # beak: orange
        [0.18, 0.15, 0.14],  # tail: near black
        [0.85, 0.85, 0.85],  # tailtip: light
        [0.97, 0.97, 0.97],  # eyering: white
    ]
)


@dataclass(frozen=True)
class Palette:
    """Per-instance region colours ``clip(mean + z @ directions + noise)``, ``z ~ N(0, I_rank)``.

    A low-rank colour space shared by the category, so instances vary like a species' plumage, not at random.
    """

    mean: np.ndarray  # (R, 3)
    directions: np.ndarray  # (rank, R, 3)
    noise: float = 0.03

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Returns (R, 3) colours in [0.02, 0.98] and the (rank,) latent code."""
        z = rng.standard_normal(self.directions.shape[0])
        c = self.mean + np.einsum("k,krc->rc", z, self.directions) + self.noise * rng.standard_normal(self.mean.shape)
        return np.clip(c, 0.02, 0.98), z


def build_palette(rng: np.random.Generator, rank: int = 3, spread: float = 0.09) -> Palette:
    """A category palette: the base colours jittered once, plus ``rank`` shared variation directions."""
    mean = np.clip(_BASE_PALETTE + 0.05 * rng.standard_normal(_BASE_PALETTE.shape), 0.05, 0.95)
    return Palette(mean, spread * rng.standard_normal((rank, len(REGIONS), 3)))


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Blend (N, 3) or (3,) colours a -> b by (N,) weights."""
    return a * (1 - t[:, None]) + b * t[:, None]


EYE_CENTRE = (0.197, -0.736, 0.228)  # on the head ellipsoid's surface, raw frame (+x; mirrored for the right eye)


def paint_bird(raw: np.ndarray, colours: np.ndarray, tau: float = 0.02) -> np.ndarray:
    """Colours of points on the procedural bird, symmetric in x (they depend on |x| only).

    Args:
        raw: (N, 3) surface points in the raw bird frame.
        colours: (R, 3) region colours in REGIONS order.
    Returns:
        (N, 3) RGB in [0, 1].
    """
    C = {name: colours[i] for i, name in enumerate(REGIONS)}
    x, y, z = np.abs(raw[:, 0]), raw[:, 1], raw[:, 2]
    ax = np.stack((x, y, z), axis=1)
    d = bird_part_distances(ax)
    w = np.exp(-(d - d.min(1, keepdims=True)) / tau)
    w = w / w.sum(1, keepdims=True)
    n = len(raw)
    one = np.ones(n)
    # body: dark back over a light belly, a rufous breast in front, dark wings with white wing bars on the sides
    body = _mix(C["belly"] * one[:, None], C["back"], _smoothstep(-0.12, 0.12, z - 0.02 + 0.08 * (y > 0.3)))
    body = _mix(body, C["breast"], _smoothstep(0.05, -0.15, y) * _smoothstep(0.10, -0.05, z))
    # the folded wing: an ellipse on the flank (|x| large), with slanted white bars near its front
    r_wing = ((y - 0.22) / 0.42) ** 2 + ((z - 0.06) / 0.21) ** 2
    wing = _smoothstep(0.22, 0.28, x) * _smoothstep(1.0, 0.8, r_wing)
    s_bar = y + 0.45 * z
    bars = (np.sin(2 * np.pi * s_bar / 0.15) > 0.5).astype(np.float64) * _smoothstep(-0.12, -0.05, s_bar) \
        * _smoothstep(0.40, 0.33, s_bar)
    body = _mix(body, _mix(C["wing"] * one[:, None], C["wingbar"], bars), wing)
    # head: coloured cap over a yellow throat, a black eye in a white ring
    head = _mix(C["throat"] * one[:, None], C["cap"], _smoothstep(0.08, 0.16, z + 0.25 * (y + 0.60)))
    e = np.linalg.norm(ax - np.asarray(EYE_CENTRE), axis=1)
    head = _mix(head, C["eyering"], (e < 0.072).astype(np.float64))
    head = _mix(head, np.array([0.03, 0.03, 0.03]), (e < 0.045).astype(np.float64))
    beak = C["beak"] * one[:, None]
    tail = _mix(C["tail"] * one[:, None], C["tailtip"], _smoothstep(1.10, 1.16, y))
    parts = np.stack((body, head, beak, tail), axis=1)  # BIRD_PARTS order
    return np.clip(np.einsum("np,npc->nc", w, parts), 0.0, 1.0)


def paint_generic(X: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """Colours of points on any template in the CUB-like frame (head at -Y, up +Z), symmetric in x.

    Uses the normalised position only: dark back over light belly, a coloured front (\"head\") cap, a dark rear
    (\"tail\") with a light tip, striped side patches.

    Args:
        X: (N, 3) surface points in the template frame.
        colours: (R, 3) region colours in REGIONS order.
    Returns:
        (N, 3) RGB in [0, 1].
    """
    C = {name: colours[i] for i, name in enumerate(REGIONS)}
    lo, hi = X.min(0), X.max(0)
    ext = np.maximum(hi - lo, 1e-9)
    u = (X - lo) / ext  # in [0, 1]^3
    ax = np.abs(X[:, 0]) / max(np.abs(X[:, 0]).max(), 1e-9)
    one = np.ones(len(X))
    c = _mix(C["belly"] * one[:, None], C["back"], _smoothstep(0.40, 0.60, u[:, 2]))
    front = _mix(C["throat"] * one[:, None], C["cap"], _smoothstep(0.45, 0.6, u[:, 2]))
    c = _mix(c, front, _smoothstep(0.25, 0.18, u[:, 1]))
    rear = _mix(C["tail"] * one[:, None], C["tailtip"], _smoothstep(0.93, 0.97, u[:, 1]))
    c = _mix(c, rear, _smoothstep(0.78, 0.85, u[:, 1]))
    bars = (np.sin(2 * np.pi * u[:, 1] / 0.08) > 0.5).astype(np.float64)
    side = _smoothstep(0.6, 0.75, ax) * _smoothstep(0.3, 0.4, u[:, 1]) * _smoothstep(0.7, 0.6, u[:, 1])
    c = _mix(c, _mix(C["wing"] * one[:, None], C["wingbar"], bars), side)
    return np.clip(c, 0.0, 1.0)


def surface_points_of_directions(
    dirs: np.ndarray, sphere: np.ndarray, faces: np.ndarray, verts: np.ndarray, k: int = 8,
) -> np.ndarray:
    """Template surface points under sphere directions (the inverse of the spherical UV map, face by face).

    A direction ``d`` lies in the spherical face whose chord triangle its ray crosses; the barycentrics of that
    crossing, applied to the template's vertices, give the surface point. Candidate faces are the ``k`` whose
    centroid directions are nearest to ``d``.

    Args:
        dirs: (N, 3) directions (any length).
        sphere: (V, 3) unit sphere points of the template's vertices; faces: (F, 3); verts: (V, 3) template.
    Returns:
        (N, 3) surface points.
    """
    from scipy.spatial import cKDTree

    d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    S = sphere[faces]  # (F, 3 corners, 3)
    cen = S.mean(1)
    cen = cen / np.linalg.norm(cen, axis=1, keepdims=True)
    Minv = np.linalg.inv(np.transpose(S, (0, 2, 1)))  # solves [S0 S1 S2] w = d for the ray-plane crossing
    _, cand = cKDTree(cen).query(d, k=min(k, len(faces)))
    w = np.einsum("nkij,nj->nki", Minv[cand], d)  # (N, k, 3), proportional to the barycentrics
    w = w / w.sum(-1, keepdims=True)
    best = w.min(-1).argmax(1)  # the face the direction is most inside
    f = cand[np.arange(len(d)), best]
    b = np.clip(w[np.arange(len(d)), best], 0.0, None)
    b = b / b.sum(-1, keepdims=True)
    return np.einsum("ni,nic->nc", b, verts[faces[f]])


# ----------------------------------------------------------------------------------------------------------------
# Contact sheet
# ----------------------------------------------------------------------------------------------------------------
def contact_sheet(
    collection_dir: str | Path, out_png: str | Path, n: int = 24, cols: int = 6, cell: int = 200,
    ids: Sequence[str] | None = None,
) -> Path:
    """Tile a folder-layout collection's images with their mask outlines into one PNG.

    Args:
        collection_dir: folder with ``images/`` and ``masks/``.
        out_png: where to write the sheet.
        n: how many instances (the first ``n`` ids in sorted order, or ``ids``).
        cols: tiles per row; cell: tile side in pixels (images are letterboxed into it).
    Returns:
        the written path.
    Raises:
        FileNotFoundError naming the folder when it has no images.
    """
    root = Path(collection_dir)
    paths = sorted((root / "images").glob("*.png")) + sorted((root / "images").glob("*.jpg"))
    if ids is not None:
        keep = set(ids)
        paths = [p for p in paths if p.stem in keep]
    paths = sorted(paths, key=lambda p: p.stem)[:n]
    if not paths:
        raise FileNotFoundError(f"{root / 'images'}: no .png/.jpg images for a contact sheet")
    rows = math.ceil(len(paths) / cols)
    label_h = 16
    sheet = np.full((rows * (cell + label_h), cols * cell, 3), 40, np.uint8)
    for k, p in enumerate(paths):
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            continue
        h, w = img.shape[:2]
        z = (cell - 4) / max(h, w)
        size = (max(1, round(w * z)), max(1, round(h * z)))
        small = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        mask = cv2.imread(str(root / "masks" / f"{p.stem}.png"), cv2.IMREAD_GRAYSCALE)
        if mask is not None and mask.shape == img.shape[:2]:
            # outline at the tile's resolution, so it stays one crisp pixel wide
            m_small = cv2.resize(((mask > 127) * 255).astype(np.uint8), size, interpolation=cv2.INTER_AREA) > 127
            contours, _ = cv2.findContours(m_small.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(small, contours, -1, (0, 255, 0), 1)
        r, c = divmod(k, cols)
        y0 = r * (cell + label_h) + (cell - small.shape[0]) // 2
        x0 = c * cell + (cell - small.shape[1]) // 2
        sheet[y0:y0 + small.shape[0], x0:x0 + small.shape[1]] = small
        cv2.putText(sheet, p.stem, (c * cell + 4, r * (cell + label_h) + cell + label_h - 4), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (230, 230, 230), 1, cv2.LINE_AA)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), sheet):
        raise OSError(f"{out}: could not write the contact sheet")
    return out


# ----------------------------------------------------------------------------------------------------------------
# The category and its instances
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SyntheticConfig:
    """Generator settings (all recorded in ``meta.json``)."""

    n: int = 120
    n_test: int = 20
    seed: int = 0
    cameras_from: str | None = None  # a CMR SfM .mat file: draw real rotations from it
    template: str | None = None  # a mesh file: build the category on it instead of the procedural bird
    n_modes: int = 6
    texels: int = 6  # T, texels per face edge (docs/conventions.md#uv-map)
    mc_resolution: int = 96
    subdivisions: int = 3  # icosphere level of the homogenised template (642 vertices)
    camera: CameraDistribution = field(default_factory=CameraDistribution)
    # near-hard rendering: the soft rasteriser at sigma, gamma -> 0 (1e-9 NDC^2 blurs edges by ~0.005 px at 320 px,
    # so alpha > 0.5 is the exact pixel-centre-inside-a-face test up to a pixel or two per image)
    sigma: float = 1e-9
    gamma: float = 1e-8
    batch: int = 24
    id_prefix: str = "syn_"

    def __post_init__(self):
        if self.n < 1:
            raise ValueError(f"n must be at least 1, got {self.n}")
        if not 0 <= self.n_test <= self.n:
            raise ValueError(f"n_test must be in [0, n={self.n}], got {self.n_test}")
        if self.n_modes < 1:
            raise ValueError(f"n_modes must be at least 1, got {self.n_modes}")


@dataclass(frozen=True)
class SyntheticCategory:
    """Everything shared by the instances: template, shape space, palette, UV painting geometry."""

    template: object  # deformable.template.Template
    model: SyntheticShapeModel
    palette: Palette
    uv_size: tuple[int, int]  # (H_uv, W_uv)
    uv_points: np.ndarray  # (H_uv * W_uv, 3) where each UV pixel lands on the template, in the painter's frame
    painter: Callable[[np.ndarray, np.ndarray], np.ndarray]  # (N, 3) points, (R, 3) colours -> (N, 3)
    # the painter is affine in the colours: uv = bias + weights @ colours; both already mirror-averaged over u -> -u
    uv_weights: np.ndarray  # (H_uv * W_uv, R)
    uv_bias: np.ndarray  # (H_uv * W_uv, 3)
    texel_uv: torch.Tensor  # (F, T*T, 2) float64
    sfm_rotations: np.ndarray | None  # (M, 3, 3)
    raw_bird: bool

    def paint_uv(self, colours: np.ndarray) -> np.ndarray:
        """(R, 3) region colours -> (H_uv, W_uv, 3) UV image, exactly left-right symmetric (u -> -u)."""
        H, W = self.uv_size
        # mirrored pixels have bitwise-equal weight rows, so the image is exactly symmetric
        # einsum, not a BLAS matmul: this thin product is faster single-threaded and never oversubscribes cores
        return np.clip(self.uv_bias + np.einsum("nr,rc->nc", self.uv_weights, colours), 0.0, 1.0).reshape(H, W, 3)

    def paint_uv_reference(self, colours: np.ndarray) -> np.ndarray:
        """Slow reference of :meth:`paint_uv`: runs the painter on every UV pixel."""
        H, W = self.uv_size
        img = self.painter(self.uv_points, colours).reshape(H, W, 3)
        return 0.5 * (img + img[:, ::-1])


def affine_paint_basis(painter: Callable, points: np.ndarray, n_regions: int) -> tuple[np.ndarray, np.ndarray]:
    """Decompose a painter that is affine in the colours and acts on every channel alike.

    Both painters blend region colours with per-point weights (plus fixed colours such as the eye), so
    ``painter(P, C) = bias(P) + weights(P) @ C``; evaluating them once makes each instance's texture a matmul.

    Returns:
        weights (N, R) and bias (N, 3).
    """
    zero = np.zeros((n_regions, 3))
    bias = painter(points, zero)
    weights = np.empty((len(points), n_regions))
    for r in range(n_regions):
        e = zero.copy()
        e[r] = 1.0
        weights[:, r] = painter(points, e)[:, 0] - bias[:, 0]
    return weights, bias


@dataclass(frozen=True)
class Instance:
    """One synthetic instance's ground truth."""

    id: str
    coefficients: np.ndarray  # (K,)
    verts: np.ndarray  # (V, 3) in the template frame
    colours: np.ndarray  # (R, 3)
    palette_code: np.ndarray  # (rank,)
    uv_image: np.ndarray  # (H_uv, W_uv, 3) float in [0, 1]
    camera: PixelCamera
    size: tuple[int, int]  # (H, W)
    angles_deg: np.ndarray  # (3,) grid (az, el, cr), NaN for SfM rotations
    background: np.ndarray  # (H, W, 3) float32


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=tuple(key)))


def build_category(cfg: SyntheticConfig, workdir: str | Path | None = None) -> SyntheticCategory:
    """Template, morphable model, palette and UV painting geometry of the category.

    Args:
        cfg: settings; ``cfg.template`` None builds the procedural bird (marching cubes, then the icosphere
            shrink-wrap of :func:`deformable.template.load_template`).
        workdir: where the raw bird mesh is written for the loader (a temporary folder if None).
    """
    import tempfile

    from deformable.io import save_obj
    from deformable.template import load_template
    from deformable.uv import face_texel_uv, uv_grid_sphere_points, uv_image_size

    rng = _rng(cfg.seed, 0)
    if cfg.template is None:
        with tempfile.TemporaryDirectory(dir=workdir) as tmp:
            raw_path = Path(tmp) / "bird_raw.obj"
            raw = bird_mesh(cfg.mc_resolution)
            save_obj(raw_path, raw.vertices, raw.faces)
            tmpl = load_template(raw_path, homogenise="always", subdivisions=cfg.subdivisions)
        tmpl = _with_source(tmpl, "procedural bird (fitter.synthetic.bird_mesh)")
        raw_points = tmpl.verts / tmpl.scale + tmpl.centre  # the loader's similarity, undone: BIRD_PARTS' frame
        to_raw = lambda X: X / tmpl.scale + tmpl.centre  # noqa: E731
        painter = lambda P, C: paint_bird(P, C)  # noqa: E731
    else:
        tmpl = load_template(cfg.template, subdivisions=cfg.subdivisions)
        raw_points = None
        to_raw = lambda X: X  # noqa: E731
        lo, hi = tmpl.verts.min(0), tmpl.verts.max(0)
        # paint_generic normalises by the bounding box of the points it gets: give it the template's, always
        painter = lambda P, C: paint_generic(np.concatenate((P, [lo, hi])), C)[:-2]  # noqa: E731

    sym = tmpl.symmetry
    symmetrize = lambda D: sym.symmetrize(torch.from_numpy(np.ascontiguousarray(D))).numpy()  # noqa: E731
    model = build_morphable_model(tmpl.verts, tmpl.faces, symmetrize, rng, raw_points=raw_points,
                                  to_template_scale=tmpl.scale, n_modes=cfg.n_modes)
    palette = build_palette(rng)
    H_uv, W_uv = uv_image_size(tmpl.n_faces, cfg.texels)
    dirs = uv_grid_sphere_points(H_uv, W_uv, dtype=torch.float64).reshape(-1, 3).numpy()
    uv_points = to_raw(surface_points_of_directions(dirs, tmpl.sphere, tmpl.faces, tmpl.verts))
    texel_uv = face_texel_uv(torch.as_tensor(tmpl.sphere), torch.as_tensor(tmpl.faces), cfg.texels)
    sfm = read_sfm_rotations(cfg.cameras_from) if cfg.cameras_from else None
    weights, bias = affine_paint_basis(painter, uv_points, len(REGIONS))
    # average each UV pixel with its mirror (column j <-> W - 1 - j is u -> -u): the painting is symmetric up to
    # rounding already, this makes it exact
    def mirror(A: np.ndarray) -> np.ndarray:
        A = A.reshape(H_uv, W_uv, -1)
        return (0.5 * (A + A[:, ::-1])).reshape(H_uv * W_uv, -1)

    weights, bias = mirror(weights), mirror(bias)
    return SyntheticCategory(tmpl, model, palette, (H_uv, W_uv), uv_points, painter, weights, bias, texel_uv, sfm,
                             raw_bird=cfg.template is None)


def _with_source(tmpl, source: str):
    import dataclasses

    return dataclasses.replace(tmpl, source=source)


def sample_instance(cat: SyntheticCategory, cfg: SyntheticConfig, index: int) -> Instance:
    """Instance ``index``: shape, texture, camera, image size and background, from its own random stream."""
    rng = _rng(cfg.seed, 1, index)
    coeffs = cat.model.sample_coefficients(rng)[0]
    verts = cat.model.shape(coeffs)[0]
    colours, code = cat.palette.sample(rng)
    uv = cat.paint_uv(colours)
    R, ang = sample_rotations(1, rng, cfg.camera, cat.sfm_rotations)
    H, W = sample_image_size(rng, cfg.camera)
    cam = fit_camera_to_image(verts, R[0], H, W, rng, cfg.camera)
    bg = random_background(H, W, rng)
    return Instance(f"{cfg.id_prefix}{index:04d}", coeffs, verts, colours, code, uv, cam, (H, W), ang[0], bg)


def render_instances(
    cat: SyntheticCategory, instances: Sequence[Instance], cfg: SyntheticConfig,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Near-hard renders composited on the backgrounds.

    One square canvas of side ``max(H, W)`` over the batch; each image is its top-left ``H x W`` crop.
    Back faces are culled (the template is closed and outward-oriented): the same image at half the cost.

    Returns:
        per instance (image (H, W, 3) uint8 RGB, mask (H, W) uint8 in {0, 255}).
    """
    from deformable.rasterizer import soft_rasterize
    from deformable.uv import sample_face_textures

    faces = torch.as_tensor(cat.template.faces, dtype=torch.long)
    out = []
    for b0 in range(0, len(instances), cfg.batch):
        chunk = instances[b0:b0 + cfg.batch]
        S = max(max(inst.size) for inst in chunk)
        verts = torch.as_tensor(np.stack([inst.camera.project_canvas_ndc(inst.verts, S) for inst in chunk]),
                                dtype=torch.float32)
        uv = torch.as_tensor(np.stack([inst.uv_image for inst in chunk]), dtype=torch.float32).permute(0, 3, 1, 2)
        tex = sample_face_textures(uv, cat.texel_uv.to(torch.float32))
        with torch.no_grad():
            r = soft_rasterize(verts, faces, S, sigma=cfg.sigma, gamma=cfg.gamma, face_textures=tex,
                               cull_backfaces=True)
        alpha = r.alpha.numpy()
        rgb = r.rgb.numpy()
        for k, inst in enumerate(chunk):
            H, W = inst.size
            a = alpha[k, :H, :W, None]
            img = rgb[k, :H, :W] * a + inst.background * (1.0 - a)
            out.append((np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8),
                        np.where(alpha[k, :H, :W] > 0.5, 255, 0).astype(np.uint8)))
    return out


def _write_png(path: Path, img: np.ndarray) -> None:
    """RGB (H, W, 3) or gray (H, W) uint8 -> PNG."""
    arr = img[..., ::-1] if img.ndim == 3 else img
    if not cv2.imwrite(str(path), np.ascontiguousarray(arr)):
        raise OSError(f"{path}: could not write")


def _json_floats(a) -> list:
    """Arrays as nested lists of floats rounded to 10 significant digits (stable, compact JSON)."""
    return np.vectorize(lambda v: float(f"{v:.10g}"), otypes=[float])(np.asarray(a, dtype=np.float64)).tolist()


N_KEYPOINTS = 12
# A keypoint vertex counts as occluded when the front-most surface at its pixel is nearer by more than this
# fraction of the object's extent (in the depth units of the camera); below it, the surface found there is the
# vertex's own neighbourhood.
KEYPOINT_DEPTH_TOL = 1e-3


def keypoint_vertices(verts: np.ndarray, n: int = N_KEYPOINTS) -> np.ndarray:
    """Indices of ``n`` template vertices spread over the surface, deterministically.

    Farthest-point sampling in 3-D, starting from the vertex with the smallest y (the bird's beak tip; ties by
    index), so the keypoints reach the extremities first.

    Args:
        verts: (V, 3) template vertices.
        n: number of keypoints (at most V).
    Returns:
        (n,) int64 vertex indices, in the order picked.
    """
    v = np.asarray(verts, dtype=np.float64)
    n = min(int(n), len(v))
    picked = [int(np.argmin(v[:, 1]))]
    d = np.linalg.norm(v - v[picked[0]], axis=1)
    while len(picked) < n:
        k = int(np.argmax(d))
        picked.append(k)
        d = np.minimum(d, np.linalg.norm(v - v[k], axis=1))
    return np.asarray(picked, dtype=np.int64)


def synthetic_keypoints(verts: np.ndarray, faces: np.ndarray, camera: PixelCamera, index: np.ndarray) -> np.ndarray:
    """Ground-truth keypoints of one instance: mesh vertices projected, visible where not occluded.

    Visibility casts a ray at each vertex's pixel (:func:`fitter.keypoints.front_surface_points`): the vertex is
    visible when the front-most surface there is no nearer than ``KEYPOINT_DEPTH_TOL`` times the object's
    projected extent.

    Args:
        verts: (V, 3) the instance's mesh; faces: (F, 3); camera: its pixel camera; index: (P,) vertex ids.
    Returns:
        (P, 3) float64 ``(col, row, visible)``.
    """
    from fitter.keypoints import front_surface_points

    proj = camera.project(verts)
    pts = proj[index]
    face, bary, _ = front_surface_points(verts, faces, camera, pts[:, :2])
    front = np.einsum("pk,pk->p", bary, proj[np.asarray(faces)[face], 2])
    extent = float(camera.s * (verts.max(axis=0) - verts.min(axis=0)).max())
    visible = pts[:, 2] - front <= KEYPOINT_DEPTH_TOL * extent
    return np.concatenate((pts[:, :2], visible[:, None].astype(np.float64)), axis=1)


def _readme(cfg: SyntheticConfig, cat: SyntheticCategory, n_train: int) -> str:
    what = "the procedural bird" if cat.raw_bird else f"the template {cfg.template}"
    cams = f"real CUB SfM rotations from {cfg.cameras_from}" if cfg.cameras_from else "the built-in distribution"
    return f"""# Synthetic collection (cmfit built-in category)

Generated by `scripts/make_synthetic.py` (fitter/synthetic.py) with seed {cfg.seed}: {cfg.n} instances of
{what}, {n_train} train / {cfg.n_test} test (`splits.json`), cameras from {cams}.

| path | content |
|---|---|
| `images/<id>.png`, `masks/<id>.png` | renders on cluttered backgrounds; masks 255 = object |
| `template.obj` | the undeformed template to fit from ({cat.template.n_verts} V / {cat.template.n_faces} F); \
its vt are the spherical UV map |
| `cameras.json` | ground truth, id -> {{"R", "s", "t"}}: `(col, row) = s * (R @ X)[:2] + t` in pixels of the \
image, (0, 0) its top-left corner |
| `gt/<id>.obj` | each instance's mesh in the template's frame, same vertex order and faces as `template.obj` |
| `gt/<id>_uv.png` | each instance's UV texture ({cat.uv_size[0]} x {cat.uv_size[1]}, row 0 = the +Z pole, \
left-right flip = mirror) |
| `gt/morphable.npz` | the shape space: `mean + coefficients @ basis` gives the gt meshes; `sphere` the UV map |
| `keypoints.json` | id -> {N_KEYPOINTS} x [col, row, visible]: the template vertices `meta.json` lists under \
`keypoints`, projected; visible = not occluded |
| `meta.json` | settings, palette, per-instance coefficients, colours, image sizes and viewpoints |

Frame: +X the object's left, +Y towards the tail, +Z up (CUB SfM); conventions in deformable/cameras.py.
"""


def make_collection(
    out: str | Path, cfg: SyntheticConfig = SyntheticConfig(), sheet: bool = True,
    category: SyntheticCategory | None = None,
) -> dict:
    """Write the synthetic collection (folder layout with ground truth) to ``out``.

    Args:
        out: output folder (created; existing files of the same names are overwritten).
        cfg: generator settings.
        sheet: also write ``contact_sheet.png``.
        category: a category already built from the same ``cfg`` by :func:`build_category` (saves its cost).
    Returns:
        a summary: ids, timings (seconds) and the folder.
    """
    from deformable.cameras import matrix_to_quat, viewpoint_azel
    from deformable.io import save_obj

    t0 = time.perf_counter()
    out = Path(out)
    cat = build_category(cfg) if category is None else category  # first: bad files fail before anything is written
    t_cat = time.perf_counter()
    for sub in ("images", "masks", "gt"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    instances = [sample_instance(cat, cfg, i) for i in range(cfg.n)]
    t_sample = time.perf_counter()
    renders = render_instances(cat, instances, cfg)
    t_render = time.perf_counter()

    tmpl = cat.template
    # the template carries its spherical UV map as OBJ texture coordinates (a neutral grey texture beside it)
    save_obj(out / "template.obj", tmpl.verts, tmpl.faces, texture=np.full(cat.uv_size + (3,), 0.5), sphere=tmpl.sphere)
    cams = {}
    per_inst = {}
    for inst, (img, mask) in zip(instances, renders):
        _write_png(out / "images" / f"{inst.id}.png", img)
        _write_png(out / "masks" / f"{inst.id}.png", mask)
        save_obj(out / "gt" / f"{inst.id}.obj", inst.verts, tmpl.faces)
        _write_png(out / "gt" / f"{inst.id}_uv.png", np.clip(inst.uv_image * 255.0 + 0.5, 0, 255).astype(np.uint8))
        cams[inst.id] = inst.camera.to_json()
        azel = viewpoint_azel(matrix_to_quat(torch.as_tensor(inst.camera.R))).numpy()
        per_inst[inst.id] = {
            "size_hw": list(inst.size),
            "coefficients": _json_floats(inst.coefficients),
            "palette_code": _json_floats(inst.palette_code),
            "colours": _json_floats(inst.colours),
            "grid_angles_deg": None if np.isnan(inst.angles_deg).any() else _json_floats(inst.angles_deg),
            "viewpoint_azel_deg": _json_floats(azel),
            "mask_area": int((mask > 0).sum()),
        }
    ids = [inst.id for inst in instances]
    n_train = cfg.n - cfg.n_test
    (out / "cameras.json").write_text(json.dumps(cams, indent=1))
    (out / "splits.json").write_text(json.dumps({"train": ids[:n_train], "test": ids[n_train:]}, indent=1))
    # Computed from the instances already drawn: no random numbers, so everything else is unchanged.
    kp_index = keypoint_vertices(tmpl.verts)
    keypoints = {inst.id: synthetic_keypoints(inst.verts, tmpl.faces, inst.camera, kp_index) for inst in instances}
    (out / "keypoints.json").write_text(json.dumps(
        {i: [[float(f"{x:.10g}"), float(f"{y:.10g}"), int(v)] for x, y, v in kp] for i, kp in keypoints.items()},
        indent=1))
    np.savez_compressed(
        out / "gt" / "morphable.npz", mean=tmpl.verts, basis=cat.model.basis, faces=tmpl.faces, sphere=tmpl.sphere,
        coefficients=np.stack([inst.coefficients for inst in instances]), ids=np.array(ids),
        mode_names=np.array(cat.model.names),
    )
    cfg_d = asdict(cfg)
    meta = {
        "generator": "fitter.synthetic.make_collection",
        "seed": cfg.seed,
        "config": cfg_d,
        "frame": "CUB SfM: +X the object's left, +Y towards the tail, +Z up; cameras: deformable/cameras.py",
        "template": {
            "source": tmpl.source, "homogenised": bool(tmpl.homogenised), "n_verts": tmpl.n_verts,
            "n_faces": tmpl.n_faces, "scale": float(tmpl.scale), "centre": _json_floats(tmpl.centre),
            "uv_map": "template.obj's vt = the spherical UV map of gt/morphable.npz 'sphere' (deformable/uv.py)",
        },
        "morphable": {
            "model": "gt = mean + sum_k c_k basis_k, c ~ N(0, 1) clipped to [-clip, clip]; basis in gt/morphable.npz",
            "mode_names": list(cat.model.names), "clip": cat.model.clip,
            "mode_max_displacement": _json_floats(np.linalg.norm(cat.model.basis, axis=-1).max(-1)),
        },
        "texture": {
            "uv_size_hw": list(cat.uv_size), "texels_per_edge": cfg.texels,
            "regions": list(REGIONS), "palette_mean": _json_floats(cat.palette.mean),
            "palette_directions": _json_floats(cat.palette.directions), "palette_noise": cat.palette.noise,
            "files": "gt/<id>_uv.png: the UV image (row 0 = +Z pole, u -> -u is the mirror)",
        },
        "rendering": {"renderer": "deformable.rasterizer.soft_rasterize", "sigma": cfg.sigma, "gamma": cfg.gamma,
                      "mask": "alpha > 0.5", "image": "rgb * alpha + background * (1 - alpha)"},
        "instances": per_inst,
        "keypoints": {
            "file": "keypoints.json: id -> [[col, row, visible], ...] (fitter/keypoints.py)",
            "vertices": [int(k) for k in kp_index],
            "method": "farthest-point sampling of the template vertices from the one with the smallest y",
            "visible": f"not occluded: the front-most surface at the vertex's pixel is at most "
                       f"{KEYPOINT_DEPTH_TOL:g} x the projected extent nearer than the vertex",
        },
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    (out / "README.md").write_text(_readme(cfg, cat, n_train))
    if sheet:
        contact_sheet(out, out / "contact_sheet.png", n=min(cfg.n, 24))
    t_end = time.perf_counter()
    return {"out": str(out), "ids": ids, "seconds": {"category": t_cat - t0, "sample": t_sample - t_cat,
                                                   "render": t_render - t_sample, "write": t_end - t_render,
                                                   "total": t_end - t0}}
