"""Third-party cameras and collections in cmfit's conventions, and frame-independent viewpoint metrics.

Everything here converts *into* the conventions of :mod:`deformable.cameras` (object frame with +X left-right,
+Y towards the back / tail, +Z up; camera ``X_c = R @ X`` with x = image right, y = image down, z = away;
pixel camera ``(col, row) = s (R X)_xy + t`` with ``(0, 0)`` the top-left image corner).

PyTorch3D (NeRS's camera estimates)
    Row vectors: ``X_view = X R_p + T``, i.e. ``X_view = R_p^T X + T`` for column vectors. View space has
    +X left, +Y up, +Z away from the camera (into the image). That is our camera frame turned 180 degrees about z,
    a proper rotation ``C = diag(-1, -1, 1)``, so ``R = C R_p^T``. ``FoVPerspectiveCameras`` project
    ``x_ndc = x_view / (z_view tan(fov / 2))`` (same for y); NDC +1 is the left / top edge of the image and the
    shorter image side spans [-1, 1] (the longer one [-aspect, aspect]), so ``col = W/2 - x_ndc min(H, W) / 2``,
    ``row = H/2 - y_ndc min(H, W) / 2``.

SoftRas (its deformation demo's ``camera.npy``)
    The eye of ``(distance, elevation, azimuth)`` (degrees) is
    ``d (cos el sin az, sin el, -cos el cos az)``; ``look_at`` builds rows ``z = normalise(at - eye)``,
    ``x = normalise(up x z)``, ``y = z x x`` (up = +Y) and maps ``X -> r (X - eye)``; the perspective divide is
    ``x / (z tan(angle))`` and the rasteriser puts NDC y = +1 at the *top* row and x = +1 at the right column.
    So pixels are ``col ~ +(r X)_x``, ``row ~ -(r X)_y`` with ``(r X)_z`` the depth: x right, y up, z away is a
    *left-handed* view, and no proper rotation reproduces it for the object itself. It is exactly the physical
    image of the mirrored object ``M X`` (``M = diag(-1, 1, 1)``, the left-right mirror of ShapeNet's frame) under
    the proper rotation ``G = D r M`` with ``D = diag(1, -1, 1)``: ``G (M X) = D r X``. ShapeNet objects are
    left-right symmetric about x = 0, so ``G`` is the ground-truth rotation of the object seen in the image.

Frame-independent metrics
    A fit recovers cameras in the template's frame, ground truth lives in another one; the two differ by one
    unknown rotation ``Q`` of the object frame (``R_i ~ G_i Q``). Relative rotations between views
    ``R_i R_j^T`` do not depend on it (:func:`relative_rotation_errors`); absolute errors are reported after
    solving for ``Q`` (:func:`align_rotations`, orthogonal Procrustes, optionally robust to flipped views).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from deformable import atomic
from deformable.cameras import PixelCamera, geodesic_deg, rotation_angle_deg
from deformable.frame import frame_rotation as _frame_rotation, parse_axis
from deformable.io import load_mesh, save_obj

__all__ = [
    "P3D_TO_CMFIT",
    "rotation_from_pytorch3d",
    "ray_alignment",
    "pixel_camera_from_pytorch3d",
    "project_pytorch3d_fov",
    "softras_eye",
    "softras_look_at",
    "project_softras",
    "rotation_from_softras",
    "pixel_camera_from_softras",
    "relative_rotation_errors",
    "nearest_rotation",
    "RotationAlignment",
    "align_rotations",
    "frame_rotation",
    "write_reoriented_mesh",
    "write_softras_collection",
    "write_ners_collection",
    "link_folder_collection",
    "read_ners_annotations",
]

# PyTorch3D view axes (+X left, +Y up, +Z away) -> ours (x right, y down, z away)
P3D_TO_CMFIT = np.diag([-1.0, -1.0, 1.0])
# SoftRas: image row grows with -y; the left-right mirror of the object frame
_SOFTRAS_D = np.diag([1.0, -1.0, 1.0])
_MIRROR_X = np.diag([-1.0, 1.0, 1.0])


# ----------------------------------------------------------------------------------------------------------------
# PyTorch3D
# ----------------------------------------------------------------------------------------------------------------
def rotation_from_pytorch3d(R_p3d: np.ndarray) -> np.ndarray:
    """Our object-to-camera rotation of a PyTorch3D camera rotation.

    Args:
        R_p3d: (..., 3, 3) PyTorch3D ``R`` (row-vector convention ``X_view = X R + T``).
    Returns:
        (..., 3, 3) ``C R_p^T`` with ``C = diag(-1, -1, 1)``.
    """
    R = np.asarray(R_p3d, dtype=np.float64)
    return P3D_TO_CMFIT @ np.swapaxes(R, -1, -2)


def fov_focal_px(fov_deg: float, height: int, width: int) -> float:
    """The focal length in pixels of a field of view ``fov_deg`` across the image's shorter side (PyTorch3D's
    ``FoVPerspectiveCameras``)."""
    return 0.5 * min(height, width) / math.tan(math.radians(fov_deg) / 2.0)


def project_pytorch3d_fov(X: np.ndarray, R_p3d: np.ndarray, T: np.ndarray, fov_deg: float, height: int,
                          width: int) -> np.ndarray:
    """Reference: pixels of points under a PyTorch3D ``FoVPerspectiveCameras`` (aspect 1), written from its
    documented conventions (row vectors, +X left / +Y up view space, shorter side spanning NDC [-1, 1]).

    Args:
        X: (V, 3) world points.
        R_p3d: (3, 3), T: (3,), fov_deg: vertical/horizontal field of view of the shorter side.
    Returns:
        (V, 3) ``(col, row, z_view)`` in our pixel coordinates (top-left corner at (0, 0)).
    """
    Xv = np.asarray(X, dtype=np.float64) @ np.asarray(R_p3d, dtype=np.float64) + np.asarray(T, dtype=np.float64)
    z = Xv[:, 2]
    k = 1.0 / math.tan(math.radians(fov_deg) / 2.0)
    x_ndc, y_ndc = k * Xv[:, 0] / z, k * Xv[:, 1] / z
    half = 0.5 * min(height, width)
    return np.stack((0.5 * width - x_ndc * half, 0.5 * height - y_ndc * half, z), axis=1)


def ray_alignment(c: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the unit direction ``c`` to the optical axis +z (Rodrigues).

    Args:
        c: (3,) direction in camera coordinates (z > 0).
    Returns:
        (3, 3) ``A`` with ``A c / |c| = (0, 0, 1)``.
    """
    c = np.asarray(c, dtype=np.float64) / np.linalg.norm(c)
    ez = np.array([0.0, 0.0, 1.0])
    v = np.cross(c, ez)
    s, co = np.linalg.norm(v), float(c @ ez)
    if s < 1e-15:
        return np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
    ang = math.atan2(s, co)
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * (K @ K)


