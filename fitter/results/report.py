"""``RUN/report.html``: a self-contained page of pictures and tables about one fit (issue 3, "Command line and outputs").

The page references PNG files in ``RUN/report/`` by relative path, so the folder can be moved or zipped as is.
Sections, each present only when its inputs exist (a missing or malformed file is listed under "Notes"):

1. Viewpoints: azimuth-elevation scatter on the viewing sphere (:func:`deformable.cameras.viewpoint_azel`,
   azimuth in [-180, 180] on x, elevation in [-90, 90] on y, as the U-CMR paper's figure) of every multiplex
   hypothesis (marker size and opacity by its softmin weight p_k), of the best cameras and of the ground truth
   (the collection's ``cameras.json`` or CUB SfM), with a histogram of the best camera's rotation error.
2. Curves: every numeric key of ``log.jsonl`` against the round (round -1 is the multiplex initialisation).
3. Instances: for the first instances, the input crop (with the fitted silhouette's outline), the fitted mesh
   rendered with its best camera in that crop, and two novel views: the object turned +90 and +180 degrees about
   its vertical axis (+Z of the template frame) in front of the best camera.
4. Shape modes: the mean of the fitted instance shapes and +-2 standard deviations along the first three
   principal components of the full (mirrored) vertices, from a fixed three-quarter view.
5. Tables: ``metrics.json``, ``summary.json``, ``restarts.json`` counts, ``skipped.json`` and ``config.json``.

Shapes come from ``model/model.npz`` (exact: ``mirror(mean + coef @ basis + residual)``), textures from
``instances/<id>.png`` (which also holds the free-texture ablation's images), else from the low-rank texture model
in the npz. Renders use :func:`deformable.rasterizer.soft_rasterize` with a tiny blur (crisp edges) composited over
white. The best-camera view shows the texture as fitted (no shading, so it is comparable to the input); novel
views and shape modes add Lambertian shading so that the 3D form reads.
"""
from __future__ import annotations

import html
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from deformable import atomic
from deformable.cameras import (NDCCameras, PixelCamera, base_quaternion, matrix_to_quat, quat_from_axis_angle,
                                quat_from_azelcr, quat_mul, quat_to_matrix)
from deformable.frame import TemplateFrame
from fitter.model import instance_textures, state_verts
from fitter.results.outputs import (RunFiles, camera_from_file, load_run_frame, load_run_model, load_run_template,
                                    read_run_files)
from fitter.inputs.collection import CollectionError, load_collection
from fitter.results.metrics import azel_from_rotations, rotation_errors
from deformable.rasterizer import soft_rasterize
from deformable.uv import face_texel_uv, sample_face_textures
from fitter.inputs.preprocess import frame_camera, prepare_sample

__all__ = [
    "FittedShapes",
    "write_report",
    "read_fitted_shapes",
    "multiplex_azel",
    "shape_pca",
    "turn_about_vertical",
    "frame_ndc_camera",
    "lambert_shading",
    "render_meshes",
    "flatten_table",
    "curve_groups",
]

log = logging.getLogger(__name__)

RENDER_SIGMA = 1e-5  # NDC^2: an edge about a fifth of a pixel wide at 128 px, crisp but still anti-aliased
RENDER_GAMMA = 1e-4
TEXELS = 4  # per face edge, for sampling the UV textures in the renders
NOVEL_TURNS_DEG = (90.0, 180.0)
THREE_QUARTER_AZEL_DEG = (45.0, 20.0)  # grid azimuth, elevation (camera above) of the shape-mode view
LIGHT_DIR = (-0.35, -0.55, -1.0)  # camera frame, towards the light: upper left, from the viewer's side
AMBIENT = 0.45


@dataclass
class FittedShapes:
    """The fitted instance meshes of a RUN, rebuilt from ``model/model.npz``.

    Attributes:
        ids: N instance ids (fitting order).
        verts: (N, V, 3) float32 full (mirrored) vertices in the template frame.
        faces: (F, 3) int64.
        sphere: (V, 3) sphere points of the UV map.
        tex_mean: (3, H, W) logits, tex_basis: (Mt, 3, H, W), tex_code: (N, Mt): the low-rank texture model.
    """

    ids: list[str]
    verts: torch.Tensor
    faces: torch.Tensor
    sphere: torch.Tensor
    tex_mean: torch.Tensor | None
    tex_basis: torch.Tensor | None
    tex_code: torch.Tensor | None

    def texture(self, row: int, run_dir: Path) -> torch.Tensor | None:
        """(3, H, W) UV texture in [0, 1] of one instance: ``instances/<id>.png`` if present, else the npz model."""
        png = Path(run_dir) / "instances" / f"{self.ids[row]}.png"
        if png.is_file():
            from PIL import Image
            try:
                a = np.asarray(Image.open(png).convert("RGB"), dtype=np.float32) / 255.0
                return torch.from_numpy(a).permute(2, 0, 1).contiguous()
            except OSError:
                pass
        if self.tex_mean is None or self.tex_code is None:
            return None
        return instance_textures(self.tex_mean, self.tex_basis, self.tex_code[row:row + 1])[0]


