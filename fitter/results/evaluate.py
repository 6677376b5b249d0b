"""Evaluating a fitted run against a collection's ground truth (docs/conventions.md#metrics;
the wiring around :mod:`fitter.results.metrics`).

A run folder holds ``cameras.json`` (id -> :class:`deformable.cameras.PixelCamera` of the original image, the
collection schema) and optionally ``instances/<id>.obj`` (fitted meshes in the template frame). The collection
supplies ground-truth cameras (``cameras.json`` or CUB's SfM, via :func:`fitter.inputs.collection.load_collection`),
masks, and for synthetic collections ``gt/<id>.obj`` and ``template.*``.

Silhouettes for the mask IoU
----------------------------
Each fitted mesh is projected with its fitted pixel camera onto a square canvas of side ``S = max(H, W)``
(the original image padded at the right / bottom) and rendered by :func:`deformable.rasterizer.soft_rasterize`
at ``r = min(render_size, S)`` pixels (default ``r = S``, the original resolution), with the pixel camera in
the canvas NDC: ``s_ndc = 2 s / S``, ``t_ndc = 2 t / S - 1``. The default ``sigma = 0.0016 / r^2`` makes the
soft edge ``sqrt(sigma)`` = 2% of a pixel (1e-8 at r = 400, the reference's evaluation sigma), a near-hard
silhouette. A wider edge (say a quarter pixel) is not harmless: at the silhouette many front and back faces
meet, and ``1 - prod(1 - D)`` over all of them lifts pixels just outside above 0.5. The render is cropped to the image,
``round(H r / S) x round(W r / S)``. At reduced resolution the GT mask is point-sampled at the render's pixel
centres (:func:`resample_mask`), as the rasteriser samples the silhouette. On a 12-instance synthetic
collection, a run holding the ground truth itself scores soft IoU 0.997 at full resolution.

Keypoint transfer
-----------------
When the collection has keypoints (``keypoints.json`` or CUB's ``parts``) and the run has instance meshes,
``pck@<alpha>`` (default PCK@0.1) is the CSM keypoint-transfer accuracy over every ordered pair of the split's
instances that have a fitted mesh (:func:`fitter.inputs.keypoints.keypoint_transfer_pck`): each keypoint is lifted
onto the source's fitted surface at its pixel, carried by (face, barycentric) to the target's fitted mesh and
projected with the target's fitted camera; correct within ``alpha * max(w, h)`` of the target's box (CUB's
annotated box, else the mask's bounding box). Every mesh must share the first one's faces (the fitter's
meshes do); a mesh with other faces is skipped.

Shape error units
-----------------
Mean symmetric surface distance in units of the collection template's largest axis-aligned extent
(``template.*``) when there is one, otherwise of each ground-truth mesh's own extent. The undeformed template's
error against the same ground truth is reported beside it as the baseline to beat.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch

from deformable.cameras import PixelCamera
from fitter.results import metrics
from deformable.io import load_mesh as _load
from deformable.rasterizer import soft_rasterize
from fitter.inputs.collection import CollectionError, load_collection, read_cameras_json, read_mask
from fitter.results.outputs import load_run_frame, load_run_placement
from fitter.inputs.keypoints import keypoint_transfer_pck, mask_box_size

__all__ = ["EvaluationError", "load_evaluated_mesh", "render_silhouette", "resample_mask",
           "evaluate_run", "format_report"]

log = logging.getLogger(__name__)


class EvaluationError(ValueError):
    """Bad run or collection data; the message names the file."""


def load_evaluated_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a mesh file being evaluated (:func:`deformable.io.load_mesh`: duplicated vertices
    merged, geometry untouched), with a failure as an EvaluationError.

    Returns:
        verts (V, 3) float64, faces (F, 3) int64.
    Raises:
        EvaluationError naming the file when it is missing, unreadable or holds no triangles.
    """

    try:
        return _load(path)
    except ValueError as e:  # deformable.io.MeshFileError names the file
        raise EvaluationError(str(e)) from None


def _crop_shape(hw: tuple[int, int], side: int, r: int) -> tuple[int, int]:
    return max(1, int(round(hw[0] * r / side))), max(1, int(round(hw[1] * r / side)))