def pixel_camera_from_pytorch3d(R_p3d: np.ndarray, T: np.ndarray, fov_deg: float, height: int, width: int,
                                frame: np.ndarray | None = None, along_ray: bool = True) -> PixelCamera:
    """The weak-perspective pixel camera that best stands in for a PyTorch3D perspective camera near the world
    origin (where the object is), exact at the origin.

    An object off the optical axis is seen by a perspective camera along the ray through it, not along the axis:
    to first order its image is the parallel projection along that ray. ``along_ray`` therefore views along the
    ray (``R = A C R_p^T`` with ``A`` the smallest rotation taking the ray to +z, :func:`ray_alignment`), which
    leaves only second-order differences; without it the rotation is off by the ray's angle (8 degrees for a
    car at 15% of the distance off axis) and so is any comparison with a weak-perspective fit.

    Args:
        R_p3d: (3, 3), T: (3,), fov_deg: as :func:`project_pytorch3d_fov`.
        height, width: image size in pixels.
        frame: (3, 3) optional proper rotation ``P`` with ``X_ours = P X_world`` (the template was reoriented
            into our object frame): the camera is returned for ``X_ours``.
        along_ray: view along the ray through the origin (default) instead of the optical axis.
    Returns:
        :class:`PixelCamera` with ``R = [A] C R_p^T P^T``, ``s = f / T_z`` (the image scale across the tilt; along
        it perspective magnifies by a further ``1 / cos`` of the ray's angle), ``t`` the origin's pixel.
    """
    T = np.asarray(T, dtype=np.float64).reshape(3)
    if not T[2] > 0:
        raise ValueError(f"PyTorch3D camera has the world origin behind it (T_z = {T[2]:.4g})")
    f = fov_focal_px(fov_deg, height, width)
    R = rotation_from_pytorch3d(R_p3d)
    if along_ray:
        R = ray_alignment(P3D_TO_CMFIT @ T) @ R
    if frame is not None:
        R = R @ np.asarray(frame, dtype=np.float64).T
    t = np.array([0.5 * width - f * T[0] / T[2], 0.5 * height - f * T[1] / T[2]])
    return PixelCamera(R, f / T[2], t)


