"""A template file's frame: which of its axes is up and which is forward.

cmfit works in one object frame (:mod:`deformable.cameras`): **+Z up, -Y forward** (the head or front; +Y towards
the tail or back) and **+X = up x forward**, the object's left, with the bilateral mirror plane ``x = 0``. The
multiplex grid turns azimuth about +Z and the flip camera mirrors x, so a template must be read into that frame.

A mesh file states its own frame with two signed axes, ``up`` and ``forward`` (``"x"``, ``"-y"``, ...). The
rotation ``P`` of :func:`frame_rotation` takes file coordinates into cmfit's, ``X = P @ X_file``; every output a
user reads (cameras, meshes) is taken back with :class:`TemplateFrame`, so that it compares directly with the
user's own ground truth in the file's frame:

* a point: ``X_file = P.T @ X``;
* a camera rotation: ``R_file = R @ P`` (``R @ X = R @ P @ X_file``); scale and translation are unchanged.

Because ``P`` is a signed permutation, both directions are exact in floating point.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["AXES", "DEFAULT_UP", "DEFAULT_FORWARD", "parse_axis", "frame_rotation", "TemplateFrame", "suggest_frame",
           "frame_warning"]

AXES = ("x", "y", "z", "-x", "-y", "-z")
DEFAULT_UP = "z"
DEFAULT_FORWARD = "-y"


def parse_axis(spec: str) -> np.ndarray:
    """(3,) the unit vector of a signed axis name (``"x"``, ``"+y"``, ``"-z"``).

    Raises:
        ValueError for anything else.
    """
    s = str(spec).strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    name = s.lstrip("+-")
    if name not in ("x", "y", "z") or len(s) - len(name) > 1:
        raise ValueError(f"an axis must be one of {', '.join(AXES)}, got {spec!r}")
    v = np.zeros(3)
    v["xyz".index(name)] = sign
    return v


def frame_rotation(up: str = DEFAULT_UP, forward: str = DEFAULT_FORWARD) -> np.ndarray:
    """The proper rotation ``P`` with ``X = P @ X_file`` for a file whose ``up`` and ``forward`` axes are given.

    Rows of ``P``: ``up x forward`` (cmfit's +X), ``-forward`` (+Y), ``up`` (+Z); the defaults give the identity.

    Args:
        up, forward: signed axis names of the file's frame, e.g. ``"y"`` and ``"z"`` for a y-up, z-forward mesh.
    Returns:
        (3, 3) float64 signed permutation with determinant +1.
    Raises:
        ValueError when an axis name is unknown or the two axes are not perpendicular.
    """
    u, f = parse_axis(up), parse_axis(forward)
    if abs(float(u @ f)) > 0:
        raise ValueError(f"up {up!r} and forward {forward!r} must be different axes")
    return np.stack([np.cross(u, f), -f, u])


@dataclass(frozen=True)
class TemplateFrame:
    """The file frame of a template (see the module docstring).

    Attributes:
        up, forward: the file's signed axis names.
    """

    up: str = DEFAULT_UP
    forward: str = DEFAULT_FORWARD

    def __post_init__(self):
        frame_rotation(self.up, self.forward)  # validates

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) ``P``, file coordinates into cmfit's."""
        return frame_rotation(self.up, self.forward)

    @property
    def is_default(self) -> bool:
        return bool(np.array_equal(self.rotation, np.eye(3)))

    def points_from_file(self, X_file: np.ndarray) -> np.ndarray:
        """(..., 3) file-frame points -> (..., 3) cmfit-frame points."""
        return np.asarray(X_file, dtype=np.float64) @ self.rotation.T

    def points_to_file(self, X: np.ndarray) -> np.ndarray:
        """(..., 3) cmfit-frame points -> (..., 3) file-frame points."""
        return np.asarray(X, dtype=np.float64) @ self.rotation

    def rotation_to_file(self, R: np.ndarray) -> np.ndarray:
        """(..., 3, 3) camera rotations acting on cmfit-frame points -> the same cameras on file-frame points."""
        return np.asarray(R, dtype=np.float64) @ self.rotation

    def rotation_from_file(self, R_file: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`rotation_to_file`."""
        return np.asarray(R_file, dtype=np.float64) @ self.rotation.T

    def to_json(self) -> dict:
        return {"up": self.up, "forward": self.forward, "rotation": self.rotation.tolist()}

    @staticmethod
    def from_json(d: dict | None) -> "TemplateFrame":
        """The frame recorded by :meth:`to_json`; the default frame for None (RUNs that predate frames)."""
        if not d:
            return TemplateFrame()
        return TemplateFrame(str(d.get("up", DEFAULT_UP)), str(d.get("forward", DEFAULT_FORWARD)))


def suggest_frame(verts: np.ndarray) -> dict:
    """A guess at a mesh's frame from its shape, for a reported suggestion (an explicit frame always wins).

    The left-right axis is the one about which the vertex set is most nearly mirror-symmetric. Of the other two,
    the longer is taken as front-back and the shorter as up: true of birds, quadrupeds, cars, planes and shoes,
    not of penguins or bottles, so this is a hint, never applied. Signs cannot be told from symmetry alone.

    Args:
        verts: (V, 3) vertices in the file's frame.
    Returns:
        dict with ``mirror_axis``, ``long_axis``, ``up_axis`` (unsigned axis names) and ``asymmetry`` (3,) per
        axis: mean distance of the mirrored vertices to the nearest vertex, over the extent.
    """
    from scipy.spatial import cKDTree

    X = np.asarray(verts, dtype=np.float64)
    X = X - 0.5 * (X.min(0) + X.max(0))
    extent = float(np.ptp(X, axis=0).max()) or 1.0
    tree = cKDTree(X)
    scores = []
    for a in range(3):
        M = X.copy()
        M[:, a] = 2 * np.median(X[:, a]) - M[:, a]  # mirrored about the median plane of that axis
        scores.append(float(tree.query(M)[0].mean()) / extent)
    mirror = int(np.argmin(scores))
    a, b = [k for k in range(3) if k != mirror]
    ext = np.ptp(X, axis=0)
    long_axis, up_axis = (a, b) if ext[a] >= ext[b] else (b, a)
    return {"mirror_axis": "xyz"[mirror], "long_axis": "xyz"[long_axis], "up_axis": "xyz"[up_axis],
            "asymmetry": scores}


def frame_warning(verts: np.ndarray, frame: TemplateFrame) -> str | None:
    """A warning when a mesh's shape suggests another frame than the one declared (:func:`suggest_frame`), or None."""
    sug = suggest_frame(verts)
    left = "xyz"[int(np.argmax(np.abs(np.cross(parse_axis(frame.up), parse_axis(frame.forward)))))]
    fwd = frame.forward.lstrip("+-")
    if sug["mirror_axis"] == left and sug["long_axis"] == fwd:
        return None
    return (f"the template's shape suggests left-right {sug['mirror_axis']} (its mirror plane) and front-back "
            f"{sug['long_axis']} (its longest other axis), up {sug['up_axis']}; the declared frame (up {frame.up}, "
            f"forward {frame.forward}) has left-right {left} and front-back {fwd}. If the file is "
            f"{sug['up_axis']}-up, fit with --up {sug['up_axis']} --forward {sug['long_axis']} (or the negated axes); "
            f"tall categories such as penguins are longest along up, where this hint is wrong")
