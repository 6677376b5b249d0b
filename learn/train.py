"""Training f and g on a fit RUN (distillation plus render losses): what ``scripts/amortize.py`` calls.

Per sample (augmented as :mod:`learn.data`), the objective is

    w_coef |c - c*|^2 / M + w_shape mean_v |V - V*|^2 + w_code |z - z*|^2 / Mt + w_uv mean |T - T*|
    + w_cam (1 - |q . q*| + mean((s, t) - (s*, t*))^2)                       (docs/conventions.md#networks)
    + w_mask L_mask(render(V, g(I)), S) + w_pixel L_pixel(render(V, T, g(I)), I)   (docs/conventions.md#losses, fitter.losses)

with starred targets from the RUN (mirrored for mirrored samples), V the mirror-completed vertices and T the UV
image. Each batch of photo crops is joined by ``novel_batch`` renders of fitted instances from new viewpoints
(:mod:`learn.novel_views`, when ``novel_views`` > 0), whose camera targets are exact and which give g the
viewpoint coverage a hundred photos lack. The render terms use g's camera detached by default (``render_camera_grad``): on the synthetic demo their
camera gradient destabilised g, which the distillation term alone trains well; they still shape f. A random
``render_samples`` of each batch is rendered (the rasteriser dominates a CPU step). Inputs are whitened outside
the mask with probability ``mask_input`` (inference whitens whenever a mask is given). At the end BatchNorm
statistics are recomputed over the data (``bn_recalibrate``). The encoder is trained with f and g, end to end (the
reference's shape training never updates its encoder, which leaves its features ImageNet's or random); Adam with a
cosine-decayed learning rate and gradient-norm clipping (100, as the reference).

Output folder (default ``RUN/amortized/``)::

    weights.pt      {"net_config", "train_config", "state_dict", "epoch", "run"}: what inference loads
    config.json     TrainConfig, NetConfig and the RUN / collection they were trained on
    log.jsonl       one line per epoch: losses, rotation error against the targets (and the val split if asked)
    checkpoint.pt   resumable state after every epoch and after the BatchNorm recalibration (``resume=True``
                    continues it); checksummed and fingerprinted with the RUN's targets and the settings
                    (:mod:`fitter.checkpoint`)

Every file is written atomically (:mod:`deformable.atomic`). A run killed during the final BatchNorm
recalibration resumes to the recalibration, not past it: the checkpoint records whether it was done.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from deformable import atomic
from deformable.cameras import NDCCameras, rotation_error_deg
from fitter.checkpoint import CheckpointError, read_checkpoint, sha256_file, sha256_text, write_checkpoint
from fitter.inputs.collection import CollectionError, load_collection
from fitter.config import FitConfig
from fitter.losses import mask_loss, pixel_l1_loss
from fitter.results.outputs import finite_json, load_run_template, read_run_json
from fitter.inputs.preprocess import mask_distance_transform

from .data import (Augmentation, CropBank, NO_AUGMENTATION, SampleBatch, load_targets, mirrored_code_map, on_white,
                   target_cameras)
from .decoder import MeshDecoder
from .losses import camera_loss, coefficient_loss, uv_loss, vertex_loss
from .networks import AmortizedNet, NetConfig
from .novel_views import (NovelViewSettings, NovelViews, instance_photo_textures, join_views, render_novel_views,
                          sample_model_shapes)

log = logging.getLogger(__name__)

__all__ = ["TrainConfig", "find_collection", "train_amortized", "load_amortized_weights", "resize_batch"]


@dataclass
class TrainConfig:
    """Everything that sets a training run (saved in ``config.json``; a resume must match it except ``epochs``).

    Each default's comment says why; the measurements behind them are in ``bench/results/defaults.md``.
    """

    # 64 px crops train about twice as fast as 128 px on a CPU (the time goes into the encoder), so more epochs
    # fit in the same time; with novel views g still underfits well past a few hundred epochs.
    epochs: int = 960
    batch_size: int = 16
    lr: float = 1e-3
    lr_final_fraction: float = 0.02    # cosine decay to lr * this at the last epoch
    grad_clip: float = 100.0
    # AdamW's decoupled weight decay (0: plain Adam): decay did not help g beyond the noise.
    weight_decay: float = 0.0
    # --- networks ---
    size: int = 64                     # crop side fed to the encoder
    width: int = 64                    # ResNet-18 first-stage width (64 = the standard network)
    uv_residual: bool = False          # also predict a residual UV image
    rotation: str = "6d"               # g's rotation output: "6d" (continuous, Zhou et al.) or "quat" (the reference's)
    weights: str | None = None         # optional local ResNet-18 weights file
    # --- data and augmentation ---
    padding: float = 0.05              # nominal crop padding (as the fitter)
    aug_scale: float = 0.1
    aug_jitter: float = 0.05
    aug_mirror: float = 0.5
    aug_rotate: float = 0.0            # degrees of in-plane rotation (off: rotated crops hurt g)
    mask_input: float = 0.8            # probability that a sample's background is whitened with its mask (inference
                                       # whitens it whenever a mask is given; the rest keeps clutter for mask-free use)
    # --- loss weights ---
    w_coef: float = 1.0
    w_shape: float = 10.0
    w_code: float = 1.0
    w_uv: float = 1.0
    # 1 - |q . q*| ~ theta^2 / 8 is flat near the target: weigh it up (much more than this did not help).
    w_cam: float = 30.0
    w_mask: float = 1.0
    w_pixel: float = 0.5
    render_size: int = 32              # resolution of the render losses (0 disables them)
    render_camera_grad: bool = False   # let the render losses move g too (off: they train f only; g is distilled)
    render_samples: int = 4            # samples of each batch that are rendered (the soft rasteriser dominates
                                       # the step time on a CPU); 0 = all
    bn_recalibrate: int = 4            # passes over the data to recompute BatchNorm statistics at the end (0: off)
    # --- novel views of the fitted instances (learn.novel_views) ---
    # A photo shows its instance from one viewpoint only; renders from new viewpoints give g exact cameras there.
    novel_views: int = 16              # views rendered of each fitted instance (0: photos only)
    novel_batch: int = 16              # novel views added to every batch of photos
    novel_turn_deg: float = 30.0       # turn about the object's up axis, away from a fitted viewpoint
    # Tilt about the camera's x axis. Views stay within this of the fitted elevations, and g regresses towards
    # them, so a small tilt biases its elevations; a much larger one was no better.
    novel_tilt_deg: float = 40.0
    # Paint the views with each instance's photo projected through its fitted camera (mirror-completed), not with
    # its low-rank fitted texture, whose views are blurred birds unlike the photos (learn.novel_views), and the
    # fitted textures of real photos are blurrier still.
    novel_photo_textures: bool = True
    # Probability that a view paints its shape with another instance's texture (learn.novel_views); off, since
    # swapping did not help g.
    novel_texture_swap: float = 0.0
    # New shapes drawn from the learned morphable model (learn.novel_views, model samples), each shown in
    # novel_views views; f's shape targets for them are the drawn coefficients (0: the fitted shapes only). Off:
    # g's errors are not for lack of shapes.
    novel_shapes: int = 0
    seed: int = 0

    def augmentation(self) -> Augmentation:
        return Augmentation(self.aug_scale, self.aug_jitter, self.aug_mirror, self.aug_rotate)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown TrainConfig keys: {unknown}")
        return cls(**d)


def find_collection(run_dir: str | Path) -> Path | None:
    """The collection a RUN was fitted on, when the RUN records it (``summary.json`` / ``config.json`` key
    ``collection``, or ``config.json``'s ``extra.collection``); None otherwise."""
    for d in (read_run_json(run_dir, "summary.json"), read_run_json(run_dir, "config.json")):
        if d is None:
            continue
        for c in (d.get("collection"), (d.get("extra") or {}).get("collection")):
            if c and Path(c).is_dir():
                return Path(c)
    return None


def _atomic_save(obj, path: Path) -> None:
    atomic.atomic_write(path, lambda f: torch.save(obj, f))


def _run_fingerprint(run: Path, ids: list[str], cfg: TrainConfig) -> dict:
    """What a training's state depends on: the RUN's fitted model and cameras (their content: a refitted RUN
    gives other targets), the instance ids and every setting but the number of epochs."""
    npz = np.load(run / "model" / "model.npz")
    h = __import__("hashlib").sha256()
    for k in sorted(npz.files):  # the arrays, not the file: a rewritten npz differs in its zip time stamps
        a = np.ascontiguousarray(npz[k])
        h.update(f"{k}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes() if a.dtype != object else repr(a.tolist()).encode())
    fp = {"run model sha256": h.hexdigest(), "run cameras sha256": sha256_file(run / "cameras.json"),
          "instances": len(ids), "instance ids sha256": sha256_text("\n".join(ids))}
    fp.update({f"setting {k}": v for k, v in cfg.to_json().items() if k != "epochs"})
    return fp


def _write_log(path: Path, history: list[dict]) -> None:
    atomic.write_text(path, "".join(json.dumps(finite_json(e)) + "\n" for e in history))


def resize_batch(images: torch.Tensor, masks: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Area-downsample (B, 3, S, S) images and (B, S, S) masks to ``size`` (bilinear when not an integer factor)."""
    S = images.shape[-1]
    if size == S:
        return images, masks
    if size < S and S % size == 0:
        return F.avg_pool2d(images, S // size), F.avg_pool2d(masks[:, None], S // size)[:, 0]
    kw = dict(size=(size, size), mode="bilinear", align_corners=False, antialias=size < S)
    return F.interpolate(images, **kw), F.interpolate(masks[:, None], **kw)[:, 0]


def _distance_transforms(masks: torch.Tensor) -> torch.Tensor:
    m = masks.detach().cpu().numpy()
    dts = [mask_distance_transform(x, threshold=min(0.5, max(float(x.max()), 1e-3))) for x in m]
    return torch.from_numpy(np.stack(dts)).to(masks.device, masks.dtype)


class _Objective:
    """The per-batch loss (module docstring) over one RUN's targets."""

    def __init__(self, cfg: TrainConfig, decoder: MeshDecoder, targets, device,
                 samples: tuple[torch.Tensor, torch.Tensor] | None = None):
        """``samples`` = (coef (K, M), residual (K, P+L, 3)): model samples whose rows follow the instances'."""
        self.cfg, self.dec, self.device = cfg, decoder, device
        inst = targets.instances
        coef, residual = inst.coef, inst.residual
        if samples is not None:
            coef, residual = torch.cat((coef, samples[0])), torch.cat((residual, samples[1]))
        self.coef, self.residual, self.code = (x.to(device) for x in (coef, residual, inst.tex_code))
        m = decoder.model
        self.A, self.b = mirrored_code_map(m.tex_mean, m.tex_basis)
        self.cameras = targets.cameras

    def target_cameras(self, batch: SampleBatch) -> NDCCameras:
        """The fitted cameras of a batch of photo crops, moved into their windows (:func:`learn.data.target_cameras`)."""
        return target_cameras([self.cameras[r] for r in batch.rows.tolist()], batch.windows, batch.mirrored,
                              batch.angles, device=self.device)

    def __call__(self, net: AmortizedNet, batch: SampleBatch, cameras: NDCCameras) -> tuple[torch.Tensor, dict]:
        """Loss of a batch whose (B,) target NDC cameras are ``cameras``."""
        cfg, dec = self.cfg, self.dec
        rows, mir = batch.rows, batch.mirrored
        pred = net(batch.images)
        tex_rows = batch.texture_rows
        coef_t, res_t, code_t = self.coef[rows], self.residual[rows], self.code[tex_rows]
        code_mt = code_t @ self.A.T + self.b
        code_t = torch.where(mir[:, None], code_mt, code_t)
        V = dec.full_verts(pred.coef, pred.residual)
        with torch.no_grad():
            V_t = dec.full_verts(coef_t, res_t)
            uv_t = dec.textures(self.code[tex_rows])
            uv_t = torch.where(mir[:, None, None, None], uv_t.flip(-1), uv_t)
        uv = dec.textures(pred.tex_code, pred.tex_residual)
        terms = {
            "coef": coefficient_loss(pred.coef, coef_t),
            "shape": vertex_loss(V, V_t),
            "code": coefficient_loss(pred.tex_code, code_t),
            "uv": uv_loss(uv, uv_t),
            "cam": camera_loss(pred.cameras, cameras),
        }
        total = (cfg.w_coef * terms["coef"] + cfg.w_shape * terms["shape"] + cfg.w_code * terms["code"]
                 + cfg.w_uv * terms["uv"] + cfg.w_cam * terms["cam"])
        if cfg.render_size > 0 and (cfg.w_mask > 0 or cfg.w_pixel > 0):
            # the first render_samples of the (shuffled) batch: an unbiased subsample of the render terms
            r = slice(0, cfg.render_samples if cfg.render_samples > 0 else len(rows))
            R = cfg.render_size
            img_r, msk_r = resize_batch(batch.images[r], batch.masks[r], R)
            cam = pred.cameras[r]
            if not cfg.render_camera_grad:
                cam = cam.detach()
            alpha, rgb = dec.render(V[r], uv[r] if cfg.w_pixel > 0 else None, cam, dec.settings(R))
            n_r = alpha.shape[0]
            pad = total.new_zeros(len(rows) - n_r)
            scale = len(rows) / n_r  # so the batch mean weighs the rendered samples as the whole batch
            terms["mask"] = torch.cat((mask_loss(alpha, msk_r, _distance_transforms(msk_r)) * scale, pad))
            total = total + cfg.w_mask * terms["mask"]
            if rgb is not None:
                terms["pixel"] = torch.cat((pixel_l1_loss(rgb, img_r.permute(0, 2, 3, 1), msk_r) * scale, pad))
                total = total + cfg.w_pixel * terms["pixel"]
        with torch.no_grad():
            terms["rot_err"] = rotation_error_deg(pred.q.detach(), cameras.q)
        return total.mean(), {k: v.detach() for k, v in terms.items()}


def mask_inputs(batch: SampleBatch, probability: float, generator: torch.Generator | None = None) -> SampleBatch:
    """The batch with each sample's background whitened by its mask with ``probability`` (inference whitens it
    whenever a mask is given; the other samples keep their clutter, for mask-free use)."""
    if probability <= 0:
        return batch
    use = torch.rand(len(batch.rows), generator=generator, device="cpu") < probability
    images = torch.where(use.to(batch.images.device)[:, None, None, None], on_white(batch.images, batch.masks),
                         batch.images)
    return dataclasses.replace(batch, images=images)


def concat_batches(a: SampleBatch, b: SampleBatch) -> SampleBatch:
    """Samples of ``a`` then ``b`` (windows are those of ``a``: target cameras travel beside the batch)."""
    tex_rows = None if a.tex_rows is None and b.tex_rows is None else torch.cat((a.texture_rows, b.texture_rows))
    return SampleBatch(rows=torch.cat((a.rows, b.rows)), images=torch.cat((a.images, b.images)),
                       masks=torch.cat((a.masks, b.masks)), windows=list(a.windows) + list(b.windows),
                       mirrored=torch.cat((a.mirrored, b.mirrored)), angles=torch.cat((a.angles, b.angles)),
                       tex_rows=tex_rows)


def _lr_at(cfg: TrainConfig, epoch: int) -> float:
    if cfg.epochs <= 1:
        return cfg.lr
    f = cfg.lr_final_fraction + (1 - cfg.lr_final_fraction) * 0.5 * (1 + math.cos(math.pi * epoch / (cfg.epochs - 1)))
    return cfg.lr * f


def _batches(n: int, batch_size: int, generator: torch.Generator) -> list[torch.Tensor]:
    """A shuffled pass; batches of at least 2 (BatchNorm needs two samples in training mode)."""
    perm = torch.randperm(n, generator=generator)
    bs = max(2, min(batch_size, n))
    out = list(perm.split(bs))
    if len(out) > 1 and len(out[-1]) < 2:
        out[-2] = torch.cat((out[-2], out[-1]))
        out.pop()
    return out


@torch.no_grad()
def _evaluate_split(net: AmortizedNet, bank: CropBank, gt_cams: dict, device, masked: bool, batch: int = 32) -> dict:
    """Rotation error of g against ground-truth cameras on un-augmented crops of the bank's instances (whitened
    with their masks when ``masked``, as inference does when given a mask)."""
    net.eval()
    errs = []
    for start in range(0, len(bank), batch):
        rows = torch.arange(start, min(start + batch, len(bank)))
        b = bank.sample(rows, NO_AUGMENTATION, device=device)
        pred = net(on_white(b.images, b.masks) if masked else b.images)
        gt = [gt_cams[bank.ids[r]] for r in rows.tolist()]
        q_gt = target_cameras(gt, b.windows, b.mirrored, device=device).q
        errs.append(rotation_error_deg(pred.q, q_gt).cpu())
    net.train()
    e = torch.cat(errs)
    return {"rot_err_mean": float(e.mean()), "rot_err_median": float(e.median()), "n": int(e.numel())}


def sample_photos_and_views(bank: CropBank, rows: torch.Tensor, aug: Augmentation, mask_input: float,
                            novel: NovelViews | None, n_views: int, generator: torch.Generator | None = None,
                            device=None) -> tuple[SampleBatch, SampleBatch | None, NDCCameras | None]:
    """One training batch: augmented photo crops of ``rows`` (whitened with probability ``mask_input``, see
    :func:`mask_inputs`) and ``n_views`` random novel views (none when ``novel`` is None).

    Returns:
        photos; views or None; the views' (V,) target cameras or None.
    """
    photos = mask_inputs(bank.sample(rows, aug, generator, device=device), mask_input, generator)
    if novel is None or n_views <= 0:
        return photos, None, None
    views, cameras = novel.sample(torch.randint(0, len(novel), (n_views,), generator=generator), aug.mirror,
                                  generator, device=device)
    return photos, views, cameras


@torch.no_grad()
def recalibrate_batchnorm(net: AmortizedNet, bank: CropBank, aug: Augmentation, mask_input: float, device,
                          passes: int = 4, batch: int = 32, seed: int = 0, novel: NovelViews | None = None,
                          views_per_photo: float = 0.0) -> None:
    """Replace every BatchNorm's running statistics by exact averages over ``passes`` augmented passes of the bank.

    The running averages of training (momentum 0.1 over small batches) jitter from epoch to epoch, which on a
    small collection moves g's predictions by tens of degrees; averaging over the whole data set removes that.
    The batches mix photos and novel views as training did (``views_per_photo`` views per photo): the layers
    after each BatchNorm learned under the statistics of that mix, and photo-only statistics cost g 1.3 degrees
    on the demo's held-out split (11.6 against 10.3 from the same weights).
    """
    bns = [m for m in net.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    net.train()
    g = torch.Generator().manual_seed(seed)
    for _ in range(passes):
        for rows in _batches(len(bank), batch, g):
            photos, views, _ = sample_photos_and_views(bank, rows, aug, mask_input, novel,
                                                       int(round(views_per_photo * len(rows))), g, device)
            net((photos if views is None else concat_batches(photos, views)).images)
    for m, mom in zip(bns, saved):
        m.momentum = mom
    net.eval()


def train_amortized(run_dir: str | Path, collection_dir: str | Path | None = None, out_dir: str | Path | None = None,
                    config: TrainConfig | None = None, device: str = "cpu", resume: bool = False,
                    progress: bool = True, val_split: str | None = None, dist=None,
                    checkpoint_seconds: float = 60.0) -> dict:
    """Train f and g on a fit RUN and write ``out_dir`` (default ``RUN/amortized``; module docstring).

    With ``dist`` (a :class:`fitter.distributed.DistContext`; ``scripts/amortize.py`` under torchrun) the network
    trains with DistributedDataParallel: every rank draws the same shuffled batches and takes its share of each
    (rows ``rank::P``; a DistributedSampler's split, per batch so that every rank takes the same number of
    steps), DDP averages the gradients, and rank 0 writes the outputs. BatchNorm statistics stay per rank (each
    rank's batch share); the final recalibration runs on rank 0 over the whole bank.

    Args:
        run_dir: a finished fit RUN (:mod:`fitter.results.outputs`).
        collection_dir: the collection it was fitted on (default: the one the RUN records, see :func:`find_collection`).
        config: :class:`TrainConfig`.
        resume: continue from ``out_dir/checkpoint.pt`` (refused when the config differs other than ``epochs``).
        val_split: a split of the collection with ground-truth cameras to report g's rotation error on each epoch
            (logged only; never trained on).
        checkpoint_seconds: write ``weights.pt`` and ``checkpoint.pt`` after an epoch when this long has passed
            since the last write (and always after the last epoch); 0 writes them after every epoch.
    Returns:
        Summary dict: epochs, seconds, the last epoch's log entry.
    """
    cfg = config or TrainConfig()
    run = Path(run_dir)
    out = Path(out_dir) if out_dir is not None else run / "amortized"
    out.mkdir(parents=True, exist_ok=True)
    if collection_dir is None:
        collection_dir = find_collection(run)
        if collection_dir is None:
            raise CollectionError(f"{run}: the RUN does not record its collection; pass it (--collection)")
    col = load_collection(collection_dir)
    dev = torch.device(device)
    model, targets = load_targets(run)
    absent = [i for i in targets.ids if i not in col.image_paths]
    if absent:
        raise CollectionError(f"{collection_dir}: fitted instances of {run} are not in the collection, e.g. {absent[:5]}")
    fit_cfg = FitConfig.load(run / "config.json") if (run / "config.json").is_file() else FitConfig()
    template = load_run_template(run)
    dec = MeshDecoder(model, template, fit_cfg.texels, fit_cfg.sigma, fit_cfg.gamma, device=dev)
    aug = cfg.augmentation()
    margin = max(0.35, 2 * aug.reach - 1 + 0.05)
    bank = CropBank(col, targets.ids, cfg.size, cfg.padding, margin=margin, progress=progress)
    val_bank = None
    if val_split is not None:
        vids = [i for i in col.subset(val_split) if i in col.cameras]
        if vids:
            val_bank = CropBank(col, vids, cfg.size, cfg.padding, margin=0.0)
    s_nominal = [c.camera_to_ndc(cam)[0] for c, cam in zip(bank.nominal, targets.cameras)]
    net_cfg = NetConfig(n_modes=dec.n_modes, n_free=int(model.mean.shape[0]), n_tex_modes=int(model.tex_basis.shape[0]),
                        uv_size=tuple(int(v) for v in model.tex_mean.shape[1:]), size=cfg.size, width=cfg.width,
                        uv_residual=cfg.uv_residual, scale_bias=float(np.mean(s_nominal)), weights=cfg.weights,
                        rotation=cfg.rotation)
    novel, samples = None, None
    if cfg.novel_views > 0:
        q_fit = torch.tensor(np.stack([cam.quaternion for cam in targets.cameras]), dtype=torch.float32)
        inst = targets.instances
        face_textures = None
        if cfg.novel_photo_textures:
            # photos at twice the sample resolution, so the texels read detail finer than a sample's pixel
            photos = CropBank(col, targets.ids, 2 * cfg.size, cfg.padding, margin=0.0)
            unmirrored = torch.zeros(len(photos), dtype=torch.bool)
            face_textures = instance_photo_textures(dec, inst, target_cameras(targets.cameras, photos.nominal, unmirrored),
                                                    photos.images, photos.masks)
        # views of the fitted shapes and of model samples are drawn alike: only the shapes and generators differ
        settings = NovelViewSettings(per_instance=cfg.novel_views, size=cfg.size, padding=cfg.padding, augmentation=aug,
                                     turn_deg=cfg.novel_turn_deg, tilt_deg=cfg.novel_tilt_deg,
                                     texture_swap=cfg.novel_texture_swap)
        render = functools.partial(render_novel_views, dec, tex_code=inst.tex_code, q_fitted=q_fit, settings=settings,
                                   progress=progress, face_textures=face_textures)
        novel = render(inst.coef, inst.residual, generator=torch.Generator().manual_seed(cfg.seed + 7))
        if cfg.novel_shapes > 0:
            gen = torch.Generator().manual_seed(cfg.seed + 11)
            coef_k, donors = sample_model_shapes(inst.coef, cfg.novel_shapes, gen)
            samples = (coef_k, inst.residual[donors])
            novel = join_views([novel, render(*samples, generator=gen, texture_rows=donors)], [0, len(targets.ids)])
    dist = dist if dist is not None and dist.world > 1 else None
    main = dist is None or dist.is_main
    if dist is not None and cfg.batch_size < 2 * dist.world:
        raise ValueError(f"batch size {cfg.batch_size} for {dist.world} processes: each needs at least 2 samples of "
                         f"a batch (BatchNorm); use --batch-size {2 * dist.world} or more")
    torch.manual_seed(cfg.seed)
    net = AmortizedNet(net_cfg).to(dev)
    ddp = net
    if dist is not None:
        # same initial weights on every rank (the seed), which DDP also broadcasts from rank 0
        ddp = torch.nn.parallel.DistributedDataParallel(net, device_ids=[dev] if dev.type == "cuda" else None,
                                                        find_unused_parameters=True)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    objective = _Objective(cfg, dec, targets, dev, samples)
    history: list[dict] = []
    start_epoch = 0
    recalibrated = False
    ckpt = out / "checkpoint.pt"
    fingerprint = _run_fingerprint(run, targets.ids, cfg)
    if resume and (ckpt.exists() or ckpt.is_symlink()):
        defaults = {f"setting {k}": v for k, v in TrainConfig().to_json().items()}
        d, _ = read_checkpoint(ckpt, "amortize", fingerprint, map_location=dev, defaults=defaults)
        if d["ids"] != targets.ids:
            raise CheckpointError(f"{ckpt}: checkpoint was made for other instances; use another out")
        if d["epoch"] > cfg.epochs:
            raise CheckpointError(f"{ckpt}: checkpoint has trained {d['epoch']} epochs, more than --epochs "
                                  f"{cfg.epochs}; resume with --epochs {d['epoch']} or more, or use another out")
        net.load_state_dict(d["state_dict"])
        opt.load_state_dict(d["optim"])
        history, start_epoch = d["history"], d["epoch"]
        # a recalibration at fewer epochs than now asked is undone by the training that follows
        recalibrated = bool(d.get("bn_recalibrated")) and start_epoch == cfg.epochs
        if d.get("bn_recalibrated") and not recalibrated:
            history = [e for e in history if not e.get("bn_recalibrated")]
        torch.set_rng_state(d["rng"])
        log.info("resuming %s after epoch %d%s", ckpt, start_epoch, " (recalibrated)" if recalibrated else "")
    elif resume:
        log.warning("--resume: no checkpoint at %s, starting afresh", ckpt)

    def checkpoint(epoch: int, bn_recalibrated: bool) -> None:
        if not main:
            return
        write_checkpoint(ckpt, {"train_config": cfg.to_json(), "ids": targets.ids, "state_dict": net.state_dict(),
                                "optim": opt.state_dict(), "history": history, "epoch": epoch,
                                "bn_recalibrated": bn_recalibrated, "rng": torch.get_rng_state()},
                         fingerprint, kind="amortize")

    if main:
        atomic.write_json(out / "config.json", {"train": cfg.to_json(), "net": net_cfg.to_json(), "run": str(run),
                                                "collection": str(collection_dir), "fit_padding": fit_cfg.padding},
                          indent=2)
    from tqdm.auto import tqdm

    t_start = last_save = time.time()
    net.train()
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.time()
        for g in opt.param_groups:
            g["lr"] = _lr_at(cfg, epoch)
        gen = torch.Generator().manual_seed(cfg.seed * 100_003 + epoch)
        sums: dict[str, float] = {}
        count = 0
        batches = _batches(len(bank), cfg.batch_size, gen)
        n_views = cfg.novel_batch
        if dist is not None:
            # each rank its share of every global batch, and its own augmentations (another generator per rank)
            batches = [rows[dist.rank::dist.world] for rows in batches]
            gen = torch.Generator().manual_seed(cfg.seed * 100_003 + epoch + 7919 * (dist.rank + 1))
            n_views = -(-cfg.novel_batch // dist.world)
        bar = tqdm(batches, desc=f"epoch {epoch + 1}/{cfg.epochs}", leave=False, disable=not (progress and main))
        for rows in bar:
            batch, views, view_cameras = sample_photos_and_views(bank, rows, aug, cfg.mask_input, novel,
                                                                 n_views, gen, dev)
            cameras = objective.target_cameras(batch)
            if views is not None:
                batch, cameras = concat_batches(batch, views), NDCCameras.cat([cameras, view_cameras])
            loss, terms = objective(ddp, batch, cameras)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
            opt.step()
            # per-sample terms are logged over the photos; the views add their own rotation error
            B = len(rows)
            count += B
            sums["loss"] = sums.get("loss", 0.0) + float(loss.detach()) * B
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v[:B].sum())
            if views is not None:
                sums["rot_err_novel"] = sums.get("rot_err_novel", 0.0) + float(terms["rot_err"][B:].mean()) * B
            if progress:
                bar.set_postfix(loss=f"{float(loss):.4f}", rot=f"{float(terms['rot_err'].mean()):.1f}")
        if dist is not None:  # the epoch's means over every rank's samples
            keys = sorted(sums)
            total = dist.all_reduce_floats([sums[k] for k in keys] + [float(count)])
            sums, count = dict(zip(keys, total[:-1])), int(total[-1])
        entry = {"epoch": epoch, "lr": opt.param_groups[0]["lr"], "seconds": round(time.time() - t0, 2)}
        entry.update({k: round(v / max(count, 1), 6) for k, v in sums.items()})
        if val_bank is not None and main:
            entry["val"] = _evaluate_split(net, val_bank, col.cameras, dev, cfg.mask_input > 0)
        history.append(entry)
        log.info("epoch %d: %s", epoch, json.dumps(entry))
        # weights.pt and the checkpoint (about 3x the weights, with Adam's moments) take seconds to write, as
        # long as an epoch on a small collection: write them every checkpoint_seconds and after the last epoch.
        # A resume repeats the epochs since (each epoch's batches and augmentations come from its own seed).
        if epoch + 1 == cfg.epochs or time.time() - last_save >= checkpoint_seconds:
            if main:
                _atomic_save({"net_config": net_cfg.to_json(), "train_config": cfg.to_json(),
                              "state_dict": net.state_dict(), "epoch": epoch + 1, "run": str(run)}, out / "weights.pt")
            checkpoint(epoch + 1, False)
            last_save = time.time()
        if main:
            _write_log(out / "log.jsonl", history)
    if dist is not None:
        # the other ranks are done: rank 0 alone recalibrates and writes (no collective below)
        dist.barrier()
        if not main:
            return {"out": str(out), "epochs": cfg.epochs, "instances": len(bank), "rank": dist.rank}
    if cfg.bn_recalibrate > 0 and cfg.epochs > 0 and not recalibrated:
        recalibrate_batchnorm(net, bank, aug, cfg.mask_input, dev, passes=cfg.bn_recalibrate, seed=cfg.seed,
                              novel=novel, views_per_photo=cfg.novel_batch / cfg.batch_size)
        final = {"epoch": cfg.epochs, "bn_recalibrated": True}
        if val_bank is not None:
            final["val"] = _evaluate_split(net, val_bank, col.cameras, dev, cfg.mask_input > 0)
        history.append(final)
        log.info("after BatchNorm recalibration: %s", json.dumps(final))
        _atomic_save({"net_config": net_cfg.to_json(), "train_config": cfg.to_json(), "state_dict": net.state_dict(),
                      "epoch": cfg.epochs, "run": str(run)}, out / "weights.pt")
        checkpoint(cfg.epochs, True)
    _write_log(out / "log.jsonl", history)
    if not (out / "weights.pt").is_file():  # zero epochs asked: still leave loadable (untrained) weights
        _atomic_save({"net_config": net_cfg.to_json(), "train_config": cfg.to_json(), "state_dict": net.state_dict(),
                      "epoch": 0, "run": str(run)}, out / "weights.pt")
    summary = {"out": str(out), "epochs": cfg.epochs, "instances": len(bank), "seconds": round(time.time() - t_start, 1),
               "last": history[-1] if history else None}
    atomic.write_json(out / "summary.json", finite_json(summary), indent=2)
    return summary


def load_amortized_weights(path: str | Path, device="cpu") -> tuple[AmortizedNet, dict]:
    """The trained network of ``weights.pt`` (in eval mode) and the file's metadata.

    Raises:
        ValueError naming the file when it is missing or not an amortised-network file.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no amortised weights (train them with scripts/amortize.py RUN)")
    try:
        d = torch.load(path, map_location=device, weights_only=False)
        net = AmortizedNet(dataclasses.replace(NetConfig.from_json(d["net_config"]), weights=None))
        net.load_state_dict(d["state_dict"])
    except Exception as e:  # torch and pickle raise a zoo of types for a corrupt, truncated or foreign file
        raise ValueError(f"{path}: not an amortised-network weights file ({type(e).__name__}: {e})") from None
    return net.to(device).eval(), d