# ----------------------------------------------------------------------------------------------------------------
# SoftRas
# ----------------------------------------------------------------------------------------------------------------
def softras_eye(distance, elevation, azimuth) -> np.ndarray:
    """SoftRas's eye position of ``(distance, elevation, azimuth)`` in degrees.

    Args:
        distance, elevation, azimuth: (...) broadcastable.
    Returns:
        (..., 3)
    """
    d, el, az = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (distance, elevation, azimuth)))
    el, az = np.radians(el), np.radians(az)
    return np.stack((d * np.cos(el) * np.sin(az), d * np.sin(el), -d * np.cos(el) * np.cos(az)), axis=-1)


def _normalise(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


def softras_look_at(eye: np.ndarray, at: Sequence[float] = (0.0, 0.0, 0.0),
                    up: Sequence[float] = (0.0, 1.0, 0.0)) -> np.ndarray:
    """SoftRas's look-at rotation ``r`` (rows: camera x, y, z axes in world coordinates); ``X_cam = r (X - eye)``.

    Args:
        eye: (..., 3).
    Returns:
        (..., 3, 3)
    """
    eye = np.asarray(eye, dtype=np.float64)
    at = np.broadcast_to(np.asarray(at, dtype=np.float64), eye.shape)
    up = np.broadcast_to(np.asarray(up, dtype=np.float64), eye.shape)
    z = _normalise(at - eye)
    x = _normalise(np.cross(up, z))
    y = _normalise(np.cross(z, x))
    return np.stack((x, y, z), axis=-2)


def project_softras(X: np.ndarray, distance: float, elevation: float, azimuth: float, image_size: int,
                    viewing_angle: float = 30.0) -> np.ndarray:
    """Reference: pixels of world points as SoftRas's look_at + perspective transform and rasteriser place them.

    Args:
        X: (V, 3) world points.
        image_size: S of the square render.
    Returns:
        (V, 3) ``(col, row, z)``, our pixel coordinates (top-left corner (0, 0); NDC y = +1 is the top row).
    """
    eye = softras_eye(distance, elevation, azimuth)
    r = softras_look_at(eye)
    Xc = (np.asarray(X, dtype=np.float64) - eye) @ r.T
    w = math.tan(math.radians(viewing_angle))
    x, y = Xc[:, 0] / Xc[:, 2] / w, Xc[:, 1] / Xc[:, 2] / w
    S = float(image_size)
    return np.stack(((x + 1.0) * S / 2.0, (1.0 - y) * S / 2.0, Xc[:, 2]), axis=1)


def rotation_from_softras(distance, elevation, azimuth) -> np.ndarray:
    """Ground-truth rotations (ours) of SoftRas viewpoints: ``G = D r M`` (see the module docstring).

    Args:
        distance, elevation, azimuth: (...) degrees, broadcastable.
    Returns:
        (..., 3, 3) proper rotations in SoftRas's world frame (ShapeNet: +Y up).
    """
    r = softras_look_at(softras_eye(distance, elevation, azimuth))
    return _SOFTRAS_D @ r @ _MIRROR_X


def pixel_camera_from_softras(distance: float, elevation: float, azimuth: float, image_size: int,
                              viewing_angle: float = 30.0, frame: np.ndarray | None = None) -> PixelCamera:
    """The weak-perspective pixel camera of a SoftRas view, exact at the world origin (where it looks).

    It projects the *mirrored* object ``M X`` (identical for ShapeNet's symmetric objects).

    Args:
        frame: (3, 3) optional proper rotation ``P`` with ``X_ours = P X_world``.
    Returns:
        :class:`PixelCamera` with ``R = G P^T``, ``s = S / (2 d tan(angle))``, ``t = (S/2, S/2)``.
    """
    R = rotation_from_softras(distance, elevation, azimuth)
    if frame is not None:
        R = R @ np.asarray(frame, dtype=np.float64).T
    s = image_size / (2.0 * float(distance) * math.tan(math.radians(viewing_angle)))
    return PixelCamera(R, s, np.array([image_size / 2.0, image_size / 2.0]))


# ----------------------------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------------------------
def relative_rotation_errors(R_pred: np.ndarray, R_gt: np.ndarray) -> dict:
    """How well fitted cameras reproduce the ground truth's rotations *between views* (frame independent).

    For every pair i < j: ``rel = R_i R_j^T`` (camera j to camera i) against ``G_i G_j^T``.

    Args:
        R_pred, R_gt: (N, 3, 3) object-to-camera rotations of the same N views (N >= 2).
    Returns:
        dict: ``geodesic`` (mean, median, p90 of the angle of ``rel_pred rel_gt^T``), ``angle_diff`` (mean,
        median of ``|angle(rel_pred) - angle(rel_gt)|``), ``n_pairs``, ``frac_below_15`` / ``frac_below_30``
        (of the geodesic errors), ``per_view`` (N,) median geodesic error of the pairs each view is in (a view
        with a wrong camera stands out), and ``pairs`` (P, 2) with ``geodesic_all`` (P,).
    """
    Rp, Rg = np.asarray(R_pred, dtype=np.float64), np.asarray(R_gt, dtype=np.float64)
    if Rp.shape != Rg.shape or Rp.ndim != 3 or Rp.shape[1:] != (3, 3):
        raise ValueError(f"expected two (N, 3, 3) arrays of the same shape, got {Rp.shape} and {Rg.shape}")
    N = Rp.shape[0]
    if N < 2:
        raise ValueError("relative rotations need at least two views")
    i, j = np.triu_indices(N, k=1)
    rel_p = Rp[i] @ np.swapaxes(Rp[j], -1, -2)
    rel_g = Rg[i] @ np.swapaxes(Rg[j], -1, -2)
    geo = geodesic_deg(rel_p, rel_g)
    diff = np.abs(rotation_angle_deg(rel_p) - rotation_angle_deg(rel_g))
    per_view = np.array([np.median(geo[(i == k) | (j == k)]) for k in range(N)])
    return {
        "geodesic": {"mean": float(geo.mean()), "median": float(np.median(geo)), "p90": float(np.percentile(geo, 90))},
        "angle_diff": {"mean": float(diff.mean()), "median": float(np.median(diff))},
        "n_pairs": int(geo.size),
        "frac_below_15": float((geo < 15).mean()),
        "frac_below_30": float((geo < 30).mean()),
        "per_view": per_view,
        "pairs": np.stack((i, j), axis=1),
        "geodesic_all": geo,
    }


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation nearest to M (polar factor with det +1)."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    return U @ np.diag([1.0, 1.0, d]) @ Vt


@dataclass(frozen=True)
class RotationAlignment:
    """The object-frame rotation aligning fitted cameras to ground truth: ``R_pred_i ~ R_gt_i Q``.

    Attributes:
        Q: (3, 3) proper rotation (ours -> theirs object frame: ``X_theirs = Q X_ours``).
        errors: (N,) degrees, ``geodesic(R_pred_i, R_gt_i Q)``.
        inliers: (N,) bool, the views the final Procrustes step used.
    """

    Q: np.ndarray
    errors: np.ndarray
    inliers: np.ndarray

    def summary(self) -> dict:
        e = self.errors
        return {"mean": float(e.mean()), "median": float(np.median(e)), "frac_below_15": float((e < 15).mean()),
                "frac_below_30": float((e < 30).mean()), "n_inliers": int(self.inliers.sum()), "n": int(e.size)}


def align_rotations(R_pred: np.ndarray, R_gt: np.ndarray, robust: bool = True,
                    inlier_deg: float = 30.0) -> RotationAlignment:
    """Best single object-frame rotation ``Q`` with ``R_pred_i ~ R_gt_i Q`` (chordal least squares).

    Plain: ``Q = polar(sum_i R_gt_i^T R_pred_i)``, the orthogonal Procrustes solution. Robust: every view's own
    ``G_i^T R_i`` is a candidate; the one with the smallest median error wins, then Procrustes is re-solved on
    the views within ``inlier_deg`` of it (twice), so a few views fitted back-to-front do not drag ``Q``.

    Args:
        R_pred, R_gt: (N, 3, 3).
    Returns:
        :class:`RotationAlignment`
    """
    Rp, Rg = np.asarray(R_pred, dtype=np.float64), np.asarray(R_gt, dtype=np.float64)
    if Rp.shape != Rg.shape or Rp.ndim != 3 or Rp.shape[1:] != (3, 3) or Rp.shape[0] < 1:
        raise ValueError(f"expected two (N, 3, 3) arrays of the same shape, got {Rp.shape} and {Rg.shape}")
    cand = np.swapaxes(Rg, -1, -2) @ Rp  # (N, 3, 3): Q_i = G_i^T R_i

    def errors(Q):
        return geodesic_deg(Rp, Rg @ Q)

    inl = np.ones(Rp.shape[0], dtype=bool)
    Q = nearest_rotation(cand.sum(0))
    if robust:
        med = [np.median(errors(Qc)) for Qc in cand]
        Q = cand[int(np.argmin(med))]
        for _ in range(2):
            inl = errors(Q) < inlier_deg
            if not inl.any():
                inl = np.ones_like(inl)
            Q = nearest_rotation(cand[inl].sum(0))
    return RotationAlignment(Q=Q, errors=errors(Q), inliers=inl)


# ----------------------------------------------------------------------------------------------------------------
# Frames and files
# ----------------------------------------------------------------------------------------------------------------
def frame_rotation(left_right: str, back: str, up: str) -> np.ndarray:
    """The rotation ``P`` taking a mesh file's frame into ours (``X_ours = P X_file``), named by three axes.

    :func:`deformable.frame.frame_rotation` with ``forward = -back``; for a mirror-symmetric object the sign of
    the left-right axis is immaterial, so it only has to be a third, distinct axis.

    Args:
        left_right, back, up: the file's axes, e.g. ``"x"``, ``"-z"``, ``"+y"``.
    Returns:
        (3, 3) proper rotation.
    Raises:
        ValueError when two of the axes coincide or a name is unknown.
    """

    axes = [np.abs(parse_axis(a)) for a in (left_right, back, up)]
    if np.linalg.matrix_rank(np.stack(axes)) < 3:
        raise ValueError(f"axes {left_right!r}, {back!r}, {up!r} are not distinct")
    b = back.strip().lstrip("+")
    return _frame_rotation(up, b[1:] if b.startswith("-") else "-" + b)


def write_reoriented_mesh(src: str | os.PathLike, dst: str | os.PathLike, P: np.ndarray) -> Path:
    """Write ``src`` rotated by ``P`` (``X' = P X``) as an OBJ at ``dst`` (geometry only; faces unchanged).

    Returns:
        dst as a Path.
    """

    verts, faces = load_mesh(src)
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    save_obj(dst, verts @ np.asarray(P, dtype=np.float64).T, faces)
    return dst


def _atomic_json(path: Path, obj) -> None:
    atomic.write_json(path, obj, indent=1)


def write_softras_collection(source_npy: str | os.PathLike, camera_npy: str | os.PathLike, out: str | os.PathLike,
                             frame: np.ndarray | None = None, viewing_angle: float = 30.0,
                             stride: int = 1) -> list[str]:
    """Turn SoftRas's demo renders into a folder-layout collection with ground-truth cameras.

    Writes ``out/images/<id>.png`` (RGB composited on black, as rendered), ``out/masks/<id>.png`` (255 where
    alpha > 127), ``out/cameras.json`` (:func:`pixel_camera_from_softras`, in the frame ``frame`` maps into) and
    ``out/softras_views.json`` (id -> distance, elevation, azimuth).

    Args:
        source_npy: (N, 4, S, S) uint8 RGBA.
        camera_npy: (N, 3) (distance, elevation, azimuth) degrees.
        frame: (3, 3) ``X_ours = P X_shapenet`` for the cameras (None: ShapeNet's frame).
        stride: keep every stride-th view.
    Returns:
        The ids written, ``view_000`` ... (index in the source arrays).
    Raises:
        ValueError naming the file for arrays of the wrong shape or type, or a view with an empty mask.
    """
    import cv2

    src = np.load(source_npy, mmap_mode="r")
    cams = np.load(camera_npy)
    if src.ndim != 4 or src.shape[1] != 4 or src.shape[2] != src.shape[3]:
        raise ValueError(f"{source_npy}: expected (N, 4, S, S) RGBA renders, got {src.shape}")
    if src.dtype != np.uint8:
        raise ValueError(f"{source_npy}: expected uint8, got {src.dtype}")
    if cams.shape != (src.shape[0], 3):
        raise ValueError(f"{camera_npy}: expected ({src.shape[0]}, 3) (distance, elevation, azimuth), got {cams.shape}")
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    S = src.shape[2]
    ids, cameras, views = [], {}, {}
    for k in range(0, src.shape[0], max(1, int(stride))):
        rgba = np.asarray(src[k]).transpose(1, 2, 0)
        mask = rgba[:, :, 3] > 127
        if not mask.any():
            raise ValueError(f"{source_npy}: view {k} has an empty alpha channel")
        iid = f"view_{k:03d}"
        cv2.imwrite(str(out / "images" / f"{iid}.png"), np.ascontiguousarray(rgba[:, :, 2::-1]))
        cv2.imwrite(str(out / "masks" / f"{iid}.png"), mask.astype(np.uint8) * 255)
        d, el, az = (float(v) for v in cams[k])
        cameras[iid] = pixel_camera_from_softras(d, el, az, S, viewing_angle, frame).to_json()
        views[iid] = {"distance": d, "elevation": el, "azimuth": az}
        ids.append(iid)
    _atomic_json(out / "cameras.json", cameras)
    _atomic_json(out / "softras_views.json", views)
    return ids


def link_folder_collection(src: str | os.PathLike, out: str | os.PathLike,
                           subdirs: Sequence[str] = ("images", "masks")) -> Path:
    """Make ``out`` a folder-layout collection whose ``images/`` and ``masks/`` are links to ``src``'s (nothing is
    copied, so third-party files stay where they are and their licences are respected).

    Returns:
        ``out``.
    Raises:
        ValueError naming the folder when ``src`` lacks one of ``subdirs`` or ``out`` already holds something else.
    """
    src, out = Path(src), Path(out)
    for sub in subdirs:
        if not (src / sub).is_dir():
            raise ValueError(f"{src / sub}: missing")
        link = out / sub
        if link.is_symlink() or link.exists():
            if link.resolve() != (src / sub).resolve():
                raise ValueError(f"{link}: exists and is not a link to {src / sub}")
        else:
            out.mkdir(parents=True, exist_ok=True)
            link.symlink_to((src / sub).resolve(), target_is_directory=True)
    return out


def read_ners_annotations(path: str | os.PathLike) -> dict[str, dict]:
    """NeRS's ``annotations_ners.json``: file stem -> that photo's annotation (bbox, mask, cameras).

    Raises:
        ValueError naming the file when it is not the expected JSON.
    """
    path = Path(path)
    try:
        d = json.loads(path.read_text())
        anns = d["annotations"]
        return {Path(a["filename"]).stem: a for a in anns}
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a NeRS annotation file ({type(e).__name__}: {e})") from None


def write_ners_collection(ners_dir: str | os.PathLike, out: str | os.PathLike, camera: str = "camera_optimized",
                          frame: np.ndarray | None = None) -> list[str]:
    """A folder-layout view of NeRS's car: ``out/images``, ``out/masks`` link to the originals (nothing copied)
    and ``out/cameras.json`` holds NeRS's ``camera`` estimates as pixel cameras (:func:`pixel_camera_from_pytorch3d`),
    in the frame ``frame`` maps into. These are NeRS's estimates, not ground truth.

    Returns:
        The ids (file stems) with an image, a mask and an annotation.
    Raises:
        ValueError naming the file for a missing folder, annotation file or camera field.
    """
    import cv2

    ners_dir, out = Path(ners_dir), Path(out)
    anns = read_ners_annotations(ners_dir / "annotations_ners.json")
    link_folder_collection(ners_dir, out)
    cams, ids = {}, []
    for img in sorted((ners_dir / "images").iterdir()):
        iid = img.stem
        if iid not in anns or not (ners_dir / "masks" / f"{iid}.png").is_file():
            continue
        a = anns[iid]
        if camera not in a:
            raise ValueError(f"{ners_dir / 'annotations_ners.json'}: '{iid}' has no '{camera}'")
        c = a[camera]
        h, w = cv2.imread(str(img), cv2.IMREAD_GRAYSCALE).shape[:2]
        cams[iid] = pixel_camera_from_pytorch3d(np.asarray(c["R"]), np.asarray(c["T"]), float(c["fov"]), h, w,
                                                frame).to_json()
        ids.append(iid)
    _atomic_json(out / "cameras.json", cams)
    return ids
