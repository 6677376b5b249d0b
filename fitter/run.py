"""``fit_collection``: collection folder in, RUN folder out (what ``scripts/fit_collection.py`` calls)."""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from deformable.cameras import matrix_to_quat
from deformable.template import load_template
from fitter.collection import CollectionError, load_collection
from fitter.config import FitConfig
from fitter.optimize import CollectionFitter
from fitter.outputs import load_checkpoint, save_checkpoint, write_run
from fitter.preprocess import prepare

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
                   progress: bool = True) -> dict:
    """Fit a collection and write the RUN folder (see :mod:`fitter.outputs`).

    Returns:
        A summary: instances fitted, seconds, and the metrics when ground truth exists.
    """
    config = config or FitConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    col = load_collection(collection_dir)  # logs each skipped file itself
    split = default_split(col, split)
    ids = col.subset(split)
    template_path = template or col.template_path
    if template_path is None:
        raise CollectionError(f"{col.root}: no template.* in the collection; pass --template MESH")
    try:
        frame = config.template_frame
    except ValueError as e:
        raise CollectionError(f"template frame: {e}") from None
    tmpl = load_template(template_path, subdivisions=config.template_subdivisions, frame=frame)
    for note in tmpl.notes:
        log.info("template %s: %s", template_path, note)
    data, skipped = prepare(col, ids, size=config.size, padding=config.padding, progress=progress)
    for what, why in skipped:
        log.warning("skipped %s: %s", what, why)
    skipped = list(col.skipped) + skipped
    gt_q = ground_truth_quats(col, data.ids, frame)
    torch.manual_seed(config.seed)
    fitter = CollectionFitter(tmpl, data, config, device=device, progress=progress, gt_q=gt_q)
    ckpt = out / "checkpoint.pt"
    state = None
    if resume and ckpt.exists():
        state = load_checkpoint(ckpt, config, data.ids, device=device)
        log.info("resuming %s after round %d", ckpt, state.round)
    elif resume:
        log.warning("--resume: no checkpoint at %s, starting afresh", ckpt)
    config.save(out / "config.json")
    state = fitter.fit(state, on_round=lambda st: save_checkpoint(ckpt, st, config, data.ids))
    write_run(out, fitter, state, data.ids, config, skipped, write_instances=write_instances)
    summary = {"collection": str(Path(collection_dir).resolve()), "instances": len(data.ids), "skipped": len(skipped), "split": split,
               "seconds": round(time.time() - t_start, 1), "rounds": state.round,
               "restarts": len(state.restarts),
               "restarts_improved": int(sum(e["improved"] for e in state.restarts)),
               "restarts_beat_best": int(sum(e["beats_best"] for e in state.restarts)),
               "restarts_final_best": int(sum(e["final_best"] for e in state.restarts))}
    if evaluate and col.cameras:
        from fitter.metrics import evaluate_run
        metrics = evaluate_run(out, collection_dir, split)
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
        summary["metrics"] = metrics
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if report:
        from fitter.report import write_report
        write_report(out, collection_dir, split)
    return summary
