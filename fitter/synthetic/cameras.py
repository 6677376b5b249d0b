"""The synthetic category's cameras: image sizes, rotations (a realistic distribution or real CUB SfM rotations)
and the weak-perspective camera that frames an instance in its image.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from deformable.cameras import PixelCamera, base_quaternion, quat_from_azelcr, quat_mul, quat_to_matrix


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
