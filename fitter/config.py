"""Fitting configuration: every weight, learning rate and schedule of the collection fitter in one dataclass.

The defaults are the settings the README demo uses (a 100-image synthetic collection fits in minutes on two
CPU cores). ``configs/quality.json`` raises resolution and rounds for large real collections. Each default's
comment says why; the measurements behind them are in ``bench/results/defaults.md``.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from deformable.cameras import check_focal
from deformable.frame import TemplateFrame
from deformable.rasterizer import RenderSettings

__all__ = ["FitConfig", "blur_sigma"]


def blur_sigma(sigma_128: float, size: int) -> float:
    """The soft rasteriser's blur (NDC^2) at ``size`` pixels for ``sigma_128`` at 128 (``FitConfig.sigma``).

    The blur is fixed in pixels, and a pixel spans ``2 / size`` in NDC, so sigma scales with ``(128 / size)^2``.

    Args:
        sigma_128: the blur at 128 px, NDC^2.
        size: the render's side in pixels.

    Returns:
        the blur at ``size`` px, NDC^2.
    """
    return sigma_128 * (128.0 / size) ** 2


@dataclass
class FitConfig:
    # --- what is fitted -------------------------------------------------------------------------------------
    # The shared bases are deliberately small: every degree of freedom a shape or texture has is one it can use
    # to explain a wrong camera, and then no camera is preferred over another.
    n_modes: int = 8                 # shape basis size M (grown one mode at a time)
    grow_every: int = 2              # rounds between adding basis modes (Cashman & Fitzgibbon)
    initial_modes: int = 8           # modes active from the first round
    mode_amplitude: float = 0.3      # norm of the smooth random fields new modes start from (0: zeros)
    residual_round: int = 1000       # per-instance residuals are learned from this round on (before: frozen at 0);
                                     # free residuals reshape silhouettes to fit wrong cameras, so off by default
    # Each instance has its own proportions (InstanceState.stretch: a scale along each template axis, the uniform
    # part left to the camera), outside the shape priors: the priors charge a deformation from the mean shape and
    # not a turn of the camera, so without it the camera takes up most of an instance's aspect (bench/shape_aspect.py).
    # Off: it lowers the suite's medians but not its means, and the demo's instances, with no such scales, lose.
    proportions: bool = False
    # Each instance has its own asymmetric pose (InstanceState.asym: the basis shapes applied with opposite signs
    # on the two halves, fitter.model.asymmetric_pose), priced as the symmetric coefficients are, from round
    # asymmetry_round on: a symmetric shape cannot swing one leg without its partner. Off: the suite gains a little
    # at both seeds and its shapes come closer, but the demo (symmetric instances) loses; from round 0 the extra
    # freedom fits wrong sides too (bench/results/defaults.md).
    asymmetry: bool = False
    asymmetry_round: int = 20
    w_asym: float = 0.01
    n_tex_modes: int = 2             # texture basis size
    # Instance texture codes are learned from this round on (before: frozen at 0, every instance renders the
    # category's mean texture). A code fitted under an instance's current best camera favours that camera, so
    # early codes turn an arbitrary pick between two silhouette twins into a lasting one.
    tex_code_round: int = 0
    # Instance shape coefficients are learned from this round on (before: frozen at 0, every instance has the
    # mean shape). Coefficients fitted under the current winner grow the outline that keeps it winning, so a
    # front-back or twin pick made while the texture is still flat becomes a lasting one. 0: holding them (4)
    # did not beat the suite's seed spread and cost the demo half a degree (bench/results/defaults.md).
    shape_code_round: int = 0
    # Each hypothesis has its own shape coefficients and texture codes (Multiplex.coef, .tex_code), refined by its
    # own loss like its camera; the shared model learns from them under the softmin weights, and the instance's
    # codes are its best hypothesis's. Shared codes are fitted under the current winner and so favour it: a wrong
    # side chosen early grows the shape and texture that keep it winning. Off: on helps the suite's car and bird
    # but loses the SoftRas airplane renders, a wider shape family (bench/results/defaults.md).
    # With free_texture only the shape coefficients are the hypothesis's: the free UV images stay the instance's.
    hypothesis_codes: bool = False
    uv_size: tuple[int, int] = (16, 32)  # (H, W) of the UV textures
    texels: int = 3                  # texels per face edge T
    texture: bool = True             # False: U-CMR noTex (mask loss only)
    free_texture: bool = False       # per-instance UV images without the shared basis (ablation)
    # The written textures (RUN/instances/<id>.png) are each instance's own, fitted to its image under its final
    # camera (fitter.bake), once the low-rank texture has done its part in choosing the cameras; 0: the low-rank
    # textures as fitted. Nothing else of the fit changes.
    bake_steps: int = 60
    bake_uv_size: tuple[int, int] = (32, 64)
    # Renders are albedo times Lambertian shading under each hypothesis's own light (deformable.shading): the
    # texture no longer bakes the shading in, and the shading tells a camera from its depth-reversed twin.
    # False: unshaded renders (the reference's).
    shading: bool = True
    # One ambient fraction for the whole collection (MorphableModel.ambient), learned like the shared model, in
    # place of each hypothesis's own: a wrong hypothesis's own ambient can flatten the shading that tells it from
    # the right one, and photos of one data set share their lighting's character.
    collection_ambient: bool = False
    # --- camera-multiplex -----------------------------------------------------------------------------------
    grid: tuple[int, int] = (8, 5)   # (n_az, n_el); 8x5 = 40 hypotheses
    elevation: float | None = None   # fixed grid elevation in degrees (cars: 20 with grid (8, 1))
    # Each grid view starts at the roll (within +-init_max_roll degrees, 15-degree steps) whose template silhouette
    # best matches the mask (fitter.multiplex.silhouette_matched_cameras): the grid has no roll, but tilted
    # objects (perched birds under CUB's cameras) need one, and upright ones lose by it (the demo 4.7 -> 6.8).
    # None: decided from the collection, 60 when its median fitter.multiplex.roll_dice_gain exceeds
    # TILTED_ROLL_GAIN, else 0 (CollectionFitter.tilt); a number forces it, 0 the reference's unrolled grid.
    init_max_roll: float | None = None
    # The initialisation renders a shrink-wrapped template's coarser icosphere level where its faces would be
    # sub-pixel (CollectionFitter.init_faces): the same silhouettes within the blur, at a fraction of the cost.
    # A kept or mirror-welded mesh has no such levels and is rendered whole.
    init_level_of_detail: bool = False
    prune_to: int = 4
    prune_round: int = 4             # rounds at the coarse resolution before pruning
    prune_init_to: int = 12          # hypotheses kept after the mask-only initialisation (K = all: none pruned)
    # Both prunes (after the initialisation and after the coarse rounds) keep hypotheses at least this far apart
    # (greedy non-maximum suppression; 0 = the reference's plain top-k, docs/conventions.md#pruning). Plain top-k often keeps two
    # copies of one pose and drops the only hypothesis near the truth; a much larger angle keeps poor poses.
    prune_min_angle: float = 20.0
    softmin_peakiness: float = 20.0  # docs/conventions.md#softmin-weights
    # Rounds before this one weigh the hypotheses by their mask loss alone, while the texture is learned from all
    # of them: an early, still arbitrary texture otherwise picks one of the two exact silhouette twins (depth-reversed)
    # and the instance's codes then adapt to the pick. 0: the pixel loss weighs from the start (the reference),
    # since a later round helped one category and hurt another.
    pixel_weights_round: int = 0
    # The pixel loss that weighs the hypotheses renders the category's mean texture (codes zero), not the
    # instance's own: the instance's codes are fitted under its current best camera and so favour it, whereas the
    # mean texture is learned from the whole collection and can tell two silhouette twins apart.
    category_texture_weights: bool = False
    # Side checks (fitter.sides) at these fractions of the rounds: every winner is weighed against its front-back
    # turn under the mean shape and a texture fitted afresh to the whole collection without codes. The fit's own
    # texture agrees with each instance's early pick of side, a fresh one with no codes only with the majority's.
    side_checks: tuple[float, ...] = (0.5, 0.75)
    side_check_steps: int = 40           # Adam steps of the fresh texture; 100 made the same swaps at 2.5x the cost
    side_check_align_steps: int = 30     # Adam steps aligning each camera and rival to the mask under the mean shape
    restarts: bool = True
    freeze_shared: bool = False          # test-time fitting: mean shape and bases stay fixed (learned model)
    restart_collapse_deg: float = 10.0   # a hypothesis this close to a better one is re-seeded
    restart_poor_r: float = 0.6          # ... or one whose normalised loss stays above this
    restart_patience: int = 2            # ... for this many consecutive rounds
    restart_max_evals: int = 40          # nlopt evaluations per restart
    restart_every: int = 4               # rounds between restart checks (after pruning)
    restart_size: int = 48               # resolution of the restart searches
    restart_max_per_check: int = 8       # restarts per check at most (poor ones first)
    restart_polish_steps: int = 10       # Adam steps of the camera on the search's best point (torch gradients)
    # --- resolution and schedule ----------------------------------------------------------------------------
    size: int = 128                  # final fitting resolution
    coarse_size: int = 64            # resolution before pruning
    init_sizes: tuple[int, ...] = (32, 64)
    init_steps: tuple[int, ...] = (10, 4)
    # Alternation rounds in total (including the coarse ones): the error still falls at round 24.
    rounds: int = 32
    # After the schedule, a second one of this many rounds learns the shared model and the codes again from the
    # template (fresh basis, zero codes), each instance with one hypothesis at its winning camera and no restarts.
    # The model learned while the cameras were still searching keeps the shapes that fitted their early errors and
    # so holds those cameras; one learned under the found cameras pulls them nearer the truth. 0: off.
    refit_rounds: int = 0
    passes_per_round: int = 2        # passes over the collection per round
    # Instances per mini-batch = batch_renders // K (// 2 with the flip loss). The shared model steps once per
    # mini-batch, so smaller batches give it more steps a round (much smaller ones were worse again).
    batch_renders: int = 120
    # How a pass cuts the collection into mini-batches. "random": a uniform permutation (the reference's).
    # "stratified": the instance order is cut into strata of nearly equal size, one per batch slot, and every
    # batch takes one (random) instance of each stratum. Both are the same for any number of processes; with
    # "random" a distributed run's ranks get uneven shares of each batch (2 ranks: ~80 % efficiency, 8: ~45 %,
    # since every rank waits for the fullest at the shared step), with "stratified" each rank gets B/P +- 1.
    batch_order: str = "random"
    init_batch_renders: int = 960    # the same for the multiplex initialisation (no shared step there)
    sigma: float = 3e-5              # soft rasteriser blur (NDC^2) at 128 px, scaled to stay the same in pixels
                                     # (blur_sigma)
    gamma: float = 1e-2
    # Front faces alone cover a closed mesh's silhouette at half the cost, but leave seams (alpha 0.75 on shared
    # edges) inside it; with back faces the layers cover each other's seams, and the cameras come out better.
    cull_backfaces: bool = False
    # --- loss weights (docs/conventions.md#loss-weights; L1 + SSIM replace the AlexNet distance) -------------
    w_mask: float = 10.0
    w_pixel: float = 1.0
    # > 0: each round's mask weight is this times the previous round's collection pixel loss over its mask loss,
    # at most w_mask and at least w_mask / 20 (fitter.losses.balanced_mask_weight). Off: it helps collections far
    # from the morphable family, but cameras of in-family shapes (the demo's) lose precision under it
    mask_balance: float = 0.0
    w_ssim: float = 0.5
    w_glap: float = 0.5
    w_def: float = 0.2
    w_residual: float = 2.0
    # Edges drawn out beyond stretch_free times their template length pay (fitter.losses.edge_stretch_loss): the
    # unsquared priors leave spikes cheap, and the suite's fits grew them (edges 4 to 14 times their median
    # stretch) where its instances reach 1.1 to 3; 3 leaves the generator's own deformations free.
    w_stretch: float = 1.0
    stretch_free: float = 3.0
    w_coef: float = 0.01
    w_mean_prior: float = 1.0        # keeps a learned mean shape near the template (fixes the scale gauge)
    w_tex_code: float = 0.01
    # Each hypothesis's light is pulled towards the collection's mean light (softmin-weighted, camera frame): a free
    # light per hypothesis can otherwise darken one side of the object to mimic a wrong camera's texture.
    w_light_prior: float = 0.0
    flip_texture: bool = True        # flip-camera texture loss after pruning (docs/conventions.md#reflection)
    # --- learning rates (Adam) ------------------------------------------------------------------------------
    lr_cam_rot: float = 0.04         # radians per step: hypotheses must be able to move (docs/conventions.md#camera-offsets)
    lr_cam_trans: float = 0.01
    lr_cam_scale: float = 0.01
    lr_init_rot: float = 0.06
    lr_light: float = 0.05           # each hypothesis's light (ambient logit, l_x, l_y)
    lr_ambient: float = 0.05         # the collection's ambient logit (collection_ambient)
    # Per-round factor on every learning rate after pruning. The shared model is still learning at the last
    # round, so decay only slows it.
    lr_decay: float = 1.0
    lr_coef: float = 0.1
    lr_residual: float = 2e-3
    lr_stretch: float = 0.01         # log scale per step: 1% of an axis, a few per round
    lr_tex_code: float = 0.05
    # 0: the mean shape stays the template. A mean free to move (2e-3) trades the whole collection's proportions
    # against its cameras' elevations; held, a collection-wide change of shape has to go through every instance's
    # coefficients, which their prior charges. Held exactly: a stiff prior instead (w_mean_prior 1e4) measured the
    # same but jitters under Adam, and a two-process fit then parts from a one-process one.
    lr_mean: float = 0.0
    lr_basis: float = 5e-3
    lr_tex: float = 0.05
    # --- projection ------------------------------------------------------------------------------------------
    # The photos' focal length in pixels of the original images (one camera for the collection). None: weak
    # perspective, the reference's, right for objects far from the camera. Close-range photos (a car a few metres
    # from a wide lens) are not: a weak-perspective fit takes the near end's magnification for a view from above.
    # With it every camera is object-centred perspective (docs/conventions.md#perspective).
    focal: float | None = None
    # --- the template file's frame (deformable.frame): its up and forward axes; outputs are written in it ------
    up: str = "z"
    forward: str = "-y"
    # --- misc -----------------------------------------------------------------------------------------------
    seed: int = 0
    padding: float = 0.05
    template_subdivisions: int = 3
    # The working resolution: a file with more vertices is fitted on its shrink-wrap (642 at level 3), so a fit's
    # cost does not follow the file's density (``--file-meshes`` carries the fit back onto the file's mesh).
    template_max_verts: int = 800
    extra: dict = field(default_factory=dict)

    @property
    def total_rounds(self) -> int:
        """The rounds of the whole fit: the schedule's and the refit's (``refit_rounds``; none with a frozen model)."""
        return self.rounds + (0 if self.freeze_shared else self.refit_rounds)

    @property
    def n_cameras(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def side_check_rounds(self) -> set[int]:
        """The rounds at whose start a side check runs: ``side_checks``, fractions of ``rounds``, from the pruning
        round on (before it the texture has barely been learned)."""
        return {r for r in (round(f * self.rounds) for f in self.side_checks) if self.prune_round <= r < self.rounds}

    def flips_texture(self, schedule_round: int) -> bool:
        """Whether the losses of ``schedule_round`` (a round within its schedule) include the flip-camera texture
        term: from the pruning on, when the fit has a texture."""
        return self.texture and self.flip_texture and schedule_round >= self.prune_round

    def render_settings(self, size: int) -> RenderSettings:
        """The fit's renders at ``size`` pixels: the blur scaled to stay fixed in pixels (:func:`blur_sigma`)."""
        return RenderSettings(size, blur_sigma(self.sigma, size), self.gamma, self.cull_backfaces)

    @property
    def template_frame(self) -> "TemplateFrame":
        return TemplateFrame(self.up, self.forward)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=2))

    @classmethod
    def from_json(cls, d: dict) -> "FitConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        d = dict(d)
        # Older runs recorded the template's mirror axis. Only x works: the multiplex grid and the flip camera
        # assume the template frame x = left-right, z = up, so other templates must be rotated into it.
        if d.pop("symmetry_axis", 0) != 0:
            raise ValueError("symmetry_axis other than 0 is not supported: rotate the template into the frame "
                             "x = left-right, z = up first (fitter.inputs.thirdparty.write_reoriented_mesh; README)")
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown config keys: {unknown}")
        for key in ("uv_size", "bake_uv_size", "grid", "init_sizes", "init_steps", "side_checks"):
            if key in d and d[key] is not None:
                d[key] = tuple(d[key])
        if d.get("focal") is not None:
            d["focal"] = check_focal(d["focal"])
        return cls(**d)

    @classmethod
    def load(cls, path: str | Path) -> "FitConfig":
        return cls.from_json(json.loads(Path(path).read_text()))