def read_fitted_shapes(run_dir: str | Path) -> FittedShapes:
    """Rebuild every instance's full vertices from ``model/model.npz`` (:func:`fitter.results.outputs.load_run_model` and
    :func:`fitter.results.outputs.load_run_template`).

    Raises:
        FileNotFoundError / KeyError / ValueError naming the file when it is missing, lacks a key or disagrees.
    """

    model, ids, inst = load_run_model(run_dir)
    tmpl = load_run_template(run_dir)
    return FittedShapes(ids=ids, verts=state_verts(model, inst, tmpl.symmetry),
                        faces=torch.as_tensor(tmpl.faces, dtype=torch.long),
                        sphere=torch.as_tensor(tmpl.sphere, dtype=torch.float32), tex_mean=model.tex_mean,
                        tex_basis=model.tex_basis, tex_code=inst.tex_code)


# ----------------------------------------------------------------------------------------------------------------
# Pure helpers
# ----------------------------------------------------------------------------------------------------------------
def multiplex_azel(multiplex: dict[str, list[dict]], ids: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Viewing-sphere coordinates and weights of every hypothesis.

    Args:
        multiplex: id -> hypotheses with "R" (3x3) and "weight" (p_k).
        ids: which instances (default all).
    Returns:
        azel (H, 2) degrees (azimuth, elevation) and weights (H,) over all H hypotheses of the instances.
    """

    ids = list(multiplex) if ids is None else [i for i in ids if i in multiplex]
    Rs = [h["R"] for i in ids for h in multiplex[i]]
    w = [float(h.get("weight", 1.0 / len(multiplex[i]))) for i in ids for h in multiplex[i]]
    if not Rs:
        return np.zeros((0, 2)), np.zeros(0)
    return azel_from_rotations(np.asarray(Rs, dtype=np.float64).reshape(-1, 3, 3)), np.asarray(w, dtype=np.float64)


def shape_pca(verts: torch.Tensor, n_modes: int = 3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Principal components of a set of shapes with corresponding vertices.

    Args:
        verts: (N, V, 3).
        n_modes: how many components at most.
    Returns:
        mean (V, 3); directions (k, V, 3), unit Frobenius norm; sd (k,) standard deviations (divisor N - 1) along
        them, descending; ``k = min(n_modes, N - 1, number of non-zero components)``.
    """
    N = verts.shape[0]
    if N == 0:
        raise ValueError("shape_pca needs at least one shape")
    X = verts.reshape(N, -1).double()
    mean = X.mean(0)
    if N < 2:
        return mean.reshape(verts.shape[1:]).to(verts.dtype), verts.new_zeros((0,) + verts.shape[1:]), verts.new_zeros(0)
    _, S, Vh = torch.linalg.svd(X - mean, full_matrices=False)
    sd = S / math.sqrt(N - 1)
    keep = sd > 1e-9 * max(float(sd[0]), 1e-30)
    k = int(min(n_modes, int(keep.sum())))
    return (mean.reshape(verts.shape[1:]).to(verts.dtype), Vh[:k].reshape((k,) + verts.shape[1:]).to(verts.dtype),
            sd[:k].to(verts.dtype))


def turn_about_vertical(R: torch.Tensor, degrees: float, axis: int = 2) -> torch.Tensor:
    """Camera rotations that see the object turned about its own vertical axis: ``R @ R_axis(degrees)``.

    Args:
        R: (..., 3, 3) camera rotations.
        degrees: the turn; axis: the object's vertical axis (2 = +Z, the template frame's up).
    Returns:
        (..., 3, 3)
    """
    ax = [0.0, 0.0, 0.0]
    ax[axis] = 1.0
    Rt = quat_to_matrix(quat_from_axis_angle(ax, torch.tensor(math.radians(degrees), dtype=torch.float64)))
    return R @ Rt.to(R.dtype).to(R.device)


def frame_ndc_camera(verts: torch.Tensor, R: torch.Tensor, fill: float = 0.85,
                     radius: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Scale and translation that centre meshes in a square render (for views without a fitted camera).

    Args:
        verts: (B, V, 3); R: (B, 3, 3).
        fill: the bounding radius maps to this fraction of the half-image.
        radius: (B,) bounding radii to use (e.g. shared across shapes so sizes compare); default each mesh's own.
    Returns:
        s (B,) and t (B, 2) of the NDC camera ``x = s (R X)_xy + t``, centring the bounding-box centre of the
        projected mesh.
    """
    centre = 0.5 * (verts.amax(1) + verts.amin(1))  # (B, 3)
    if radius is None:
        radius = (verts - centre[:, None]).norm(dim=-1).amax(1)
    s = fill / radius.clamp_min(1e-12)
    xy = torch.einsum("bij,bvj->bvi", R, verts)[..., :2]
    c2 = 0.5 * (xy.amax(1) + xy.amin(1))
    return s, -s[:, None] * c2


def lambert_shading(verts_cam: torch.Tensor, faces: torch.Tensor, ambient: float = AMBIENT,
                    light: Sequence[float] = LIGHT_DIR) -> torch.Tensor:
    """Per-face two-sided Lambertian brightness for a directional light given in the camera frame.

    Args:
        verts_cam: (B, V, 3) camera-frame vertices; faces: (F, 3).
    Returns:
        (B, F) in [ambient, 1].
    """
    tri = verts_cam[:, faces]  # (B, F, 3, 3)
    n = torch.linalg.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)
    L = torch.as_tensor(light, dtype=verts_cam.dtype, device=verts_cam.device)
    L = L / L.norm()
    return ambient + (1.0 - ambient) * (n @ L).abs()


def render_meshes(verts: torch.Tensor, faces: torch.Tensor, cameras: NDCCameras, size: int,
                  uv_images: torch.Tensor | None = None, sphere: torch.Tensor | None = None,
                  shade: bool | torch.Tensor = True, colour: Sequence[float] = (0.72, 0.74, 0.78),
                  chunk: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Crisp renders over white of meshes seen by NDC cameras.

    Args:
        verts: (B, V, 3) object-frame vertices; faces: (F, 3) long.
        cameras: (B,) NDC cameras.
        size: render side in pixels.
        uv_images: (B, 3, H, W) UV textures in [0, 1] with ``sphere`` (V, 3) their sphere points; None: ``colour``.
        shade: multiply by :func:`lambert_shading`; a bool, or a (B,) bool tensor per mesh.
    Returns:
        rgb (B, size, size, 3) float32 in [0, 1] and alpha (B, size, size) float32.
    """
    # The per-chunk tensors are small, so intra-op threads only add synchronisation; on a busy machine two
    # OpenMP threads made these renders 15-35x slower (wall) than one. Restored on exit.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _render_meshes(verts, faces, cameras, size, uv_images, sphere, shade, colour, chunk)
    finally:
        torch.set_num_threads(threads)


@torch.no_grad()
def _render_meshes(verts, faces, cameras, size, uv_images, sphere, shade, colour, chunk):
    faces = faces.long()
    texel_uv = face_texel_uv(sphere.float(), faces, TEXELS) if uv_images is not None else None
    rgbs, alphas = [], []
    for a in range(0, verts.shape[0], chunk):
        b = slice(a, a + chunk)
        cam = cameras[b].to(torch.float32)
        vc = torch.einsum("bij,bvj->bvi", cam.rotations(), verts[b].float())   # camera frame, for the shading
        ndc = cam.project(verts[b].float())
        if uv_images is not None:
            tex = sample_face_textures(uv_images[b].float(), texel_uv)  # (b, F, T*T, 3)
        else:
            tex = torch.as_tensor(colour, dtype=torch.float32).expand(vc.shape[0], faces.shape[0], 1, 3)
        on = torch.as_tensor(shade).expand(verts.shape[0])[b]
        if bool(on.any()):
            lit = lambert_shading(vc, faces)[..., None, None]
            tex = torch.where(on[:, None, None, None], tex * lit, tex)
        with torch.no_grad():
            out = soft_rasterize(ndc, faces, size, sigma=RENDER_SIGMA, gamma=RENDER_GAMMA, face_textures=tex.contiguous())
        alpha = out.alpha.float().clamp(0, 1)
        rgb = out.rgb.float()  # (b, S, S, 3), normalised colour (not premultiplied)
        img = rgb.clamp(0, 1) * alpha[..., None] + (1.0 - alpha[..., None])  # over white
        rgbs.append(img.clamp(0, 1).cpu().numpy())
        alphas.append(alpha.cpu().numpy())
    return np.concatenate(rgbs), np.concatenate(alphas)


def flatten_table(d: Any, prefix: str = "") -> list[tuple[str, str]]:
    """Rows ``(dotted.key, formatted value)`` of a nested JSON object, for the tables."""
    rows: list[tuple[str, str]] = []
    if isinstance(d, dict):
        for k, v in d.items():
            rows.extend(flatten_table(v, f"{prefix}{k}."))
        return rows
    key = prefix[:-1] if prefix.endswith(".") else prefix
    if isinstance(d, bool) or d is None:
        return [(key, str(d))]
    if isinstance(d, float):
        return [(key, f"{d:.4g}")]
    if isinstance(d, int):
        return [(key, str(d))]
    if isinstance(d, list):
        if len(d) <= 12 and all(isinstance(x, (int, float, str, bool)) or x is None for x in d):
            return [(key, ", ".join(f"{x:.4g}" if isinstance(x, float) else str(x) for x in d))]
        text = json.dumps(d)
        return [(key, text if len(text) <= 200 else text[:200] + f"... ({len(d)} items)")]
    return [(key, str(d))]


# ----------------------------------------------------------------------------------------------------------------
# Figures (matplotlib's object API: no global backend state is touched)
# ----------------------------------------------------------------------------------------------------------------
def _figure(w: float, h: float):
    from matplotlib.figure import Figure
    return Figure(figsize=(w, h), dpi=100)


def _azel_axes(ax, title: str) -> None:
    ax.set_xlim(-180, 180)
    ax.set_ylim(-90, 90)
    ax.set_xticks(range(-180, 181, 60))
    ax.set_yticks(range(-90, 91, 30))
    ax.set_xlabel("azimuth (deg)")
    ax.set_ylabel("elevation (deg)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.set_aspect("equal")


def _plot_viewpoints(path: Path, hyp: tuple[np.ndarray, np.ndarray] | None, best: np.ndarray | None,
                     gt: np.ndarray | None, errors: np.ndarray | None) -> None:
    n = sum(x is not None for x in (hyp, best, gt, errors))
    cols = 1 if n == 1 else 2
    nrows = math.ceil(n / cols)
    fig = _figure(5.2 * cols, 3.1 * nrows)
    axes = list(fig.subplots(nrows, cols, squeeze=False).ravel())
    for ax in axes[n:]:
        ax.set_visible(False)
    i = 0
    if hyp is not None:
        azel, w = hyp
        rgba = np.zeros((len(w), 4))
        rgba[:, :3] = (0.12, 0.35, 0.75)
        rgba[:, 3] = np.clip(0.08 + 0.92 * w, 0.0, 1.0)
        axes[i].scatter(azel[:, 0], azel[:, 1], s=2 + 40 * np.clip(w, 0, 1), c=rgba, linewidths=0)
        _azel_axes(axes[i], f"multiplex ({len(w)} hypotheses; size, opacity = p_k)")
        i += 1
    if best is not None:
        axes[i].scatter(best[:, 0], best[:, 1], s=8, c="tab:orange", alpha=0.7, linewidths=0)
        _azel_axes(axes[i], f"best camera ({len(best)})")
        i += 1
    if gt is not None:
        axes[i].scatter(gt[:, 0], gt[:, 1], s=8, c="tab:green", alpha=0.7, linewidths=0)
        _azel_axes(axes[i], f"ground truth ({len(gt)})")
        i += 1
    if errors is not None:
        ax = axes[i]
        ax.hist(errors, bins=np.linspace(0, 180, 37), color="tab:red", alpha=0.8)
        ax.set_xlim(0, 180)
        ax.set_xlabel("best-camera rotation error (deg)")
        ax.set_ylabel("instances")
        ax.set_title(f"rotation error: mean {errors.mean():.1f}, median {np.median(errors):.1f} deg", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def curve_groups(rows: list[dict]) -> list[list[str]]:
    """The numeric keys of log rows (except "round"), keys sharing a prefix up to their last "_" in one panel
    (rot_err_mean, rot_err_median, rot_err_oracle), in order of first appearance."""
    keys: list[str] = []
    for e in rows:
        for k, v in e.items():
            if k != "round" and k not in keys and _is_number(v):
                keys.append(k)
    prefix = {k: k.rsplit("_", 1)[0] if "_" in k else k for k in keys}
    groups: dict[str, list[str]] = {}
    for k in keys:
        p = prefix[k]
        shared = sum(prefix[j] == p for j in keys) > 1
        groups.setdefault(p if shared else k, []).append(k)
    return list(groups.values())


def _plot_curves(path: Path, rows: list[dict]) -> bool:
    from matplotlib.ticker import MaxNLocator

    groups = curve_groups(rows)
    if not groups:
        return False
    cols = min(4, len(groups))
    nrows = math.ceil(len(groups) / cols)
    fig = _figure(3.4 * cols, 2.4 * nrows)
    axes = fig.subplots(nrows, cols, squeeze=False).ravel()
    for ax, keys in zip(axes, groups):
        ys = []
        for k in keys:
            pts = [(e.get("round", j), e[k]) for j, e in enumerate(rows) if _is_number(e.get(k))]
            x, y = np.asarray(pts, dtype=np.float64).T
            ax.plot(x, y, "o-", ms=3, lw=1.2, label=k)
            ys.append(y)
        y = np.concatenate(ys)
        if np.all(y > 0) and y.max() > 30 * y.min():  # losses spanning decades read better in log
            ax.set_yscale("log")
        if len(keys) > 1:
            ax.legend(fontsize=7)
        ax.set_title(keys[0] if len(keys) == 1 else keys[0].rsplit("_", 1)[0] + "_*", fontsize=9)
        ax.set_xlabel("round", fontsize=8)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.tick_params(labelsize=7)
        ax.grid(True, lw=0.3, alpha=0.5)
    for ax in axes[len(groups):]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(path)
    return True


def outline(alpha: np.ndarray, level: float = 0.5) -> np.ndarray:
    """(H, W) bool: pixels of ``alpha > level`` with a 4-neighbour outside it (the silhouette's one-pixel outline)."""
    m = np.asarray(alpha) > level
    p = np.pad(m, 1, constant_values=False)
    interior = p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
    return m & ~interior


def _save_mosaic(path: Path, cells: list[list[np.ndarray | None]], row_labels: Sequence[str],
                 col_titles: Sequence[str], blank_text: Sequence[str] = (), cell: int = 128) -> None:
    """One picture of a grid of equal-size RGB images, with row labels and column titles.

    A single image drawn in one matplotlib axes (with figure text for the labels): tens of times faster to
    save than one axes per cell, which matters for the report's time budget.

    Args:
        cells: rows of (cell, cell, 3) float images in [0, 1], or None for an empty cell.
        blank_text: per column, what an empty cell says.
    """
    gap, left, top = 4, 118, 22
    nrow, ncol = len(cells), len(col_titles)
    H = top + nrow * (cell + gap)
    W = left + ncol * (cell + gap)
    canvas = np.ones((H, W, 3), dtype=np.float32)
    empty = []
    for r, row in enumerate(cells):
        for c in range(ncol):
            y, x = top + r * (cell + gap), left + c * (cell + gap)
            img = row[c] if c < len(row) else None
            if img is None:
                canvas[y:y + cell, x:x + cell] = 0.93
                empty.append((r, c, y, x))
                continue
            im = np.asarray(img, dtype=np.float32)
            if im.shape[:2] != (cell, cell):  # nearest resample to the cell
                iy = (np.arange(cell) * im.shape[0] // cell)
                ix = (np.arange(cell) * im.shape[1] // cell)
                im = im[iy][:, ix]
            canvas[y:y + cell, x:x + cell] = np.clip(im[..., :3], 0.0, 1.0)
            canvas[y - 1:y, x:x + cell] = canvas[y + cell:y + cell + 1, x:x + cell] = 0.8  # thin frame
            canvas[y:y + cell, x - 1:x] = canvas[y:y + cell, x + cell:x + cell + 1] = 0.8
    dpi = 100
    fig = _figure(W / dpi, H / dpi)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.imshow(canvas, interpolation="nearest")
    ax.set_axis_off()
    for c, t in enumerate(col_titles):
        ax.text(left + c * (cell + gap) + cell / 2, top - 6, t, ha="center", va="bottom", fontsize=8)
    for r, t in enumerate(row_labels):
        ax.text(left - 6, top + r * (cell + gap) + cell / 2, t, ha="right", va="center", fontsize=7)
    for r, c, y, x in empty:
        if c < len(blank_text) and blank_text[c]:
            ax.text(x + cell / 2, y + cell / 2, blank_text[c], ha="center", va="center", fontsize=7, color="0.4")
    fig.savefig(path, dpi=dpi)


# ----------------------------------------------------------------------------------------------------------------
# Sections
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class _GroundTruth:
    collection: Any = None
    cameras: dict[str, PixelCamera] = field(default_factory=dict)


def _open_collection(collection_dir, split, notes: list[str]) -> _GroundTruth:
    gt = _GroundTruth()
    if collection_dir is None:
        notes.append("no collection given: no inputs and no ground truth")
        return gt
    try:
        # only CUB benefits from loading one split (fewer .mat files); a folder collection loads lazily anyway
        hint = None if split in (None, "all") or not (Path(collection_dir) / "cachedir").is_dir() else split
        try:
            col = load_collection(collection_dir, split_hint=hint, validate=False)
        except CollectionError:
            if hint is None:
                raise
            col = load_collection(collection_dir, validate=False)  # the split may be gone: show what is there
        gt.collection = col
        gt.cameras = dict(col.cameras)
    except (CollectionError, OSError) as e:
        notes.append(f"collection {collection_dir}: {e}")
    if gt.collection is not None and not gt.cameras:
        notes.append("the collection has no ground-truth cameras")
    return gt


def _section_viewpoints(out: Path, rf: RunFiles, ids: list[str], gt: _GroundTruth) -> str | None:
    hyp = multiplex_azel(rf.multiplex, ids) if rf.multiplex else None
    if hyp is not None and len(hyp[1]) == 0:
        hyp = None
    best_ids = [i for i in ids if rf.cameras and i in rf.cameras]
    best = azel_from_rotations(np.stack([rf.cameras[i].R for i in best_ids])) if best_ids else None
    gt_ids = [i for i in ids if i in gt.cameras]
    gt_azel = azel_from_rotations(np.stack([gt.cameras[i].R for i in gt_ids])) if gt_ids else None
    both = [i for i in best_ids if i in gt.cameras]
    errors = None
    if both:
        errors = rotation_errors(np.stack([rf.cameras[i].R for i in both]), np.stack([gt.cameras[i].R for i in both]))
    if hyp is None and best is None and gt_azel is None:
        return None
    _plot_viewpoints(out / "viewpoints.png", hyp, best, gt_azel, errors)
    return "viewpoints.png"


def _input_crop(gt: _GroundTruth, id: str, size: int, padding: float):
    """(image (S, S, 3), mask (S, S), crop) of one instance, or None when the collection cannot give it."""

    if gt.collection is None or id not in gt.collection.image_paths:
        return None
    try:
        s = gt.collection.load(id)
        img, msk, _, crop = prepare_sample(s.image, s.mask, size=size, padding=padding)
        return img, msk, crop
    except (CollectionError, ValueError, OSError) as e:
        log.warning("report: cannot load input %s: %s", id, e)
        return None


def _section_instances(out: Path, rf: RunFiles, shapes: FittedShapes | None, gt: _GroundTruth,
                       n_show: int, size: int, notes: list[str]) -> str | None:

    if shapes is None:
        return None
    padding = float((rf.config or {}).get("padding", 0.05))
    rows_idx = [r for r, i in enumerate(shapes.ids) if rf.cameras and i in rf.cameras][:n_show]
    if not rows_idx:
        notes.append("no instance has a best camera: no render grid")
        return None
    try:
        import deformable.rasterizer  # noqa: F401
        can_render = True
    except ImportError as e:
        can_render = False
        notes.append(f"renders skipped: deformable.rasterizer is not available ({e})")
    ids = [shapes.ids[r] for r in rows_idx]
    verts = shapes.verts[rows_idx]
    B = len(ids)
    inputs, R_best, s_best, t_best, inv_focal = [], [], [], [], []
    for r, i in zip(rows_idx, ids):
        cam = rf.cameras[i]
        got = _input_crop(gt, i, size, padding)
        if got is not None:
            s_ndc, t_ndc, _ = got[2].camera_to_ndc(cam)
            inv_focal.append(got[2].inv_focal_ndc(cam.focal))
        else:  # no input image: frame the projected mesh itself, as the fitter framed the mask
            s1, t1 = frame_camera(shapes.verts[r][None].double(), torch.as_tensor(cam.quaternion)[None], padding)
            s_ndc, t_ndc = float(s1[0]), t1[0].numpy()
            inv_focal.append(0.0)
        inputs.append(got)
        R_best.append(torch.as_tensor(cam.R, dtype=torch.float32))
        s_best.append(float(s_ndc))
        t_best.append(torch.as_tensor(t_ndc, dtype=torch.float32))
    R_best = torch.stack(R_best)
    s_best = torch.tensor(s_best)
    t_best = torch.stack(t_best)
    uv = [shapes.texture(r, rf.run_dir) for r in rows_idx]
    textured = all(u is not None for u in uv) and len({tuple(u.shape) for u in uv}) == 1
    uv_images = torch.stack(uv) if textured else None
    n_views = 1 + len(NOVEL_TURNS_DEG)
    views: list[list[np.ndarray | None]] = [[None] * B for _ in range(n_views)]
    edges: list[np.ndarray | None] = [None] * B
    if can_render:
        Rs, ss, ts = [R_best], [s_best], [t_best]
        for deg in NOVEL_TURNS_DEG:
            Rn = turn_about_vertical(R_best, deg)
            s, t = frame_ndc_camera(verts, Rn, fill=0.92)
            # the best view's scale where it fits, so sizes match across the row; recentre on the object
            k = torch.minimum(s_best, s) / s
            Rs.append(Rn)
            ss.append(s * k)
            ts.append(t * k[:, None])
        # the best view shows the texture as fitted; novel views (and untextured meshes) get shading
        shade = torch.tensor([not textured] * B + [True] * (B * len(NOVEL_TURNS_DEG)))
        # the fitted view in the fit's projection (perspective where the fit had a focal length), novel views weak
        f = torch.tensor(inv_focal + [0.0] * (B * len(NOVEL_TURNS_DEG)))
        cams = NDCCameras(torch.cat(ss), torch.cat(ts), matrix_to_quat(torch.cat(Rs)), f if bool(f.any()) else None)
        rgb, alpha = render_meshes(verts.repeat(n_views, 1, 1), shapes.faces, cams, size,
                                   None if uv_images is None else uv_images.repeat(n_views, 1, 1, 1), shapes.sphere,
                                   shade=shade)
        views = [list(rgb[v * B:(v + 1) * B]) for v in range(n_views)]
        edges = [outline(a) for a in alpha[:B]]
    errs = {i: float(rotation_errors(rf.cameras[i].R[None], gt.cameras[i].R[None])[0]) for i in ids if i in gt.cameras}
    cells, labels = [], []
    for b, i in enumerate(ids):
        label = i if len(i) <= 18 else i[:8] + "..." + i[-7:]
        hyps = (rf.multiplex or {}).get(i)
        if hyps:
            label += f"\np = {max(float(h.get('weight', 0)) for h in hyps):.2f}"
        if i in errs:
            label += f"\nerror {errs[i]:.0f}°"
        labels.append(label)
        inp = None
        if inputs[b] is not None:
            inp = inputs[b][0].copy()
            if edges[b] is not None:
                inp[edges[b]] = (1.0, 0.0, 0.0)
        cells.append([inp] + [v[b] for v in views])
    titles = ["input + fitted outline", "best camera"] + [f"turned {d:+.0f}°" for d in NOVEL_TURNS_DEG]
    _save_mosaic(out / "instances.png", cells, labels, titles, ["no input"] + ["no renderer"] * n_views, size)
    return "instances.png"


def _section_pca(out: Path, shapes: FittedShapes | None, size: int) -> tuple[str | None, list[float]]:
    if shapes is None or shapes.verts.shape[0] == 0:
        return None, []
    try:
        import deformable.rasterizer  # noqa: F401
    except ImportError:
        return None, []
    mean, dirs, sd = shape_pca(shapes.verts, 3)
    # rows: mean alone, then per mode (-2 sd, mean, +2 sd)
    shapes_list = [mean]
    for k in range(dirs.shape[0]):
        for c in (-2.0, 2.0):
            shapes_list.append(mean + c * sd[k] * dirs[k])
    V = torch.stack(shapes_list)
    az, el = (math.radians(a) for a in THREE_QUARTER_AZEL_DEG)
    q = quat_mul(quat_from_azelcr(torch.tensor(az), torch.tensor(el), torch.tensor(0.0)), base_quaternion())
    R = quat_to_matrix(q).expand(V.shape[0], 3, 3)
    # one scale and one centre (the mean's) for every render, so that size changes and shifts along a mode
    # stay visible; the scale fits the largest projected half-extent of any of the shapes
    xy = torch.einsum("ij,bvj->bvi", R[0], V)[..., :2]
    c2 = 0.5 * (xy[0].amax(0) + xy[0].amin(0))
    half = (xy - c2).abs().amax()
    s = torch.full((V.shape[0],), 0.9 / max(float(half), 1e-12))
    t = (-s[0] * c2).expand(V.shape[0], 2)
    size = int(round(1.5 * size))  # modes are subtle: larger pictures
    rgb, _ = render_meshes(V, shapes.faces, NDCCameras(s, t, q.expand(V.shape[0], 4)), size, shade=True)
    k = dirs.shape[0]
    if k == 0:
        why = "one instance" if shapes.verts.shape[0] < 2 else "identical shapes"
        cells, labels = [[None, rgb[0], None]], [f"{why}:\nno modes"]
    else:
        cells = [[rgb[1 + 2 * r], rgb[0], rgb[2 + 2 * r]] for r in range(k)]
        X = shapes.verts.reshape(shapes.verts.shape[0], -1).double()
        total = float(((X - X.mean(0)) ** 2).sum()) / max(1, X.shape[0] - 1)
        n_v = shapes.verts.shape[1]
        # per mode: share of the shape variance, and the RMS vertex displacement of 1 sd (template units)
        labels = [f"PC{r + 1}: {100 * float(sd[r]) ** 2 / total:.0f}% var\n1 sd = {float(sd[r]) / math.sqrt(n_v):.3g} rms"
                  for r in range(k)]
    _save_mosaic(out / "pca.png", cells, labels, ["-2 sd", "mean", "+2 sd"], cell=size)
    return "pca.png", [float(x) / math.sqrt(shapes.verts.shape[1]) for x in sd]


# ----------------------------------------------------------------------------------------------------------------
# The page
# ----------------------------------------------------------------------------------------------------------------
_CSS = """body{font-family:sans-serif;margin:1.5em;max-width:1400px;color:#222}
h1{font-size:1.4em}h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;font-size:0.85em;margin:0.5em 0}td,th{border:1px solid #ddd;padding:2px 8px;text-align:left}
th{background:#f3f3f3}img{max-width:100%;border:1px solid #eee}.note{color:#8a5a00}.small{color:#666;font-size:0.85em}"""


def _table(rows: list[tuple[str, str]], head: tuple[str, str] | None = ("key", "value")) -> str:
    body = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>" for k, v in rows)
    th = "" if head is None else f"<tr><th>{html.escape(head[0])}</th><th>{html.escape(head[1])}</th></tr>"
    return f"<table>{th}{body}</table>"


def _restart_rows(events: list) -> list[tuple[str, str]]:
    ev = [e for e in events if isinstance(e, dict)]
    rows = [("restarts", str(len(ev))), ("improved", str(sum(bool(e.get("improved")) for e in ev)))]
    reasons: dict[str, int] = {}
    for e in ev:
        reasons[str(e.get("reason", "?"))] = reasons.get(str(e.get("reason", "?")), 0) + 1
    rows += [(f"reason: {k}", str(v)) for k, v in sorted(reasons.items())]
    drops = [e["loss_before"] - e["loss_after"] for e in ev
             if isinstance(e.get("loss_before"), (int, float)) and isinstance(e.get("loss_after"), (int, float))]
    if drops:
        rows.append(("mean loss drop of the re-seeded hypothesis", f"{np.mean(drops):.4g}"))
    beat = [e for e in ev if isinstance(e.get("loss_after"), (int, float))
            and isinstance(e.get("instance_best_before"), (int, float)) and e["loss_after"] < e["instance_best_before"]]
    if ev:
        rows.append(("re-seeded hypothesis beat its instance's best", str(len(beat))))
    return rows


def write_report(run_dir: str | Path, collection_dir: str | Path | None = None, split: str | None = None,
                 max_instances: int = 12, render_size: int = 128) -> Path:
    """Write ``RUN/report.html`` and its pictures in ``RUN/report/`` (module docstring).

    Args:
        run_dir: the RUN folder (:mod:`fitter.results.outputs`).
        collection_dir: the fitted collection, for the input images and ground-truth cameras; None: without them.
        split: the fitted split (restricts which instances are shown and compared); None or "all": every fitted one.
        max_instances: rows of the input / render grid.
        render_size: pixels of each render and input crop.
    Returns:
        The path of ``report.html``.
    Raises:
        FileNotFoundError when ``run_dir`` is not a folder. Missing or malformed files inside it only remove their
        sections (listed under "Notes" on the page).
    """
    t0 = time.time()
    run = Path(run_dir)
    if not run.is_dir():
        raise FileNotFoundError(f"{run}: not a RUN folder")
    out = run / "report"
    out.mkdir(exist_ok=True)
    rf = read_run_files(run)
    notes = rf.notes
    shapes = None
    try:
        shapes = read_fitted_shapes(run)
    except (OSError, KeyError, ValueError) as e:
        notes.append(f"model/model.npz: {e} (no renders, no shape modes)")
    gt = _open_collection(collection_dir, split, notes)
    # Cameras are written and given in the template file's frame; every view here is in the model's.
    try:
        frame = load_run_frame(run)
    except ValueError as e:
        notes.append(str(e))
        frame = TemplateFrame()
    if not frame.is_default:
        rf.cameras = rf.cameras and {i: camera_from_file(c, frame) for i, c in rf.cameras.items()}
        rf.multiplex = rf.multiplex and {i: [dict(h, R=frame.rotation_from_file(h["R"]).tolist()) for h in hyps]
                                         for i, hyps in rf.multiplex.items()}
        gt.cameras = {i: camera_from_file(c, frame) for i, c in gt.cameras.items()}

    ids = list(shapes.ids) if shapes is not None else sorted(set(rf.cameras or {}) | set(rf.multiplex or {}))
    if split not in (None, "all") and gt.collection is not None and split in gt.collection.splits:
        wanted = set(gt.collection.splits[split])
        ids = [i for i in ids if i in wanted] or ids

    sections: list[str] = []

    def run_section(title: str, fn, *args):
        try:
            return fn(*args)
        except Exception as e:  # a report must not kill the fit that produced it; the page says what failed
            log.exception("report section %s failed", title)
            notes.append(f"section '{title}' failed: {type(e).__name__}: {e}")
            return None

    def img(name: str | None, caption: str) -> str:
        if name is None:
            return ""
        return f'<p class="small">{html.escape(caption)}</p><img src="report/{html.escape(name)}" alt="{html.escape(name)}">'

    name = run_section("viewpoints", _section_viewpoints, out, rf, ids, gt)
    if name:
        sections.append("<h2>Viewpoints</h2>" + img(
            name, "Viewing-sphere azimuth / elevation (deformable.cameras.viewpoint_azel), in reading order: every "
            "multiplex hypothesis (marker size and opacity by its softmin weight p_k), the best camera per instance, "
            "the ground truth, and a histogram of the best camera's geodesic rotation error."))
    if rf.log:
        ok = run_section("curves", _plot_curves, out / "curves.png", rf.log)
        if ok:
            sections.append("<h2>Curves</h2>" + img("curves.png", "Every numeric key of log.jsonl per round "
                                                    "(round -1: the multiplex initialisation)."))
    name = run_section("instances", _section_instances, out, rf, shapes, gt, max_instances, render_size, notes)
    if name:
        sections.append("<h2>Instances</h2>" + img(
            name, f"First {min(max_instances, len(ids))} instances: the input crop with the fitted silhouette's "
            "outline (red), the fitted mesh from its best camera, and the object turned about its vertical axis. "
            "Labels: id, best weight p, rotation error against ground truth."))
    got = run_section("shape modes", _section_pca, out, shapes, render_size)
    if got and got[0]:
        sds = ", ".join(f"{x:.3g}" for x in got[1])
        sections.append("<h2>Shape modes</h2>" + img(
            got[0], f"Mean of the fitted instance shapes and +-2 sd along the first principal components "
            f"(1 sd moves the vertices by {sds or 'n/a'} RMS, template units), fixed three-quarter view."))

    tables = []
    if rf.metrics:
        tables.append("<h3>metrics.json</h3>" + _table(flatten_table(rf.metrics)))
    if rf.summary:
        summ = {k: v for k, v in rf.summary.items() if not (k == "metrics" and rf.metrics)}  # shown above
        tables.append("<h3>summary.json</h3>" + _table(flatten_table(summ)))
    if rf.restarts is not None:
        tables.append("<h3>restarts.json</h3>" + _table(_restart_rows(rf.restarts)))
    if rf.skipped:
        sk = [(str(e.get("id", "?")), str(e.get("reason", ""))) for e in rf.skipped if isinstance(e, dict)]
        tables.append(f"<h3>skipped.json ({len(sk)})</h3>" + _table(sk[:50], ("id", "reason")))
    template = rf.template
    if template:
        # the user's mesh may have been replaced by a shrink-wrap: say so where they look, with the reasons
        rows = [("source", str(template.get("source"))), ("homogenised", str(template.get("homogenised")))]
        rows += [("note", str(n)) for n in template.get("notes") or []]
        tables.append("<h3>template.json</h3>" + _table(rows, None))
    if rf.config:
        tables.append("<details><summary>config.json</summary>" + _table(flatten_table(rf.config)) + "</details>")
    if tables:
        sections.append("<h2>Numbers</h2>" + "".join(tables))

    n_hyp = sorted({len(v) for v in (rf.multiplex or {}).values()})
    head = [("run", str(run.resolve())), ("collection", str(collection_dir) if collection_dir else "none"),
            ("split", str(split or "all")), ("instances fitted", str(len(ids))),
            ("hypotheses per instance", ", ".join(map(str, n_hyp)) or "n/a"),
            ("ground-truth cameras", str(sum(i in gt.cameras for i in ids)))]
    note_html = ""
    if notes:
        note_html = "<h2>Notes</h2><ul>" + "".join(f'<li class="note">{html.escape(n)}</li>' for n in notes) + "</ul>"
    page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>cmfit report: {html.escape(run.name)}</title>"
            f"<style>{_CSS}</style></head><body><h1>cmfit report: {html.escape(run.name)}</h1>"
            f"{_table(head, None)}{note_html}{''.join(sections)}"
            f"<p class='small'>written {time.strftime('%Y-%m-%d %H:%M:%S')} in {time.time() - t0:.1f} s</p>"
            "</body></html>")
    return atomic.write_text(run / "report.html", page)
