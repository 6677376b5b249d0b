"""Training samples for f and g: the fitted instances of a RUN, their crops, and augmentation with exact cameras.

Targets (distillation) come from a fit RUN through its documented outputs (:mod:`fitter.results.outputs`): the best
camera of every instance (``cameras.json``, original-image pixels) and its shape coefficients, residual and texture
codes (``model/model.npz``).

Augmentation
----------------------------
Each instance is cropped once, around its mask as :func:`fitter.inputs.preprocess.square_crop` does, into a *base crop*
that is ``1 + margin`` times larger than the nominal window, at the same pixel size. A sample's window is the
nominal one scaled by ``a ~ exp(U(-log(1 + scale), log(1 + scale)))`` and shifted by ``U(-jitter, jitter)`` times its
side, a :class:`~deformable.cameras.CropTransform` of the original image, resampled bilinearly from the base crop.
Because a crop is a similarity of the image plane, the target camera of the sample is exactly
``window.camera_to_ndc(fitted pixel camera)`` (the crop affine carried instead of an SfM anchor,
docs/conventions.md#crops).

Mirroring flips the crop left-right, which is the image of the object mirrored in its symmetry plane; the target
camera becomes the flip camera (docs/conventions.md#reflection: ``t_x -> -t_x``, ``q -> (w, x, -y, -z)``). The fitted
shapes are symmetric, so the shape targets (coefficients and free-vertex residual) are unchanged. The mirrored
texture is the left-right flip of the UV image (:mod:`deformable.uv`); its target codes are the least-squares codes
of that flipped image in the model's texture basis (:func:`mirrored_code_map`, exact when the basis span is closed
under mirroring), and the UV-space loss compares with the flipped image itself.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from deformable.cameras import CropTransform, NDCCameras, PixelCamera, quat_from_axis_angle, quat_mul
from fitter.inputs.collection import Collection, CollectionError
from fitter.model import InstanceState, MorphableModel, fold_proportions
from fitter.inputs.preprocess import crop_image, square_crop
from fitter.results.outputs import load_run_model, read_run_cameras

__all__ = ["Augmentation", "RunTargets", "load_targets", "mirrored_code_map", "CropBank", "SampleBatch",
           "sample_framing", "reframe_ndc", "mirror_cameras", "sample_windows", "target_cameras", "on_white"]


@dataclass(frozen=True)
class Augmentation:
    """Random crop framing, in-plane rotation and mirroring.

    Attributes:
        scale: window side multiplied by ``exp(U(-log(1 + scale), log(1 + scale)))``.
        jitter: window centre moved by ``U(-jitter, jitter)`` times the nominal side, in x and y independently.
        rotate: image content rotated by ``U(-rotate, rotate)`` degrees about the window centre.
        mirror: probability of a horizontal flip.
    """

    scale: float = 0.1
    jitter: float = 0.05
    mirror: float = 0.5
    rotate: float = 0.0

    def __post_init__(self):
        if self.scale < 0 or self.jitter < 0 or not 0 <= self.mirror <= 1 or not 0 <= self.rotate <= 180:
            raise ValueError(f"Augmentation needs scale, jitter >= 0, mirror in [0, 1], rotate in [0, 180]: {self}")

    @property
    def reach(self) -> float:
        """Largest distance from the nominal centre to a sampled pixel, in nominal sides (per axis)."""
        r = math.radians(min(self.rotate, 45.0))
        return 0.5 * (1.0 + self.scale) * (math.cos(r) + math.sin(r)) + self.jitter


NO_AUGMENTATION = Augmentation(0.0, 0.0, 0.0)


@dataclass
class RunTargets:
    """What f and g are distilled from, for the fitted instances of a RUN.

    Attributes:
        ids: N instance ids (the RUN's order).
        cameras: N fitted best cameras (original-image pixels).
        instances: coefficients (N, M), residuals (N, P+L, 3) and texture codes (N, Mt).
    """

    ids: list[str]
    cameras: list[PixelCamera]
    instances: InstanceState


def load_targets(run_dir: str | Path, device="cpu") -> tuple[MorphableModel, RunTargets]:
    """The learned model and the per-instance targets of a fit RUN.

    Raises:
        ValueError naming the file when the RUN lacks ``model/model.npz`` or ``cameras.json`` or they disagree.
    """

    run = Path(run_dir)
    for need in (run / "model" / "model.npz", run / "cameras.json"):
        if not need.is_file():
            raise ValueError(f"{need}: missing; {run} is not a finished fit RUN (run scripts/fit_collection.py)")
    model, ids, inst = load_run_model(run, device=device)
    cams = read_run_cameras(run, frame="model")
    missing = [i for i in ids if i not in cams]
    if missing:
        raise ValueError(f"{run / 'cameras.json'}: no camera for fitted ids {missing[:5]}")
    if inst.stretch is not None:    # f has no proportions of its own: its residual target carries them
        inst = fold_proportions(model, inst)
    # f predicts symmetric shapes: an asymmetric pose (FitConfig.asymmetry) is left to test-time refinement
    return model, RunTargets(ids=list(ids), cameras=[cams[i] for i in ids], instances=inst)


def mirrored_code_map(tex_mean: torch.Tensor, tex_basis: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The affine map from a texture code to the code of its mirror image, ``c' = A c + b``.

    ``c'`` minimises ``|| (T_mean + B c') - flip(T_mean + B c) ||`` in logit space, with flip the left-right flip of
    the UV image (u -> -u, the object's mirror).

    Args:
        tex_mean: (3, H, W) mean texture logits; tex_basis: (Mt, 3, H, W).
    Returns:
        A (Mt, Mt), b (Mt,) in the dtype of ``tex_basis``.
    """
    Mt = tex_basis.shape[0]
    if Mt == 0:
        return tex_basis.new_zeros(0, 0), tex_basis.new_zeros(0)
    B = tex_basis.double().reshape(Mt, -1).T                          # (D, Mt)
    Bf = tex_basis.double().flip(-1).reshape(Mt, -1).T
    d = (tex_mean.double().flip(-1) - tex_mean.double()).reshape(-1, 1)
    sol = torch.linalg.lstsq(B, torch.cat((Bf, d), dim=1)).solution  # (Mt, Mt + 1)
    return sol[:, :Mt].to(tex_basis.dtype), sol[:, Mt].to(tex_basis.dtype)


def sample_framing(n: int, aug: Augmentation, generator: torch.Generator | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The crop augmentation's random framing: how much a window grows and how far its centre moves.

    Args:
        n: number of samples.
        aug: the augmentation (``scale`` and ``jitter`` are used here).
    Returns:
        a (n,) float64 side factors ``exp(U(-log(1 + scale), log(1 + scale)))``; j (n, 2) float64 centre shifts
        ``U(-jitter, jitter)`` in nominal sides (x, y).
    """
    u = torch.rand(n, 3, generator=generator, dtype=torch.float64) * 2.0 - 1.0
    return torch.exp(u[:, 0] * math.log1p(aug.scale)), u[:, 1:] * aug.jitter


def reframe_ndc(s: torch.Tensor, t: torch.Tensor, zoom: torch.Tensor, shift: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """A camera's NDC scale and translation carried from a nominal window into its augmented window.

    The augmented window is ``zoom`` times the nominal side and centred ``shift`` nominal sides away
    (:func:`sample_framing`): in the nominal window's NDC its centre is ``2 shift`` and its half-side ``zoom``, so
    a point's NDC go ``x -> (x - 2 shift) / zoom``.

    Args:
        s: (N,) scales; t: (N, 2) translations (NDC of the nominal window).
        zoom: (N,) side factors; shift: (N, 2) centre shifts in nominal sides.
    Returns:
        s (N,), t (N, 2) in the NDC of the augmented window.
    """
    return s / zoom, (t - 2.0 * shift) / zoom[..., None]


def mirror_cameras(cameras: NDCCameras, mirrored: torch.Tensor) -> NDCCameras:
    """NDC cameras replaced by their flip cameras (docs/conventions.md#reflection) where ``mirrored``.

    Args:
        cameras: (N,); mirrored: (N,) bool, on the cameras' device.
    Returns:
        (N,) cameras.
    """
    f = cameras.flipped()
    m = mirrored.to(torch.bool)
    return NDCCameras(torch.where(m, f.s, cameras.s), torch.where(m[:, None], f.t, cameras.t),
                      torch.where(m[:, None], f.q, cameras.q))


def sample_windows(crops: list[CropTransform], aug: Augmentation, generator: torch.Generator | None = None,
                   size: int | None = None) -> list[CropTransform]:
    """Randomly scaled and shifted windows around nominal crops (original-image pixels).

    Args:
        crops: nominal windows.
        aug: the augmentation (``scale`` and ``jitter`` are used here).
        size: output resolution of the windows (default each crop's own).
    Returns:
        One :class:`CropTransform` per crop.
    """
    zoom, shift = sample_framing(len(crops), aug, generator)
    # A nominal crop's NDC of original pixels are ``x = s0 p + t0``; carried into the window (reframe_ndc), the
    # window is where they span [-1, 1].
    s0 = torch.tensor([2.0 / c.side for c in crops], dtype=torch.float64)
    t0 = torch.tensor([(-1.0 - 2.0 * c.x0 / c.side, -1.0 - 2.0 * c.y0 / c.side) for c in crops],
                      dtype=torch.float64).reshape(-1, 2)
    s, t = reframe_ndc(s0, t0, zoom, shift)
    corner = -(1.0 + t) / s[:, None]
    return [CropTransform(x0=float(x0), y0=float(y0), side=float(2.0 / k), size=int(size or c.size))
            for c, k, (x0, y0) in zip(crops, s.tolist(), corner.tolist())]


def target_cameras(cameras: list[PixelCamera], windows: list[CropTransform], mirrored: torch.Tensor,
                   angles: torch.Tensor | None = None, dtype=torch.float32, device=None) -> NDCCameras:
    """NDC cameras of sample windows, rotated in plane and reflected as the samples were (docs/conventions.md#reflection, #crops).

    A window's camera is ``window.camera_to_ndc`` (exact: a crop is a similarity). Content rotated by ``phi``
    about the window centre (``u = Rot(phi) x`` in NDC) has the camera ``(s, Rot(phi) t, q_z(phi) (x) q)``; mirroring
    then applies the flip camera.

    Args:
        cameras: N pixel cameras of the original images.
        windows: N windows the samples were cut from.
        mirrored: (N,) bool, the samples flipped left-right (after the rotation).
        angles: (N,) in-plane rotations phi in radians, or None.
    Returns:
        (N,) cameras.
    """
    st = [w.camera_to_ndc(c) for c, w in zip(cameras, windows)]
    s = torch.tensor([x[0] for x in st], dtype=torch.float64)
    t = torch.tensor(np.stack([x[1] for x in st]), dtype=torch.float64).reshape(-1, 2)
    q = torch.tensor(np.stack([x[2] for x in st]), dtype=torch.float64).reshape(-1, 4)
    if angles is not None:
        a = angles.detach().cpu().to(torch.float64)
        c, sn = torch.cos(a), torch.sin(a)
        t = torch.stack((c * t[:, 0] - sn * t[:, 1], sn * t[:, 0] + c * t[:, 1]), dim=1)
        q = quat_mul(quat_from_axis_angle((0.0, 0.0, 1.0), a), q)
    return mirror_cameras(NDCCameras(s, t, q), mirrored.cpu()).to(dtype=dtype, device=device)


def on_white(images: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """Images with the background replaced by white (the crop fill): ``I m + (1 - m)``.

    Args:
        images: (B, 3, S, S) in [0, 1]; masks: (B, S, S) soft masks.
    Returns:
        (B, 3, S, S)
    """
    m = masks[:, None].to(images.dtype)
    return images * m + (1.0 - m)


@dataclass
class SampleBatch:
    """Augmented samples.

    Attributes:
        rows: (B,) long indices into the bank's instances.
        images: (B, 3, S, S) RGB in [0, 1]; masks: (B, S, S) soft masks.
        windows: B windows of the original images (before rotation and mirroring).
        mirrored: (B,) bool.
        angles: (B,) in-plane rotations of the content in radians (see :func:`target_cameras`).
        tex_rows: (B,) long, the instances whose textures the samples show, where that is not ``rows`` (novel
            views painted with another instance's texture); None: ``rows``.
    """

    rows: torch.Tensor
    images: torch.Tensor
    masks: torch.Tensor
    windows: list[CropTransform]
    mirrored: torch.Tensor
    angles: torch.Tensor
    tex_rows: torch.Tensor | None = None

    @property
    def texture_rows(self) -> torch.Tensor:
        return self.rows if self.tex_rows is None else self.tex_rows


class CropBank:
    """Base crops of instances, held in memory as 8-bit, from which augmented samples are resampled.

    Args:
        collection: the :class:`~fitter.inputs.collection.Collection`.
        ids: instances to hold.
        size: sample resolution S.
        padding: nominal crop padding (as :func:`fitter.inputs.preprocess.square_crop`).
        margin: base crops are ``1 + margin`` times the nominal side (must exceed ``2 * aug.reach - 1``).
        progress: tqdm bar while cropping.
    Raises:
        CollectionError naming the instance when it cannot be decoded or its mask is empty.
    """

    def __init__(self, collection: Collection, ids: list[str], size: int, padding: float = 0.05, margin: float = 0.35,
                 progress: bool = False):
        from tqdm.auto import tqdm

        self.ids = list(ids)
        self.size, self.padding, self.margin = int(size), float(padding), float(margin)
        self.base_size = int(math.ceil(self.size * (1.0 + self.margin)))
        self.nominal: list[CropTransform] = []
        self.base: list[CropTransform] = []
        imgs, msks = [], []
        for i in tqdm(self.ids, desc="cropping", unit="img", disable=not progress):
            s = collection.load(i)
            try:
                c = square_crop(s.mask, padding=self.padding, size=self.size)
            except ValueError as e:
                raise CollectionError(f"{collection.mask_paths.get(i, i)}: {e}") from None
            side = c.side * (1.0 + self.margin)
            b = CropTransform(c.x0 + 0.5 * c.side - 0.5 * side, c.y0 + 0.5 * c.side - 0.5 * side, side, self.base_size)
            self.nominal.append(c)
            self.base.append(b)
            imgs.append(np.round(np.clip(crop_image(s.image, b, fill=1.0), 0, 1) * 255).astype(np.uint8))
            msks.append(np.round(np.clip(crop_image(s.mask, b, fill=0.0), 0, 1) * 255).astype(np.uint8))
        self.images = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).contiguous()  # (N, 3, Sb, Sb) uint8
        self.masks = torch.from_numpy(np.stack(msks)).contiguous()                        # (N, Sb, Sb) uint8

    def __len__(self) -> int:
        return len(self.ids)

    def sample(self, rows: torch.Tensor, aug: Augmentation, generator: torch.Generator | None = None,
               device=None) -> SampleBatch:
        """Augmented crops of the given instances.

        Args:
            rows: (B,) long indices.
            aug: :class:`Augmentation` (``NO_AUGMENTATION`` gives the nominal crops).
        Returns:
            :class:`SampleBatch` on ``device``.
        """
        if aug.reach > 0.5 * (1.0 + self.margin) + 1e-9:
            raise ValueError(f"augmentation reaches {aug.reach:.3f} of the side but the bank's margin covers only "
                             f"{0.5 * (1 + self.margin):.3f}; raise margin")
        rows = torch.as_tensor(rows, dtype=torch.long).cpu()
        windows = sample_windows([self.nominal[r] for r in rows.tolist()], aug, generator, self.size)
        mirrored = torch.rand(len(rows), generator=generator) < aug.mirror
        angles = torch.deg2rad((torch.rand(len(rows), generator=generator, dtype=torch.float64) * 2 - 1) * aug.rotate)
        S = self.size
        # each output pixel centre u (window NDC) reads the window point x = Rot(-phi) u; in the base crop's
        # align_corners=False grid that is g = c + (side / base side) x, with c the window centre there
        u = (2.0 * torch.arange(S, dtype=torch.float64) + 1.0) / S - 1.0
        uu = torch.stack(torch.meshgrid(u, u, indexing="xy"), dim=-1)                  # (S, S, 2): (col, row)
        grids = []
        for r, w, a in zip(rows.tolist(), windows, angles.tolist()):
            b = self.base[r]
            c = torch.tensor([2.0 * (w.x0 + 0.5 * w.side - b.x0) / b.side - 1.0,
                              2.0 * (w.y0 + 0.5 * w.side - b.y0) / b.side - 1.0], dtype=torch.float64)
            ca, sa = math.cos(a), math.sin(a)
            rot = torch.tensor([[ca, sa], [-sa, ca]], dtype=torch.float64)              # Rot(-phi)
            grids.append(c + (w.side / b.side) * uu @ rot.T)
        grid = torch.stack(grids).to(torch.float32)
        img = self.images[rows].float() / 255.0
        msk = self.masks[rows].float()[:, None] / 255.0
        # white outside the image: resample (1 - image) with zero padding
        img = 1.0 - F.grid_sample(1.0 - img, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        msk = F.grid_sample(msk, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[:, 0]
        flip = mirrored[:, None, None]
        img = torch.where(flip[:, None], img.flip(-1), img)
        msk = torch.where(flip, msk.flip(-1), msk)
        return SampleBatch(rows=rows.to(device), images=img.clamp(0, 1).to(device), masks=msk.clamp(0, 1).to(device),
                           windows=windows, mirrored=mirrored.to(device), angles=angles.to(device))
