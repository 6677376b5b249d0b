"""Per-render losses and shape regularisers (docs/conventions.md#losses), as small pure functions over batched tensors.

Every per-render loss returns one value per render, so the camera-multiplex can weight, rank and prune
hypotheses with them. Images are RGB in [0, 1]; masks are soft in [0, 1]; ``dt`` is the one-sided distance
transform of the mask, 0 inside the object.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = [
    "mask_loss",
    "balanced_mask_weight",
    "pixel_l1_loss",
    "ssim_loss",
    "box_filter",
    "laplacian_loss",
    "edge_stretch_loss",
    "deformation_loss",
    "soft_iou",
]


def mask_loss(alpha: torch.Tensor, mask: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """Silhouette loss ``mean_pixels( dt * A + (A - S)^2 )``, over all pixels (not the mask's area).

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


def balanced_mask_weight(mask: float, pixel: float, balance: float, w_mask: float) -> float:
    """The mask term's weight in proportion to the pixel term's residual over its own (``FitConfig.mask_balance``).

    Weighting each term by the inverse of its residual trusts a silhouette the shape model explains poorly
    (a collection outside the morphable family) less than the texture, and one it explains well more.

    Args:
        mask, pixel: the collection's mean mask and pixel losses (of the winners, the previous round's).
        balance: the factor on ``pixel / mask``; w_mask: the configured weight, the result's ceiling
            (and a twentieth of it the floor, so a near-zero pixel loss cannot switch the silhouettes off).
    Returns:
        the weight.
    """
    ratio = pixel / max(mask, 1e-12)
    return float(min(w_mask, max(w_mask / 20.0, balance * ratio)))


def pixel_l1_loss(rgb: torch.Tensor, image: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked L1 colour loss, both images masked by the *target* mask (as the reference's), per mask pixel.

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


def box_filter(x: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over a ``window x window`` box around each pixel, windows clipped at the border.

    Args:
        x: (N, C, H, W)
    Returns:
        (N, C, H, W)
    """
    r = window // 2

    def along(v: torch.Tensor, dim: int) -> torch.Tensor:
        n = v.shape[dim]
        c = v.cumsum(dim)
        last = c.narrow(dim, n - 1, 1)
        # window sum at i = c[min(i + r, n - 1)] - c[i - r - 1] (0 before the start)
        ahead = torch.cat([c.narrow(dim, r, n - r)] + [last] * r, dim) if r < n else last.expand_as(c)
        zeros = torch.zeros_like(c.narrow(dim, 0, min(r + 1, n)))
        behind = torch.cat((zeros, c.narrow(dim, 0, n - r - 1)), dim) if r + 1 < n else zeros.narrow(dim, 0, n)
        idx = torch.arange(n, device=v.device, dtype=v.dtype)
        count = ((idx + r).clamp(max=n - 1) - (idx - r).clamp(min=0) + 1).view((-1, 1) if dim == 2 else (-1,))
        return (ahead - behind) / count

    return along(along(x, 2), 3)


def box_filter_reference(x: torch.Tensor, window: int) -> torch.Tensor:
    """:func:`box_filter` by average pooling (O(window^2) per pixel), for tests."""
    return F.avg_pool2d(x, window, stride=1, padding=window // 2, count_include_pad=False)


def ssim_loss(rgb: torch.Tensor, image: torch.Tensor, mask: torch.Tensor, window: int = 7) -> torch.Tensor:
    """Structural term ``1 - SSIM`` of the masked images, averaged over the mask (Wang et al. 2004).

    Replaces the reference's ImageNet AlexNet distance, which cannot be downloaded here:
    SSIM compares local means, contrasts and correlations, so it rewards texture structure aligned with the
    image rather than mean colour alone. It is computed on luminance (Rec. 601 weights), since colour is already
    in the L1 term, with a square ``window`` (the box-window variant of SSIM): through cumulative sums a box filter
    costs the same for any window, many times less than a Gaussian depthwise convolution and its backward.

    Args:
        rgb: (..., H, W, 3), image: (..., H, W, 3), mask: (..., H, W)
    Returns:
        (...) per-render loss in [0, 2].
    """
    lead = rgb.shape[:-3]
    H, W = rgb.shape[-3:-1]
    luma = rgb.new_tensor([0.299, 0.587, 0.114])
    a = ((rgb @ luma) * mask).reshape(-1, 1, H, W)
    target = (image @ luma) * mask          # one per target, however many renders (hypotheses) share it

    blur = lambda x: box_filter(x, window)  # noqa: E731

    def per_render(x: torch.Tensor) -> torch.Tensor:
        """A target's statistic, filtered once, repeated for every render compared with it."""
        return blur(x.reshape(-1, 1, H, W)).reshape(x.shape).expand(rgb.shape[:-1]).reshape(-1, 1, H, W)

    b = target.expand(rgb.shape[:-1]).reshape(-1, 1, H, W)
    mu_a, mu_b = blur(a), per_render(target)
    var_a = blur(a * a) - mu_a ** 2
    var_b = per_render(target * target) - mu_b ** 2
    cov = blur(a * b) - mu_a * mu_b
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    ssim = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))
    mm = mask.expand(rgb.shape[:-1]).reshape(-1, 1, H, W)
    per = ((1.0 - ssim) * mm).sum(dim=(1, 2, 3)) / mm.sum(dim=(1, 2, 3)).clamp_min(1.0)
    return per.reshape(lead)


def laplacian_loss(L: torch.Tensor, verts: torch.Tensor) -> torch.Tensor:
    """Mean per-vertex norm of ``L @ V`` (unsquared, as the reference, so a few sharp features are cheap).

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


def edge_stretch_loss(verts: torch.Tensor, edges: torch.Tensor, rest_lengths: torch.Tensor,
                      threshold: float) -> torch.Tensor:
    """Mean over edges of ``relu(l / l0 - threshold)^2``: nothing for edges up to ``threshold`` times their rest
    length, and a steeply growing price beyond, where a mesh grows a spike (a few vertices drawn far out to
    cover a thin part of an outline) rather than deforming.

    Args:
        verts: (N, V, 3); edges: (E, 2) long; rest_lengths: (E,) > 0; threshold: the free stretch factor.
    Returns:
        () scalar (mean over instances and edges).
    """
    d = verts[:, edges[:, 0]] - verts[:, edges[:, 1]]
    ratio = (d.pow(2).sum(-1) + 1e-12).sqrt() / rest_lengths
    return torch.relu(ratio - threshold).pow(2).mean()


def deformation_loss(delta: torch.Tensor) -> torch.Tensor:
    """Mean per-vertex norm of a deformation (unsquared, as the reference).

    Args:
        delta: (N, V, 3)
    Returns:
        () scalar.
    """
    return (delta.pow(2).sum(-1) + 1e-12).sqrt().mean()


def soft_iou(alpha: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Soft IoU ``sum(S A) / sum(S + A - S A)`` per render (docs/conventions.md#metrics).

    Args:
        alpha: (..., H, W), mask: (..., H, W)
    Returns:
        (...)
    """
    inter = (alpha * mask).sum(dim=(-2, -1))
    union = (alpha + mask - alpha * mask).sum(dim=(-2, -1))
    return inter / union.clamp_min(1e-8)
