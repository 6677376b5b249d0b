"""Weak-perspective (and object-centred perspective) cameras, rotations and the camera-multiplex grid.

Conventions (every other module follows them; docs/conventions.md#cameras states them for readers)
--------------------------------------------------------------------------------------------------
Object frame
    The template's frame. For birds this is CMR's SfM frame: +X the object's anatomical left, +Y towards the
    tail, +Z up. The bilateral symmetry plane is ``x = 0`` (axis 0 by default).

Camera frame
    ``X_c = R @ X``: x = image right, y = image down, z = depth, **larger z is farther from the viewer**.
    Right-handed, so a camera looking at a point sees it along +z.

Pixel coordinates
    Continuous ``(col, row)``, ``(0, 0)`` the top-left *corner* of the image, rows growing downward.
    Pixel ``[i, j]`` (row i, column j) covers ``[j, j+1) x [i, i+1)``; its centre is ``(j + 0.5, i + 0.5)``.

Pixel camera (:class:`PixelCamera`, what ``cameras.json`` stores, in the original image)
    ``(col, row) = s * (R @ X)[:2] + t``, ``depth = s * (R @ X)[2]``.

Perspective (a camera with a focal length ``f``; docs/conventions.md#perspective)
    ``(col, row) = s * (R @ X)[:2] / (1 + s (R @ X)[2] / f) + t``: a pinhole camera of focal length ``f`` with the
    object's origin at depth ``f / s`` on the ray through ``t``. Without ``f``, weak perspective.

NDC of a square ``S x S`` render (what the rasteriser consumes)
    ``x = 2 * col / S - 1``, ``y = 2 * row / S - 1`` (y points *down*), so the image spans ``[-1, 1]^2`` and
    pixel centres sit at ``(2j + 1 - S) / S``. An NDC camera is ``(s, t, q)`` with
    ``x_ndc = s * (R(q) @ X)[:2] + t`` and ``z_ndc = s * (R(q) @ X)[2]``.

Rotations
    Unit quaternions ``q = (w, x, y, z)``, Hamilton product, scalar first; ``R(q) X = q (0, X) q*``.
    Euler triples ``(az, el, cr)`` are rotations about the *camera* axes y, x, z, azimuth applied first:
    ``R(az, el, cr) = R_z(cr) R_x(el) R_y(az)``.
    The base (head-on) view ``R_base`` is +90 degrees about x: object up (+Z) -> image up (-y), object +Y (tail)
    -> away from the viewer (+z), object +X -> image right (+x). Multiplex camera k is
    ``R_k = R_x(el_k) R_y(az_k) R_base``.

Viewing-sphere coordinates (plots and the distribution metrics)
    ``p = R_z(-90) R_x(90) R_base R^T (0, 0, -1)``, ``az = atan2(p_y, p_x)``, ``el = acos(p_z / |p|) - 90``.
    A grid camera (az_k, el_k) maps to ``(-az_k mod 360, el_k)``; positive elevation means the camera is above.

Flip (reflection) camera
    Mirroring the object in x and the image left-right maps ``R -> M R M`` with ``M = diag(-1, 1, 1)``,
    i.e. ``q -> (w, x, -y, -z)``; ``t_x -> -t_x`` in NDC and ``t_col -> W - t_col`` in pixels.

Crops
    A :class:`CropTransform` is a square window of side ``side`` (original pixels) with top-left corner ``(x0, y0)``,
    resized to ``size`` pixels. Crop pixel = ``(original - (x0, y0)) * size / side``. Cameras move between the
    original image and a crop exactly, because a crop-and-resize is a similarity transform of the image plane.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

__all__ = [
    "NDCCameras",
    "PixelCamera",
    "CropTransform",
    "quat_mul",
    "quat_conjugate",
    "quat_normalize",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_from_axis_angle",
    "quat_from_azelcr",
    "azelcr_from_quat",
    "base_quaternion",
    "multiplex_grid",
    "viewpoint_azel",
    "rotation_error_deg",
    "rotation_angle_deg",
    "geodesic_deg",
    "random_rotation_quats",
    "check_focal",
]


# ----------------------------------------------------------------------------------------------------------------
# Quaternions (torch, batched over any leading shape)
# ----------------------------------------------------------------------------------------------------------------
def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a (x) b``.

    Args:
        a, b: (..., 4) quaternions (w, x, y, z), broadcastable.
    Returns:
        (..., 4)
    """
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) -> (..., 4): the inverse of a unit quaternion."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """(..., 4) -> (..., 4) unit quaternions."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of (not necessarily unit) quaternions.

    Args:
        q: (..., 4) quaternions (w, x, y, z); normalised here.
    Returns:
        (..., 3, 3) with ``R @ X == q (0, X) q*``.
    """
    w, x, y, z = quat_normalize(q).unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions of rotation matrices, with ``w >= 0``.

    Uses the largest-diagonal branch for each matrix, which is stable for every rotation.

    Args:
        R: (..., 3, 3) rotation matrices.
    Returns:
        (..., 4) quaternions (w, x, y, z).
    """
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = torch.stack(
        (
            torch.stack((1 + tr, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]), -1),
            torch.stack((m[:, 2, 1] - m[:, 1, 2], 1 + 2 * m[:, 0, 0] - tr, m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0]), -1),
            torch.stack((m[:, 0, 2] - m[:, 2, 0], m[:, 0, 1] + m[:, 1, 0], 1 + 2 * m[:, 1, 1] - tr, m[:, 1, 2] + m[:, 2, 1]), -1),
            torch.stack((m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 + 2 * m[:, 2, 2] - tr), -1),
        ),
        dim=1,
    )  # (n, 4 branches, 4); branch b has component b equal to 4 * q_b^2 (up to scale)
    diag = torch.stack((tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]), -1)
    best = diag.argmax(-1)
    q = cand[torch.arange(m.shape[0]), best]
    q = quat_normalize(q)
    q = torch.where(q[:, :1] < 0, -q, q)
    return q.reshape(R.shape[:-2] + (4,))


