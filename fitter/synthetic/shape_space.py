"""The synthetic category's shapes: the procedural bird (a smooth union of signed-distance primitives) and
the symmetric ground-truth morphable model its instances are drawn from.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import trimesh
from deformable.laplacian import graph_laplacian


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
