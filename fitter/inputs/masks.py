"""Object masks from photos, for users who have images but no masks.

Two extractors:

* :func:`white_background_mask`: product photos on a white background (the paper's shoes). Threshold the
  distance from white, clean up with a small opening and closing, fill holes (a shoe's opening, a bag's
  handle) and keep the largest connected component.
* :func:`grabcut_mask`: anything else, with OpenCV's GrabCut seeded by a box around the object (by default a
  central box leaving a margin of background on every side).

Both take the image as (H, W, 3) RGB, float in [0, 1] or uint8, and return an (H, W) bool mask.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np
from scipy import ndimage

__all__ = [
    "white_background_mask",
    "grabcut_mask",
    "default_box",
    "largest_component",
    "fill_holes",
    "binary_iou",
]


def _as_float_rgb(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {img.shape}")
    img = img[:, :, :3]
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 65535.0
    return np.clip(img.astype(np.float32), 0.0, 1.0)


def _disk(radius: int) -> np.ndarray:
    r = int(radius)
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    return (x * x + y * y) <= r * r + r  # the "rounder" digital disk (a 3x3 cross plus corners at r = 1)


def largest_component(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (H, W) bool: the largest 8-connected component (all False stays all False)."""
    lab, n = ndimage.label(mask, structure=np.ones((3, 3), bool))
    if n <= 1:
        return lab > 0
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == int(sizes.argmax())


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (H, W) bool with every background region not connected to the border filled."""
    return ndimage.binary_fill_holes(mask)


def binary_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H, W) masks (object where > 0.5); 1.0 when both are empty."""
    a, b = np.asarray(a) > 0.5, np.asarray(b) > 0.5
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def white_background_mask(
    image: np.ndarray,
    threshold: float = 0.08,
    open_radius: int = 1,
    close_radius: int = 2,
    blur_sigma: float = 0.0,
) -> np.ndarray:
    """Object mask of a photo on a white background.

    A pixel is object when its distance from white, ``1 - min(r, g, b)``, exceeds ``threshold``: dark and
    saturated colours both qualify, near-white highlights inside the object are recovered by hole filling.

    Args:
        image: (H, W, 3) RGB, float in [0, 1] or uint8.
        threshold: distance from white above which a pixel is object (0.08 = about 20 grey levels, above
            JPEG noise on a white background).
        open_radius: radius of the opening that removes specks and halo noise (0 disables).
        close_radius: radius of the closing that bridges thin gaps in the outline (0 disables).
        blur_sigma: Gaussian pre-smoothing in pixels against JPEG noise (0, the default, keeps thin parts such
            as heels and laces at full contrast).
    Returns:
        (H, W) bool: the largest component, holes filled.
    """
    img = _as_float_rgb(image)
    dist = 1.0 - img.min(axis=2)
    if blur_sigma > 0:
        dist = ndimage.gaussian_filter(dist, blur_sigma)
    fg = dist > threshold
    if open_radius > 0:
        fg = ndimage.binary_opening(fg, structure=_disk(open_radius))
    if close_radius > 0:
        # pad so that closing does not glue the object to the image border
        r = int(close_radius)
        fg = ndimage.binary_closing(np.pad(fg, r), structure=_disk(r))[r:-r, r:-r]
    fg = fill_holes(fg)
    return largest_component(fg)


def default_box(height: int, width: int, margin: float = 0.05) -> tuple[int, int, int, int]:
    """The central GrabCut box (x1, y1, x2, y2), leaving ``margin`` of each side as sure background."""
    mx, my = max(1, round(margin * width)), max(1, round(margin * height))
    return mx, my, width - mx, height - my


def grabcut_mask(
    image: np.ndarray,
    box: Sequence[int] | None = None,
    iters: int = 5,
    margin: float = 0.05,
    cleanup: bool = True,
    seed: int = 0,
) -> np.ndarray:
    """Object mask by GrabCut, everything outside ``box`` being background.

    Args:
        image: (H, W, 3) RGB, float in [0, 1] or uint8.
        box: (x1, y1, x2, y2) in pixels (x2, y2 exclusive) around the object; default :func:`default_box`.
        iters: GrabCut iterations.
        margin: margin of the default box.
        cleanup: keep the largest component and fill its holes.
        seed: seed of OpenCV's RNG (GrabCut's GMM initialisation), for reproducible masks.
    Returns:
        (H, W) bool.
    Raises:
        ValueError if the box is empty, outside the image, or leaves no background.
    """
    img = _as_float_rgb(image)
    H, W = img.shape[:2]
    x1, y1, x2, y2 = (int(round(v)) for v in (box if box is not None else default_box(H, W, margin)))
    x1, y1, x2, y2 = max(0, x1), max(0, y1), min(W, x2), min(H, y2)
    if x2 - x1 < 2 or y2 - y1 < 2:
        raise ValueError(f"GrabCut box {box} is empty inside the {W}x{H} image")
    if x1 == 0 and y1 == 0 and x2 == W and y2 == H:
        raise ValueError("GrabCut box covers the whole image: no background to learn from; give a smaller --box")
    bgr = np.ascontiguousarray((img[:, :, ::-1] * 255.0 + 0.5).astype(np.uint8))
    gc = np.zeros((H, W), np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(int(seed))
    cv2.grabCut(bgr, gc, (x1, y1, x2 - x1, y2 - y1), bgd, fgd, int(iters), cv2.GC_INIT_WITH_RECT)
    fg = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    if cleanup:
        fg = largest_component(fill_holes(fg))
    return fg
