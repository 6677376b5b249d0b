"""The category suite: synthetic collections of real templates, made by a generator that is not the fitter's model.

Generality is measured on these (``bench/categories.py``), not on the built-in bird alone. For each category a
real template file (``../shared/data/templates/``) is posed, deformed, painted, lit and rendered here, by code
that shares nothing with the fitter's shape space, texture basis or soft rasteriser:

* **Shapes**: the file's own mesh (dense or not, any genus: the fitter only ever sees its shrink-wrap), scaled per
  axis, tapered, with the front part (neck, head, bonnet) bent up or down, and for animals each leg swung by its
  own angle and each wing lifted by its own angle (asymmetric poses), plus a few smooth bumps.
* **Appearance**: what real categories share, colours of regions of the body (top, belly, front, extremities) drawn
  once per category and varied per instance, under each instance's own procedural pattern (stripes, patches,
  two-tone with a noisy boundary, or colours taken from a real photo) at a random strength; Lambertian shading
  under a random light with ambient light, on cluttered backgrounds.
* **Rendering**: a hard z-buffered painter's-algorithm rasteriser (OpenCV polygon fill, 2x supersampling),
  per-pixel interpolated normals. Non-square images, off-centre objects, cameras with a few degrees of roll.
* **Viewpoints**: azimuth over the full circle; elevations as real data sets show them (birds: CUB's own SfM
  cameras when ``../shared/data/cub_sfm`` is present, otherwise mostly -10 to 40; cars 0 to 30; animals -20 to 50).
  ``<category>_tilted`` (:func:`suite_category`) is any category under CUB's SfM cameras instead: leaning in its
  images as CUB's perched birds do, which the upright categories never are.
* **Projection**: weak perspective, as the fitter's default cameras. ``<category>_close`` is any category
  photographed close up instead: a pinhole camera whose focal length is the image's longer side (a 53-degree
  field of view across it), so the object, filling half to 85% of the image, is 2.4 to 4 half-lengths away and its
  near end is magnified 1.7 to 2.4 times as much as its far end (docs/conventions.md#perspective).

Each category differs only in its template file and the file's declared frame (:mod:`deformable.frame`); the
collection is written in that frame (template, ground-truth cameras and meshes), as a user's data would be.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from deformable.cameras import PixelCamera
from deformable.frame import TemplateFrame
from deformable.io import load_mesh, load_mesh_with_sphere, save_obj
from fitter.inputs.collection import read_cameras_json, write_cameras_json
from fitter.synthetic import (
    CameraDistribution,
    fit_camera_to_image,
    random_background,
    read_sfm_rotations,
    sample_rotations,
)
from deformable.template import load_template

__all__ = ["Category", "SUITE", "suite_category", "SuiteSettings", "QUICK", "FULL", "find_data_dir", "make_category_collection",
           "deform", "AppearancePlan", "appearance_plan", "region_albedo", "paint", "render_hard", "write_in_frame"]


@dataclass(frozen=True)
class Category:
    """One row of the suite.

    Attributes:
        name: row name; template: file name under ``templates/``; up, forward: the file's frame.
        kind: "bird", "quadruped" or "rigid" (which pose deformations apply).
        elevation: (lo, hi) degrees where most views lie; 15% are drawn up to 15 degrees beyond.
        sfm: draw the rotations from CUB's SfM cameras when available (birds).
        focal: the photos' focal length in units of the image's longer side (one camera for the collection), or
            None: weak perspective.
    """

    name: str
    template: str
    up: str
    forward: str
    kind: str
    elevation: tuple[float, float]
    sfm: bool = False
    focal: float | None = None

    @property
    def frame(self) -> TemplateFrame:
        return TemplateFrame(self.up, self.forward)


SUITE: tuple[Category, ...] = (
    Category("bird", "bird_ucmr555.obj", "z", "-y", "bird", (-10.0, 40.0), sfm=True),
    Category("penguin", "penguin.obj", "y", "z", "bird", (-10.0, 40.0)),
    Category("cow", "csm_cow_2.off", "z", "-y", "quadruped", (-20.0, 50.0)),
    Category("horse", "csm_horse_2.off", "z", "-y", "quadruped", (-20.0, 50.0)),
    Category("sheep", "csm_sheep.off", "z", "-y", "quadruped", (-20.0, 50.0)),
    Category("bear", "csm_bear.off", "z", "-y", "quadruped", (-20.0, 50.0)),
    Category("car", "car_ners_642.obj", "y", "z", "rigid", (0.0, 30.0)),
    Category("aeroplane", "csm_aeroplane_final.off", "z", "-y", "rigid", (-10.0, 40.0)),
    Category("boot", "boot_genus12.obj", "y", "x", "rigid", (0.0, 40.0)),
)


TILTED_SUFFIX = "_tilted"
CLOSE_SUFFIX = "_close"
# The close-range rows' focal length over the image's longer side: a phone's wide lens, a car photographed from a
# few metres (ners_car's photos: 0.65 of their longer side).
CLOSE_FOCAL = 1.0


def suite_category(name: str, data_dir: str | Path | None = None) -> Category:
    """The suite's row ``name``; for ``<row>_tilted`` that row under CUB's SfM cameras (``Category.sfm``), for
    ``<row>_close`` photographed close up (``Category.focal``: :data:`CLOSE_FOCAL`).

    The SfM cameras lean the object in its images (a bird's up axis 36 degrees from the image's at the median),
    so a tilted row measures the rolled starts (``FitConfig.init_max_roll``) on a category other than the bird.

    Raises:
        KeyError: no such row.
        FileNotFoundError: a tilted row without ``cub_sfm/anno_train.mat`` in the shared data folder.
    """
    rows = {c.name: c for c in SUITE}
    if name in rows:
        return rows[name]
    if name.endswith(CLOSE_SUFFIX) and name[:-len(CLOSE_SUFFIX)] in rows:
        return replace(rows[name[:-len(CLOSE_SUFFIX)]], name=name, focal=CLOSE_FOCAL)
    base = name[:-len(TILTED_SUFFIX)] if name.endswith(TILTED_SUFFIX) else None
    if base not in rows:
        raise KeyError(f"no suite category {name!r}: one of {sorted(rows)}, or one of them + {TILTED_SUFFIX!r} "
                       f"or {CLOSE_SUFFIX!r}")
    data_dir = Path(data_dir) if data_dir is not None else find_data_dir()
    if data_dir is None or not (data_dir / "cub_sfm" / "anno_train.mat").is_file():
        raise FileNotFoundError(f"{name}: CUB's SfM cameras (cub_sfm/anno_train.mat in the shared data folder "
                                f"{data_dir}) are not there")
    return replace(rows[base], name=name, sfm=True)


@dataclass(frozen=True)
class SuiteSettings:
    """Collection size and image size (the fitter's settings are its defaults, the same for every category)."""

    n: int = 100
    size: int = 160          # longer image side in pixels; the shorter is 70-100% of it
    seed: int = 0


FULL = SuiteSettings()
QUICK = SuiteSettings(n=32, size=112)


def find_data_dir(start: str | Path | None = None) -> Path | None:
    """``../shared/data`` next to the project root (or ``$CMFIT_SHARED_DATA``), None when absent."""
    import os

    env = os.environ.get("CMFIT_SHARED_DATA")
    if env:
        return Path(env) if Path(env).is_dir() else None
    root = Path(start) if start is not None else Path(__file__).resolve().parents[2]  # the project root
    for cand in (root.parent / "shared" / "data", root / "shared" / "data"):
        if (cand / "templates").is_dir():
            return cand
    return None


# ----------------------------------------------------------------------------------------------------------------
# Shapes
# ----------------------------------------------------------------------------------------------------------------
def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _bend(X: np.ndarray, w: np.ndarray, R: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """Rotate points about ``pivot`` by ``R``, blended per point by ``w`` in [0, 1] (a soft joint)."""
    moved = (X - pivot) @ R.T + pivot
    return X + w[:, None] * (moved - X)


def deform(X: np.ndarray, kind: str, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """A posed, reshaped instance of a template in cmfit's frame (z up, -y forward, x left-right).

    Args:
        X: (V, 3) the normalised template (largest extent 2); kind: "bird", "quadruped" or "rigid".
    Returns:
        (V, 3) deformed vertices and the drawn parameters.
    """
    lo, hi = X.min(0), X.max(0)
    ext = hi - lo
    p: dict = {"axis_scale": np.exp(rng.normal(0.0, 0.07, 3)).tolist(), "taper": float(rng.normal(0.0, 0.12))}
    Y = X * np.asarray(p["axis_scale"])
    # taper: the cross-section grows or shrinks from back to front
    yn = (X[:, 1] - lo[1]) / ext[1] - 0.5
    Y[:, [0, 2]] *= (1.0 - p["taper"] * yn)[:, None]
    if kind in ("bird", "quadruped"):
        # front part (neck / head) bent up or down about a joint a quarter of the length from the front
        p["neck_deg"] = float(rng.normal(0.0, 12.0))
        yj = lo[1] + 0.3 * ext[1]
        w = 1.0 - _smoothstep(yj - 0.15 * ext[1], yj + 0.05 * ext[1], X[:, 1])
        Y = _bend(Y, w, _rot_x(math.radians(p["neck_deg"])), np.array([0.0, yj, Y[:, 2].mean()]))
    if kind == "quadruped":
        # legs: everything below 40% of the height, each quarter (front/back x left/right) swung on its own
        zj = lo[2] + 0.4 * ext[2]
        w = 1.0 - _smoothstep(zj - 0.1 * ext[2], zj + 0.05 * ext[2], X[:, 2])
        legs = rng.normal(0.0, 12.0, 4)
        p["legs_deg"] = legs.tolist()
        ymid = 0.5 * (lo[1] + hi[1])
        for k, (front, left) in enumerate(((1, 1), (1, 0), (0, 1), (0, 0))):
            sel = ((X[:, 1] < ymid) == bool(front)) & ((X[:, 0] > 0) == bool(left))
            pivot = np.array([0.0, Y[sel, 1].mean() if sel.any() else 0.0, zj])
            Y[sel] = _bend(Y[sel], w[sel], _rot_x(math.radians(legs[k])), pivot)
    if kind == "bird":
        # wings / flippers: the outer sides of the upper body lifted or lowered, left and right apart
        wings = rng.normal(0.0, 8.0, 2)
        p["wings_deg"] = wings.tolist()
        xj = 0.25 * ext[0]
        for k, side in enumerate((1.0, -1.0)):
            w = _smoothstep(xj, xj + 0.25 * ext[0], side * X[:, 0])
            R = _rot_y(-side * math.radians(wings[k]))
            Y = _bend(Y, w, R, np.array([side * xj, 0.0, Y[:, 2].mean()]))
    # a few smooth bumps (asymmetric)
    n_b = int(rng.integers(2, 6))
    centres = X[rng.integers(0, len(X), n_b)]
    amps = rng.normal(0.0, 0.03, (n_b, 3))
    radius = 0.25 * float(ext.max())
    for c, a in zip(centres, amps):
        Y = Y + np.exp(-((X - c) ** 2).sum(1) / (2 * radius ** 2))[:, None] * a
    p["bumps"] = n_b
    return Y, p


# ----------------------------------------------------------------------------------------------------------------
# Appearance
# ----------------------------------------------------------------------------------------------------------------
def _hsv_colour(rng: np.random.Generator, sat=(0.2, 0.9), val=(0.25, 0.95)) -> np.ndarray:
    h, s, v = rng.uniform(0, 1), rng.uniform(*sat), rng.uniform(*val)
    i, f = int(h * 6) % 6, h * 6 - int(h * 6)
    pq = [v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)]
    return np.array([(v, pq[2], pq[0]), (pq[1], v, pq[0]), (pq[0], v, pq[2]), (pq[0], pq[1], v),
                     (pq[2], pq[0], v), (v, pq[0], pq[1])][i])


def _value_noise(P: np.ndarray, rng: np.random.Generator, freq: float) -> np.ndarray:
    """Smooth noise in [-1, 1] at points (N, 3): a sum of random plane waves."""
    k = rng.normal(0.0, freq, (8, 3))
    ph = rng.uniform(0, 2 * np.pi, 8)
    return np.sin(P @ k.T + ph).mean(1) * math.sqrt(2.0)


@dataclass(frozen=True)
class AppearancePlan:
    """What a category's instances share in appearance, as real categories do (a horse's darker legs and lighter
    muzzle, a car's dark windows, a bird's pale belly): colours of four regions of the rest shape, each instance
    varying them and laying its own pattern over them.

    Attributes:
        colours: (4, 3) top, bottom, front, low-extremity colours; levels: (3,) z of the top / bottom boundary,
        -y of the front boundary and z of the extremities, in the normalised rest frame.
    """

    colours: np.ndarray
    levels: np.ndarray


def appearance_plan(rng: np.random.Generator) -> AppearancePlan:
    cols = np.stack([_hsv_colour(rng), _hsv_colour(rng, sat=(0.0, 0.5), val=(0.55, 1.0)), _hsv_colour(rng),
                     _hsv_colour(rng, val=(0.1, 0.6))])
    return AppearancePlan(cols, np.array([rng.uniform(-0.2, 0.3), rng.uniform(0.45, 0.75), rng.uniform(-0.75, -0.4)]))


def region_albedo(P: np.ndarray, plan: AppearancePlan, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) an instance's variation of the category's region colours at rest-frame points (N, 3)."""
    cols = plan.colours * rng.uniform(0.75, 1.25, (4, 1)) + rng.normal(0, 0.05, (4, 3))
    if rng.uniform() < 0.3:  # a differently coloured individual
        cols[0] = _hsv_colour(rng)
    z0, y0, zl = plan.levels + rng.normal(0, 0.04, 3)
    top = 0.5 + 0.5 * np.tanh((P[:, 2] - z0) / 0.08)
    front = 0.5 + 0.5 * np.tanh((-P[:, 1] - y0) / 0.06)
    low = 0.5 + 0.5 * np.tanh((zl - P[:, 2]) / 0.05)
    col = cols[1] + (cols[0] - cols[1]) * top[:, None]
    col = col + (cols[2] - col) * front[:, None]
    return col + (cols[3] - col) * low[:, None]


def paint(P: np.ndarray, style: str, rng: np.random.Generator, photo: np.ndarray | None = None) -> np.ndarray:
    """Albedo (N, 3) in [0, 1] at rest-frame surface points (N, 3), so patterns move with the deformation.

    Styles: "stripes", "patches", "two_tone", "photo" (colours of a real photo, projected by direction).
    """
    if style == "stripes":
        c1, c2 = _hsv_colour(rng), _hsv_colour(rng)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        f = rng.uniform(3.0, 9.0)
        t = 0.5 + 0.5 * np.tanh(4.0 * np.sin(f * math.pi * (P @ d) + rng.uniform(0, 6.3)))
        col = c1 + (c2 - c1) * t[:, None]
    elif style == "patches":
        k = int(rng.integers(5, 14))
        centres = P[rng.integers(0, len(P), k)] + rng.normal(0, 0.05, (k, 3))
        cols = np.stack([_hsv_colour(rng) for _ in range(k)])
        d2 = ((P[:, None, :] - centres[None]) ** 2).sum(-1)
        w = np.exp(-(d2 - d2.min(1, keepdims=True)) / 0.004)
        col = (w[:, :, None] * cols[None]).sum(1) / w.sum(1, keepdims=True)
    elif style == "two_tone":
        top, bottom = _hsv_colour(rng), _hsv_colour(rng, sat=(0.0, 0.4), val=(0.6, 1.0))
        h = P[:, 2] + 0.08 * _value_noise(P, rng, 6.0) + rng.uniform(-0.15, 0.15)
        t = 0.5 + 0.5 * np.tanh(h / 0.05)
        col = bottom + (top - bottom) * t[:, None]
    elif style == "photo" and photo is not None:
        d = P / np.maximum(np.linalg.norm(P, axis=1, keepdims=True), 1e-9)
        u = (np.arctan2(d[:, 0], -d[:, 1]) / (2 * math.pi) + 0.5 + rng.uniform(0, 1)) % 1.0
        v = np.arccos(np.clip(d[:, 2], -1, 1)) / math.pi
        H, W = photo.shape[:2]
        col = photo[np.clip((v * (H - 1)).astype(int), 0, H - 1), np.clip((u * (W - 1)).astype(int), 0, W - 1)]
    else:
        raise ValueError(f"unknown paint style {style!r}")
    col = col * (1.0 + 0.12 * _value_noise(P, rng, 25.0))[:, None]
    return np.clip(col, 0.0, 1.0)


# ----------------------------------------------------------------------------------------------------------------
# Rendering (hard, z-buffered by painting back to front)
# ----------------------------------------------------------------------------------------------------------------
def _vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n = np.zeros_like(V)
    for k in range(3):
        np.add.at(n, F[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def render_hard(V: np.ndarray, F: np.ndarray, cam: PixelCamera, H: int, W: int, supersample: int = 2
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Face-index buffer of a mesh seen by a pixel camera, with the pixels' barycentrics.

    Every face is filled as a polygon, farthest first, so nearer faces overwrite farther ones (painter's
    algorithm; exact for meshes without interpenetrating faces, whatever their genus or winding).

    Args:
        V: (V, 3), F: (F, 3) the mesh in the camera's object frame; cam: the pixel camera; H, W: image size.
    Returns:
        face (h, w) int (-1 = background), bary (h, w, 3), at ``supersample`` times the resolution, and
        the projected vertices (V, 3) (col, row, depth) in supersampled pixels, and the face depth order.
    """
    k = supersample
    proj = cam.project(V) * np.array([k, k, k])
    h, w = H * k, W * k
    buf = np.zeros((h, w), np.float32)
    depth = proj[F, 2].mean(1)
    order = np.argsort(-depth)  # farthest first
    pts = np.round(proj[:, :2] * 16).astype(np.int32)  # 4 fractional bits
    for f in order:
        cv2.fillConvexPoly(buf, pts[F[f]], float(f + 1), lineType=cv2.LINE_8, shift=4)
    face = buf.astype(np.int64) - 1
    ii, jj = np.nonzero(face >= 0)
    fid = face[ii, jj]
    a, b, c = (proj[F[fid, m], :2] for m in range(3))
    p = np.stack((jj + 0.5, ii + 0.5), 1)
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    bary = np.zeros((h, w, 3))
    bc = np.clip(np.stack((1 - l1 - l2, l1, l2), 1), 0, 1)
    bary[ii, jj] = bc / np.maximum(bc.sum(1, keepdims=True), 1e-12)
    return face, bary, proj, order


def _shade(V_rest, V, F, cam, H, W, albedo_fn, light, ambient, background):
    face, bary, _, _ = render_hard(V, F, cam, H, W)
    ii, jj = np.nonzero(face >= 0)
    fid, bc = face[ii, jj], bary[ii, jj]
    rest = (V_rest[F[fid]] * bc[:, :, None]).sum(1)
    n_obj = (_vertex_normals(V, F)[F[fid]] * bc[:, :, None]).sum(1)
    n_cam = n_obj @ np.asarray(cam.R).T
    n_cam /= np.maximum(np.linalg.norm(n_cam, axis=1, keepdims=True), 1e-12)
    # normals face the viewer (-z); both sides lit alike (open or inconsistently wound meshes)
    n_cam *= -np.sign(n_cam[:, 2:3] + 1e-12)
    lam = np.clip(n_cam @ light, 0.0, None)
    col = albedo_fn(rest) * (ambient + (1 - ambient) * lam)[:, None]
    img = np.zeros((face.shape[0], face.shape[1], 3))
    img[ii, jj] = col
    cover = (face >= 0).astype(np.float64)
    # box-filter the supersampled image: anti-aliased edges, as a camera's
    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    alpha = cv2.resize(cover, (W, H), interpolation=cv2.INTER_AREA)
    out = img + (1 - alpha[..., None]) * background
    return np.clip(out, 0, 1), alpha


# ----------------------------------------------------------------------------------------------------------------
# Collections
# ----------------------------------------------------------------------------------------------------------------
def _framed_in_perspective(verts: np.ndarray, cam: PixelCamera, H: int, W: int, focal: float,
                           margin: float) -> PixelCamera:
    """The weak-perspective framing ``cam`` of a mesh as a pinhole camera of focal length ``focal`` pixels: the
    scale shrunk until the magnified near end fits inside the image's margin, the box shifted inside it.

    Args:
        verts: (V, 3) the instance's mesh; cam: its weak-perspective framing; H, W: the image's size.
    """
    size = np.array([W, H], dtype=np.float64)

    def box(s: float, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = PixelCamera(cam.R, s, t, focal).project(verts)[:, :2]
        return xy.min(0), xy.max(0)

    s, t = cam.s, np.asarray(cam.t, dtype=np.float64)
    for _ in range(4):
        lo, hi = box(s, t)
        k = min(1.0, *((size - 2 * margin) / np.maximum(hi - lo, 1e-9)))
        if k < 1.0:
            s = s * k * 0.99
            lo, hi = box(s, t)
        t = t + np.maximum(margin - lo, 0.0) - np.maximum(hi - (size - margin), 0.0)
        if k >= 1.0:
            break
    return PixelCamera(cam.R, float(s), t, float(focal))


def _normalised_template(path: Path, frame: TemplateFrame) -> tuple[np.ndarray, np.ndarray]:
    """The file's own mesh in cmfit's frame, centred and scaled as the fitter will centre and scale it.

    The fitter writes its meshes in its template's frame (:func:`deformable.template.load_template`: the vertex
    mean off the mirror axis, the mirror plane on it, largest extent 2); the ground truth is put in the same
    place so that shape errors measure shape, not a shift of the origin.
    """

    verts, faces = load_mesh(path)
    tmpl = load_template(path, frame=frame)
    return tmpl.points_from_file(verts), faces


def _photos(data_dir: Path) -> list[np.ndarray]:
    out = []
    for p in sorted((data_dir / "photos").glob("*")):
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is not None:
            out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float64) / 255.0)
    return out


def make_category_collection(category: Category, out: str | Path, settings: SuiteSettings = FULL,
                             data_dir: str | Path | None = None) -> Path:
    """Write a folder-layout collection of one suite category (module docstring).

    Writes ``images/``, ``masks/``, ``template.obj`` (the normalised template in the file's frame),
    ``cameras.json`` and ``gt/<id>.obj`` (file frame), ``meta.json`` (category, frame, per-instance draws).

    Args:
        category: the row; out: the folder; settings: size of the collection and its images;
        data_dir: the shared data folder (default :func:`find_data_dir`).
    Returns:
        the folder.
    Raises:
        FileNotFoundError when the template is not there.
    """
    data_dir = Path(data_dir) if data_dir is not None else find_data_dir()
    if data_dir is None or not (data_dir / "templates" / category.template).is_file():
        raise FileNotFoundError(f"template {category.template} not found (shared data folder: {data_dir})")
    out = Path(out)
    for sub in ("images", "masks", "gt"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    frame = category.frame
    X, F = _normalised_template(data_dir / "templates" / category.template, frame)
    save_obj(out / "template.obj", frame.points_to_file(X), F)
    photos = _photos(data_dir)
    key = sum(map(ord, category.name))  # instance n of a category does not depend on the collection size
    sfm = None
    if category.sfm and (data_dir / "cub_sfm" / "anno_train.mat").is_file():
        sfm = read_sfm_rotations(data_dir / "cub_sfm" / "anno_train.mat")
    dist = CameraDistribution(fill=(0.5, 0.85))
    cams, meta = {}, []
    styles = ["stripes", "patches", "two_tone"] + (["photo"] if photos else [])
    plan = appearance_plan(np.random.default_rng([settings.seed, key]))
    for n in range(settings.n):
        iid = f"{category.name}_{n:04d}"
        r = np.random.default_rng([settings.seed, key, n])
        Vd, pose = deform(X, category.kind, r)
        if sfm is not None:
            R, ang = sample_rotations(1, r, sfm_rotations=sfm)
        else:
            lo, hi = category.elevation
            wide = r.uniform() < 0.15
            el = r.uniform(lo - 15, hi + 15) if wide else r.uniform(lo, hi)
            R, ang = sample_rotations(1, r, CameraDistribution(el_mean_deg=el, el_std_deg=0.0, el_clip_deg=(-90, 90),
                                                                cr_std_deg=3.0))
        R = R[0]
        long_side = settings.size
        short = int(round(long_side * r.uniform(0.7, 1.0)))
        H, W = (short, long_side) if r.uniform() < 0.6 else (long_side, short)
        cam = fit_camera_to_image(Vd, R, H, W, r, dist)
        if category.focal is not None:
            cam = _framed_in_perspective(Vd, cam, H, W, category.focal * settings.size, dist.margin_px)
        style = styles[int(r.integers(0, len(styles)))]
        photo = photos[int(r.integers(0, len(photos)))] if style == "photo" else None
        paint_rng_seed = int(r.integers(0, 2 ** 31))
        overlay = float(r.uniform(0.2, 0.6))  # how much of the instance's own pattern covers the category's regions

        def albedo(P, s=style, ph=photo, sd=paint_rng_seed, a=overlay):
            g = np.random.default_rng(sd)
            return (1 - a) * region_albedo(P, plan, g) + a * paint(P, s, g, ph)
        light = np.array([r.uniform(-0.6, 0.6), r.uniform(-0.9, -0.2), -1.0])
        light /= np.linalg.norm(light)
        ambient = float(r.uniform(0.25, 0.55))
        bg = random_background(H, W, r)
        img, alpha = _shade(X, Vd, F, cam, H, W, albedo, light, ambient, bg)
        cv2.imwrite(str(out / "images" / f"{iid}.png"), cv2.cvtColor((img * 255).round().astype(np.uint8),
                                                                      cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / "masks" / f"{iid}.png"), ((alpha > 0.5) * 255).astype(np.uint8))
        cam_file = cam.with_rotation(frame.rotation_to_file(cam.R))
        cams[iid] = cam_file
        save_obj(out / "gt" / f"{iid}.obj", frame.points_to_file(Vd), F)
        meta.append({"id": iid, "style": style, "overlay": overlay, "pose": pose, "image_hw": [H, W], "ambient": ambient,
                     "azelcr_deg": None if np.isnan(ang[0, 0]) else ang[0].tolist()})
    write_cameras_json(out / "cameras.json", cams)
    (out / "meta.json").write_text(json.dumps({
        "generator": "fitter.synthetic.category_suite", "category": asdict(category), "settings": asdict(settings),
        "frame": frame.to_json(), "rotations": "CUB SfM" if sfm is not None else "grid angles",
        "focal_px": None if category.focal is None else category.focal * settings.size,
        "instances": meta}, indent=1))
    return out


def write_in_frame(folder: str | Path, frame: TemplateFrame) -> None:
    """Rewrite a collection made in cmfit's frame so that it is in ``frame``: ``template.obj``, ``gt/*.obj`` and
    ``cameras.json`` (as a user's collection with a template of that frame would be). Images are unchanged.

    The rotation is a signed permutation, so the rewrite loses nothing; ``meta.json`` records the frame.
    """

    folder = Path(folder)
    if frame.is_default:
        return
    for path in [folder / "template.obj", *sorted((folder / "gt").glob("*.obj"))]:
        if not path.is_file():
            continue
        verts, faces, sphere = load_mesh_with_sphere(path)
        # the spherical UV map is a property of cmfit's frame (deformable.uv); it turns with the mesh
        save_obj(path, frame.points_to_file(verts), faces,
                 sphere=None if sphere is None else frame.points_to_file(sphere))
    if (folder / "cameras.json").is_file():
        cams = read_cameras_json(folder / "cameras.json")
        write_cameras_json(folder / "cameras.json",
                           {i: PixelCamera(frame.rotation_to_file(c.R), c.s, c.t) for i, c in cams.items()})
    meta_path = folder / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    meta["frame"] = frame.to_json()
    meta_path.write_text(json.dumps(meta, indent=1))
