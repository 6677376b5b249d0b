"""Annotated 2-D keypoints and the keypoint-transfer evaluation (PCK, the CUB protocol of CSM).

Keypoints of an instance are a (P, 3) float64 array of ``(x, y, visible)``: ``(x, y)`` in the continuous pixel
coordinates of the original image (deformable/cameras.py: ``(0, 0)`` the top-left corner, pixel ``[i, j]``
centred at ``(j + 0.5, i + 0.5)``), ``visible`` 1.0 or 0.0. Every instance of a collection has the same P, and
keypoint p means the same part everywhere.

Sources
-------
* Folder layout: ``root/keypoints.json``, ``{id: [[x, y, visible], ...]}`` (:func:`read_keypoints_json`).
  ``visible`` is a number or boolean (> 0 counts as visible); the coordinates of an invisible keypoint may be
  null. The file is optional; a malformed file or entry is skipped with a warning naming the file (and id).
* CUB / CMR: the ``parts`` field of ``data/{split}_cub_cleaned.mat``, 3 x 15 ``(x, y, visible)`` in 1-based
  MATLAB pixels (:func:`cub_parts_to_keypoints`). MATLAB pixel ``i`` is centred at ``i - 0.5`` in our
  coordinates, so ``(x, y) -> (x - 0.5, y - 0.5)``: the same shift as the SfM translations
  (fitter/inputs/collection.py), so the SfM cameras project CMR's 3-D keypoints onto these points.

Transfer (:func:`keypoint_transfer_pck`)
----------------------------------------
For an ordered pair (A, B) and a keypoint visible in both, A's keypoint is lifted onto A's fitted surface: the
front-most surface point (smallest depth) under A's camera at that pixel, found by casting a ray along the
camera's depth axis through every face (:func:`front_surface_points`). When the pixel misses the projected
mesh, the closest point of the projected mesh (a point of its silhouette) is used instead, again taking the
front-most surface point there; such misses are counted. The surface point is a (face, barycentric) on the
topology the fitted meshes share; the same (face, barycentric) on B's fitted mesh is projected with B's camera.
The transfer is correct when it lands within ``alpha * max(w, h)`` of B's own keypoint, (w, h) B's box (the
annotated CUB box, else the bounding box of B's mask). As CSM does, a transferred point counts whether or not
it is occluded in B. PCK is the fraction of correct transfers over every pair and keypoint compared.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from deformable.cameras import PixelCamera

__all__ = [
    "read_keypoints_json",
    "cub_parts_to_keypoints",
    "mask_box_size",
    "front_surface_points",
    "keypoint_transfer_pck",
]

log = logging.getLogger(__name__)

# Ties in the 2-D distance to a projected face (pixels): faces meeting at the hit point are all candidates
# for the front-most one; pixel coordinates are ~1e3, so float64 round-off is far below this.
_TIE_PX = 1e-6


# ----------------------------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------------------------
def _keypoint_array(value: object) -> np.ndarray:
    """(P, 3) float64 of one entry; ValueError saying what is wrong."""
    if not isinstance(value, (list, tuple)) or not value:
        raise ValueError(f"expected a non-empty list of [x, y, visible], got {value!r:.80}")
    rows = []
    for k, row in enumerate(value):
        if not isinstance(row, (list, tuple)) or len(row) != 3:
            raise ValueError(f"keypoint {k}: expected [x, y, visible], got {row!r:.80}")
        vis = row[2]
        if isinstance(vis, bool):
            vis = float(vis)
        if not isinstance(vis, (int, float)) or not np.isfinite(vis):
            raise ValueError(f"keypoint {k}: visible must be a number or boolean, got {row[2]!r:.40}")
        xy = []
        for c in row[:2]:
            if c is None:
                xy.append(np.nan)
            elif isinstance(c, (int, float)) and not isinstance(c, bool):
                xy.append(float(c))
            else:
                raise ValueError(f"keypoint {k}: coordinates must be numbers, got {row!r:.80}")
        if vis > 0 and not np.all(np.isfinite(xy)):
            raise ValueError(f"keypoint {k} is visible but has non-finite coordinates {row!r:.80}")
        rows.append((xy[0], xy[1], 1.0 if vis > 0 else 0.0))
    return np.asarray(rows, dtype=np.float64)


def read_keypoints_json(path: str | Path, ids: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """Read a collection's ``keypoints.json`` (module docstring), warning about and skipping what is malformed.

    Args:
        path: the file.
        ids: the collection's usable ids; entries for other ids are dropped (with one warning). None keeps all.
    Returns:
        id -> (P, 3) float64 ``(x, y, visible)``, the same P for every id; empty when the file is unreadable
        or holds nothing usable. Never raises for bad content.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        log.warning("%s: cannot read keypoints (%s); no keypoints used", path, e)
        return {}
    if not isinstance(data, dict):
        log.warning("%s: expected an object mapping id -> [[x, y, visible], ...], got %s; no keypoints used",
                    path, type(data).__name__)
        return {}
    parsed: dict[str, np.ndarray] = {}
    for k, v in data.items():
        try:
            parsed[str(k)] = _keypoint_array(v)
        except ValueError as e:
            log.warning("%s: id '%s': %s; skipping its keypoints", path, k, e)
    if parsed:
        # The most common count defines P, so one bad entry cannot disqualify the rest.
        counts = np.bincount([len(a) for a in parsed.values()])
        P = int(counts.argmax())
        for k in [k for k, a in parsed.items() if len(a) != P]:
            log.warning("%s: id '%s' has %d keypoints but most ids have %d; skipping its keypoints",
                        path, k, len(parsed[k]), P)
            del parsed[k]
    if ids is not None:
        usable = set(ids)
        extra = sorted(set(parsed) - usable)
        if extra:
            log.warning("%s: %d ids are not usable instances of the collection (skipped or absent), e.g. %s",
                        path, len(extra), extra[:5])
        missing = sorted(usable - set(parsed))
        if missing and parsed:
            log.info("%s: %d instances have no keypoints, e.g. %s", path, len(missing), missing[:5])
        parsed = {k: a for k, a in parsed.items() if k in usable}
    return parsed


