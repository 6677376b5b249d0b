"""When does per-instance optimisation beat amortised inference? The three methods on held-out images.

On a split the RUN never fitted (default ``test``):

1. ``amortized``: f and g, one network pass per image (batch 1).
2. ``optimized``: test-time optimisation with the learned morphable model frozen: the RUN's whole schedule
   (fresh grid multiplex per image, multiplex initialisation, alternation, pruning, restarts) where only the
   per-instance coefficients, residuals, texture codes and cameras move (``FitConfig.freeze_shared``).
3. ``refined``: amortised initialisation + refinement rounds: g's camera and its twin
   (:func:`learn.warmstart.hypotheses_around`) beside the best cells of a mask-only grid initialisation, the
   mean codes (or f's, ``refine_codes``), then ``fit(state, initialise=False)``, model frozen, no restarts
   (:func:`learn.warmstart.refine_instances`).

Output (``RUN/compare/`` by default)::

    <method>/cameras.json, <method>/instances/<id>.obj   laid out like a fit RUN (original-image pixel cameras)
    compare.json    per method: the fitter.results.evaluate.evaluate_run metrics and seconds per image
    compare.md      the table
    compare.png     rotation error and mask IoU against seconds per image

Seconds per image count the method's own work (network passes, fitting), not decoding and cropping the images,
which is the same for all three; ``refined`` includes its amortised prediction.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from deformable import atomic
from deformable.io import save_obj
from fitter.inputs.collection import load_collection, write_cameras_json
from fitter.model import InstanceState
from fitter.optimize import CollectionFitter
from fitter.results.outputs import camera_to_file, finite_json, read_run_json, write_run, write_template_json
from fitter.inputs.preprocess import prepare
from fitter.run import ground_truth_quats

from .inference import Predictor
from .warmstart import Refinement, refine_instances, test_time_config
from .networks import Prediction
from fitter.results.evaluate import evaluate_run

log = logging.getLogger(__name__)

__all__ = ["CompareConfig", "METHODS", "compare", "format_table", "plot_comparison"]

METHODS = ("amortized", "optimized", "refined")


@dataclass
class CompareConfig:
    """Settings of the comparison.

    Attributes:
        split: the held-out split.
        methods: which of :data:`METHODS` to run.
        refine_rounds, refine_passes: refinement schedule (one gradient step per instance and pass; passes default
            to the RUN's), :func:`learn.warmstart.refine_config`.
        hypotheses: K camera hypotheses the refinement starts from (pruned as in the RUN's schedule).
        predicted: how many of them come from g (its camera, its twin, then steps of ``spread``); the rest are the
            best cells of a mask-only grid initialisation.
        spread: azimuth step (degrees) between predicted hypotheses beyond the twin.
        refine_codes: what the refinement's shape and texture codes start from: ``"mean"`` (zero codes, the
            learned mean shape and texture) or ``"predicted"`` (f's). f's codes are fitted to g's camera, so where
            g is wrong they hold the refinement in g's view.
        optimize_overrides: FitConfig fields changed for the test-time optimisation (e.g. {"rounds": 8}).
        render_size: silhouette render side for the mask IoU (None: original resolution).
    """

    split: str = "test"
    methods: tuple[str, ...] = METHODS
    # the error still falls from 16 to 24 rounds, at a cost per image that grows with the rounds
    refine_rounds: int = 24
    refine_passes: int | None = None
    hypotheses: int = 12
    predicted: int = 2
    spread: float = 45.0
    refine_codes: str = "mean"
    optimize_overrides: dict = field(default_factory=dict)
    render_size: int | None = None


def _amortized(predictor: Predictor, col, ids: list[str], out: Path, progress: bool):
    """Batch-1 predictions; writes ``out/cameras.json`` and ``out/instances``. Returns (cameras, codes, seconds)."""
    from tqdm.auto import tqdm

    cams, preds, seconds = {}, [], 0.0
    (out / "instances").mkdir(parents=True, exist_ok=True)
    faces, sphere = predictor.decoder.template.faces, predictor.decoder.template.sphere
    frame = predictor.fit_config.template_frame
    for i in tqdm(ids, desc="amortized", disable=not progress, leave=False):
        s = col.load(i)
        crop = predictor.crop_for_mask(s.mask)
        x = predictor.crop_tensor(s.image, crop, s.mask)
        t0 = time.perf_counter()
        p = predictor.predict_crops(x)
        verts, uv = predictor.decode(p)
        seconds += time.perf_counter() - t0
        cams[i] = predictor.pixel_camera(p, crop)
        preds.append(p)
        save_obj(out / "instances" / f"{i}.obj", frame.points_to_file(verts[0].cpu().numpy()), faces,
                 texture=uv[0].permute(1, 2, 0).cpu().numpy(), sphere=sphere)
    write_cameras_json(out / "cameras.json", {i: camera_to_file(c, frame) for i, c in cams.items()})

    return cams, Prediction.cat(preds), seconds


def _row(metrics: dict, seconds_per_image: float) -> dict:
    c, m, s = metrics.get("cameras") or {}, metrics.get("masks") or {}, metrics.get("shape") or {}
    return {
        "rotation_mean": c.get("rotation_mean"), "rotation_median": c.get("rotation_median"),
        "w_az": c.get("w_az"), "w_el": c.get("w_el"), "w_az_wrap": c.get("w_az_wrap"),
        "entropy": c.get("entropy_pred"), "entropy_gt": c.get("entropy_gt"),
        "mask_iou_soft": m.get("soft"), "mask_iou_hard": m.get("hard"),
        "shape_error": s.get("mean"), "shape_error_template": s.get("template_mean"),
        "seconds_per_image": seconds_per_image, "n": metrics.get("n_fitted"),
    }


def compare(collection_dir: str | Path, run_dir: str | Path, out_dir: str | Path | None = None,
            config: CompareConfig | None = None, device: str = "cpu", progress: bool = True,
            weights: str | Path | None = None) -> dict:
    """Run and score the three methods (module docstring).

    Args:
        collection_dir: the collection (with ground truth for the camera / shape metrics).
        run_dir: the fit RUN with ``amortized/weights.pt``.
        out_dir: default ``RUN/compare``.
        weights: amortised weights other than ``RUN/amortized/weights.pt``.
    Returns:
        The ``compare.json`` content.
    """

    cfg = config or CompareConfig()
    unknown = [m for m in cfg.methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {METHODS}")
    if cfg.refine_codes not in ("mean", "predicted"):
        raise ValueError(f"refine_codes must be 'mean' or 'predicted', got {cfg.refine_codes!r}")
    run = Path(run_dir)
    out = Path(out_dir) if out_dir is not None else run / "compare"
    out.mkdir(parents=True, exist_ok=True)
    col = load_collection(collection_dir)
    ids = col.subset(cfg.split)
    fitted = set(read_run_json(run, "cameras.json") or {})
    overlap = sorted(set(ids) & fitted)
    if overlap:
        log.warning("%d instances of split '%s' were fitted by the RUN (e.g. %s): not a held-out comparison",
                    len(overlap), cfg.split, overlap[:3])
    predictor = Predictor.load(run, weights=weights, device=device)
    fit_cfg, template, model = predictor.fit_config, predictor.decoder.template, predictor.decoder.model
    data, skipped = prepare(col, ids, size=fit_cfg.size, padding=fit_cfg.padding, progress=progress)
    ids = data.ids
    n = len(ids)
    gt_q = ground_truth_quats(col, ids, fit_cfg.template_frame)
    seconds: dict[str, float] = {}

    cams = preds = None
    t_amortized = 0.0
    if "amortized" in cfg.methods or "refined" in cfg.methods:
        cams, preds, t_amortized = _amortized(predictor, col, ids, out / "amortized", progress)
        atomic.write_json(out / "amortized" / "config.json", fit_cfg.to_json(), indent=2)  # the frame of its outputs
        write_template_json(out / "amortized", template, fit_cfg.template_frame)  # ... and their placement
        seconds["amortized"] = t_amortized / n
    if "optimized" in cfg.methods:
        tcfg = test_time_config(fit_cfg, **cfg.optimize_overrides)
        fitter = CollectionFitter(template, data, tcfg, device=device, progress=progress, gt_q=gt_q)
        torch.manual_seed(tcfg.seed)
        state = fitter.initial_state(model=model.frozen_copy(device))
        t0 = time.perf_counter()
        state = fitter.fit(state)
        seconds["optimized"] = (time.perf_counter() - t0) / n
        write_run(out / "optimized", fitter.template, fitter.data.crops, state, ids, tcfg, skipped)
    if "refined" in cfg.methods:
        inst = InstanceState(coef=preds.coef.cpu(), residual=preds.residual.cpu(), tex_code=preds.tex_code.cpu())
        if cfg.refine_codes == "mean":
            inst = InstanceState(coef=torch.zeros_like(inst.coef), residual=torch.zeros_like(inst.residual),
                                 tex_code=torch.zeros_like(inst.tex_code))
        t0 = time.perf_counter()
        refinement = Refinement(rounds=cfg.refine_rounds, passes=cfg.refine_passes, hypotheses=cfg.hypotheses,
                                predicted=cfg.predicted, spread=cfg.spread)
        fitter, state = refine_instances(template, model, data, fit_cfg, [cams[i] for i in ids], inst, refinement,
                                         device=device, progress=progress, gt_q=gt_q)
        seconds["refined"] = (time.perf_counter() - t0) / n + t_amortized / n
        write_run(out / "refined", fitter.template, fitter.data.crops, state, ids, fitter.cfg, skipped)

    result = {"collection": str(collection_dir), "run": str(run), "split": cfg.split, "n": n,
              "skipped": [{"id": a, "reason": b} for a, b in skipped], "config": asdict(cfg), "methods": {}}
    for m in METHODS:
        if m not in cfg.methods:
            continue
        metrics = evaluate_run(out / m, collection_dir, cfg.split, render_size=cfg.render_size, progress=progress)
        atomic.write_json(out / m / "metrics.json", finite_json(metrics), indent=2)
        result["methods"][m] = _row(metrics, seconds[m])
    rm = read_run_json(run, "metrics.json")
    if rm is not None:
        result["fit_reference"] = {"split": rm.get("split"), **_row(rm, float("nan"))}
        result["fit_reference"]["seconds_per_image"] = None
    atomic.write_json(out / "compare.json", finite_json(result), indent=2)
    atomic.write_text(out / "compare.md", format_table(result))
    plot_comparison(result, out / "compare.png")
    return result


def _f(x, spec=".2f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def format_table(result: dict) -> str:
    """The markdown table of :func:`compare`'s result."""
    head = ("| method | rot. err. mean (deg) | median | W az | W el | entropy (nats) | soft mask IoU | shape err. "
            "| s / image |\n|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    rows = list(result["methods"].items())
    if "fit_reference" in result:
        rows.append((f"fit RUN ({result['fit_reference'].get('split')} split, reference)", result["fit_reference"]))
    for name, r in rows:
        lines.append(f"| {name} | {_f(r['rotation_mean'])} | {_f(r['rotation_median'])} | {_f(r['w_az'])} | "
                     f"{_f(r['w_el'])} | {_f(r['entropy'], '.3f')} | {_f(r['mask_iou_soft'], '.3f')} | "
                     f"{_f(r['shape_error'], '.4f')} | {_f(r['seconds_per_image'], '.4g')} |")
    any_row = next(iter(result["methods"].values()), {})
    foot = (f"\n{result['n']} images of split '{result['split']}'; ground-truth entropy "
            f"{_f(any_row.get('entropy_gt'), '.3f')} nats; undeformed-template shape error "
            f"{_f(any_row.get('shape_error_template'), '.4f')}.\n")
    return head + "\n".join(lines) + "\n" + foot


def plot_comparison(result: dict, path: str | Path) -> None:
    """Rotation error and soft mask IoU against seconds per image (log scale), one point per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, key, label in ((axes[0], "rotation_mean", "mean rotation error (deg)"),
                           (axes[1], "mask_iou_soft", "soft mask IoU")):
        for name, r in result["methods"].items():
            x, y = r["seconds_per_image"], r[key]
            if x is None or y is None:
                continue
            ax.scatter([x], [y], s=40)
            ax.annotate(name, (x, y), textcoords="offset points", xytext=(5, 4))
        ax.set_xscale("log")
        ax.set_xlabel("seconds per image")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"{result['n']} held-out images ({result['split']})")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
