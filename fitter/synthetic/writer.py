"""The synthetic category and its collection on disk: the category (template, shape model, palette), its
instances, their renders, keypoints and the folder layout written by :func:`make_collection`.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import torch

from deformable.cameras import PixelCamera, matrix_to_quat, viewpoint_azel
from fitter.synthetic.appearance import (
    REGIONS,
    Palette,
    build_palette,
    paint_bird,
    paint_generic,
    random_background,
    surface_points_of_directions,
)
from fitter.synthetic.cameras import (
    CameraDistribution,
    fit_camera_to_image,
    read_sfm_rotations,
    sample_image_size,
    sample_rotations,
)
from fitter.synthetic.shape_space import SyntheticShapeModel, bird_mesh, build_morphable_model
from deformable.io import save_obj
from deformable.template import load_template
from deformable.uv import face_texel_uv, sample_face_textures, uv_grid_sphere_points, uv_image_size
from deformable.rasterizer import soft_rasterize
from fitter.inputs.keypoints import front_surface_points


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

    Visibility casts a ray at each vertex's pixel (:func:`fitter.inputs.keypoints.front_surface_points`): the vertex is
    visible when the front-most surface there is no nearer than ``KEYPOINT_DEPTH_TOL`` times the object's
    projected extent.

    Args:
        verts: (V, 3) the instance's mesh; faces: (F, 3); camera: its pixel camera; index: (P,) vertex ids.
    Returns:
        (P, 3) float64 ``(col, row, visible)``.
    """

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

Generated by `scripts/make_synthetic.py` (fitter/synthetic/) with seed {cfg.seed}: {cfg.n} instances of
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
            "file": "keypoints.json: id -> [[col, row, visible], ...] (fitter/inputs/keypoints.py)",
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