def cub_parts_to_keypoints(parts: object) -> np.ndarray:
    """CMR's ``parts`` (3 x P: x, y, visible in 1-based MATLAB pixels) as (P, 3) keypoints in our coordinates.

    Args:
        parts: (3, P) array-like (a (P, 3) one is accepted when P != 3).
    Returns:
        (P, 3) float64 ``(x - 0.5, y - 0.5, visible)``, visible 1.0 where the annotation's flag is > 0.
    Raises:
        ValueError for another shape, non-numeric entries or a visible keypoint with non-finite coordinates.
    """
    a = np.asarray(parts, dtype=np.float64)
    if a.ndim != 2 or 3 not in a.shape:
        raise ValueError(f"parts must be 3 x P, got shape {a.shape}")
    if a.shape[0] != 3:
        a = a.T
    kp = a.T.copy()
    vis = np.nan_to_num(kp[:, 2], nan=0.0) > 0
    if not np.all(np.isfinite(kp[vis, :2])):
        raise ValueError("a visible part has non-finite coordinates")
    kp[:, :2] -= 0.5
    kp[:, 2] = vis
    return kp


def mask_box_size(mask: np.ndarray) -> tuple[float, float]:
    """(w, h) in pixels of the tight box around a mask's object pixels ((0, 0) for an empty mask).

    Args:
        mask: (H, W), object where > 0.5.
    """
    m = np.asarray(mask) > 0.5
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    if rows.size == 0:
        return 0.0, 0.0
    return float(cols[-1] - cols[0] + 1), float(rows[-1] - rows[0] + 1)


# ----------------------------------------------------------------------------------------------------------------
# Ray casting
# ----------------------------------------------------------------------------------------------------------------
def _cross2(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    return u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]


