"""``fit_collection``: collection folder in, RUN folder out (what ``scripts/fit_collection.py`` calls)."""
from __future__ import annotations

import logging
import shutil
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
from fitter.checkpoint import CheckpointError
from fitter.inputs.collection import CollectionError, load_collection
from fitter.config import FitConfig
from fitter.optimize import CollectionFitter
from fitter.multiplex import TILTED_ROLL_GAIN
from fitter.distributed import DistContext, shard_bounds
from fitter.results.outputs import (SHARED_NAME, FiniteTracker, finite_json, fit_fingerprint, gather_state, load_checkpoint,
                            load_sharded_checkpoint, roll_back_non_finite, save_checkpoint, save_sharded_checkpoint,
                            slice_state, write_file_meshes, write_run)
from fitter.inputs.preprocess import outline_outliers, prepare
from fitter.results.evaluate import evaluate_run
from fitter.results.report import write_report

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
                   progress: bool = True, keep_implausible: bool = False, file_meshes: bool = False,
                   dist: DistContext | None = None) -> dict:
    """Fit a collection and write the RUN folder (see :mod:`fitter.results.outputs`).

    With ``dist`` (:func:`fitter.distributed.init_from_env`, every rank calls this with the same arguments) the
    instances are split into contiguous blocks, one per rank (:mod:`fitter.distributed`); checkpoints are
    ``RUN/checkpoint/`` shards; rank 0 writes the RUN. ``resume`` continues a checkpoint written by any number
    of processes (one process's ``checkpoint.pt`` or another world size's shards): the schedule is global, so
    a resumed run follows the uninterrupted one whatever the process counts.

    Implausible masks (:func:`fitter.inputs.preprocess.implausible`) are skips unless ``keep_implausible``. A malformed
    cameras.json only costs the evaluation. ``file_meshes`` also writes the template file's own mesh carried by
    each fit when the fit worked on its shrink-wrap (:func:`fitter.results.outputs.write_file_meshes`). ``resume``
    refuses a checkpoint of another template, collection or settings (its fingerprint) and one further along
    than ``config.rounds``.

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
    dist = dist if dist is not None and dist.world > 1 else None
    main = dist is None or dist.is_main
    try:
        lo, hi = (0, len(ids)) if dist is None else shard_bounds(len(ids), dist.world, dist.rank)
    except ValueError as e:  # more processes than instances
        raise CollectionError(f"{col.root}: split '{split}': {e}") from None
    try:
        data, skipped = prepare(col, ids[lo:hi], size=config.size, padding=config.padding,
                                progress=progress and main, plausibility="warn" if keep_implausible else "skip")
        error = None
    except CollectionError as e:  # e.g. every instance of a rank's block skipped
        if dist is None:
            raise
        data, skipped, error = None, [], str(e)
    if dist is not None:
        errors = [e for e in dist.gather_objects(error) if e is not None]
        if errors:  # every rank stops with the same message rather than the others waiting for the failed one
            raise CollectionError(f"{errors[0]} (the block of instances of one of {dist.world} processes; fewer "
                                  "processes, or fix the data)")
        skipped = [x for part in dist.gather_objects(skipped) for x in part]
        dist.set_counts(len(data.ids))
    for what, why in skipped:
        if main:
            log.warning("skipped %s: %s", what, why)
    skipped = list(col.skipped) + skipped
    warnings_ = list(col.warnings)
    all_ids = list(data.ids) if dist is None else [i for part in dist.gather_objects(list(data.ids)) for i in part]
    # the outliers are relative to the whole collection: a distributed run compares all masks at 32 px on rank 0
    masks = data.masks if dist is None else _gather_masks(dist, data, 32)
    for row, dice in (outline_outliers(masks) if main else []):  # rank 0 alone reports them (summary.json)
        warnings_.append(f"mask of '{all_ids[row]}' is unlike every other outline of the collection (best dice "
                         f"{dice:.2f}): a mask of another object? fitted anyway")
        log.warning(warnings_[-1])
    gt_q = ground_truth_quats(col, data.ids, frame)
    if dist is not None and not all(dist.gather_objects(gt_q is not None)):
        gt_q = None  # the logged errors need every instance's ground truth
    rasteriser = rasterizer_backend(device)
    if main:
        log.info("rasteriser: %s", rasteriser)
    torch.manual_seed(config.seed)
    fitter = CollectionFitter(tmpl, data, config, device=device, progress=progress and main, gt_q=gt_q, dist=dist)
    asked_roll, config = config.init_max_roll, fitter.cfg  # init_max_roll None is decided from the masks
    tilt = fitter.tilt  # measured by the fitter where it decided
    if asked_roll is not None and asked_roll <= 0:  # turned off: measured here, to warn (every rank gathers)
        tilt = fitter.collection_roll_gain()
    if main and tilt is not None:
        if asked_roll is None:
            log.info("tilt: the masks match the template's views %.3f dice better (median) when the views may roll "
                     "in the image: %s", tilt,
                     f"tilted, every grid view starts at its best roll within {config.init_max_roll:g} degrees"
                     if config.init_max_roll > 0 else "upright, the grid views start unrolled")
        elif tilt > TILTED_ROLL_GAIN:
            warnings_.append(f"the masks match the template's views {tilt:.3f} dice better (median) when the "
                             "views may roll in the image: the objects look tilted in their images, and --roll 0 "
                             "(init_max_roll) keeps the grid views unrolled; leave --roll out to let the fit roll them")
            log.warning(warnings_[-1])
    ckpt, shards = out / "checkpoint.pt", out / "checkpoint"
    fingerprint = fit_fingerprint(config, all_ids, template_path)
    state = None
    if resume:
        try:
            state, error = _resume(ckpt, shards, config, all_ids, fitter, device, fingerprint, dist), None
        except CheckpointError as e:
            if dist is None:
                raise
            error = e
        if dist is not None:  # a shard only one rank reads may be the broken one: all ranks stop with its message
            errors = [e for e in dist.gather_objects(None if error is None else str(error)) if e is not None]
            if errors:
                raise CheckpointError(errors[0])
    if main:
        atomic.write_json(out / "config.json", config.to_json(), indent=2)
    last_finite = FiniteTracker()

    def on_round(st):
        last_finite(st)
        if dist is None:
            save_checkpoint(ckpt, st, config, all_ids, fingerprint)
            if shards.exists():  # a distributed checkpoint this run resumed from is now the older one
                shutil.rmtree(shards, ignore_errors=True)
        else:
            save_sharded_checkpoint(shards, st, config, all_ids, fingerprint, dist)
            if main and (ckpt.exists() or ckpt.is_symlink()):
                ckpt.unlink()

    state = fitter.fit(state, on_round=on_round)
    # Non-finite state is replaced before anything reads it (the bake, the files); each rank rolls back its own
    # rows against its own tracker, and rank 0 writes the gathered, finite state.
    rolled_back = roll_back_non_finite(state, fitter.template_free, list(data.ids), last_finite)
    t_bake = time.time()
    baked = fitter.baked_textures(state) if write_instances and config.bake_steps > 0 else None
    textures, bake_losses = (None, None) if baked is None else baked
    bake_seconds = time.time() - t_bake
    if bake_losses is not None and main:
        log.info("baked %d instance textures under their cameras in %.1f s (pixel loss %.4f -> %.4f, median)",
                 len(bake_losses), bake_seconds, float(bake_losses[:, 0].median()),
                 float(bake_losses[:, 1].median()))
    if dist is None:
        write_run(out, tmpl, data.crops, state, data.ids, config, skipped, write_instances=write_instances,
                  textures=textures)
        if file_meshes:
            write_file_meshes(out, tmpl, state, data.ids, config, write_instances=write_instances)
    else:
        reports = dist.gather_objects(rolled_back)
        rolled_back = {"model": reports[0]["model"], "instances": [i for r in reports for i in r["instances"]],
                       "hypotheses": sum(r["hypotheses"] for r in reports)}
        full = gather_state(state, dist)
        crops = [c for part in dist.gather_objects(list(data.crops)) for c in part]
        if textures is not None:
            textures, bake_losses = dist.gather_rows(textures), dist.gather_rows(bake_losses)
        if main:
            write_run(out, tmpl, crops, full, all_ids, config, skipped, write_instances=write_instances,
                      textures=textures)
            if file_meshes:
                write_file_meshes(out, tmpl, full, all_ids, config, write_instances=write_instances)
    summary = {"collection": str(Path(collection_dir).resolve()), "instances": len(all_ids), "skipped": len(skipped), "split": split,
               "seconds": round(time.time() - t_start, 1), "rounds": state.round,
               "restarts": len(state.restarts),
               "restarts_improved": int(sum(e["improved"] for e in state.restarts)),
               "restarts_beat_best": int(sum(e["beats_best"] for e in state.restarts)),
               "restarts_final_best": int(sum(e["final_best"] for e in state.restarts)),
               "rolled_back": rolled_back, "rasteriser": rasteriser, "init_max_roll": config.init_max_roll}
    if bake_losses is not None:  # how far the written textures follow the photos (the fit's pixel loss, median)
        summary["bake"] = {"steps": config.bake_steps, "uv_size": list(config.bake_uv_size),
                           "seconds": round(bake_seconds, 1),
                           "pixel_low_rank": round(float(bake_losses[:, 0].median()), 5),
                           "pixel_baked": round(float(bake_losses[:, 1].median()), 5)}
    if tilt is not None:
        summary["median_roll_gain"] = round(tilt, 4)
    if dist is not None:
        summary["processes"] = dist.world
    if warnings_:
        summary["warnings"] = warnings_
    if main:
        if evaluate and col.cameras:
            metrics = evaluate_run(out, collection_dir, split)
            atomic.write_json(out / "metrics.json", finite_json(metrics), indent=2)
            summary["metrics"] = metrics
        atomic.write_json(out / "summary.json", finite_json(summary), indent=2)
        if report:
            write_report(out, collection_dir, split)
    # (no barrier: the other ranks are done once the state is gathered; rank 0 alone writes and evaluates)
    return summary


def _gather_masks(dist: DistContext, data, size: int) -> torch.Tensor:
    """(N, size, size) every rank's prepared masks, resampled to ``size`` px (all-gathered)."""
    return dist.gather_rows(data.at_size(size).masks if data.size != size else data.masks)


def _resume(ckpt: Path, shards: Path, config, ids: list[str], fitter, device, fingerprint, dist):
    """The state to resume from, or None (no checkpoint: a fresh start). A distributed run prefers its sharded
    checkpoint and one process its ``checkpoint.pt``; either reads the other's (``checkpoint.pt`` is one shard),
    so a run resumes on any number of processes."""
    lo, hi = fitter.offset, fitter.offset + fitter.n
    have_full = ckpt.exists() or ckpt.is_symlink()
    have_shards = (shards / SHARED_NAME).exists()
    main = dist is None or dist.is_main
    if have_shards and (dist is not None or not have_full):
        state = load_sharded_checkpoint(shards, config, ids, lo, hi, device=device, fingerprint=fingerprint)
        where = shards / SHARED_NAME
    elif have_full:
        state = load_checkpoint(ckpt, config, ids, device=device, fingerprint=fingerprint)
        if dist is not None:
            state = slice_state(state, lo, hi)
        where = ckpt
    else:
        if main:
            log.warning("--resume: no checkpoint at %s or %s, starting afresh", ckpt, shards / SHARED_NAME)
        return None
    if main:
        log.info("resuming %s after round %d", where, state.round)
    return state
