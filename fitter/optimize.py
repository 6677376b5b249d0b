"""The alternating collection optimiser: camera-multiplexes, morphable model and textures, fitted jointly.

Stages (docs/conventions.md#schedule; a classical optimiser in the style of Cashman & Fitzgibbon, no network):

1. **Multiplex initialisation.** Every instance gets the K grid rotations with scale and translation matched to
   its mask's moments, then all hypotheses descend the silhouette loss of the template, coarse to fine.
2. **Alternation**, per round and pass over the collection in mini-batches of instances:
   (a) every hypothesis descends its *own* loss ``w_mask L_mask,k + w_pixel L_pixel,k``;
   (b) the instance's coefficients, residual, texture code (and proportions) descend the softmin-weighted
       expected loss ``sum_k p_k L_k`` plus regularisers;
   (c) the shared model (mean shape, shape basis, texture mean and basis) takes one step per mini-batch on the
       sum over the batch's instances (a stochastic step: several per pass, one per pass only when the whole
       collection fits in one batch).
   (a) and (b) come from one backward pass: the projected vertices and textures carry the camera gradient
   unweighted and the shape/texture gradient weighted by p_k (the weights of the previous pass, detached).
   With ``hypothesis_codes`` the coefficients and texture codes of (b) are each hypothesis's own and descend
   its own loss with its camera (:func:`fitter.model.split_gradient`); the residual and the shared model
   still take the weighted one.
   The shape basis starts from smooth random symmetric fields (:func:`fitter.model.smooth_modes`) and is learned
   by gradient like the rest of the shared model; with ``initial_modes < n_modes`` it grows by one mode every
   ``grow_every`` rounds (the residuals' principal direction once residuals are on, see ``residual_round``).
3. **Restarts**: hypotheses that collapse onto a better one or stay poor are re-seeded by an nlopt global
   search over the viewing sphere away from the other hypotheses (:mod:`fitter.restarts`).
4. **Pruning** K -> ``prune_to`` by p_k after ``prune_round`` rounds, then the full resolution and the
   flip-camera texture loss (docs/conventions.md#reflection).
5. **Refit** (``refit_rounds``, off by default): every instance keeps only its winning hypothesis, the shared
   model and the codes start again from the template, and the schedule runs again without restarts
   (:meth:`CollectionFitter.start_refit`).

Per-instance state is only touched a mini-batch at a time, so memory does not grow with the collection beyond
that state, and the shared gradients are plain sums over a mini-batch's instances, which a distributed run
(:mod:`fitter.distributed`) all-reduces over its ranks before each shared step.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass

import torch

from deformable.cameras import NDCCameras, check_focal, multiplex_grid, quat_normalize, rotation_error_deg
from deformable.laplacian import graph_laplacian, to_torch_sparse, unique_edges
from deformable.template import Template, coarse_faces, icosphere_level
from deformable.shading import Lighting, SurfaceNormals
from deformable.uv import face_texel_uv, sample_face_textures
from fitter.bake import bake_textures
from fitter.config import FitConfig
from fitter.distributed import DistContext
from fitter.losses import (balanced_mask_weight, deformation_loss, edge_stretch_loss, laplacian_loss, mask_loss,
                           soft_iou)
from fitter.model import (InstanceState, MorphableModel, grow_basis, instance_shapes, instance_textures,
                          smooth_modes, split_gradient, state_verts_and_mirror, texture_logits, with_proportions,
                          asymmetric_pose)
from fitter.multiplex import (Multiplex, hypothesis_losses, moment_matched_scale_translation, offset_cameras,
                              render_hypotheses, roll_dice_gain, silhouette_matched_cameras, softmin_weights,
                              TILT_GRID, TILTED_MAX_ROLL, TILTED_ROLL_GAIN,
                              zero_offsets)
from fitter.inputs.preprocess import PreparedBatch
from fitter.restarts import restart_hypotheses
from fitter.sides import side_check
from fitter.row_adam import RowAdam
from fitter.state import FitState

log = logging.getLogger(__name__)

__all__ = ["FitState", "CollectionFitter", "stratified_batches"]


@dataclass
class BatchObjective:
    """One mini-batch's loss (:meth:`CollectionFitter._batch_objective`) and the leaves it differentiates.

    Attributes:
        total: () the batch's share of the collection loss.
        coef, code: (B, M), (B, Mt) the instances' codes, or (B, K, M), (B, K, Mt) the hypotheses' own
            (``hypothesis_codes``: rows of the ``Multiplex``'s).
        residual: (B, P+L, 3); tex_free: (B, 3, H, W) or None; light: (B, K, 3) or None (unshaded).
        stretch: (B, 3) the instances' proportions (``FitConfig.proportions``) or None.
        asym: (B, M) the instances' asymmetric poses (``FitConfig.asymmetry``) or None.
        offsets: the cameras' (B, K, 3) rotation, (B, K, 2) translation and (B, K) scale offsets.
        mask_loss, pixel_loss: (B, K) each hypothesis's; weighing_pixel_loss: (B, K) the detached pixel loss the
            softmin weighs (``category_texture_weights``: under the mean texture).
        alpha: (B, K, S, S) the silhouettes.
    """

    total: torch.Tensor
    coef: torch.Tensor
    residual: torch.Tensor
    code: torch.Tensor
    tex_free: torch.Tensor | None
    light: torch.Tensor | None
    offsets: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    mask_loss: torch.Tensor
    pixel_loss: torch.Tensor
    weighing_pixel_loss: torch.Tensor
    alpha: torch.Tensor
    stretch: torch.Tensor | None = None
    asym: torch.Tensor | None = None


def _progress(iterable, enabled: bool, **kw):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm
    return tqdm(iterable, **kw)


class CollectionFitter:
    """Fits a prepared collection.

    Args:
        template: the category template (mean-shape initialisation, symmetry, UV sphere).
        data: the instances' crops at the fitting resolution ``config.size``.
        config: all weights and schedules.
        gt_q: optional (N, 4) ground-truth rotations in the crop frame, used for logging only.
        dist: this process's place in a distributed fit (:mod:`fitter.distributed`): ``data`` and ``gt_q`` are
            then this rank's block of the collection. None: one process.
    """

    def __init__(self, template: Template, data: PreparedBatch, config: FitConfig, device: str | torch.device = "cpu",
                 progress: bool = True, gt_q: torch.Tensor | None = None, dist: DistContext | None = None):
        if config.asymmetry and config.hypothesis_codes:
            raise ValueError("asymmetry is not supported with hypothesis_codes (each hypothesis's own codes)")
        self.cfg = config
        self.device = torch.device(device)
        self.dtype = torch.float32
        self.progress = progress
        self.template = template
        self.sym = template.symmetry
        self.faces = torch.as_tensor(template.faces, dtype=torch.long, device=self.device)
        self.template_free = torch.as_tensor(template.free_verts(), dtype=self.dtype, device=self.device)
        self.laplacian = graph_laplacian(template.faces, len(template.verts))      # scipy, for the initial basis
        self.L = to_torch_sparse(self.laplacian, self.dtype, self.device)
        self.edges = torch.as_tensor(unique_edges(template.faces), dtype=torch.long, device=self.device)
        tv = torch.as_tensor(template.verts, dtype=self.dtype, device=self.device)
        self.edge_lengths = (tv[self.edges[:, 0]] - tv[self.edges[:, 1]]).norm(dim=-1).clamp_min(1e-9)
        sphere = torch.as_tensor(template.sphere, dtype=self.dtype, device=self.device)
        self.texel_uv = face_texel_uv(sphere, self.faces, config.texels)
        self.normals = SurfaceNormals(self.faces, len(template.verts), config.texels, self.dtype, self.device)
        self.data = data.to(self.device)
        self._sizes: dict[int, PreparedBatch] = {data.size: self.data}
        self.gt_q = None if gt_q is None else gt_q.to(self.device, self.dtype)
        if config.batch_order not in ("random", "stratified"):
            raise ValueError(f"batch_order must be 'random' or 'stratified', got {config.batch_order!r}")
        if not all(0.0 < f < 1.0 for f in config.side_checks):
            raise ValueError(f"side_checks are fractions of the rounds, each in (0, 1), got {config.side_checks}")
        if config.focal is not None:
            check_focal(config.focal)
        self.n = len(data.ids)                      # instances held here (this rank's block)
        self.dist = dist if dist is not None and dist.world > 1 else None
        if self.dist is not None:
            self.dist.set_counts(self.n)
        self.n_global = self.n if self.dist is None else self.dist.n_global   # instances of the whole fit
        self.offset = 0 if self.dist is None else self.dist.offset           # global index of local row 0
        self._init_faces: dict[int, torch.Tensor] = {}
        # The collection's median roll_dice_gain where the rolled starts are decided from it (init_max_roll None:
        # self.cfg then holds the decision); None where the config fixed them.
        self.tilt: float | None = None
        if config.init_max_roll is None:
            self.tilt = self.collection_roll_gain()
            self.cfg = dataclasses.replace(
                config, init_max_roll=TILTED_MAX_ROLL if self.tilt > TILTED_ROLL_GAIN else 0.0)

    # ------------------------------------------------------------------------------------------------------------
    # data and shapes
    # ------------------------------------------------------------------------------------------------------------
    def at_size(self, size: int) -> PreparedBatch:
        if size not in self._sizes:
            self._sizes[size] = self.data.at_size(size)
        return self._sizes[size]

    def full_verts(self, free: torch.Tensor) -> torch.Tensor:
        return self.sym.to_full(free)

    # ------------------------------------------------------------------------------------------------------------
    # initial state
    # ------------------------------------------------------------------------------------------------------------
    def initial_model(self) -> MorphableModel:
        """The template as mean shape, smooth random basis fields (:func:`smooth_modes`, seeded by ``cfg.seed``) and
        the collection's mean colour as mean texture."""
        cfg = self.cfg
        g = torch.Generator().manual_seed(cfg.seed)
        d = self.data
        m = d.masks[..., None]
        if self.dist is None:
            mean_colour = (d.images.permute(0, 2, 3, 1) * m).sum(dim=(0, 1, 2)) / m.sum().clamp_min(1.0)
        else:  # the collection's mean colour: per-rank sums, all-reduced
            sums = torch.cat(((d.images.permute(0, 2, 3, 1) * m).sum(dim=(0, 1, 2)), m.sum().view(1)))
            self.dist.all_reduce_(sums)
            mean_colour = sums[:3] / sums[3].clamp_min(1.0)
        basis = None
        if cfg.mode_amplitude > 0:
            basis = smooth_modes(self.laplacian, self.sym, cfg.n_modes, cfg.mode_amplitude, g).to(self.dtype)
        model = MorphableModel.from_template(self.template_free.cpu(), cfg.n_modes, cfg.uv_size, cfg.n_tex_modes,
                                             mean_colour.cpu(), generator=g, basis=basis).to(self.device)
        model.n_active = min(cfg.initial_modes, cfg.n_modes)
        if cfg.shading and cfg.collection_ambient:
            model.ambient = torch.zeros((), dtype=self.dtype, device=self.device)   # half ambient, as a light's
        return model

    def initial_state(self, model: MorphableModel | None = None) -> FitState:
        """Template mean shape (or a given learned model), zero codes, moment-matched grid multiplexes."""
        cfg = self.cfg
        if model is None:
            model = self.initial_model()
        if cfg.shading and cfg.collection_ambient and model.ambient is None:
            model.ambient = torch.zeros((), dtype=self.dtype, device=self.device)   # half ambient, as a light's
        inst = InstanceState.zeros(self.n, model, free_texture=cfg.free_texture, proportions=cfg.proportions,
                                   asymmetry=cfg.asymmetry)
        n_az, n_el = cfg.grid
        q = multiplex_grid(n_az, n_el, cfg.elevation, dtype=self.dtype, device=self.device)
        verts, masks = self.full_verts(self.template_free), self.at_size(64).masks
        if cfg.init_max_roll > 0:
            s, t, q_n, _ = silhouette_matched_cameras(verts, self.faces, q, masks, max_roll=cfg.init_max_roll)
            mp = Multiplex.from_cameras(NDCCameras(s, t, q_n))
        else:
            s, t = moment_matched_scale_translation(verts, self.faces, q, masks)
            mp = Multiplex.from_grid(self.n, n_az, n_el, cfg.elevation, s, t, dtype=self.dtype, device=self.device)
        mp.inv_focal = self.inv_focal(mp.k)
        return FitState(round=0, model=model, instances=inst, multiplex=mp)

    def inv_focal(self, k: int) -> torch.Tensor | None:
        """(N, K) every instance's one over ``cfg.focal`` in its crop's NDC (:meth:`CropTransform.inv_focal_ndc`),
        for multiplexes of K hypotheses; None where the fit is weak perspective (``cfg.focal`` None)."""
        if self.cfg.focal is None:
            return None
        f = torch.tensor([c.inv_focal_ndc(self.cfg.focal) for c in self.data.crops], dtype=self.dtype,
                         device=self.device)
        return f[:, None].expand(-1, k).clone()

    def roll_gain(self) -> torch.Tensor:
        """(N,) :func:`fitter.multiplex.roll_dice_gain` of the template's views on ``TILT_GRID`` (not the fit's
        grid) against this fitter's masks."""
        q = multiplex_grid(*TILT_GRID, dtype=self.dtype, device=self.device)
        return roll_dice_gain(self.full_verts(self.template_free), self.faces, q, self.at_size(64).masks)

    def collection_roll_gain(self) -> float:
        """The median :meth:`roll_gain` over the whole collection (every rank's instances in a distributed fit,
        so that all ranks decide alike)."""
        gain = self.roll_gain()
        return float((gain if self.dist is None else self.dist.gather_rows(gain)).median())

    def _camera_optimisers(self, K: int, lr_rot: float, mp: Multiplex | None = None) -> dict[str, RowAdam]:
        """Per-hypothesis optimisers: the camera offsets, the light and (when ``mp`` has them) its own codes."""
        cfg, kw = self.cfg, dict(dtype=self.dtype, device=self.device)
        opt = {
            "rot": RowAdam((self.n, K, 3), lr_rot, **kw),
            "trans": RowAdam((self.n, K, 2), cfg.lr_cam_trans, **kw),
            "scale": RowAdam((self.n, K), cfg.lr_cam_scale, **kw),
            "light": RowAdam((self.n, K, 3), cfg.lr_light, **kw),
        }
        if mp is not None and mp.coef is not None:
            opt["coef"] = RowAdam(tuple(mp.coef.shape), cfg.lr_coef, **kw)
            opt["tex_code"] = RowAdam(tuple(mp.tex_code.shape), cfg.lr_tex_code, **kw)
        return opt

    def _instance_optimisers(self, state: FitState) -> dict[str, RowAdam]:
        cfg, kw = self.cfg, dict(dtype=self.dtype, device=self.device)
        opt = {
            "coef": RowAdam(tuple(state.instances.coef.shape), cfg.lr_coef, **kw),
            "residual": RowAdam(tuple(state.instances.residual.shape), cfg.lr_residual, **kw),
            "tex_code": RowAdam(tuple(state.instances.tex_code.shape), cfg.lr_tex_code, **kw),
        }
        if state.instances.tex_free is not None:
            opt["tex_free"] = RowAdam(tuple(state.instances.tex_free.shape), cfg.lr_tex, **kw)
        if state.instances.stretch is not None:
            opt["stretch"] = RowAdam(tuple(state.instances.stretch.shape), cfg.lr_stretch, **kw)
        if state.instances.asym is not None:
            opt["asym"] = RowAdam(tuple(state.instances.asym.shape), cfg.lr_coef, **kw)
        return opt

    def _shared_optimiser(self, model: MorphableModel) -> torch.optim.Adam:
        cfg = self.cfg
        for x in model.tensors().values():
            x.requires_grad_(True)
        groups = [
            {"params": [model.mean], "lr": cfg.lr_mean},
            {"params": [model.basis], "lr": cfg.lr_basis},
            {"params": [model.tex_mean, model.tex_basis], "lr": cfg.lr_tex},
        ]
        if model.ambient is not None:
            groups.append({"params": [model.ambient], "lr": cfg.lr_ambient})
        return torch.optim.Adam(groups)

    # ------------------------------------------------------------------------------------------------------------
    # camera steps
    # ------------------------------------------------------------------------------------------------------------
    @staticmethod
    def _apply_camera_update(mp: Multiplex, rows: torch.Tensor, d_rot, d_trans, d_scale) -> None:
        cams = offset_cameras(mp.cameras[rows], d_rot, d_trans, d_scale)
        mp.s[rows], mp.t[rows], mp.q[rows] = cams.s, cams.t, quat_normalize(cams.q)

    def _batches(self, n_per_batch: int, seed: int) -> list[tuple[torch.Tensor, int]]:
        """The mini-batches of one pass: ``(rows, B)`` with this process's rows (local indices) of each global batch
        and the global batch's size B.

        The permutation is of all N instances of the fit, drawn from ``seed`` alone, so every rank of a distributed
        run cuts the same global batches and takes its own rows of each (possibly none): the schedule of shared
        steps is the one-process schedule.
        """
        g = torch.Generator().manual_seed(seed)
        if self.cfg.batch_order == "stratified":
            batches = stratified_batches(self.n_global, max(1, n_per_batch), g)
            batches = [rows.to(self.device) for rows in batches]
        else:
            perm = torch.randperm(self.n_global, generator=g).to(self.device)
            batches = perm.split(max(1, n_per_batch))
        if self.dist is None:
            return [(rows, len(rows)) for rows in batches]
        lo, hi = self.offset, self.offset + self.n
        return [(rows[(rows >= lo) & (rows < hi)] - lo, len(rows)) for rows in batches]

    def init_faces(self, size: int) -> torch.Tensor:
        """The faces the mask-only initialisation renders at ``size`` pixels.

        With ``init_level_of_detail`` and an icosphere-ordered (homogenised) template: the coarsest icosphere level
        inside it with at least about 2 pixels per visible face. The blur is fixed in pixels, so a sub-pixel face
        costs the rasteriser as much as a large one while changing the silhouette by less than the blur.
        """
        level = icosphere_level(self.template.faces) if self.cfg.init_level_of_detail else None
        if level is None:
            return self.faces
        # about half the surface is seen, covering about half the crop: 0.5 S^2 / (10 * 4^l) >= 2
        want = max(0, int(math.floor(math.log(max(size, 1) ** 2 / 40.0, 4))))
        if want >= level:
            return self.faces
        if want not in self._init_faces:
            self._init_faces[want] = torch.as_tensor(coarse_faces(self.template.faces, want), dtype=torch.long,
                                                     device=self.device)
        return self._init_faces[want]

    def initialise_multiplex(self, state: FitState) -> None:
        """Stage A: all hypotheses descend the mean shape's (initially the template's) silhouette loss, coarse to fine."""
        cfg, mp = self.cfg, state.multiplex
        verts = self.full_verts(state.model.mean.detach())  # the template, or a learned mean shape
        K = mp.k
        opt = self._camera_optimisers(K, cfg.lr_init_rot)
        per_batch = max(1, cfg.init_batch_renders // K)
        for size, steps in zip(cfg.init_sizes, cfg.init_steps):
            d = self.at_size(size)
            faces = self.init_faces(size)
            for step in _progress(range(steps), self.progress, desc=f"multiplex init {size}px", leave=False):
                for rows, _ in self._batches(per_batch, cfg.seed * 7919 + step + 1000 * size):
                    if len(rows) == 0:
                        continue
                    d_rot, d_trans, d_scale = zero_offsets(len(rows), K, self.dtype, self.device)
                    cams = offset_cameras(mp.cameras[rows], d_rot, d_trans, d_scale)
                    alpha, _ = render_hypotheses(verts[None].expand(len(rows), -1, -1), faces, cams,
                                                 cfg.render_settings(size))
                    lm = mask_loss(alpha, d.masks[rows, None], d.dts[rows, None])
                    lm.sum().backward()
                    with torch.no_grad():
                        self._apply_camera_update(mp, rows, opt["rot"].update(rows, d_rot.grad),
                                                  opt["trans"].update(rows, d_trans.grad),
                                                  opt["scale"].update(rows, d_scale.grad))
                        mp.mask_loss[rows] = lm.detach()
        mp.pixel_loss.zero_()
        mp.weights = softmin_weights(mp.mask_loss, None, cfg.softmin_peakiness)

    # ------------------------------------------------------------------------------------------------------------
    # one pass of the alternation
    # ------------------------------------------------------------------------------------------------------------
    def _mean_light(self, mp: Multiplex) -> torch.Tensor:
        """(3,) the collection's softmin-weighted mean light (all ranks), detached."""
        sums = torch.cat(((mp.weights[..., None] * mp.light).sum((0, 1)), mp.weights.sum().view(1)))
        if self.dist is not None:
            self.dist.all_reduce_(sums)
        return sums[:3] / sums[3].clamp_min(1e-12)

    def _batch_objective(self, state: FitState, rows: torch.Tensor, size: int, flip: bool, weigh_pixels: bool,
                         mean_light: torch.Tensor | None, w_mask: float | None = None) -> "BatchObjective":
        """The loss of one mini-batch (this rank's ``rows``) and the leaves its gradient reaches (module doc), with the
        round's mask weight ``w_mask`` (``FitConfig.mask_balance``; None: ``w_mask`` of the config)."""
        cfg, mp, model, inst = self.cfg, state.multiplex, state.model, state.instances
        d = self.at_size(size)
        B, K, nA, use_tex = len(rows), mp.k, model.n_active, cfg.texture
        own_codes = mp.coef is not None
        codes = mp if own_codes else inst                                       # (B, K, .) or (B, .) rows
        coef = codes.coef[rows].clone().requires_grad_(True)
        residual = inst.residual[rows].clone().requires_grad_(True)
        code = codes.tex_code[rows].clone().requires_grad_(True)
        tex_free = None if inst.tex_free is None else inst.tex_free[rows].clone().requires_grad_(True)
        stretch = None if inst.stretch is None else inst.stretch[rows].clone().requires_grad_(True)
        asym = None if inst.asym is None else inst.asym[rows].clone().requires_grad_(True)
        d_rot, d_trans, d_scale = zero_offsets(B, K, self.dtype, self.device)
        light = mp.light[rows].clone().requires_grad_(True) if use_tex and cfg.shading else None
        p = mp.weights[rows]                                                    # (B, K), last pass's, detached
        cams = offset_cameras(mp.cameras[rows], d_rot, d_trans, d_scale)
        # a collection ambient learns from the softmin-weighted loss, as the rest of the shared model
        render_light = None if light is None else model.lights(light, p)
        flip_shapes = None          # the instances' mirror images for the flip-camera term, where not symmetric
        if own_codes:
            # each hypothesis's codes take its own loss's gradient, the shared model and the residual the
            # softmin-weighted one (module doc), through every term below
            w = p.reshape(B * K, 1, 1)
            flat = coef.flatten(0, 1)[:, :nA]
            res = residual.repeat_interleave(K, 0)
            res_mix = split_gradient(res.detach(), res, w)
            shape = split_gradient(instance_shapes(model.mean.detach(), model.basis[:nA].detach(), flat, res.detach()),
                                   instance_shapes(model.mean, model.basis[:nA], flat.detach(), res), w)
            st_mix = None       # the proportions are the instance's, like the residual: the softmin-weighted gradient
            if stretch is not None:
                st = stretch.repeat_interleave(K, 0)
                st_mix = split_gradient(st.detach(), st, w[..., 0])
            free = with_proportions(shape, st_mix)
            mean_mix = split_gradient(model.mean.detach(), model.mean, w)
            verts = self.full_verts(free)                                       # (B K, V, 3)
            v_mix = verts.reshape(B, K, *verts.shape[1:])
            face_tex = None
            if use_tex and tex_free is not None:
                # the free_texture ablation's UV images have no codes: they stay the instance's, weighted by p_k
                face_tex = self._weighted_instance_textures(model, None, tex_free, p)
            elif use_tex:   # the split logits stand in for the low-rank model's
                flat_code = code.flatten(0, 1)
                logits = split_gradient(texture_logits(model.tex_mean.detach(), model.tex_basis.detach(), flat_code),
                                        texture_logits(model.tex_mean, model.tex_basis, flat_code.detach()),
                                        w[..., None])
                ft = sample_face_textures(instance_textures(model.tex_mean, model.tex_basis, flat_code, logits),
                                          self.texel_uv)
                face_tex = ft.reshape(B, K, *ft.shape[1:])                      # (B, K, F, TT, 3)
            lighting = None
            if light is not None:
                normals = self.normals.texel_normals(verts)
                lighting = Lighting(render_light, normals.reshape(B, K, *normals.shape[1:]))
        else:
            shape = instance_shapes(model.mean, model.basis[:nA], coef[:, :nA], residual)
            # the priors judge the deformation from the mean before the proportions, which they leave free
            free = with_proportions(shape, stretch)
            verts = self.full_verts(free)                                       # (B, V, 3)
            mirrored = None
            if asym is not None:
                odd = asymmetric_pose(model.mean, model.basis[:nA], asym[:, :nA], self.sym)
                verts, mirrored = verts + odd, verts - odd
            face_tex = None
            if use_tex:
                face_tex = self._weighted_instance_textures(model, code, tex_free, p)
            v_mix, lighting = self._mixed(verts, p, render_light)
            if mirrored is not None:
                flip_shapes = self._mixed(mirrored, p, render_light)
        lm, lp, alpha = self._hypothesis_losses(v_mix, cams, face_tex, d, rows, size, flip, lighting, flip_shapes)
        lk = (cfg.w_mask if w_mask is None else w_mask) * lm + (cfg.w_pixel * lp if use_tex else 0.0)
        lp_weigh = lp.detach()
        if use_tex and weigh_pixels and cfg.category_texture_weights:
            with torch.no_grad():
                uv0 = instance_textures(model.tex_mean, model.tex_basis, code.new_zeros(B, code.shape[-1]), None)
                ft0 = sample_face_textures(uv0, self.texel_uv)[:, None].expand(B, K, -1, -1, -1)
                _, lp_weigh, _ = self._hypothesis_losses(v_mix.detach(), cams.detach(), ft0, d, rows, size, flip,
                                                         None if lighting is None else lighting.detach())
        if own_codes:   # every hypothesis pays its own shape's priors
            reg = self._instance_regularisers(verts, shape, flat, res_mix, code.flatten(0, 1), model, mean_mix) * K
        else:
            reg = self._instance_regularisers(verts, shape, coef[:, :nA], residual, code, model)
            if asym is not None:
                reg = reg + cfg.w_asym * asym[:, :nA].pow(2).sum(1).mean() + cfg.w_def * deformation_loss(odd)
        if light is not None and mean_light is not None:
            lk = lk + cfg.w_light_prior * (light - mean_light).pow(2).sum(-1)
        total = (lk.sum() + reg * B) / self.n_global
        return BatchObjective(total, coef, residual, code, tex_free, light, (d_rot, d_trans, d_scale), lm, lp,
                              lp_weigh, alpha, stretch, asym)

    def _pass(self, state: FitState, size: int, flip: bool, pass_seed: int, cam_opt, inst_opt, shared_opt,
              weigh_pixels: bool = True, w_mask: float | None = None) -> dict:
        cfg, mp, model, inst = self.cfg, state.multiplex, state.model, state.instances
        mean_light = self._mean_light(mp) if cfg.shading and cfg.w_light_prior > 0 else None
        d = self.at_size(size)
        per_batch = max(1, cfg.batch_renders // (mp.k * (2 if flip else 1)))
        codes, code_opt = (mp, cam_opt) if mp.coef is not None else (inst, inst_opt)     # whose codes are fitted
        sums = {"mask": 0.0, "pixel": 0.0, "iou": 0.0}
        for rows, B_global in self._batches(per_batch, pass_seed):
            B = len(rows)
            if B == 0:  # none of this global batch is here: the shared step still takes the other ranks' gradient
                self._shared_step(model, shared_opt, B_global / self.n_global)
                continue
            obj = self._batch_objective(state, rows, size, flip, weigh_pixels, mean_light, w_mask)
            obj.total.backward()
            with torch.no_grad():
                d_rot, d_trans, d_scale = obj.offsets
                self._apply_camera_update(mp, rows, cam_opt["rot"].update(rows, d_rot.grad),
                                          cam_opt["trans"].update(rows, d_trans.grad),
                                          cam_opt["scale"].update(rows, d_scale.grad))
                if obj.light is not None:
                    mp.light[rows] += cam_opt["light"].update(rows, obj.light.grad)
                codes.coef[rows] += code_opt["coef"].update(rows, obj.coef.grad)
                inst.residual[rows] += inst_opt["residual"].update(rows, obj.residual.grad)
                if obj.stretch is not None:
                    inst.stretch[rows] += inst_opt["stretch"].update(rows, obj.stretch.grad)
                if obj.asym is not None:
                    inst.asym[rows] += inst_opt["asym"].update(rows, obj.asym.grad)
                if cfg.texture and obj.tex_free is None:
                    codes.tex_code[rows] += code_opt["tex_code"].update(rows, obj.code.grad)
                if obj.tex_free is not None:
                    inst.tex_free[rows] += inst_opt["tex_free"].update(rows, obj.tex_free.grad)
                lm, lp = obj.mask_loss.detach(), obj.pixel_loss.detach()
                mp.mask_loss[rows] = lm
                mp.pixel_loss[rows] = obj.weighing_pixel_loss
                mp.weights[rows] = softmin_weights(lm, obj.weighing_pixel_loss if cfg.texture and weigh_pixels
                                                   else None, cfg.softmin_peakiness)
                best = mp.weights[rows].argmax(1)
                i = torch.arange(B, device=self.device)
                if mp.coef is not None:     # the instance's codes are its best hypothesis's (outputs, restarts)
                    inst.coef[rows], inst.tex_code[rows] = mp.coef[rows, best], mp.tex_code[rows, best]
                sums["mask"] += float(lm[i, best].sum())
                sums["pixel"] += float(lp[i, best].sum())
                sums["iou"] += float(soft_iou(obj.alpha.detach()[i, best], d.masks[rows]).sum())
            self._shared_step(model, shared_opt, B_global / self.n_global)
        if self.dist is not None:
            sums = dict(zip(sums, self.dist.all_reduce_floats(list(sums.values()))))
        return {k: v / self.n_global for k, v in sums.items()}

    def _shared_step(self, model: MorphableModel, shared_opt, fraction: float) -> None:
        """(c) the shared model: one step on a mini-batch's gradient plus ``fraction`` (its share) of the priors.

        Stepping once per mini-batch rather than once per pass gives the shared model several steps a round,
        and the cameras follow a better-fitted shape (``FitConfig.batch_renders``).
        """
        cfg = self.cfg
        if self.dist is not None:
            self._all_reduce_grads(model)
        prior = cfg.w_mean_prior * (model.mean - self.template_free).pow(2).sum(-1).mean() \
            + 1e-3 * model.tex_basis.pow(2).mean()
        (fraction * prior).backward()
        for x in model.tensors().values():
            if x.grad is not None:
                torch.nan_to_num_(x.grad, nan=0.0, posinf=0.0, neginf=0.0)
        if not cfg.freeze_shared:
            shared_opt.step()
        shared_opt.zero_grad(set_to_none=True)

    def _all_reduce_grads(self, model: MorphableModel) -> None:
        """SUM the shared tensors' mini-batch gradients over ranks, in one flat all-reduce.

        A rank without rows in the batch has no gradient (None); it contributes zeros. A tensor no rank has a
        gradient for stays None, as it would in one process (Adam then skips it), so a count per tensor travels
        with the gradients.
        """
        xs = list(model.tensors().values())
        flat = torch.cat([(x.grad if x.grad is not None else torch.zeros_like(x)).reshape(-1) for x in xs]
                         + [torch.tensor([float(x.grad is not None) for x in xs], dtype=xs[0].dtype,
                                         device=xs[0].device)])
        self.dist.all_reduce_(flat)
        have = flat[-len(xs):]
        i = 0
        for j, x in enumerate(xs):
            g = flat[i:i + x.numel()].view_as(x)
            i += x.numel()
            x.grad = g.clone() if float(have[j]) > 0 else None

    def _weighted_instance_textures(self, model: MorphableModel, code: torch.Tensor | None,
                                    tex_free: torch.Tensor | None, p: torch.Tensor) -> torch.Tensor:
        """The instances' face textures, one per hypothesis: unweighted values, gradient weighted by p_k.

        Args:
            code: (B, Mt) texture codes (unused where ``tex_free`` is given); tex_free: (B, 3, H, W) or None.
            p: (B, K) softmin weights.
        Returns:
            (B, K, F, TT, 3)
        """
        ft = sample_face_textures(instance_textures(model.tex_mean, model.tex_basis, code, tex_free), self.texel_uv)
        ft = ft[:, None].expand(-1, p.shape[1], *ft.shape[1:])
        return ft.detach() + p[..., None, None, None] * (ft - ft.detach())

    def _mixed(self, verts: torch.Tensor, p: torch.Tensor, light: torch.Tensor | None):
        """(B, K, V, 3) vertices whose camera gradient is each hypothesis's own and whose shape gradient is
        weighted by the softmin weights ``p`` (B, K) (module doc), and their :class:`Lighting` (None unshaded)."""
        B, K = p.shape
        V = verts.shape[1]
        v_cam = verts.detach()[:, None].expand(B, K, V, 3)
        v_shape = verts[:, None].expand(B, K, V, 3)
        lighting = None if light is None else Lighting(light, self.normals.texel_normals(verts), p)
        return v_cam + p[..., None, None] * (v_shape - v_shape.detach()), lighting

    def _hypothesis_losses(self, verts, cameras: NDCCameras, face_tex, d: PreparedBatch, rows, size: int,
                           flip: bool, lighting: Lighting | None = None, flip_shapes=None):
        """Per-hypothesis mask and pixel losses, (B, K) each, and the (B, K, S, S) silhouettes.

        Args:
            verts: (B, K, V, 3); cameras: (B, K); face_tex: (B, K, F, T*T, 3) or None;
            lighting: the hypotheses' lights and the instances' normals (shaded renders) or None.
            flip_shapes: ``(verts, lighting)`` of the instances' mirror images for the flip-camera term, or None:
                the shapes are symmetric, their own mirror images.
        """
        return hypothesis_losses(verts, self.faces, cameras, self.cfg.render_settings(size), face_tex, d, rows,
                                 self.cfg.w_ssim, flip, lighting, flip_shapes)

    def _instance_regularisers(self, verts, free, coef, residual, code, model: MorphableModel,
                               mean: torch.Tensor | None = None) -> torch.Tensor:
        """Per-instance mean of the shape and code priors (docs/conventions.md#losses); ``mean``: the mean shape
        the deformation is taken from (default the model's)."""
        cfg = self.cfg
        delta = self.full_verts(free - (model.mean if mean is None else mean))
        reg = cfg.w_glap * laplacian_loss(self.L, verts) + cfg.w_def * deformation_loss(delta) \
            + cfg.w_residual * deformation_loss(self.full_verts(residual))
        if cfg.w_stretch > 0:
            reg = reg + cfg.w_stretch * edge_stretch_loss(verts, self.edges, self.edge_lengths, cfg.stretch_free)
        if coef.shape[1] > 0:
            reg = reg + cfg.w_coef * coef.pow(2).sum(1).mean()
        if cfg.texture:
            reg = reg + cfg.w_tex_code * code.pow(2).sum(1).mean()
        return reg

    # ------------------------------------------------------------------------------------------------------------
    # the whole schedule
    # ------------------------------------------------------------------------------------------------------------
    def _set_learning_rates(self, r: int, cam_opt, inst_opt, shared_opt) -> None:
        """Learning rates of round ``r``: ``lr_decay ** (rounds since pruning)`` times the configured ones."""
        cfg = self.cfg
        f = cfg.lr_decay ** max(0, r - cfg.prune_round + 1)
        cam_opt["rot"].lr, cam_opt["trans"].lr, cam_opt["scale"].lr, cam_opt["light"].lr = \
            f * cfg.lr_cam_rot, f * cfg.lr_cam_trans, f * cfg.lr_cam_scale, f * cfg.lr_light
        base = {"coef": cfg.lr_coef, "residual": cfg.lr_residual, "tex_code": cfg.lr_tex_code, "tex_free": cfg.lr_tex,
                "stretch": cfg.lr_stretch, "asym": cfg.lr_coef}
        held_before = {"coef": cfg.shape_code_round, "residual": cfg.residual_round, "tex_code": cfg.tex_code_round,
                       "asym": cfg.asymmetry_round}
        for opt in (inst_opt, cam_opt):
            for name, o in opt.items():
                if name in base:
                    o.lr = 0.0 if r < held_before.get(name, 0) else f * base[name]
        for group, lr in zip(shared_opt.param_groups, (cfg.lr_mean, cfg.lr_basis, cfg.lr_tex, cfg.lr_ambient)):
            group["lr"] = f * lr

    def round_size(self, r: int) -> int:
        return self.cfg.coarse_size if r < self.cfg.prune_round else self.cfg.size

    def fit(self, state: FitState | None = None, on_round=None, initialise: bool = True) -> FitState:
        """Runs (or resumes) the schedule. ``on_round(state)`` is called after every round (checkpointing).

        A given ``state`` with ``round == 0`` and ``initialise=True`` (e.g. a learned, frozen model from
        :meth:`initial_state`) still gets the multiplex initialisation; ``initialise=False`` keeps its cameras
        (amortised initialisation followed by refinement).
        """
        cfg = self.cfg
        if state is None:
            torch.manual_seed(cfg.seed)
            state = self.initial_state()
        if state.round == 0 and not state.history and initialise:
            t0 = time.time()
            self.initialise_multiplex(state)
            grid_oracle = self._oracle_each(state)
            # The mask-only losses already rule most grid cells out; keeping the best few of the 40 makes the
            # texture-aware coarse rounds several times cheaper with almost no loss of the best hypothesis.
            if cfg.prune_init_to < state.multiplex.k:
                state.multiplex = state.multiplex.prune(cfg.prune_init_to, cfg.prune_min_angle)
            info = {} if grid_oracle is None else {"rot_err_oracle_grid_each": grid_oracle}
            state.history.append(self._log_entry(state, -1, cfg.init_sizes[-1], info, time.time() - t0))
            if on_round is not None:
                on_round(state)
        mp = state.multiplex
        if cfg.hypothesis_codes and mp.coef is None:     # every hypothesis starts from the instance's codes
            mp.start_own_codes(state.instances.coef, state.instances.tex_code)
        shared_opt = self._shared_optimiser(state.model)
        cam_opt = self._camera_optimisers(state.multiplex.k, cfg.lr_cam_rot, state.multiplex)
        inst_opt = self._instance_optimisers(state)
        if state.optim:
            shared_opt.load_state_dict(state.optim["shared"])
            for name, o in cam_opt.items():
                if name in state.optim["cam"]:      # checkpoints before the lights have none for them
                    o.load_state_dict(state.optim["cam"][name])
            for name, o in inst_opt.items():
                o.load_state_dict(state.optim["inst"][name])
        for r in range(state.round, cfg.total_rounds):
            t0 = time.time()
            if r == cfg.rounds:       # the refit (refit_rounds): a fresh shared model under the winners
                self.start_refit(state)
                shared_opt = self._shared_optimiser(state.model)
                cam_opt = self._camera_optimisers(1, cfg.lr_cam_rot, state.multiplex)
                inst_opt = self._instance_optimisers(state)
            refit = r >= cfg.rounds
            s = r - cfg.rounds if refit else r                      # the round within its schedule
            if s == cfg.prune_round and state.multiplex.k > cfg.prune_to:
                state.multiplex = state.multiplex.prune(cfg.prune_to, cfg.prune_min_angle)
                cam_opt = self._camera_optimisers(state.multiplex.k, cfg.lr_cam_rot, state.multiplex)
            size = self.round_size(s)
            self._set_learning_rates(s, cam_opt, inst_opt, shared_opt)
            w_mask = self._round_mask_weight(state, s)
            round_cfg = cfg if w_mask == cfg.w_mask else dataclasses.replace(cfg, w_mask=w_mask)
            flip = cfg.flips_texture(s)
            side_check_now = cfg.texture and not refit and r in cfg.side_check_rounds
            if side_check_now:
                log.info("round %s: side check of %d instances (a fresh texture, then every winner against its "
                         "turn)", r, self.n_global)
                swaps = self._side_check(state, round_cfg, flip, cam_opt, inst_opt)
            stats = {}
            for p in _progress(range(cfg.passes_per_round), self.progress,
                               desc=f"round {r + 1}/{cfg.total_rounds} {size}px", leave=False):
                stats = self._pass(state, size, flip, cfg.seed * 1_000_003 + r * 101 + p, cam_opt, inst_opt,
                                   shared_opt, weigh_pixels=s >= cfg.pixel_weights_round, w_mask=w_mask)
            info = {"refit": True, **stats} if refit else dict(stats)
            if cfg.mask_balance > 0:
                info["w_mask"] = round(w_mask, 6)
            if side_check_now:
                info["side_swaps"] = swaps
            if s >= 1 and s % cfg.grow_every == 0 and not cfg.freeze_shared:
                info["basis_explained"] = self._grow_basis(state)
            if cfg.restarts and not refit and r >= cfg.prune_round and (r - cfg.prune_round) % cfg.restart_every == 0:
                events = restart_hypotheses(state, self.at_size(min(cfg.restart_size, size)), round_cfg, self.faces,
                                            self.texel_uv, self.sym, seed=cfg.seed * 31 + r, dist=self.dist,
                                            offset=self.offset)
                for e in events:
                    e["round"] = r
                state.restarts.extend(events)       # every rank's, in the global order (fitter.restarts)
                info["restarts"] = len(events)
                for e in events:
                    n = e["instance"] - self.offset
                    if 0 <= n < self.n:
                        for name in ("rot", "light", "coef", "tex_code"):
                            if name in cam_opt:
                                cam_opt[name].reset(torch.tensor([n]), torch.tensor([e["hypothesis"]]))
            state.round = r + 1
            state.optim = {"shared": shared_opt.state_dict(),
                           "cam": {k: o.state_dict() for k, o in cam_opt.items()},
                           "inst": {k: o.state_dict() for k, o in inst_opt.items()}}
            state.history.append(self._log_entry(state, r, size, info, time.time() - t0))
            if on_round is not None:
                on_round(state)
        for x in state.model.tensors().values():
            x.requires_grad_(False)
        best = state.multiplex.best()
        _mark_final_best(state, best if self.dist is None else self.dist.gather_rows(best))
        return state

    def _round_mask_weight(self, state: FitState, s: int) -> float:
        """The mask weight of round ``s`` of its schedule: ``w_mask``, or with ``mask_balance`` from the second round
        on :func:`fitter.losses.balanced_mask_weight` of the last round's losses (the history, so a resumed or
        distributed fit takes the same weights)."""
        cfg = self.cfg
        last = state.history[-1] if state.history else {}
        if cfg.mask_balance <= 0 or not cfg.texture or s < 1 or not last.get("pixel"):
            return cfg.w_mask
        return balanced_mask_weight(last["mask"], last["pixel"], cfg.mask_balance, cfg.w_mask)

    def _side_check(self, state: FitState, cfg: FitConfig, flip: bool, cam_opt, inst_opt) -> list[dict]:
        """:func:`fitter.sides.side_check` at the coarse resolution under the round's weights ``cfg``; a swapping
        instance's optimiser moments are reset with what they moved (its winner's camera and light, its shape and
        texture unknowns)."""
        events = side_check(state, self.at_size(cfg.coarse_size), cfg, self.faces, self.texel_uv, self.sym,
                            flip, dist=self.dist, offset=self.offset)
        for e in events:
            n = e["instance"] - self.offset
            if not 0 <= n < self.n:
                continue
            rows, cols = torch.tensor([n]), torch.tensor([e["hypothesis"]])
            for o in cam_opt.values():
                o.reset(rows, cols)
            for o in inst_opt.values():
                o.reset(rows)
        return events

    @torch.no_grad()
    def baked_textures(self, state: FitState) -> tuple[torch.Tensor, torch.Tensor] | None:
        """This rank's instances' textures baked under their winners and their pixel losses before and after
        (:func:`fitter.bake.bake_textures`), or None when the fit has no texture."""
        cfg = self.cfg
        if not cfg.texture:
            return None
        mp, model, inst = state.multiplex, state.model, state.instances
        rows, b = torch.arange(self.n, device=self.device), mp.best()
        verts, mirror = state_verts_and_mirror(model, inst, self.sym)
        light = model.lights(mp.light[rows, b]) if cfg.shading else None
        normals = self.normals.texel_normals(verts) if cfg.shading else None
        mirrored = None
        if mirror is not None:
            mirrored = (mirror, self.normals.texel_normals(mirror) if cfg.shading else None)
        init = inst.tex_free if inst.tex_free is not None else texture_logits(model.tex_mean, model.tex_basis,
                                                                              inst.tex_code)
        return bake_textures(verts, self.faces, mp.best_cameras(), light, normals, init, self.at_size(cfg.size), cfg,
                             self.texel_uv, mirrored=mirrored)

    def start_refit(self, state: FitState) -> None:
        """The refit's start (``FitConfig.refit_rounds``): every instance keeps only its winning hypothesis (camera
        and light), and the shared model, the codes and the residuals start again from :meth:`initial_model`."""
        state.multiplex = state.multiplex.winners()
        state.multiplex.coef = state.multiplex.tex_code = None
        state.model = self.initial_model()
        state.instances = InstanceState.zeros(self.n, state.model, free_texture=self.cfg.free_texture,
                                              proportions=self.cfg.proportions, asymmetry=self.cfg.asymmetry)
        if self.cfg.hypothesis_codes:
            state.multiplex.start_own_codes(state.instances.coef, state.instances.tex_code)

    def _grow_basis(self, state: FitState) -> float:
        """:func:`fitter.model.grow_basis` over the whole collection: a distributed run all-gathers the coefficients
        and residuals, grows the basis on every rank from the same full matrices (the same SVD), keeps its own rows
        and takes rank 0's new mode so that the shared model stays identical on every rank. With
        ``hypothesis_codes`` every hypothesis takes the new mode's coefficient the instance's residual gave."""
        inst, m = state.instances, state.model.n_active
        if self.dist is None:
            explained = grow_basis(state.model, inst)
        else:
            full = InstanceState(coef=self.dist.gather_rows(inst.coef), residual=self.dist.gather_rows(inst.residual),
                                 tex_code=inst.tex_code)
            explained = grow_basis(state.model, full)
            self.dist.broadcast_(state.model.basis.data)
            rows = slice(self.offset, self.offset + self.n)
            inst.coef.copy_(full.coef[rows])
            inst.residual.copy_(full.residual[rows])
        if state.multiplex.coef is not None and state.model.n_active > m:
            state.multiplex.coef[:, :, m] = inst.coef[:, None, m]
        return explained

    def _log_entry(self, state: FitState, r: int, size: int, info: dict, seconds: float) -> dict:
        mp = state.multiplex
        e = {"round": r, "size": size, "K": mp.k, "n_modes": state.model.n_active, "seconds": round(seconds, 2),
             "best_weight": float(self._all_rows(mp.weights.max(1).values).mean())}
        e.update({k: (round(v, 6) if isinstance(v, float) else v) for k, v in info.items()})
        if self.gt_q is not None:
            err = self._all_rows(rotation_error_deg(mp.best_cameras().q, self.gt_q))
            e["rot_err_mean"] = float(err.mean())
            e["rot_err_median"] = float(err.median())
            oracle = self._all_rows(rotation_error_deg(mp.q, self.gt_q[:, None]).min(1).values)
            e["rot_err_oracle"] = float(oracle.mean())
            # per instance, for the failure analysis of bench/categories.py (right view never found, lost, beaten)
            e["rot_err_each"] = [round(float(v), 2) for v in err]
            e["rot_err_oracle_each"] = [round(float(v), 2) for v in oracle]
        log.info("round %s: %s", r, json.dumps({k: v for k, v in e.items() if not k.endswith("_each")}))
        return e

    def _oracle_each(self, state: FitState) -> list[float] | None:
        """Per instance, the rotation error of the hypothesis nearest the ground truth (None without it)."""
        if self.gt_q is None:
            return None
        err = self._all_rows(rotation_error_deg(state.multiplex.q, self.gt_q[:, None]).min(1).values)
        return [round(float(v), 2) for v in err]

    def _all_rows(self, x: torch.Tensor) -> torch.Tensor:
        """(N, ...) per-instance values of the whole collection from this rank's (n, ...) rows (all-gathered)."""
        return x if self.dist is None else self.dist.gather_rows(x)



def stratified_batches(n: int, size: int, generator: torch.Generator) -> list[torch.Tensor]:
    """A pass over ``n`` instances in mini-batches of at most ``size``, one instance of each stratum per batch.

    The instance order is cut into ``min(size, n)`` contiguous strata of nearly equal size; each stratum is
    shuffled and its k-th member goes to batch k; the batches come in random order. Every batch then spans the
    whole collection, so any contiguous block of it (a distributed rank's instances) holds its proportional share
    of every batch, +- 1.

    Returns:
        ceil(n / size) (about) (B,) long tensors that partition ``range(n)``.
    """
    strata = min(size, n)
    s = torch.arange(n) * strata // n                                  # stratum of each instance
    key = torch.rand(n, generator=generator, dtype=torch.float64)
    order = torch.argsort(s.double() * 2.0 + key)                       # by stratum, shuffled within
    counts = torch.bincount(s, minlength=strata)
    starts = torch.cumsum(counts, 0) - counts
    member = torch.empty(n, dtype=torch.long)
    member[order] = torch.arange(n) - starts[s[order]]                 # rank within its stratum = batch index
    n_batches = int(counts.max())
    by_batch = torch.argsort(member * strata + s)                       # batch-major, strata in order
    sizes = torch.bincount(member, minlength=n_batches).tolist()
    batches = list(by_batch.split(sizes))
    return [batches[j] for j in torch.randperm(n_batches, generator=generator).tolist()]


def _mark_final_best(state: FitState, best: torch.Tensor) -> None:
    """Record on each instance's last restart of a hypothesis whether that hypothesis ended up the best.

    Args:
        best: (N,) the best hypothesis of every instance of the fit (global indices, as the events').
    """
    best = best.tolist()
    last: dict[tuple[int, int], dict] = {}
    for e in state.restarts:
        e["final_best"] = False
        if e.get("accepted", True):
            last[(e["instance"], e["hypothesis"])] = e
    for (n, k), e in last.items():
        e["final_best"] = best[n] == k
