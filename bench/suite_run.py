"""A RUN loaded for the diagnostics (`bench/twin_losses.py`, `bench/precision_floor.py`,
`bench/side_check_variants.py`).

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
        gt_q: (N, 4) their true rotations in cmfit's frame (None without cameras.json); state: the checkpoint.
    """

    col_dir: Path
    cfg: FitConfig
    col: Collection
    template: Template
    data: PreparedBatch
    ids: list[str]
    gt_q: torch.Tensor | None
    state: FitState


def load_run(col_dir: Path, run_dir: Path, checkpoint: Path | None = None, template: str | Path | None = None) -> SuiteRun:
    """The RUN ``run_dir`` of the collection ``col_dir`` at ``checkpoint`` (default: its final ``checkpoint.pt``),
    fitted with ``template`` (default: the collection's)."""
    cfg = FitConfig.load(run_dir / "config.json")
    col = load_collection(col_dir, ground_truth="warn")
    template_path = template or col.template_path
    tmpl = load_template(template_path, subdivisions=cfg.template_subdivisions, max_verts=cfg.template_max_verts,
                         frame=cfg.template_frame)
    data, _ = prepare(col, col.subset(default_split(col, None)), size=cfg.size, padding=cfg.padding,
                      progress=False, plausibility="skip")
    ids = list(data.ids)
    state = load_checkpoint(checkpoint or run_dir / "checkpoint.pt", cfg, ids,
                            fingerprint=fit_fingerprint(cfg, ids, template_path))
    return SuiteRun(col_dir, cfg, col, tmpl, data, ids, ground_truth_quats(col, ids, cfg.template_frame), state)


def load_suite_run(work: Path, category: str) -> SuiteRun:
    """The RUN ``work/<category>_run`` of the collection ``work/<category>``."""
    return load_run(work / category, work / f"{category}_run")
