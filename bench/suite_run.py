"""A finished category-suite RUN loaded for the diagnostics (`bench/twin_losses.py`, `bench/precision_floor.py`).

Not a test: the collection, the fit's template, the prepared crops and the final checkpoint of one category of a
``bench/categories.py --work`` folder, as the fit saw them.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deformable.template import Template, load_template  # noqa: E402
from fitter.config import FitConfig  # noqa: E402
from fitter.inputs.collection import Collection, load_collection  # noqa: E402
from fitter.inputs.preprocess import PreparedBatch, prepare  # noqa: E402
from fitter.results.outputs import fit_fingerprint, load_checkpoint  # noqa: E402
from fitter.run import default_split, ground_truth_quats  # noqa: E402
from fitter.state import FitState  # noqa: E402


@dataclass
class SuiteRun:
    """One category's fit.

    Attributes:
        col_dir: the collection folder; cfg: the RUN's configuration; col: the collection.
        template: the fit's template; data: the fitted instances' crops at ``cfg.size``; ids: their ids.
        gt_q: (N, 4) their true rotations in cmfit's frame; state: the final checkpoint.
    """

    col_dir: Path
    cfg: FitConfig
    col: Collection
    template: Template
    data: PreparedBatch
    ids: list[str]
    gt_q: torch.Tensor
    state: FitState


def load_suite_run(work: Path, category: str) -> SuiteRun:
    """The RUN ``work/<category>_run`` of the collection ``work/<category>``."""
    col_dir, run_dir = work / category, work / f"{category}_run"
    cfg = FitConfig.load(run_dir / "config.json")
    col = load_collection(col_dir, ground_truth="warn")
    template = load_template(col.template_path, subdivisions=cfg.template_subdivisions,
                             max_verts=cfg.template_max_verts, frame=cfg.template_frame)
    data, _ = prepare(col, col.subset(default_split(col, None)), size=cfg.size, padding=cfg.padding,
                      progress=False, plausibility="skip")
    ids = list(data.ids)
    state = load_checkpoint(run_dir / "checkpoint.pt", cfg, ids,
                            fingerprint=fit_fingerprint(cfg, ids, col.template_path))
    return SuiteRun(col_dir, cfg, col, template, data, ids, ground_truth_quats(col, ids, cfg.template_frame), state)