def _closest_on_triangles(p: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """2-D distance from points to filled triangles and the barycentrics of the closest point.

    Args:
        p: (P, 2) points; tri: (F, 3, 2) triangles.
    Returns:
        dist (P, F), bary (P, F, 3). Degenerate (zero-area) triangles are handled as their edges.
    """
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]  # (1, F, 2)
    q = p[:, None, :]  # (P, 1, 2)
    area = _cross2(b - a, c - a)  # (1, F)
    ok = np.abs(area) > 1e-12 * np.maximum(1.0, np.abs(tri).max()) ** 2
    safe = np.where(ok, area, 1.0)
    u = _cross2(q - a, c - a) / safe  # weight of b
    v = _cross2(b - a, q - a) / safe  # weight of c
    inside = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
    bary_in = np.stack((1 - u - v, u, v), axis=-1)

    best_d = np.full(inside.shape, np.inf)
    best_w = np.zeros(inside.shape + (3,))
    # Edge (x0 -> x1) carries weight (1 - t) on corner i and t on corner j.
    for x0, x1, i, j in ((a, b, 0, 1), (b, c, 1, 2), (c, a, 2, 0)):
        d = x1 - x0
        t = np.clip(((q - x0) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-300), 0.0, 1.0)
        e = q - (x0 + t[..., None] * d)
        dist = np.sqrt((e * e).sum(-1))
        better = dist < best_d
        w = np.zeros(inside.shape + (3,))
        w[..., i], w[..., j] = 1 - t, t
        best_d = np.where(better, dist, best_d)
        best_w = np.where(better[..., None], w, best_w)
    dist = np.where(inside, 0.0, best_d)
    bary = np.where(inside[..., None], bary_in, best_w)
    return dist, bary


