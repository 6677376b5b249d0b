"""Distillation losses of f and g (docs/conventions.md#networks), one value per sample so they can be weighted and logged.

The render losses (mask and pixel, through the soft rasteriser) reuse :mod:`fitter.losses`.
"""
from __future__ import annotations

import torch

from deformable.cameras import NDCCameras

__all__ = ["quaternion_loss", "camera_loss", "coefficient_loss", "vertex_loss", "uv_loss"]


def quaternion_loss(q: torch.Tensor, q_target: torch.Tensor) -> torch.Tensor:
    """``1 - |q . q*|``: 0 iff the two unit quaternions are the same rotation, and sign invariant.

    Args:
        q: (..., 4) predicted quaternions (normalised here).
        q_target: (..., 4) target quaternions (normalised here).
    Returns:
        (...) in [0, 1]; equals ``1 - cos(theta / 2)`` for a relative rotation of angle theta.
    """
    qn = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    tn = q_target / q_target.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return 1.0 - (qn * tn).sum(-1).abs()


def camera_loss(pred: NDCCameras, target: NDCCameras) -> torch.Tensor:
    """The camera loss of g (docs/conventions.md#networks): quaternion loss plus the mean squared error of (s, t_x, t_y).

    Args:
        pred: (B,) predicted NDC cameras; target: (B,) their targets.
    Returns:
        (B,) per-sample loss.
    """
    st = torch.cat((pred.s[:, None], pred.t), dim=1)
    st_target = torch.cat((target.s[:, None], target.t), dim=1)
    return quaternion_loss(pred.q, target.q) + (st - st_target).pow(2).mean(dim=1)


def coefficient_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the last dimension.

    Args:
        pred, target: (B, M). M may be 0 (no basis mode grown yet): the loss is then 0.
    Returns:
        (B,)
    """
    if pred.shape[-1] == 0:
        return pred.new_zeros(pred.shape[:-1])
    return (pred - target).pow(2).mean(dim=-1)


def vertex_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared distance between corresponding vertices.

    Args:
        pred, target: (B, V, 3).
    Returns:
        (B,)
    """
    return (pred - target).pow(2).sum(-1).mean(-1)


def uv_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute colour difference of UV images.

    Args:
        pred, target: (B, 3, H, W) in [0, 1].
    Returns:
        (B,)
    """
    return (pred - target).abs().mean(dim=(1, 2, 3))
