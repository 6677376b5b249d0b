"""Adam over per-instance state, advanced only for the rows (instances) of the current mini-batch.

A standard optimiser over an ``(N, ...)`` tensor would move every instance at every step through its
momentum; here an instance's moments and step count advance only when the instance is in the mini-batch
(the reference's "NonZeroGradOnly" Adam, docs/conventions.md#camera-offsets), so the result does not depend on
batch order artefacts and the state shards over instances.
"""
from __future__ import annotations

import torch

__all__ = ["RowAdam"]


class RowAdam:
    """Adam for one ``(N, ...)`` tensor with per-row step counts.

    Args:
        shape: shape of the optimised tensor, rows first.
        lr: learning rate.
    """

    def __init__(self, shape: tuple[int, ...], lr: float, betas=(0.9, 0.999), eps: float = 1e-8,
                 dtype=torch.float32, device=None):
        self.lr = lr
        self.betas = betas
        self.eps = eps
        self.m = torch.zeros(shape, dtype=dtype, device=device)
        self.v = torch.zeros(shape, dtype=dtype, device=device)
        self.steps = torch.zeros(shape[0], dtype=torch.long, device=device)

    @torch.no_grad()
    def update(self, rows: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
        """The Adam step for the given rows (to be *added* to the parameters).

        Args:
            rows: (B,) long row indices.
            grad: (B, ...) gradients of those rows.
        Returns:
            (B, ...) the update ``-lr * m_hat / (sqrt(v_hat) + eps)``.
        """
        b1, b2 = self.betas
        grad = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
        m = self.m[rows] * b1 + (1 - b1) * grad
        v = self.v[rows] * b2 + (1 - b2) * grad * grad
        self.m[rows] = m
        self.v[rows] = v
        self.steps[rows] += 1
        n = self.steps[rows].to(grad.dtype).view((-1,) + (1,) * (grad.dim() - 1))
        m_hat = m / (1 - b1 ** n)
        v_hat = v / (1 - b2 ** n)
        return -self.lr * m_hat / (v_hat.sqrt() + self.eps)

    def reset(self, rows: torch.Tensor, cols: torch.Tensor | None = None) -> None:
        """Forget the moments of re-seeded entries (rows, or (row, col) pairs for multiplex hypotheses)."""
        if cols is None:
            self.m[rows] = 0
            self.v[rows] = 0
            self.steps[rows] = 0
        else:
            self.m[rows, cols] = 0
            self.v[rows, cols] = 0

    def state_dict(self) -> dict:
        return {"m": self.m, "v": self.v, "steps": self.steps, "lr": self.lr}

    def load_state_dict(self, d: dict) -> None:
        self.m, self.v, self.steps, self.lr = d["m"], d["v"], d["steps"], d["lr"]