def render_silhouette(
    verts: np.ndarray,
    faces: np.ndarray,
    camera: PixelCamera,
    image_hw: tuple[int, int],
    render_size: int | None = None,
    sigma: float | None = None,
) -> np.ndarray:
    """Soft silhouette of a mesh seen by a pixel camera, on the original image's pixel grid (module docstring).

    Args:
        verts: (V, 3), faces: (F, 3) the mesh in the object frame.
        camera: pixel camera of the original image.
        image_hw: (H, W) of the original image.
        render_size: render side r (capped at S = max(H, W)); None renders at S.
        sigma: SoftRas sigma in canvas NDC units; default 0.0016 / r^2 (an edge 2% of a pixel wide).
    Returns:
        (round(H r / S), round(W r / S)) float32 alpha in [0, 1] ((H, W) at full resolution).
    """

    H, W = int(image_hw[0]), int(image_hw[1])
    S = max(H, W)
    r = S if render_size is None else max(1, min(int(render_size), S))
    if sigma is None:
        sigma = 0.0016 / r ** 2
    ndc = camera.project_canvas_ndc(verts, S)
    v = torch.as_tensor(ndc, dtype=torch.float32)[None]
    f = torch.as_tensor(np.asarray(faces), dtype=torch.long)
    with torch.no_grad():
        alpha = soft_rasterize(v, f, r, sigma=sigma).alpha[0]
    h, w = _crop_shape((H, W), S, r)
    return alpha[:h, :w].clamp(0.0, 1.0).cpu().numpy()


def resample_mask(mask: np.ndarray, render_size: int | None = None) -> np.ndarray:
    """A GT mask on the grid :func:`render_silhouette` returns for its image.

    At reduced resolution the mask is point-sampled at the render's pixel centres, the way the rasteriser samples
    the silhouette, so a perfect fit scores about what it scores at full resolution (an area-averaged mask would
    have fractional edges that a near-hard render can never match).

    Args:
        mask: (H, W) in [0, 1].
        render_size: as in :func:`render_silhouette`.
    Returns:
        (round(H r / S), round(W r / S)) float32: the mask itself at full resolution, else the mask at original
        pixel ``floor((i + 0.5) S / r)`` (zero beyond the image, in the canvas padding).
    """
    H, W = mask.shape
    S = max(H, W)
    r = S if render_size is None else max(1, min(int(render_size), S))
    m = np.asarray(mask, dtype=np.float32)
    if r == S:
        return m
    h, w = _crop_shape((H, W), S, r)
    rows = np.floor((np.arange(h) + 0.5) * S / r).astype(np.int64)
    cols = np.floor((np.arange(w) + 0.5) * S / r).astype(np.int64)
    out = np.zeros((h, w), dtype=np.float32)
    ri, ci = rows < H, cols < W
    out[np.ix_(ri, ci)] = m[np.ix_(rows[ri], cols[ci])]
    return out


def _read_gt_mask(coll, id: str) -> np.ndarray:
    """(H, W) GT mask of the original image; folder collections read only the mask file, not the photo."""

    path = getattr(coll, "mask_paths", {}).get(id)
    if getattr(coll, "layout", None) == "folder" and path is not None:
        return read_mask(path)
    return coll.load(id).mask


def _progress(it: Iterable, desc: str, enabled: bool, total: int | None = None):
    if not enabled:
        return it
    from tqdm import tqdm

    return tqdm(it, desc=desc, total=total, leave=False)


def _extent(verts: np.ndarray, faces: np.ndarray) -> float:
    used = verts[np.unique(faces)]
    return float((used.max(axis=0) - used.min(axis=0)).max())


