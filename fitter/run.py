"""``fit_collection``: collection folder in, RUN folder out (what ``scripts/fit_collection.py`` calls)."""
from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch

from deformable import atomic
from deformable.cameras import matrix_to_quat
from deformable.frame import frame_warning
from deformable.rasterizer import backend as rasterizer_backend
from deformable.io import load_mesh
from deformable.template import load_template
from fitter.inputs.collection import CollectionError, load_collection
from fitter.config import FitConfig
from fitter.optimize import CollectionFitter
from fitter.results.outputs import (FiniteTracker, finite_json, fit_fingerprint, load_checkpoint, save_checkpoint,
                            write_file_meshes, write_run)
from fitter.inputs.preprocess import outline_outliers, prepare

log = logging.getLogger(__name__)

__all__ = ["fit_collection", "default_split", "ground_truth_quats"]


def default_split(collection, split: str | None) -> str:
    """The train split when the collection has one, otherwise every instance."""
    if split is not None:
        return split
    return "train" if "train" in collection.splits else "all"


def ground_truth_quats(col, ids: list[str], frame) -> torch.Tensor | None:
    """(N, 4) float32 ground-truth rotations of ``ids`` in cmfit's frame (the collection's are in the template
    file's ``frame``), for the fitter's logs; None unless every instance has one."""
    if not ids or not all(i in col.cameras for i in ids):
        return None
    R = frame.rotation_from_file(np.stack([col.cameras[i].R for i in ids]))
    return matrix_to_quat(torch.as_tensor(R, dtype=torch.float64)).float()


def fit_collection(collection_dir: str | Path, out_dir: str | Path, config: FitConfig | None = None,
                   template: str | Path | None = None, split: str | None = None, device: str = "cpu",
                   resume: bool = False, write_instances: bool = True, evaluate: bool = True, report: bool = True,
                   progress: bool = True, keep_implausible: bool = False, file_meshes: bool = False) -> dict:
    """Fit a collection and write the RUN folder (see :mod:`fitter.results.outputs`).

    Implausible masks (:func:`fitter.inputs.preprocess.implausible`) are skips unless ``keep_implausible``. A malformed
    cameras.json only costs the evaluation. ``file_meshes`` also writes the template file's own mesh carried by
    each fit when the fit worked on its shrink-wrap (:func:`fitter.results.outputs.write_file_meshes`). ``resume`` refuses a checkpoint of another template, collection or
    settings (its fingerprint) and one further along than ``config.rounds``.

    Returns:
        A summary: instances fitted, seconds, the metrics when ground truth exists, and ``rolled_back``: the
        non-finite state replaced before writing (:func:`fitter.results.outputs.roll_back_non_finite`).
    """
    config = config or FitConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    col = load_collection(collection_dir, ground_truth="warn")  # logs each skipped file itself
    split = default_split(col, split)
    ids = col.subset(split)
    if not ids:
        raise CollectionError(f"{col.root / 'splits.json'}: split '{split}' has no usable instance (its ids are "
                              "missing from images/ or were skipped)")
    template_path = template or col.template_path
    if template_path is None:
        raise CollectionError(f"{col.root}: no template.* in the collection; pass --template MESH")
    try:
        frame = config.template_frame
    except ValueError as e:
        raise CollectionError(f"template frame: {e}") from None
    tmpl = load_template(template_path, subdivisions=config.template_subdivisions, max_verts=config.template_max_verts,
                         frame=frame)
    for note in tmpl.notes:
        log.info("template %s: %s", template_path, note)
    hint = frame_warning(load_mesh(template_path)[0], frame)
    if hint:
        log.warning("template %s: %s", template_path, hint)
    data, skipped = prepare(col, ids, size=config.size, padding=config.padding, progress=progress,
                            plausibility="warn" if keep_implausible else "skip")
    for what, why in skipped:
        log.warning("skipped %s: %s", what, why)
    skipped = list(col.skipped) + skipped
    warnings_ = list(col.warnings)
    for row, dice in outline_outliers(data.masks):
        warnings_.append(f"mask of '{data.ids[row]}' is unlike every other outline of the collection (best dice "
                         f"{dice:.2f}): a mask of another object? fitted anyway")
        log.warning(warnings_[-1])
    gt_q = ground_truth_quats(col, data.ids, frame)
    rasteriser = rasterizer_backend(device)
    log.info("rasteriser: %s", rasteriser)
    torch.manual_seed(config.seed)
    fitter = CollectionFitter(tmpl, data, config, device=device, progress=progress, gt_q=gt_q)
    ckpt = out / "checkpoint.pt"
    fingerprint = fit_fingerprint(config, data.ids, template_path)
    state = None
    if resume and (ckpt.exists() or ckpt.is_symlink()):
        state = load_checkpoint(ckpt, config, data.ids, device=device, fingerprint=fingerprint)
        log.info("resuming %s after round %d", ckpt, state.round)
    elif resume:
        log.warning("--resume: no checkpoint at %s, starting afresh", ckpt)
    atomic.write_json(out / "config.json", config.to_json(), indent=2)
    last_finite = FiniteTracker()

    def on_round(st):
        last_finite(st)
        save_checkpoint(ckpt, st, config, data.ids, fingerprint)

    state = fitter.fit(state, on_round=on_round)
    rolled_back = write_run(out, fitter, state, data.ids, config, skipped, write_instances=write_instances,
                            last_finite=last_finite)
    if file_meshes:
        write_file_meshes(out, fitter, state, data.ids, config, write_instances=write_instances)
    summary = {"collection": str(Path(collection_dir).resolve()), "instances": len(data.ids), "skipped": len(skipped), "split": split,
               "seconds": round(time.time() - t_start, 1), "rounds": state.round,
               "restarts": len(state.restarts),
               "restarts_improved": int(sum(e["improved"] for e in state.restarts)),
               "restarts_beat_best": int(sum(e["beats_best"] for e in state.restarts)),
               "restarts_final_best": int(sum(e["final_best"] for e in state.restarts)),
               "rolled_back": rolled_back, "rasteriser": rasteriser}
    if warnings_:
        summary["warnings"] = warnings_
    if evaluate and col.cameras:
        from fitter.results.evaluate import evaluate_run
        metrics = evaluate_run(out, collection_dir, split)
        atomic.write_json(out / "metrics.json", finite_json(metrics), indent=2)
        summary["metrics"] = metrics
    atomic.write_json(out / "summary.json", finite_json(summary), indent=2)
    if report:
        from fitter.results.report import write_report
        write_report(out, collection_dir, split)
    return summary
