"""Square crops, resizing and mask distance transforms (docs/conventions.md#crops), keeping each crop as an exact similarity.

Every instance is cropped to a square around its mask's bounding box and resized to the fitting resolution.
The crop is a :class:`deformable.cameras.CropTransform`, so a camera fitted in the crop converts exactly back
to the original image's pixels (the crop affine is carried instead of the reference's SfM anchor camera,
docs/conventions.md#crops). Unlike the reference, the crop window is not rounded to whole pixels: the warp
resamples at the exact window, so nothing is lost by rounding.

The benchmark protocol uses a tight crop (``padding = 0``); fitting uses ``padding = 0.05`` (the reference's
non-train setting; no jitter, which only serves network training).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage

from deformable.cameras import CropTransform, quat_to_matrix

from .collection import Collection, CollectionError, IMAGE_EXTENSIONS, mask_grey_fraction

log = logging.getLogger(__name__)

__all__ = [
    "mask_bbox",
    "square_window",
    "square_crop",
    "frame_camera",
    "crop_image",
    "crop_image_reference",
    "mask_distance_transform",
    "PreparedBatch",
    "prepare",
    "prepare_sample",
    "implausible",
    "outline_outliers",
]

# Plausibility of a mask (:func:`implausible`). Each limit flags files that are almost always wrong (an inverted
# mask, an all-white one, a photo saved as its mask, a stray pixel) and that would otherwise be fitted silently,
# with cameras tens of degrees off. --keep-implausible fits them anyway.
MIN_IMAGE_SIDE = 8            # pixels of the shorter image side
MIN_OBJECT_PIXELS = 16
MIN_OBJECT_FRACTION = 1 / 8   # of the fitting size: the object's longer box side below this is upsampled > 8x
MAX_COVERAGE = 0.95           # of the image
MAX_GREY_FRACTION = 0.2       # of a mask file's pixels (mask_grey_fraction)

# The warp supersamples by up to this factor before an exact box (area) reduction, so strong downscaling
# (a 2000-px photo to 128 px) averages every source pixel instead of aliasing.
_MAX_SUPERSAMPLE = 16
_MAX_WARP = 2048  # largest intermediate warp side (memory: 2048^2 x 3 float32 = 50 MB)


def mask_bbox(mask: np.ndarray) -> np.ndarray:
    """Tight box of a mask's object pixels in continuous pixel coordinates.

    Args:
        mask: (H, W), object where > 0.5.
    Returns:
        (4,) float64 (x1, y1, x2, y2): pixel edges, so a single object pixel at [i, j] gives (j, i, j+1, i+1).
    Raises:
        ValueError for an empty mask.
    """
    m = np.asarray(mask) > 0.5
    rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    if rows.size == 0:
        raise ValueError("mask is empty: no bounding box")
    return np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], dtype=np.float64)


def square_window(lo, hi, padding: float):
    """The square window the crops put around a box: centred on it, of side ``max(w, h) * (1 + 2 * padding)``.

    The one framing rule of masks (:func:`square_crop`) and of projected meshes (:func:`frame_camera`).

    Args:
        lo, hi: (..., 2) box corners (x1, y1) and (x2, y2), numpy arrays or torch tensors.
        padding: fraction of the box's longer side added on each side.
    Returns:
        centre (..., 2) and side (...), of the input's type.
    """
    w, h = (hi - lo)[..., 0], (hi - lo)[..., 1]
    longer = torch.maximum(w, h) if isinstance(w, torch.Tensor) else np.maximum(w, h)
    return 0.5 * (lo + hi), longer * (1.0 + 2.0 * padding)


def frame_camera(verts: torch.Tensor, q: torch.Tensor, padding: float) -> tuple[torch.Tensor, torch.Tensor]:
    """NDC scale and translation that frame projected meshes as :func:`square_crop` frames masks.

    Args:
        verts: (B, V, 3) object-frame shapes; q: (B, 4) rotations.
        padding: the crop padding (fraction of the box's longer side on each side).
    Returns:
        s (B,), t (B, 2): the box of ``(R X)_xy`` maps to the centred square of half-side ``1 / (1 + 2 padding)``.
    """
    R = quat_to_matrix(q).to(verts.dtype)
    xy = torch.einsum("bij,bvj->bvi", R, verts)[..., :2]
    centre, side = square_window(xy.amin(dim=1), xy.amax(dim=1), padding)
    s = 2.0 / side
    return s, -s[:, None] * centre


def square_crop(mask_bbox_or_mask: np.ndarray | Sequence[float], padding: float = 0.05, size: int = 128) -> CropTransform:
    """Square window centred on a box, of side ``max(w, h) * (1 + 2 * padding)``, as the reference's squared box.

    Args:
        mask_bbox_or_mask: an (H, W) mask, or a box (x1, y1, x2, y2) in continuous pixel coordinates.
        padding: fraction of the box's longer side added on each side (0 = tight, as the benchmark).
        size: output resolution in pixels.
    Returns:
        The :class:`CropTransform`; it may extend past the image (the outside is filled when cropping).
    """
    a = np.asarray(mask_bbox_or_mask)
    if a.ndim == 2:
        box = mask_bbox(a)
    elif a.shape == (4,):
        box = a.astype(np.float64)
    else:
        raise ValueError(f"expected an (H, W) mask or a (4,) box, got shape {a.shape}")
    x1, y1, x2, y2 = box
    w, h = x2 - x1, y2 - y1
    if not (np.all(np.isfinite(box)) and w >= 0 and h >= 0 and max(w, h) > 0):
        raise ValueError(f"degenerate box {box.tolist()}")
    if padding < 0 or size < 1:
        raise ValueError(f"need padding >= 0 and size >= 1, got {padding}, {size}")
    (cx, cy), side = square_window(box[:2], box[2:], padding)
    return CropTransform(x0=float(cx - side / 2), y0=float(cy - side / 2), side=float(side), size=int(size))


def _warp_matrix(crop: CropTransform, out_size: int) -> np.ndarray:
    """cv2 affine (index coordinates, pixel centres at integers) of the crop rendered at ``out_size`` pixels."""
    k = out_size / crop.side
    # continuous: c_out = k (c_in - x0); cv2 indices are continuous - 0.5 on both sides.
    return np.array(
        [[k, 0.0, k * (0.5 - crop.x0) - 0.5], [0.0, k, k * (0.5 - crop.y0) - 0.5]], dtype=np.float64
    )


def crop_image(image: np.ndarray, crop: CropTransform, fill: float) -> np.ndarray:
    """Resample the crop window of an image at ``crop.size`` pixels: the exact similarity, bilinear.

    When the window shrinks (``crop.zoom < 1``), the warp runs at an integer multiple ``m`` of the size, about one
    sample per source pixel, and is then box-averaged over m x m blocks (an exact area reduction, still the same
    similarity), so soft mask borders are area coverages instead of aliased samples.

    Args:
        image: (H, W) or (H, W, C) float array (images: RGB in [0, 1]; masks: {0, 1}).
        crop: the window.
        fill: value outside the image (1 = white for photos, 0 for masks).
    Returns:
        (size, size) or (size, size, C) float32.
    """
    img = np.ascontiguousarray(image, dtype=np.float32)
    if img.ndim not in (2, 3):
        raise ValueError(f"expected (H, W) or (H, W, C), got {img.shape}")
    if img.ndim == 3 and img.shape[2] > 4:  # cv2 warps at most 4 channels at once
        return np.stack([crop_image(img[:, :, c], crop, fill) for c in range(img.shape[2])], axis=-1)
    S = crop.size
    # warp at about one sample per source pixel, then box-average m x m blocks
    m = 1 if crop.zoom >= 1.0 else max(1, min(math.ceil(1.0 / crop.zoom), _MAX_SUPERSAMPLE, _MAX_WARP // S))
    big = S * m
    out = cv2.warpAffine(
        img, _warp_matrix(crop, big), (big, big), flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT, borderValue=(fill,) * 4,
    )
    if img.ndim == 3 and out.ndim == 2:
        out = out[:, :, None]
    if m > 1:
        out = out.reshape(S, m, S, m, *out.shape[2:]).mean(axis=(1, 3))
    return np.ascontiguousarray(out, dtype=np.float32)


def crop_image_reference(image: np.ndarray, crop: CropTransform, fill: float) -> np.ndarray:
    """Slow reference of :func:`crop_image` without supersampling: bilinear at each crop pixel centre.

    Args / Returns: as :func:`crop_image`.
    """
    img = np.asarray(image, dtype=np.float64)
    squeeze = img.ndim == 2
    if squeeze:
        img = img[:, :, None]
    H, W, C = img.shape
    S = crop.size
    centres = np.arange(S) + 0.5
    gx, gy = np.meshgrid(centres, centres)
    orig = crop.to_original(np.stack((gx, gy), -1))  # (S, S, 2) continuous
    fx, fy = orig[..., 0] - 0.5, orig[..., 1] - 0.5  # index coordinates
    x0, y0 = np.floor(fx).astype(int), np.floor(fy).astype(int)
    ax, ay = fx - x0, fy - y0
    out = np.zeros((S, S, C))
    for dy, wy in ((0, 1 - ay), (1, ay)):
        for dx, wx in ((0, 1 - ax), (1, ax)):
            xi, yi = x0 + dx, y0 + dy
            inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
            val = np.where(inside[..., None], img[np.clip(yi, 0, H - 1), np.clip(xi, 0, W - 1)], fill)
            out += (wx * wy)[..., None] * val
    out = out.astype(np.float32)
    return out[..., 0] if squeeze else out


def mask_distance_transform(mask: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """One-sided distance to the object for the silhouette loss (docs/conventions.md#losses).

    Every pixel outside the object (mask < threshold) gets its Euclidean distance, in pixels, to the nearest
    object pixel, divided by max(H, W); object pixels get 0. ``threshold=1.0`` is the reference's EDT(1 - S),
    which also counts the soft border as outside.

    Args:
        mask: (H, W) or (N, H, W) soft mask in [0, 1], numpy or torch.
        threshold: object where mask >= threshold.
    Returns:
        Same shape, float32 (numpy in, numpy out; torch in, torch out on the same device).
    Raises:
        ValueError for a mask with no object pixel (the distance is undefined).
    """
    if isinstance(mask, torch.Tensor):
        out = mask_distance_transform(mask.detach().cpu().numpy(), threshold)
        return torch.from_numpy(out).to(mask.device)
    m = np.asarray(mask)
    if m.ndim == 3:
        return np.stack([mask_distance_transform(x, threshold) for x in m]) if len(m) else m.astype(np.float32)
    if m.ndim != 2:
        raise ValueError(f"expected (H, W) or (N, H, W), got {m.shape}")
    outside = m < threshold
    if outside.all():
        raise ValueError("mask has no object pixel: distance transform undefined")
    return (ndimage.distance_transform_edt(outside) / max(m.shape)).astype(np.float32)


@dataclass
class PreparedBatch:
    """Cropped, resized instances ready for fitting.

    Attributes:
        ids: N instance ids.
        images: (N, 3, S, S) float32 RGB in [0, 1], white outside the original image.
        masks: (N, S, S) float32 soft masks in [0, 1] (resampled, never binarised, as the reference).
        dts: (N, S, S) float32 :func:`mask_distance_transform` of the masks.
        crops: N :class:`CropTransform` mapping original pixels to these S x S crops.
    """

    ids: list[str]
    images: torch.Tensor
    masks: torch.Tensor
    dts: torch.Tensor
    crops: list[CropTransform]

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def size(self) -> int:
        """S, the crop resolution."""
        return int(self.masks.shape[-1])

    def at_size(self, size: int) -> "PreparedBatch":
        """The same crops at another resolution (coarse-to-fine fitting).

        Downsampling averages areas (exact box filter for integer factors, antialiased bilinear otherwise);
        upsampling is bilinear. The windows stay the same, so only ``crop.size`` changes, and the distance
        transforms are recomputed from the resampled masks.
        """
        if size == self.size:
            return self
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size}")
        if len(self.ids) == 0:
            empty = self.masks.new_zeros((0, size, size))
            return PreparedBatch([], self.images.new_zeros((0, 3, size, size)), empty, empty.clone(), [])
        S = self.size
        if size < S and S % size == 0:
            resize = lambda x: F.avg_pool2d(x, S // size)  # noqa: E731
        else:
            resize = lambda x: F.interpolate(  # noqa: E731
                x, size=(size, size), mode="bilinear", align_corners=False, antialias=size < S
            )
        images = resize(self.images).clamp(0.0, 1.0)
        masks = resize(self.masks[:, None])[:, 0].clamp(0.0, 1.0)
        # an object thinner than a pixel at the new size may have no pixel >= 0.5: use its densest pixels
        m_np = masks.detach().cpu().numpy()
        dts = np.stack([mask_distance_transform(m, threshold=min(0.5, float(m.max()))) for m in m_np])
        return PreparedBatch(
            ids=list(self.ids), images=images, masks=masks, dts=torch.from_numpy(dts).to(masks.device),
            crops=[replace(c, size=int(size)) for c in self.crops],
        )

    def select(self, idx) -> "PreparedBatch":
        """A sub-batch by integer indices, a slice, or a boolean mask (list, numpy or torch)."""
        if isinstance(idx, slice):
            sel = list(range(len(self.ids)))[idx]
        else:
            t = torch.as_tensor(np.asarray(idx.cpu() if isinstance(idx, torch.Tensor) else idx))
            if t.dtype == torch.bool:
                if t.numel() != len(self.ids):
                    raise IndexError(f"boolean selector of length {t.numel()} for a batch of {len(self.ids)}")
                t = torch.nonzero(t).flatten()
            sel = [int(i) for i in t.reshape(-1)]
        index = torch.as_tensor(sel, dtype=torch.long, device=self.images.device)
        return PreparedBatch(
            ids=[self.ids[i] for i in sel], images=self.images.index_select(0, index),
            masks=self.masks.index_select(0, index), dts=self.dts.index_select(0, index),
            crops=[self.crops[i] for i in sel],
        )

    def to(self, device) -> "PreparedBatch":
        """The batch with its tensors on ``device``."""
        return PreparedBatch(
            ids=list(self.ids), images=self.images.to(device), masks=self.masks.to(device),
            dts=self.dts.to(device), crops=list(self.crops),
        )


def prepare_sample(image: np.ndarray, mask: np.ndarray, size: int = 128, padding: float = 0.05):
    """Crop one decoded instance.

    Args:
        image: (H, W, 3) float RGB in [0, 1].
        mask: (H, W) in {0, 1}.
    Returns:
        (image (S, S, 3), mask (S, S), dt (S, S), crop) as float32 numpy arrays and the CropTransform.
    """
    crop = square_crop(mask, padding=padding, size=size)
    img = np.clip(crop_image(image, crop, fill=1.0), 0.0, 1.0)
    msk = np.clip(crop_image(mask, crop, fill=0.0), 0.0, 1.0)
    return img, msk, mask_distance_transform(msk), crop


def implausible(mask: np.ndarray, size: int, grey_fraction: float = 0.0) -> str | None:
    """Why a decoded (H, W) mask is implausible for fitting at ``size`` px, or None.

    Args:
        mask: (H, W), object where > 0.5.
        grey_fraction: the mask file's :func:`fitter.inputs.collection.mask_grey_fraction` (0 when not a file).
    """
    m = np.asarray(mask) > 0.5
    H, W = m.shape
    n = int(m.sum())
    cover = n / max(m.size, 1)
    if grey_fraction > MAX_GREY_FRACTION:
        return (f"{grey_fraction:.0%} of the mask's pixels are grey: it looks like a photo, not a mask "
                "(is the photo saved as its own mask?)")
    if min(H, W) < MIN_IMAGE_SIDE:
        return f"image is {W}x{H} pixels, too small to fit"
    if n < MIN_OBJECT_PIXELS:
        return f"mask has only {n} object pixels"
    border = (m[0].any(), m[-1].any(), m[:, 0].any(), m[:, -1].any())
    if all(border):
        bg = ~m
        if bg.any() and not (bg[0].any() or bg[-1].any() or bg[:, 0].any() or bg[:, -1].any()):
            return (f"mask looks inverted: the object ({cover:.0%} of the image) surrounds an enclosed "
                    "background region")
        if cover > MAX_COVERAGE:
            return f"mask covers {cover:.0%} of the image (an all-object or inverted mask?)"
        return (f"the object touches all four image borders ({cover:.0%} of the image): a truncated object or "
                "an inverted mask")
    if cover > MAX_COVERAGE:
        return f"mask covers {cover:.0%} of the image (an all-object or inverted mask?)"
    box = mask_bbox(m)
    side = float(max(box[2] - box[0], box[3] - box[1]))
    if side < MIN_OBJECT_FRACTION * size:
        return (f"the object is {side:.0f} px across, too small to fit at {size} px "
                f"(it would be magnified {size / side:.0f} times)")
    return None


def outline_outliers(masks: torch.Tensor, min_instances: int = 8, spread: float = 5.0,
                     max_dice: float = 0.7) -> list[tuple[int, float]]:
    """Masks whose outline is unlike every other outline of the collection (a mask of the wrong object, a blob).

    Each mask is resampled in its moment frame (centroid, sqrt of the area: :func:`fitter.multiplex.
    moment_frame_samples`) and compared by dice with every other, the other turned by up to +-60 degrees.
    Other views of the same category leave some neighbour alike; a mask whose best match lies more than
    ``spread`` robust deviations (MAD) below the collection's median best match, and below ``max_dice`` (unusual
    views of a small collection stay above it), is an outlier.

    Args:
        masks: (N, S, S) prepared masks in [0, 1].
    Returns:
        (row, best dice) of each outlier, worst first; none for fewer than ``min_instances`` masks.
    """

    n = masks.shape[0]
    if n < min_instances:
        return []
    m = masks.double()
    area, cen = image_moments(m)
    phi = torch.deg2rad(torch.arange(-60.0, 61.0, 15.0, dtype=torch.float64))
    c, s_ = torch.cos(phi), torch.sin(phi)
    rot = torch.stack((torch.stack((c, -s_), -1), torch.stack((s_, c), -1)), -2)       # (R, 2, 2)
    R = rot.shape[0]
    base = moment_frame_samples(m, cen, area.sqrt(), None, 24, 1.6).reshape(n, -1)
    turned = moment_frame_samples(m.repeat_interleave(R, 0), cen.repeat_interleave(R, 0),
                                  area.sqrt().repeat_interleave(R, 0), rot.repeat(n, 1, 1), 24, 1.6).reshape(n * R, -1)
    dice = 2 * (base @ turned.T) / ((base * base).sum(1, keepdim=True) + (turned * turned).sum(1)[None])
    dice = dice.reshape(n, n, R).amax(-1)
    dice.fill_diagonal_(-1.0)
    best = dice.amax(1)
    med = best.median()
    mad = (best - med).abs().median().clamp_min(0.01)
    out = [(int(i), float(best[i])) for i in torch.nonzero((best < med - spread * mad) & (best < max_dice)).flatten()]
    return sorted(out, key=lambda x: x[1])


def prepare(
    collection: Collection,
    ids: list[str],
    size: int = 128,
    padding: float = 0.05,
    progress: bool = True,
    plausibility: str = "off",
) -> tuple[PreparedBatch, list[tuple[str, str]]]:
    """Decode, crop and resize instances of a collection.

    Args:
        collection: the :class:`Collection`.
        ids: which instances (e.g. ``collection.subset("train")``).
        size: crop resolution S.
        padding: crop padding (0.05 for fitting, 0 for the benchmark's tight crop).
        progress: show a tqdm bar.
        plausibility: "off", "skip" (an :func:`implausible` mask is a skip) or "warn" (it is only logged).
    Returns:
        (batch, skipped): the batch of every instance that decoded, and (id, reason) for the ones that did not
        (bad data only found when decoding, e.g. a corrupt file in a lazily validated collection, and with
        ``plausibility="skip"`` implausible masks).
    Raises:
        CollectionError if none of the instances could be prepared.
    """
    from tqdm.auto import tqdm

    if plausibility not in ("off", "skip", "warn"):
        raise ValueError(f"plausibility must be 'off', 'skip' or 'warn', got {plausibility!r}")
    ids = list(ids)
    if not ids:
        raise CollectionError(f"{collection.root}: no instances to prepare (the split is empty or none of its ids "
                              "is usable)")
    imgs, msks, dts, crops, good, skipped = [], [], [], [], [], []
    for i in tqdm(ids, desc="preparing", unit="img", disable=not progress):
        try:
            s = collection.load(i)
            if plausibility != "off":
                mpath = collection.mask_paths.get(i)
                is_file = mpath is not None and Path(mpath).suffix.lower() in IMAGE_EXTENSIONS
                why = implausible(s.mask, size, mask_grey_fraction(mpath) if is_file else 0.0)
                if why is not None:
                    where = mpath if is_file else i
                    if plausibility == "skip":
                        raise CollectionError(f"{where}: implausible mask of '{i}': {why} "
                                              "(--keep-implausible fits it anyway)")
                    log.warning("%s: implausible mask of '%s' kept (--keep-implausible): %s", where, i, why)
            img, msk, dt, crop = prepare_sample(s.image, s.mask, size=size, padding=padding)
            if not msk.max() >= 0.5:  # a mask of a few pixels that vanishes at this resolution
                raise CollectionError(f"{collection.mask_paths.get(i, i)}: object of '{i}' vanishes at {size} px")
        except (CollectionError, ValueError) as e:
            skipped.append((i, str(e)))
            continue
        imgs.append(img)
        msks.append(msk)
        dts.append(dt)
        crops.append(crop)
        good.append(i)
    if not good:
        first = f": {skipped[0][1]}" if skipped else ""
        raise CollectionError(f"{collection.root}: none of {len(ids)} instances could be prepared{first}")
    batch = PreparedBatch(
        ids=good,
        images=torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).contiguous(),
        masks=torch.from_numpy(np.stack(msks)),
        dts=torch.from_numpy(np.stack(dts)),
        crops=crops,
    )
    return batch, skipped


# ----------------------------------------------------------------------------------------------------------------
# Moments of soft images (masks and silhouettes)
# ----------------------------------------------------------------------------------------------------------------
def image_moments(img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Area (N,) in NDC^2 and centroid (N, 2) in NDC of (N, S, S) soft images."""
    S = img.shape[-1]
    c = (2 * torch.arange(S, dtype=img.dtype, device=img.device) + 1 - S) / S
    m0 = img.sum(dim=(-2, -1))
    cx = (img.sum(dim=-2) * c).sum(-1) / m0.clamp_min(1e-8)
    cy = (img.sum(dim=-1) * c).sum(-1) / m0.clamp_min(1e-8)
    return m0 * (2.0 / S) ** 2, torch.stack((cx, cy), dim=-1)


def moment_frame_samples(img: torch.Tensor, centre: torch.Tensor, radius: torch.Tensor, rot: torch.Tensor | None,
                        grid: int, reach: float) -> torch.Tensor:
    """Soft images resampled in their own moment frame: centred on the centroid, in units of sqrt(area).

    Args:
        img: (B, S, S); centre: (B, 2) NDC centroids; radius: (B,) sqrt of the areas (NDC);
        rot: (B, 2, 2) in-plane rotations applied to the sampling offsets, or None; grid: G; reach: half-width
        of the sampled window in units of sqrt(area).
    Returns:
        (B, G, G)
    """
    u = torch.linspace(-reach, reach, grid, dtype=img.dtype, device=img.device)
    uy, ux = torch.meshgrid(u, u, indexing="ij")
    off = torch.stack((ux, uy), -1).reshape(1, -1, 2)                       # (1, G*G, 2)
    if rot is not None:
        off = off @ rot.transpose(1, 2)
    pts = centre[:, None, :] + radius[:, None, None] * off                  # (B, G*G, 2) NDC = grid_sample coords
    # align_corners=False puts pixel centres at (2j + 1 - S) / S, the rasteriser's NDC
    out = torch.nn.functional.grid_sample(img[:, None], pts[:, None], mode="bilinear", padding_mode="zeros",
                                          align_corners=False)
    return out.reshape(img.shape[0], grid, grid)