def evaluate_run(
    run_dir: str | Path,
    collection_dir: str | Path,
    split: str = "all",
    render_size: int | None = None,
    n_samples: int = 4000,
    progress: bool = True,
    load_mesh_fn: Callable[[Path], tuple[np.ndarray, np.ndarray]] | None = None,
    pck_alpha: float = 0.1,
) -> dict:
    """All metrics (docs/conventions.md#metrics) of a run against a collection's ground truth.

    Args:
        run_dir: the run folder (``cameras.json``, optional ``instances/<id>.obj``).
        collection_dir: the collection (folder or CUB layout).
        split: "train", "test" (from splits.json / CUB split files) or "all".
        render_size: silhouette render side for the mask IoU (None: the original resolution).
        n_samples: surface samples per mesh for the shape error.
        progress: show progress bars.
        load_mesh_fn: mesh reader (default :func:`load_evaluated_mesh`).
        pck_alpha: keypoint-transfer threshold as a fraction of the target's box size.
    Returns:
        JSON-serialisable dict: ``split``, ``n_split`` (instances in the split), ``n_fitted`` (of them with a
        fitted camera), ``cameras`` (:func:`fitter.results.metrics.evaluate_cameras`, or None without GT cameras),
        ``masks`` (soft / hard mean IoU, ``n``, ``missing_mesh``, ``failed``; None without instance meshes),
        ``shape`` (``mean``, ``median``, ``n``; ``template_mean`` the undeformed template's error over the same
        instances (over every GT mesh when none was fitted), ``template_n``, ``extent``, ``extent_from``, ``file_units``
        (whether the fitted meshes were moved into the file's units and position by RUN/template.json); None
        without ``gt/`` meshes), ``keypoints`` (:func:`fitter.inputs.keypoints.keypoint_transfer_pck`'s dict; None
        without collection keypoints or instance meshes) with its PCK also as ``pck@<alpha>`` (e.g. ``pck@0.1``),
        ``n_run_outside_split``, ``skipped`` (id -> reason for instances a metric could not use).
    Raises:
        EvaluationError / fitter.inputs.collection.CollectionError naming the file for a missing or malformed run
        cameras.json or an unreadable collection.
    """

    run_dir, collection_dir = Path(run_dir), Path(collection_dir)
    read_mesh = load_mesh_fn or load_evaluated_mesh
    cam_path = run_dir / "cameras.json"
    if not cam_path.is_file():
        raise EvaluationError(f"{cam_path}: run has no cameras.json")
    pred = read_cameras_json(cam_path)
    coll = load_collection(collection_dir, validate=False)
    ids = coll.subset(split)
    skipped: dict[str, str] = {}
    out: dict = {"split": split, "n_split": len(ids), "n_fitted": sum(i in pred for i in ids),
                 "n_run_outside_split": len(set(pred) - set(ids))}

    # Cameras
    gt_cams = {i: coll.cameras[i] for i in ids if i in coll.cameras}
    frame = load_run_frame(run_dir)
    out["cameras"] = (metrics.evaluate_cameras({i: pred[i] for i in ids if i in pred}, gt_cams, frame=frame)
                      if gt_cams else None)

    # Masks: render each fitted instance with its fitted camera
    inst_dir = run_dir / "instances"
    fitted = [i for i in ids if i in pred]
    with_mesh = [i for i in fitted if (inst_dir / f"{i}.obj").is_file()]
    meshes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    box_sizes: dict[str, float] = {}
    if with_mesh:
        alphas, gts, failed = [], [], 0
        for i in _progress(with_mesh, "mask IoU", progress):
            try:
                meshes[i] = read_mesh(inst_dir / f"{i}.obj")
                mask = _read_gt_mask(coll, i)
            except (EvaluationError, CollectionError) as e:
                skipped[i] = str(e)
                failed += 1
                continue
            alphas.append(render_silhouette(*meshes[i], pred[i], mask.shape, render_size))
            gts.append(resample_mask(mask, render_size))
            box_sizes[i] = _box_size(coll, i, mask)
        out["masks"] = {**metrics.mask_iou(alphas, gts), "missing_mesh": len(fitted) - len(with_mesh),
                        "failed": failed, "render_size": render_size}
    else:
        out["masks"] = None

    out["keypoints"] = _keypoint_pck(coll, [i for i in ids if i in box_sizes], meshes, pred, box_sizes,
                                     pck_alpha, skipped)
    out[f"pck@{pck_alpha:g}"] = out["keypoints"]["pck"] if out["keypoints"] else None

    # Shapes against gt/<id>.obj, in units of the template file's extent
    gt_dir = collection_dir / "gt"
    gt_ids = [i for i in ids if (gt_dir / f"{i}.obj").is_file()]
    shape = None
    if gt_ids:
        template = None
        tpath = getattr(coll, "template_path", None)
        if tpath is not None:
            try:
                template = read_mesh(Path(tpath))
            except EvaluationError as e:
                log.warning("%s; shape errors use each ground-truth mesh's extent", e)
        extent = _extent(*template) if template is not None else None
        # the fitted meshes back in the file's units and position, where the ground truth is
        placement = load_run_placement(run_dir)
        offset = frame.points_to_file(placement[1]) if placement is not None else np.zeros(3)
        unit = placement[0] if placement is not None else 1.0
        errs: dict[str, float] = {}
        base: dict[str, float] = {}
        for i in _progress(gt_ids, "shape error", progress):
            try:
                gv, gf = read_mesh(gt_dir / f"{i}.obj")
            except EvaluationError as e:
                skipped[i] = str(e)
                continue
            if template is not None:
                base[i] = metrics.shape_error(*template, gv, gf, n_samples=n_samples, extent=extent)
            if i in with_mesh:
                try:
                    fv, ff = meshes[i] if i in meshes else read_mesh(inst_dir / f"{i}.obj")
                except EvaluationError as e:
                    skipped[i] = str(e)
                    continue
                errs[i] = metrics.shape_error(fv / unit + offset, ff, gv, gf, n_samples=n_samples, extent=extent)
        summary = metrics.summarize_errors(np.asarray(list(errs.values())))
        # The baseline over the same instances as the fit when there are any, so the two compare directly.
        base_ids = [i for i in errs if i in base] or list(base)
        shape = {"mean": summary["mean"], "median": summary["median"], "n": summary["n"],
                 "template_mean": float(np.mean([base[i] for i in base_ids])) if base_ids else None,
                 "template_n": len(base_ids),
                 "extent": extent, "extent_from": "template" if extent is not None else "each ground-truth mesh",
                 "file_units": placement is not None}
    out["shape"] = shape
    out["skipped"] = skipped
    return out


