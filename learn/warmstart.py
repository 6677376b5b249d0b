"""Glue between amortised predictions and the collection fitter (:mod:`fitter.optimize`).

The fitter's documented entry points are ``CollectionFitter.initial_state(model=...)`` (a fresh grid multiplex per
instance) and ``fit(state, initialise=...)``. Starting it *from predictions* needs a :class:`~fitter.optimize.FitState`
whose codes come from f and whose multiplex comes from g; this module builds one:

* :func:`hypotheses_around` turns one predicted camera into K hypotheses: the prediction, its depth-reversed twin
  (docs/conventions.md#reflection: the same silhouette for a symmetric shape, the classic weak-perspective
  ambiguity), then
  rotations of the prediction about the camera's vertical axis by +-``spread`` degrees, +-2 ``spread``, ...
* :func:`fit_state_from_cameras` converts original-image pixel cameras into the NDC cameras of the fitter's crops
  (exact, :class:`deformable.cameras.CropTransform`) and stacks them with given instance codes.
* :func:`test_time_config` / :func:`refine_config`: the learned model frozen (``freeze_shared``); refinement runs
  the RUN's schedule cut short, without restarts or side checks (the prediction is the alternative they would
  search for).
* :func:`refine_instances`: the refinement itself; its multiplex mixes hypotheses around the prediction with the
  best cells of a mask-only grid initialisation.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from deformable.cameras import PixelCamera, quat_from_axis_angle, quat_to_matrix
from fitter.config import FitConfig
from fitter.model import InstanceState, MorphableModel
from fitter.multiplex import Multiplex
from fitter.optimize import CollectionFitter
from fitter.state import FitState

__all__ = ["hypotheses_around", "fit_state_from_cameras", "test_time_config", "Refinement",
           "refine_config", "refine_instances"]


def hypotheses_around(cam: PixelCamera, k: int, spread: float = 45.0) -> list[PixelCamera]:
    """K camera hypotheses seeded by one prediction (module docstring for the order).

    Rotations about the camera's own axes leave the projected object centre at ``t``, so s and t are kept.

    Args:
        cam: the predicted camera (original-image pixels).
        k: number of hypotheses (>= 1).
        spread: azimuth step in degrees.
    Returns:
        k pixel cameras, the prediction first.
    """
    if k < 1:
        raise ValueError(f"need at least one hypothesis, got {k}")
    out = [cam]
    if k > 1:
        out.append(cam.depth_reversed())
    step = 1
    while len(out) < k:
        for sign in (1.0, -1.0):
            if len(out) == k:
                break
            a = torch.tensor(math.radians(sign * step * spread), dtype=torch.float64)
            Ry = quat_to_matrix(quat_from_axis_angle((0.0, 1.0, 0.0), a)).numpy()
            out.append(PixelCamera(Ry @ np.asarray(cam.R, dtype=np.float64), cam.s, np.asarray(cam.t).copy()))
        step += 1
    return out


def fit_state_from_cameras(fitter: CollectionFitter, model: MorphableModel, cameras: list[list[PixelCamera]],
                           instances: InstanceState | None = None) -> FitState:
    """A round-0 :class:`FitState` of the fitter's instances with given hypotheses and codes.

    Args:
        fitter: its ``data.crops[i]`` is instance i's crop.
        model: the (learned) morphable model.
        cameras: per instance, K pixel cameras of its original image (the same K for all).
        instances: codes (coef (N, M) with M = the model's basis rows, residual, tex_code); zeros when None.
    Returns:
        The state, with uniform weights 1/K and zero losses; pass it to ``fitter.fit(state, initialise=False)``.
    """
    n = fitter.n
    if len(cameras) != n:
        raise ValueError(f"{len(cameras)} camera lists for {n} instances")
    K = len(cameras[0])
    if K < 1 or any(len(c) != K for c in cameras):
        raise ValueError("every instance needs the same number (>= 1) of hypotheses")
    dt, dev = fitter.dtype, fitter.device
    s = torch.empty(n, K, dtype=torch.float64)
    t = torch.empty(n, K, 2, dtype=torch.float64)
    q = torch.empty(n, K, 4, dtype=torch.float64)
    for i, (crop, cams) in enumerate(zip(fitter.data.crops, cameras)):
        for k, c in enumerate(cams):
            si, ti, qi = crop.camera_to_ndc(c)
            s[i, k], t[i, k], q[i, k] = si, torch.as_tensor(ti), torch.as_tensor(qi)
    z = torch.zeros(n, K, dtype=dt, device=dev)
    mp = Multiplex(s=s.to(dt).to(dev), t=t.to(dt).to(dev), q=q.to(dt).to(dev), mask_loss=z.clone(),
                   pixel_loss=z.clone(), weights=torch.full((n, K), 1.0 / K, dtype=dt, device=dev),
                   poor_rounds=torch.zeros(n, K, dtype=torch.long, device=dev), inv_focal=fitter.inv_focal(K))
    if instances is None:
        instances = InstanceState.zeros(n, model, free_texture=fitter.cfg.free_texture)
    M = model.basis.shape[0]
    if instances.coef.shape != (n, M) or instances.tex_code.shape != (n, model.tex_basis.shape[0]) \
            or instances.residual.shape != (n, *model.mean.shape):
        raise ValueError(f"instance codes {tuple(instances.coef.shape)}, {tuple(instances.residual.shape)}, "
                         f"{tuple(instances.tex_code.shape)} do not fit the model ({n} instances, {M} modes)")
    if instances.stretch is not None and instances.stretch.shape != (n, 3):
        raise ValueError(f"instance proportions {tuple(instances.stretch.shape)}: expected ({n}, 3), one log factor "
                         "per template axis")
    inst = InstanceState(coef=instances.coef.to(dt).to(dev).clone(), residual=instances.residual.to(dt).to(dev).clone(),
                         tex_code=instances.tex_code.to(dt).to(dev).clone(),
                         tex_free=None if instances.tex_free is None else instances.tex_free.to(dt).to(dev).clone(),
                         stretch=_proportions(instances, n, fitter.cfg.proportions, dt, dev),
                         asym=_asymmetry(instances, n, M, fitter.cfg.asymmetry, dt, dev))
    return FitState(round=0, model=model, instances=inst, multiplex=mp)


def _proportions(instances: InstanceState, n: int, fitted: bool, dtype, device) -> torch.Tensor | None:
    """(n, 3) the instances' proportions to refine when the fit has them (``FitConfig.proportions``): theirs when
    given, else zeros (f predicts none: its residual carries them); None when the fit has none."""
    if not fitted:
        return None
    if instances.stretch is not None:
        return instances.stretch.to(dtype).to(device).clone()
    return torch.zeros(n, 3, dtype=dtype, device=device)


def _asymmetry(instances: InstanceState, n: int, M: int, fitted: bool, dtype, device) -> torch.Tensor | None:
    """(n, M) the instances' asymmetric poses to refine when the fit has them (``FitConfig.asymmetry``): theirs
    when given, else zeros (f predicts symmetric shapes); None when the fit has none."""
    if not fitted:
        return None
    if instances.asym is not None:
        if instances.asym.shape != (n, M):
            raise ValueError(f"instance asymmetric poses {tuple(instances.asym.shape)}: expected ({n}, {M})")
        return instances.asym.to(dtype).to(device).clone()
    return torch.zeros(n, M, dtype=dtype, device=device)


def test_time_config(base: FitConfig, **overrides) -> FitConfig:
    """The RUN's schedule on new images with the learned model frozen (method 2 of the comparison)."""
    return dataclasses.replace(base, freeze_shared=True, **overrides)


@dataclass(frozen=True)
class Refinement:
    """How predictions are refined by the fitter (:func:`refine_instances`).

    Attributes:
        rounds, passes: refinement rounds and passes per round (one gradient step per instance each pass; None:
            the RUN's ``passes_per_round``).
        hypotheses: K hypotheses in all.
        predicted: how many of them come from the prediction (:func:`hypotheses_around`: it, its twin, turns of
            +-``spread`` degrees, ...; at most K); the rest are the best cells of a fresh grid multiplex.
        spread: degrees between the predicted hypotheses' turns.
    """

    rounds: int = 2
    passes: int | None = None
    hypotheses: int = 4
    predicted: int = 2
    spread: float = 45.0


def refine_config(base: FitConfig, refinement: Refinement, **overrides) -> FitConfig:
    """Refinement from predictions: the RUN's schedule cut to ``refinement.rounds``, model frozen, no restarts and
    no side checks (a short polish of the predictions, not a search).

    A refinement longer than the RUN's coarse stage keeps it (``hypotheses`` at the coarse resolution, pruned to
    the RUN's ``prune_to`` after ``prune_round`` rounds); a shorter one starts at the final resolution.
    """
    rounds = int(refinement.rounds)
    kw = dict(freeze_shared=True, rounds=rounds, restarts=False, side_checks=(),
              prune_to=min(base.prune_to, int(refinement.hypotheses)),
              prune_round=base.prune_round if rounds > base.prune_round else 0)
    if refinement.passes is not None:
        kw["passes_per_round"] = int(refinement.passes)
    kw.update(overrides)
    return dataclasses.replace(base, **kw)


def refine_instances(template, model: MorphableModel, data, base_config: FitConfig, cameras: list[PixelCamera],
                     instances: InstanceState, refinement: Refinement = Refinement(), device="cpu",
                     progress: bool = False, gt_q: torch.Tensor | None = None) -> tuple[CollectionFitter, FitState]:
    """Amortised initialisation + refinement: fit prepared instances starting from predictions, model frozen.

    The multiplex holds ``predicted`` hypotheses from :func:`hypotheses_around` (the prediction, its twin, ...)
    and, when ``hypotheses > predicted``, the best of a fresh grid multiplex after the fitter's mask-only
    initialisation with the mean shape: g is wrong by far more than the refinement can correct often enough
    (front-back and top-view confusions) that a cheap, prediction-independent alternative pays for itself.

    Args:
        template: the RUN's template; model: its learned model (copied, never modified).
        data: :class:`fitter.inputs.preprocess.PreparedBatch` of the instances at ``base_config.size``.
        base_config: the RUN's :class:`FitConfig`.
        cameras: one predicted pixel camera per instance.
        instances: predicted codes (coef (N, M), residual (N, P+L, 3), tex_code (N, Mt)).
        refinement: rounds, passes and hypotheses of the refinement.
        gt_q: optional (N, 4) ground-truth rotations, for the fitter's per-round log only.
    Returns:
        (fitter, final state).
    """
    hypotheses = refinement.hypotheses
    if refinement.predicted < 1:
        raise ValueError(f"at least one hypothesis must come from the prediction, got {refinement.predicted}")
    predicted = min(int(refinement.predicted), hypotheses)
    cfg = refine_config(base_config, refinement)
    frozen = model.frozen_copy(device)
    fitter = CollectionFitter(template, data, cfg, device=device, progress=progress, gt_q=gt_q)
    state = fit_state_from_cameras(fitter, frozen, [hypotheses_around(c, predicted, refinement.spread) for c in cameras],
                                   instances)
    if hypotheses > predicted:
        grid = fitter.initial_state(model=frozen)
        fitter.initialise_multiplex(grid)
        state.multiplex = Multiplex.cat([state.multiplex, grid.multiplex.prune(hypotheses - predicted,
                                                                                cfg.prune_min_angle)])
    return fitter, fitter.fit(state, initialise=False)