def quat_from_axis_angle(axis: Sequence[float] | torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Quaternion of a rotation by ``angle`` (radians) about a unit ``axis``.

    Args:
        axis: (3,) or (..., 3) unit axis.
        angle: (...) radians.
    Returns:
        (..., 4)
    """
    angle = torch.as_tensor(angle)
    axis = torch.as_tensor(axis, dtype=angle.dtype, device=angle.device)
    half = 0.5 * angle
    return torch.cat((torch.cos(half)[..., None], torch.sin(half)[..., None] * axis), dim=-1)


def quat_from_azelcr(az: torch.Tensor, el: torch.Tensor, cr: torch.Tensor) -> torch.Tensor:
    """``q_z(cr) (x) q_x(el) (x) q_y(az)``: rotations about the camera axes, azimuth first (radians).

    Args:
        az, el, cr: (...) broadcastable radians.
    Returns:
        (..., 4)
    """
    az, el, cr = torch.broadcast_tensors(torch.as_tensor(az), torch.as_tensor(el), torch.as_tensor(cr))
    qy = quat_from_axis_angle((0.0, 1.0, 0.0), az)
    qx = quat_from_axis_angle((1.0, 0.0, 0.0), el)
    qz = quat_from_axis_angle((0.0, 0.0, 1.0), cr)
    return quat_mul(qz, quat_mul(qx, qy))


def azelcr_from_quat(q: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`quat_from_azelcr`: ``R = R_z(cr) R_x(el) R_y(az)``.

    Args:
        q: (..., 4)
    Returns:
        (..., 3) radians (az, el, cr), el in [-pi/2, pi/2].
    """
    R = quat_to_matrix(q)
    # R = Rz(c) Rx(e) Ry(a): R[2,1] = sin e, R[2,0] = -cos e sin a, R[2,2] = cos e cos a,
    # R[0,1] = -sin c cos e, R[1,1] = cos c cos e.
    el = torch.asin(R[..., 2, 1].clamp(-1.0, 1.0))
    az = torch.atan2(-R[..., 2, 0], R[..., 2, 2])
    cr = torch.atan2(-R[..., 0, 1], R[..., 1, 1])
    return torch.stack((az, el, cr), dim=-1)


def base_quaternion(dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> torch.Tensor:
    """(4,) the head-on view R_base: +90 degrees about x."""
    return quat_from_axis_angle((1.0, 0.0, 0.0), torch.tensor(math.pi / 2, dtype=dtype, device=device))


def random_rotation_quats(n: int, generator: torch.Generator | None = None, dtype=torch.float32) -> torch.Tensor:
    """(n, 4) rotations uniform on SO(3) (normalised Gaussians), ``w >= 0``."""
    q = quat_normalize(torch.randn(n, 4, generator=generator, dtype=dtype))
    return torch.where(q[:, :1] < 0, -q, q)


def check_focal(focal: object) -> float:
    """A focal length in pixels as a float: a number, finite and above 0 (docs/conventions.md#perspective).

    Raises:
        ValueError: anything else (a string, a boolean, 0, a negative or non-finite number).
    """
    if isinstance(focal, bool) or not isinstance(focal, (int, float)) or not math.isfinite(focal) or focal <= 0:
        raise ValueError(f"focal is a focal length in pixels of the original images (a number above 0), "
                         f"got {focal!r:.50}")
    return float(focal)


# ----------------------------------------------------------------------------------------------------------------
# Projection, reflection, the multiplex grid
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NDCCameras:
    """A batch of cameras in the NDC of square renders (the optimiser's and the networks' camera): weak perspective,
    or object-centred perspective when ``inv_focal`` is given.

    Weak perspective: ``x_ndc = s * (R(q) @ X)[:2] + t`` and ``z_ndc = s * (R(q) @ X)[2]`` (module docstring).
    Object-centred perspective (docs/conventions.md#perspective): a pinhole camera of focal length ``f`` (NDC)
    sees the object's origin at depth ``f / s`` on the ray through ``t``, so ``x_ndc = s * X_c[:2] / (1 + k X_c[2])
    + t`` with ``X_c = R(q) @ X`` and ``k = s / f = s * inv_focal``; the depth stays ``s * X_c[2]``. The
    distance follows the scale: a camera that sees the object larger is nearer, and sees it in stronger
    perspective. ``inv_focal`` 0 is weak perspective.

    Any leading batch shape ``(...)``, the same for all fields; :class:`PixelCamera` is the original-image twin
    that files hold, and :meth:`CropTransform.camera_to_ndc` / :meth:`CropTransform.camera_from_ndc` convert
    between them (``inv_focal`` from :meth:`CropTransform.inv_focal_ndc`).

    Attributes:
        s: (...) scales.
        t: (..., 2) translations.
        q: (..., 4) rotation quaternions (not necessarily normalised while an optimiser moves them).
        inv_focal: (...) one over the focal length in NDC, or None: weak perspective.
    """

    s: torch.Tensor
    t: torch.Tensor
    q: torch.Tensor
    inv_focal: torch.Tensor | None = None

    def __post_init__(self):
        shape = tuple(self.s.shape)
        if tuple(self.t.shape) != shape + (2,) or tuple(self.q.shape) != shape + (4,):
            raise ValueError(f"NDCCameras: s {tuple(self.s.shape)}, t {tuple(self.t.shape)} and q "
                             f"{tuple(self.q.shape)} do not share a batch shape")
        if self.inv_focal is not None and tuple(self.inv_focal.shape) != shape:
            raise ValueError(f"NDCCameras: inv_focal {tuple(self.inv_focal.shape)} does not match s {shape}")

    def with_poses(self, s: torch.Tensor, t: torch.Tensor, q: torch.Tensor) -> "NDCCameras":
        """Cameras of other poses (the same batch shape) with these cameras' projection (their ``inv_focal``)."""
        return NDCCameras(s, t, q, self.inv_focal)

    @property
    def shape(self) -> torch.Size:
        return self.s.shape

    def __len__(self) -> int:
        return self.s.shape[0]

    def __getitem__(self, index) -> "NDCCameras":
        """Index the batch dimensions (an int, a slice, a mask or an index tensor, or a tuple of them)."""
        f = None if self.inv_focal is None else self.inv_focal[index]
        return NDCCameras(self.s[index], self.t[index], self.q[index], f)

    def reshape(self, *shape: int) -> "NDCCameras":
        """The same cameras with batch shape ``shape``."""
        f = None if self.inv_focal is None else self.inv_focal.reshape(*shape)
        return NDCCameras(self.s.reshape(*shape), self.t.reshape(*shape, 2), self.q.reshape(*shape, 4), f)

    def detach(self) -> "NDCCameras":
        f = None if self.inv_focal is None else self.inv_focal.detach()
        return NDCCameras(self.s.detach(), self.t.detach(), self.q.detach(), f)

    def to(self, *args, **kwargs) -> "NDCCameras":
        """``Tensor.to`` on every field (device and / or dtype)."""
        f = None if self.inv_focal is None else self.inv_focal.to(*args, **kwargs)
        return NDCCameras(self.s.to(*args, **kwargs), self.t.to(*args, **kwargs), self.q.to(*args, **kwargs), f)

    @staticmethod
    def cat(cameras: Sequence["NDCCameras"], dim: int = 0) -> "NDCCameras":
        """Concatenate along batch dimension ``dim`` (non-negative); all weak perspective, or all not."""
        perspective = {c.inv_focal is not None for c in cameras}
        if len(perspective) > 1:
            raise ValueError("NDCCameras.cat: weak-perspective and perspective cameras cannot be mixed")
        f = torch.cat([c.inv_focal for c in cameras], dim) if perspective == {True} else None
        return NDCCameras(torch.cat([c.s for c in cameras], dim), torch.cat([c.t for c in cameras], dim),
                          torch.cat([c.q for c in cameras], dim), f)

    def rotations(self) -> torch.Tensor:
        """(..., 3, 3) the rotation matrices ``R(q)``."""
        return quat_to_matrix(self.q)

    def project(self, verts: torch.Tensor) -> torch.Tensor:
        """Projection into NDC (weak or object-centred perspective, class docstring), camera n projecting shape n.

        Args:
            verts: (N, V, 3) object-frame points, or (V, 3) shared by every camera; the cameras' batch shape is (N,).
        Returns:
            (N, V, 3): ``(s R X / (1 + k (R X)_z) + t, s (R X)_z)``, ``k = s * inv_focal`` (0: weak perspective).
        """
        R = self.rotations()
        xc = torch.einsum("nij,nvj->nvi", R, verts.expand(R.shape[0], -1, -1) if verts.dim() == 2 else verts)
        xy = self.s[:, None, None] * xc[..., :2]
        if self.inv_focal is not None:
            # A point nearer than a tenth of the object's distance would be behind or at the pinhole: such a
            # focal length is not a photo's, and the clamp keeps the projection finite while the scale moves.
            k = (self.s * self.inv_focal)[:, None]
            xy = xy / (1.0 + k * xc[..., 2]).clamp_min(0.1)[..., None]
        z = self.s[:, None] * xc[..., 2]
        return torch.cat((xy + self.t[:, None, :], z[..., None]), dim=-1)

    def flipped(self) -> "NDCCameras":
        """The reflection cameras (docs/conventions.md#reflection): rendering the x-mirrored object with them gives
        the left-right mirrored image; ``t -> (-t_x, t_y)`` and ``q -> (w, x, -y, -z)`` (the depths are the
        same, so this holds in perspective too)."""
        return self.with_poses(self.s, self.t * self.t.new_tensor([-1.0, 1.0]),
                          self.q * self.q.new_tensor([1.0, 1.0, -1.0, -1.0]))

    def depth_reversed(self) -> "NDCCameras":
        """The depth-reversed twins ``R' = D R M`` (``D = diag(1, 1, -1)``, ``M = diag(-1, 1, 1)``), s and t kept:
        they project the x-mirrored object where these cameras project the object, with depth reversed, so a
        mirror-symmetric shape has the same silhouette under both (the weak-perspective ambiguity;
        docs/conventions.md#reflection; in perspective only nearly, the near and far parts trading sizes).
        ``q' = (0, 0, 1, 0) (x) (w, x, -y, -z)``: a half-turn about the camera's y axis after the flip camera's
        rotation."""
        half_turn_y = self.q.new_tensor([0.0, 0.0, 1.0, 0.0]).expand_as(self.q)
        return self.with_poses(self.s, self.t,
                               quat_mul(half_turn_y, self.q * self.q.new_tensor([1.0, 1.0, -1.0, -1.0])))


def multiplex_grid(
    n_az: int = 8,
    n_el: int = 5,
    elevation: float | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Initial rotations of a camera-multiplex (docs/conventions.md#multiplex-grid), azimuth-major.

    Args:
        n_az: azimuths 0, 360/n_az, ... degrees.
        n_el: elevations ``linspace(-90, 90, n_el + 1, endpoint=False)[1:]`` (-60..60 for 5), or
            ``[elevation]`` when ``elevation`` is given (the car grid, 8 x 1 at 20 degrees).
    Returns:
        (n_az * n_el, 4) quaternions ``q_x(el) (x) q_y(az) (x) q_base``.
    """
    az = torch.arange(n_az, dtype=torch.float64) * (2 * math.pi / n_az)
    if elevation is not None:
        el = torch.full((n_el,), math.radians(elevation), dtype=torch.float64)
    else:
        el = torch.linspace(-math.pi / 2, math.pi / 2, n_el + 2, dtype=torch.float64)[1:-1]
    A, E = torch.meshgrid(az, el, indexing="ij")
    q = quat_mul(quat_from_azelcr(A.reshape(-1), E.reshape(-1), torch.zeros(A.numel(), dtype=torch.float64)),
                 base_quaternion(torch.float64))
    return q.to(dtype=dtype, device=device)


def viewpoint_azel(q: torch.Tensor) -> torch.Tensor:
    """Viewing-sphere coordinates of cameras (docs/conventions.md#viewing-sphere), used by the distribution metrics and plots.

    Args:
        q: (..., 4) camera rotations.
    Returns:
        (..., 2) degrees: azimuth in [-180, 180], elevation in [-90, 90].
    """
    R = quat_to_matrix(q)
    d = torch.einsum("...ji,j->...i", R, R.new_tensor([0.0, 0.0, -1.0]))  # R^T (0, 0, -1): towards the camera
    rx90 = quat_to_matrix(quat_from_axis_angle((1.0, 0.0, 0.0), torch.tensor(math.pi / 2, dtype=R.dtype)))
    rzm90 = quat_to_matrix(quat_from_axis_angle((0.0, 0.0, 1.0), torch.tensor(-math.pi / 2, dtype=R.dtype)))
    M = (rzm90 @ rx90 @ quat_to_matrix(base_quaternion(R.dtype))).to(R.device)
    p = torch.einsum("ij,...j->...i", M, d)
    az = torch.rad2deg(torch.atan2(p[..., 1], p[..., 0]))
    # el = acos(p_z / |p|) - 90 degrees, i.e. -asin(p_z / |p|), which is accurate near the poles
    el = -torch.rad2deg(torch.asin((p[..., 2] / p.norm(dim=-1).clamp_min(1e-12)).clamp(-1.0, 1.0)))
    return torch.stack((az, el), dim=-1)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle of rotation matrices, in degrees.

    ``atan2(sin, cos)`` of the angle's sine (half the norm of the skew part) and cosine (``(tr R - 1) / 2``):
    accurate near 0 and 180 degrees, where ``acos((tr R - 1) / 2)`` loses half the digits.

    Args:
        R: (..., 3, 3) rotation matrices.
    Returns:
        (...) float64 degrees in [0, 180].
    """
    R = np.asarray(R, dtype=np.float64)
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    v = np.stack((R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]), axis=-1)
    sin = 0.5 * np.linalg.norm(v, axis=-1)
    return np.degrees(np.arctan2(sin, cos))


def geodesic_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotation matrices: :func:`rotation_angle_deg` of ``A B^T``.

    Args:
        A, B: (..., 3, 3) broadcastable.
    Returns:
        (...) float64 degrees in [0, 180].
    """
    A, B = np.asarray(A, dtype=np.float64), np.asarray(B, dtype=np.float64)
    return rotation_angle_deg(A @ np.swapaxes(B, -1, -2))


def rotation_error_deg(q_pred: torch.Tensor, q_gt: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations given as quaternions, handling the q / -q double cover (docs/conventions.md#metrics); for
    matrices, :func:`geodesic_deg` (or ``fitter.results.metrics.rotation_errors``, through this function).

    Args:
        q_pred, q_gt: (..., 4)
    Returns:
        (...) degrees in [0, 180].
    """
    dot = (quat_normalize(q_pred) * quat_normalize(q_gt)).sum(-1).abs().clamp(max=1.0)
    return torch.rad2deg(2 * torch.acos(dot))


# ----------------------------------------------------------------------------------------------------------------
# Pixel cameras and crops (numpy, one instance at a time: this is I/O, not the optimiser's hot path)
# ----------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PixelCamera:
    """A camera in pixel coordinates of the original image (the ``cameras.json`` schema): weak perspective, or
    object-centred perspective with a focal length (:class:`NDCCameras`; docs/conventions.md#perspective).

    ``(col, row) = s * X_c[:2] / (1 + s X_c[2] / focal) + t`` with ``X_c = R @ X`` (``focal`` None: weak
    perspective, ``s * X_c[:2] + t``); ``depth = s * X_c[2]``. See the module docstring.
    """

    R: np.ndarray  # (3, 3)
    s: float
    t: np.ndarray  # (2,)
    focal: float | None = None   # pixels; None: weak perspective

    def project(self, X: np.ndarray) -> np.ndarray:
        """(V, 3) object points -> (V, 3) (col, row, depth)."""
        Xc = np.asarray(X, dtype=np.float64) @ np.asarray(self.R, dtype=np.float64).T
        xy = self.s * Xc[:, :2]
        if self.focal is not None:   # the clamp of NDCCameras.project
            xy = xy / np.maximum(1.0 + self.s * Xc[:, 2:] / self.focal, 0.1)
        return np.concatenate((xy + self.t, self.s * Xc[:, 2:]), axis=1)

    def project_canvas_ndc(self, X: np.ndarray, side: float) -> np.ndarray:
        """Project object points into the NDC of a square canvas whose top-left corner is the image's.

        A canvas of side ``max(H, W)`` holds the whole image, so one render of it, cropped to ``H x W``, is the
        image's render.

        Args:
            X: (V, 3) object-frame points.
            side: canvas side S in original pixels.
        Returns:
            (V, 3) float64 ``(x, y, z)``: ``x, y = 2 (col, row) / S - 1`` and ``z = 2 depth / S``.
        """
        p = self.project(X)
        return np.concatenate((2.0 * p[:, :2] / side - 1.0, 2.0 * p[:, 2:] / side), axis=1)

    def flipped(self, width: float) -> "PixelCamera":
        """Camera of the x-mirrored object in the left-right mirrored image of the given width."""
        M = np.diag([-1.0, 1.0, 1.0])
        return PixelCamera(M @ self.R @ M, self.s, np.array([width - self.t[0], self.t[1]]), self.focal)

    def depth_reversed(self) -> "PixelCamera":
        """The depth-reversed twin ``D R M`` (as :meth:`NDCCameras.depth_reversed`): the same silhouette for a
        mirror-symmetric object, opposite depth order."""
        R = np.diag([1.0, 1.0, -1.0]) @ np.asarray(self.R, dtype=np.float64) @ np.diag([-1.0, 1.0, 1.0])
        return PixelCamera(R, self.s, np.asarray(self.t, dtype=np.float64).copy(), self.focal)

    def with_rotation(self, R: np.ndarray) -> "PixelCamera":
        """The same camera (scale, translation, focal length) with rotation ``R`` (3, 3)."""
        return PixelCamera(np.asarray(R, dtype=np.float64), self.s, np.asarray(self.t, dtype=np.float64), self.focal)

    def to_json(self) -> dict:
        d = {"R": np.asarray(self.R).tolist(), "s": float(self.s), "t": [float(v) for v in self.t]}
        if self.focal is not None:
            d["focal"] = float(self.focal)
        return d

    @staticmethod
    def from_json(d: dict) -> "PixelCamera":
        R = np.asarray(d["R"], dtype=np.float64).reshape(3, 3)
        t = np.asarray(d["t"], dtype=np.float64).reshape(2)
        s = float(d["s"])
        focal = None if d.get("focal") is None else check_focal(float(d["focal"]))
        if not (np.all(np.isfinite(R)) and np.isfinite(s) and np.all(np.isfinite(t))):
            raise ValueError(f"camera has non-finite entries: {d}")
        return PixelCamera(R, s, t, focal)

    @property
    def quaternion(self) -> np.ndarray:
        """(4,) the rotation as a unit quaternion (w >= 0)."""
        return matrix_to_quat(torch.as_tensor(self.R, dtype=torch.float64)).numpy()


@dataclass(frozen=True)
class CropTransform:
    """A square crop of the original image, resized to ``size`` x ``size`` pixels.

    ``crop_pixel = (original_pixel - (x0, y0)) * size / side``.
    """

    x0: float
    y0: float
    side: float
    size: int

    @property
    def zoom(self) -> float:
        """Crop pixels per original pixel."""
        return self.size / self.side

    def to_crop(self, pts: np.ndarray) -> np.ndarray:
        """(..., 2) original (col, row) -> crop (col, row)."""
        return (np.asarray(pts, dtype=np.float64) - (self.x0, self.y0)) * self.zoom

    def to_original(self, pts: np.ndarray) -> np.ndarray:
        """(..., 2) crop (col, row) -> original (col, row)."""
        return np.asarray(pts, dtype=np.float64) / self.zoom + (self.x0, self.y0)

    def inv_focal_ndc(self, focal: float | None) -> float:
        """One over a focal length of ``focal`` original pixels in this crop's NDC (0 for None: weak perspective).

        A crop-and-resize scales the focal length as it scales ``s``, so ``s * inv_focal`` (the object's inverse
        distance, :class:`NDCCameras`) is the same in every crop and at every resolution.
        """
        return 0.0 if focal is None else self.side / (2.0 * float(focal))

    def camera_to_ndc(self, cam: PixelCamera) -> tuple[float, np.ndarray, np.ndarray]:
        """An original-image pixel camera as an NDC camera of this crop.

        Returns:
            s (float), t (2,), q (4,)
        """
        k = self.zoom
        s_ndc = 2.0 * k * cam.s / self.size
        t_ndc = 2.0 * k * (np.asarray(cam.t) - (self.x0, self.y0)) / self.size - 1.0
        return s_ndc, t_ndc, cam.quaternion

    def camera_from_ndc(self, s: float, t: np.ndarray, q: np.ndarray, focal: float | None = None) -> PixelCamera:
        """Inverse of :meth:`camera_to_ndc`: an NDC camera of this crop as an original-image pixel camera (of focal
        length ``focal`` original pixels: the NDC camera's ``inv_focal`` is :meth:`inv_focal_ndc` of it)."""
        k = self.zoom
        s_pix = float(s) * self.size / (2.0 * k)
        t_pix = (np.asarray(t, dtype=np.float64) + 1.0) * self.size / (2.0 * k) + (self.x0, self.y0)
        R = quat_to_matrix(torch.as_tensor(np.asarray(q), dtype=torch.float64)).numpy()
        return PixelCamera(R, s_pix, t_pix, focal)
