"""View pooling: one feature map per scene from any number of views, independent of their order."""

from __future__ import annotations

import torch
from torch import nn


class ViewPool(nn.Module):
    """Element-wise max (or mean) over the views of a scene.

    Contract: x (B, V, C, H, W), mask (B, V) bool with True for a real view -> (B, C, H, W).
    Padded views never contribute; every scene needs at least one real view.
    """

    def __init__(self, mode: str = "max") -> None:
        super().__init__()
        if mode not in ("max", "mean"):
            raise ValueError(f"pool mode {mode!r}; choose 'max' or 'mean'")
        self.mode = mode

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        B, V = mask.shape
        if x.shape[:2] != (B, V):
            raise ValueError(f"features {tuple(x.shape)} do not match mask {tuple(mask.shape)}")
        if not bool(mask.any(dim=1).all()):
            raise ValueError("every scene needs at least one view")
        m = mask.view(B, V, 1, 1, 1)
        if self.mode == "max":
            if bool(mask.all()):  # nothing to mask out: no masked copy of x
                return x.amax(dim=1)  # (B, C, H, W)
            return x.masked_fill(~m, float("-inf")).amax(dim=1)  # (B, C, H, W)
        count = mask.sum(dim=1).view(B, 1, 1, 1).to(x.dtype)
        return (x * m).sum(dim=1) / count  # (B, C, H, W)

    @torch.no_grad()
    def share(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, V) fraction of the pooled features each view supplies; rows sum to 1.

        Max: the share of pooled elements a view won (elements that are zero in every view, as
        ReLU features often are, are won by nobody and left out). Mean: the share of the summed
        (non-negative) activation.
        """
        B, V = mask.shape
        m = mask.view(B, V, 1, 1, 1)
        if self.mode == "mean":
            mass = (x.clamp(min=0) * m).flatten(2).sum(dim=2)  # (B, V)
        else:
            xm = x.masked_fill(~m, float("-inf"))
            best, winner = xm.max(dim=1)  # (B, C, H, W)
            live = (best > 0).flatten(1)  # (B, C*H*W)
            onehot = nn.functional.one_hot(winner.flatten(1), V).to(x.dtype)  # (B, CHW, V)
            mass = (onehot * live.unsqueeze(-1)).sum(dim=1)  # (B, V)
        total = mass.sum(dim=1, keepdim=True)
        uniform = mask.to(x.dtype) / mask.sum(dim=1, keepdim=True)
        return torch.where(total > 0, mass / total.clamp(min=1e-12), uniform)