def front_surface_points(
    verts: np.ndarray, faces: np.ndarray, camera: PixelCamera, pixels: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The front-most surface point of a mesh under each pixel (a ray along the camera's depth axis).

    Every face is tested, front- or back-facing, so open meshes work too. A pixel outside the projected mesh
    moves to the closest point of the projection (on its silhouette) first; among the faces reaching the hit
    point, the one with the smallest depth there wins.

    Args:
        verts: (V, 3) object-frame vertices; faces: (F, 3) int.
        camera: pixel camera of the image the pixels are in.
        pixels: (P, 2) ``(col, row)``.
    Returns:
        face (P,) int64, bary (P, 3) barycentrics in that face (summing to 1), miss (P,) bool (True where the
        pixel lies outside the projected mesh and the silhouette point was used).
    """
    faces = np.asarray(faces, dtype=np.int64)
    proj = camera.project(np.asarray(verts, dtype=np.float64))  # (V, 3) col, row, depth
    tri = proj[faces]  # (F, 3, 3)
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    dist, bary = _closest_on_triangles(px, tri[:, :, :2])
    dmin = dist.min(axis=1, keepdims=True)
    depth = np.einsum("pfk,fk->pf", bary, tri[:, :, 2])
    depth = np.where(dist <= dmin + _TIE_PX, depth, np.inf)
    face = depth.argmin(axis=1)
    rows = np.arange(len(px))
    return face, bary[rows, face], dmin[:, 0] > _TIE_PX


# ----------------------------------------------------------------------------------------------------------------
# PCK
# ----------------------------------------------------------------------------------------------------------------
def keypoint_transfer_pck(
    verts: Sequence[np.ndarray] | np.ndarray,
    faces: np.ndarray,
    cameras: Sequence[PixelCamera],
    keypoints: np.ndarray,
    box_sizes: np.ndarray,
    alpha: float = 0.1,
    chunk: int = 2_000_000,
) -> dict:
    """PCK of transferring every instance's keypoints to every other instance through the fitted meshes.

    See the module docstring for the protocol. All ordered pairs (A, B), A != B, are compared; a keypoint
    counts for a pair when it is visible in both A and B.

    Args:
        verts: (N, V, 3) fitted meshes (or N arrays (V, 3)), sharing the topology ``faces``.
        faces: (F, 3) int.
        cameras: N fitted pixel cameras, of the original images.
        keypoints: (N, P, 3) annotated ``(x, y, visible)`` in the original images.
        box_sizes: (N,) ``max(w, h)`` of each instance's box in pixels.
        alpha: threshold as a fraction of the target's box size.
        chunk: bound on the pairs x keypoints x corners handled at once (memory).
    Returns:
        ``{"pck", "alpha", "n_instances", "n_pairs" (ordered pairs with at least one keypoint compared),
        "n_keypoints" (transfers compared), "n_correct", "per_keypoint" (P,) PCK or None per keypoint,
        "source_misses" (visible source keypoints outside their own projected mesh), "mean_error" (in units of
        the target's box size)}``; pck and mean_error are None when nothing is compared.
    Raises:
        ValueError for inconsistent shapes.
    """
    V = np.stack([np.asarray(v, dtype=np.float64) for v in verts]) if len(verts) else np.zeros((0, 0, 3))
    f = np.asarray(faces, dtype=np.int64)
    kp = np.asarray(keypoints, dtype=np.float64)
    box = np.asarray(box_sizes, dtype=np.float64).reshape(-1)
    N = V.shape[0]
    if kp.ndim != 3 or kp.shape[0] != N or kp.shape[2] != 3 or len(cameras) != N or box.shape[0] != N:
        raise ValueError(f"need N meshes, cameras, (N, P, 3) keypoints and N box sizes; got {N} meshes, "
                         f"{len(cameras)} cameras, keypoints {kp.shape}, {box.shape[0]} box sizes")
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= V.shape[1])):
        raise ValueError(f"faces must be (F, 3) indices into the {V.shape[1]} vertices, got {f.shape}")
    P = kp.shape[1]
    vis = kp[:, :, 2] > 0  # (N, P)
    out = {"pck": None, "alpha": float(alpha), "n_instances": N, "n_pairs": 0, "n_keypoints": 0, "n_correct": 0,
           "per_keypoint": [None] * P, "source_misses": 0, "mean_error": None}
    if N < 2 or P == 0:
        return out

    # Lift each source keypoint onto its own fitted surface once; pairs only re-use the (face, barycentric).
    src_face = np.zeros((N, P), dtype=np.int64)
    src_bary = np.zeros((N, P, 3))
    misses = 0
    for a in range(N):
        xy = np.where(vis[a][:, None], kp[a, :, :2], 0.0)
        fa, ba, miss = front_surface_points(V[a], f, cameras[a], xy)
        src_face[a], src_bary[a] = fa, ba
        misses += int((miss & vis[a]).sum())

    # Weak perspective is affine, so projecting the barycentric mix of B's corners equals mixing their projections
    # (in perspective, nearly: a face spans a tiny range of depths).
    proj = np.stack([cameras[b].project(V[b])[:, :2] for b in range(N)])  # (N, V, 2)
    thr = alpha * box  # (N,)
    n_cmp = np.zeros(P, dtype=np.int64)
    n_ok = np.zeros(P, dtype=np.int64)
    pair_has = 0
    err_sum = 0.0
    rows = max(1, chunk // max(1, N * P * 3))
    for a0 in range(0, N, rows):
        a1 = min(N, a0 + rows)
        corners = f[src_face[a0:a1]]  # (nA, P, 3) vertex ids
        pts = np.einsum("apk,bapkc->bapc", src_bary[a0:a1], proj[:, corners])  # (N_B, nA, P, 2)
        err = np.linalg.norm(pts - kp[:, None, :, :2], axis=-1)  # (N_B, nA, P)
        valid = vis[:, None, :] & vis[None, a0:a1, :]
        valid[np.arange(a0, a1), np.arange(a1 - a0)] = False  # A == B
        ok = valid & (err <= thr[:, None, None])
        n_cmp += valid.sum(axis=(0, 1))
        n_ok += ok.sum(axis=(0, 1))
        pair_has += int(valid.any(axis=2).sum())
        err_sum += float((np.where(valid, err, 0.0) / np.maximum(box, 1e-12)[:, None, None]).sum())
    total = int(n_cmp.sum())
    out.update(n_pairs=pair_has, n_keypoints=total, n_correct=int(n_ok.sum()), source_misses=misses,
               per_keypoint=[float(o / c) if c else None for o, c in zip(n_ok, n_cmp)])
    if total:
        out["pck"] = float(n_ok.sum() / total)
        out["mean_error"] = err_sum / total
    return out
