"""Fitting configuration: every weight, learning rate and schedule of the collection fitter in one dataclass.

The defaults are the settings the README demo uses (a 100-image synthetic collection fits in minutes on two
CPU cores). ``configs/quality.json`` raises resolution and rounds for large real collections.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["FitConfig"]


@dataclass
class FitConfig:
    # --- what is fitted -------------------------------------------------------------------------------------
    n_modes: int = 8                 # shape basis size M (grown one mode at a time)
    grow_every: int = 2              # rounds between adding basis modes (Cashman & Fitzgibbon)
    n_tex_modes: int = 8             # texture basis size
    uv_size: tuple[int, int] = (32, 64)  # (H, W) of the UV textures
    texels: int = 4                  # texels per face edge T
    texture: bool = True             # False: U-CMR noTex (mask loss only)
    free_texture: bool = False       # per-instance UV images without the shared basis (ablation)
    # --- camera-multiplex -----------------------------------------------------------------------------------
    grid: tuple[int, int] = (8, 5)   # (n_az, n_el); 8x5 = 40 hypotheses
    elevation: float | None = None   # fixed grid elevation in degrees (cars: 20 with grid (8, 1))
    prune_to: int = 4
    prune_round: int = 2             # rounds at the coarse resolution before pruning
    prune_init_to: int = 12          # hypotheses kept after the mask-only initialisation (K = all: none pruned)
    prune_min_angle: float = 0.0     # kept hypotheses at least this far apart (degrees); 0 = plain top-k (SPEC 2.3)
    softmin_peakiness: float = 20.0  # SPEC 3
    restarts: bool = True
    freeze_shared: bool = False          # test-time fitting: mean shape and bases stay fixed (learned model)
    restart_collapse_deg: float = 10.0   # a hypothesis this close to a better one is re-seeded
    restart_poor_r: float = 0.6          # ... or one whose normalised loss stays above this
    restart_patience: int = 2            # ... for this many consecutive rounds
    restart_max_evals: int = 40          # nlopt evaluations per restart
    restart_every: int = 3               # rounds between restart checks (after pruning)
    restart_size: int = 48               # resolution of the restart searches
    restart_max_per_check: int = 16      # restarts per check at most (poor ones first)
    # --- resolution and schedule ----------------------------------------------------------------------------
    size: int = 128                  # final fitting resolution
    coarse_size: int = 64            # resolution before pruning
    init_sizes: tuple[int, ...] = (32, 64)
    init_steps: tuple[int, ...] = (15, 5)
    rounds: int = 12                 # alternation rounds in total (including the coarse ones)
    passes_per_round: int = 2        # passes over the collection per round
    batch_renders: int = 960         # instances per mini-batch = batch_renders // K
    sigma: float = 3e-5              # soft rasteriser blur (NDC^2) at 128 px, scaled to stay the same in pixels
    gamma: float = 1e-2
    # --- loss weights (SPEC 4.8; L1 + SSIM replace the unavailable AlexNet distance) -----------------------
    w_mask: float = 10.0
    w_pixel: float = 1.0
    w_ssim: float = 0.5
    w_glap: float = 0.5
    w_def: float = 0.2
    w_residual: float = 2.0
    w_coef: float = 0.01
    w_mean_prior: float = 1.0        # keeps the mean shape near the template (fixes the scale gauge)
    w_tex_code: float = 0.01
    flip_texture: bool = True        # flip-camera texture loss after pruning (SPEC 1.6)
    # --- learning rates (Adam) ------------------------------------------------------------------------------
    lr_cam_rot: float = 0.04         # radians per step: hypotheses must be able to move (SPEC 2.5)
    lr_cam_trans: float = 0.01
    lr_cam_scale: float = 0.01
    lr_init_rot: float = 0.06
    lr_decay: float = 0.85           # per round after pruning
    lr_coef: float = 0.05
    lr_residual: float = 2e-3
    lr_tex_code: float = 0.05
    lr_mean: float = 2e-3
    lr_basis: float = 2e-3
    lr_tex: float = 0.05
    # --- misc -----------------------------------------------------------------------------------------------
    seed: int = 0
    padding: float = 0.05
    template_subdivisions: int = 3
    symmetry_axis: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def n_cameras(self) -> int:
        return self.grid[0] * self.grid[1]

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=2))

    @classmethod
    def from_json(cls, d: dict) -> "FitConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown config keys: {unknown}")
        d = dict(d)
        for key in ("uv_size", "grid", "init_sizes", "init_steps"):
            if key in d and d[key] is not None:
                d[key] = tuple(d[key])
        return cls(**d)

    @classmethod
    def load(cls, path: str | Path) -> "FitConfig":
        return cls.from_json(json.loads(Path(path).read_text()))