def _box_size(coll, id: str, mask: np.ndarray) -> float:
    """max(w, h) of the PCK box: the annotated box where the collection has one (CUB), else the mask's."""

    bb = getattr(coll, "bboxes", {}).get(id)
    if bb is not None:
        return float(max(bb[2] - bb[0], bb[3] - bb[1]))
    return max(mask_box_size(mask))


def _keypoint_pck(coll, ids: list[str], meshes: dict, cams: dict, box_sizes: dict, alpha: float,
                  skipped: dict) -> dict | None:
    """PCK over the ids with keypoints and a fitted mesh of the shared topology (module docstring), or None."""

    kps = getattr(coll, "keypoints", {}) or {}
    use = [i for i in ids if i in kps and i in meshes]
    if not kps or not use:
        return None
    faces = meshes[use[0]][1]
    same = []
    for i in use:
        v, f = meshes[i]
        if f.shape == faces.shape and np.array_equal(f, faces) and len(v) == len(meshes[use[0]][0]):
            same.append(i)
        else:
            skipped.setdefault(i, f"instances/{i}.obj: {len(v)} vertices / {len(f)} faces, not the topology of "
                                  f"instances/{use[0]}.obj; left out of the keypoint transfer")
    res = keypoint_transfer_pck([meshes[i][0] for i in same], faces, [cams[i] for i in same],
                                np.stack([kps[i] for i in same]), np.array([box_sizes[i] for i in same]), alpha)
    res["missing_keypoints"] = sum(i not in kps for i in ids)
    return res


def format_report(result: dict) -> str:
    """A few human-readable lines summarising :func:`evaluate_run`'s result."""

    def f(x, spec=".2f"):
        return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)

    lines = [f"split {result['split']}: {result['n_split']} instances, {result['n_fitted']} with a fitted camera"]
    c = result.get("cameras")
    if c:
        lines.append(f"rotation error  mean {f(c['rotation_mean'])} deg, median {f(c['rotation_median'])} deg "
                     f"(n={c['n']}, missing {c['missing']})")
        lines.append(f"entropy         pred {f(c['entropy_pred'], '.3f')} nats, gt {f(c['entropy_gt'], '.3f')} nats")
        lines.append(f"wasserstein     az {f(c['w_az'])} deg, el {f(c['w_el'])} deg, az wrap-aware {f(c['w_az_wrap'])} deg")
    else:
        lines.append("cameras: no ground truth")
    m = result.get("masks")
    lines.append(f"mask IoU        soft {f(m['soft'], '.4f')}, thresholded {f(m['hard'], '.4f')} (n={m['n']})"
                 if m else "mask IoU: no instance meshes in the run")
    s = result.get("shape")
    lines.append(f"shape error     mean {f(s['mean'], '.4f')}, median {f(s['median'], '.4f')} (n={s['n']}); "
                 f"undeformed template {f(s['template_mean'], '.4f')} (units: extent of {s['extent_from']})"
                 if s else "shape error: no gt/ meshes")
    k = result.get("keypoints")
    if k:
        lines.append(f"keypoints       PCK@{k['alpha']:g} {f(k['pck'], '.4f')} ({k['n_keypoints']} transfers, "
                     f"{k['n_pairs']} pairs of {k['n_instances']} instances; {k['source_misses']} source "
                     f"keypoints off their own silhouette)")
    else:
        lines.append("keypoints: none in the collection, or no instance meshes in the run")
    if result.get("skipped"):
        lines.append(f"skipped {len(result['skipped'])}: " + "; ".join(list(result["skipped"].values())[:3]))
    return "\n".join(lines)
