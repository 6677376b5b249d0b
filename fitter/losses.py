"""Per-render losses and shape regularisers (SPEC 4.1-4.5), as small pure functions over batched tensors.

Every per-render loss returns one value per render, so the camera-multiplex can weight, rank and prune
hypotheses with them. Images are RGB in [0, 1]; masks are soft in [0, 1]; ``dt`` is the one-sided distance
transform of the mask (SPEC 4.1), 0 inside the object.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = [
    "mask_loss",
    "pixel_l1_loss",
    "ssim_loss",
    "laplacian_loss",
    "deformation_loss",
    "soft_iou",
]


def mask_loss(alpha: torch.Tensor, mask: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """Silhouette loss ``mean_pixels( dt * A + (A - S)^2 )`` (SPEC 4.1).

    The one-sided distance-transform term pulls mass that lies outside the mask back towards it even when
    the rendered silhouette does not overlap the mask at all.

    Args:
        alpha: (..., H, W) rendered soft silhouettes A.
        mask: (..., H, W) target masks S (broadcastable to alpha).
        dt: (..., H, W) distance transforms of the masks, in units of the image side.
    Returns:
        (...) one loss per render.
    """
    return (dt * alpha + (alpha - mask) ** 2).mean(dim=(-2, -1))


def pixel_l1_loss(rgb: torch.Tensor, image: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked L1 colour loss, both images masked by the *target* mask (SPEC 4.2), per mask pixel.

    Args:
        rgb: (..., H, W, 3) rendered colour.
        image: (..., H, W, 3) target image.
        mask: (..., H, W) target mask.
    Returns:
        (...) mean absolute colour error over the mask (0 where the mask is empty).
    """
    m = mask[..., None]
    err = ((rgb - image).abs() * m).sum(dim=(-3, -2, -1))
    return err / (3.0 * mask.sum(dim=(-2, -1))).clamp_min(1.0)


def _gaussian_window(size: int, sigma: float, dtype: torch.dtype, device) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    w = torch.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def ssim_loss(rgb: torch.Tensor, image: torch.Tensor, mask: torch.Tensor, window: int = 7,
              sigma: float = 1.5) -> torch.Tensor:
    """Structural term ``1 - SSIM`` of the masked images, averaged over the mask (Wang et al. 2004).

    Replaces the reference's ImageNet AlexNet distance, which cannot be downloaded here (SPEC 4.2):
    SSIM compares local means, contrasts and correlations, so it rewards texture structure aligned with the
    image rather than mean colour alone.

    Args:
        rgb: (..., H, W, 3), image: (..., H, W, 3), mask: (..., H, W)
    Returns:
        (...) per-render loss in [0, 2].
    """
    lead = rgb.shape[:-3]
    H, W = rgb.shape[-3:-1]
    m = mask[..., None]
    a = (rgb * m).reshape(-1, H, W, 3).permute(0, 3, 1, 2)
    b = (image * m).expand_as(rgb).reshape(-1, H, W, 3).permute(0, 3, 1, 2)
    g = _gaussian_window(window, sigma, rgb.dtype, rgb.device)
    C = a.shape[1]

    def blur(x: torch.Tensor) -> torch.Tensor:
        x = F.conv2d(x, g.view(1, 1, 1, -1).expand(C, 1, 1, window), padding=(0, window // 2), groups=C)
        return F.conv2d(x, g.view(1, 1, -1, 1).expand(C, 1, window, 1), padding=(window // 2, 0), groups=C)

    mu_a, mu_b = blur(a), blur(b)
    var_a = blur(a * a) - mu_a ** 2
    var_b = blur(b * b) - mu_b ** 2
    cov = blur(a * b) - mu_a * mu_b
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    ssim = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))
    mm = mask.expand(rgb.shape[:-1]).reshape(-1, 1, H, W)
    per = ((1.0 - ssim).mean(dim=1, keepdim=True) * mm).sum(dim=(1, 2, 3)) / mm.sum(dim=(1, 2, 3)).clamp_min(1.0)
    return per.reshape(lead)


def laplacian_loss(L: torch.Tensor, verts: torch.Tensor) -> torch.Tensor:
    """Mean per-vertex norm of ``L @ V`` (SPEC 4.3 / 4.4: unsquared, so a few sharp features are cheap).

    Args:
        L: (V, V) sparse or dense Laplacian.
        verts: (N, V, 3)
    Returns:
        () scalar.
    """
    N, V, _ = verts.shape
    flat = verts.permute(1, 0, 2).reshape(V, N * 3)
    LV = (torch.sparse.mm(L, flat) if L.is_sparse else L @ flat).reshape(V, N, 3)
    return (LV.pow(2).sum(-1) + 1e-12).sqrt().mean()


def deformation_loss(delta: torch.Tensor) -> torch.Tensor:
    """Mean per-vertex norm of a deformation (SPEC 4.5).

    Args:
        delta: (N, V, 3)
    Returns:
        () scalar.
    """
    return (delta.pow(2).sum(-1) + 1e-12).sqrt().mean()


def soft_iou(alpha: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Soft IoU ``sum(S A) / sum(S + A - S A)`` per render (SPEC 7).

    Args:
        alpha: (..., H, W), mask: (..., H, W)
    Returns:
        (...)
    """
    inter = (alpha * mask).sum(dim=(-2, -1))
    union = (alpha + mask - alpha * mask).sum(dim=(-2, -1))
    return inter / union.clamp_min(1e-8)
