"""Per-dimension min-max normalisation to [-1, 1], stored inside checkpoints.

``y = 2 (x - min) / (max - min) - 1``. A dimension whose range is below ``eps`` (a constant in the
data) maps to 0 and back to its constant, so it neither blows up nor carries noise.
"""

from __future__ import annotations

import torch


class MinMaxNormalizer:
    """Affine map of each last-axis dimension of ``x`` to [-1, 1] from the data's min and max."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor, eps: float = 1e-6):
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if low.shape != high.shape or low.dim() != 1:
            raise ValueError(f"low and high must be 1-D of one shape, got {tuple(low.shape)}, {tuple(high.shape)}")
        if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
            raise ValueError("normaliser bounds must be finite")
        if (high < low).any():
            raise ValueError("normaliser high < low in some dimension")
        self.low, self.high, self.eps = low, high, float(eps)
        span = high - low
        self._const = span < eps
        self._scale = torch.where(self._const, torch.zeros_like(span), 2.0 / span.clamp(min=eps))

    @classmethod
    def fit(cls, data: torch.Tensor, eps: float = 1e-6) -> "MinMaxNormalizer":
        """Bounds from ``data`` (..., D): min and max over every leading axis."""
        flat = torch.as_tensor(data, dtype=torch.float32).reshape(-1, data.shape[-1])
        if not torch.isfinite(flat).all():
            raise ValueError("cannot fit a normaliser to non-finite data")
        return cls(flat.min(0).values, flat.max(0).values, eps)

    @property
    def dim(self) -> int:
        return self.low.numel()

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        low, scale = self.low.to(x.device, x.dtype), self._scale.to(x.device, x.dtype)
        y = (x - low) * scale - 1.0
        return torch.where(self._const.to(x.device), torch.zeros_like(y), y)

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        low, high = self.low.to(y.device, y.dtype), self.high.to(y.device, y.dtype)
        return (y + 1.0) * 0.5 * (high - low) + low

    def state_dict(self) -> dict:
        return {"low": self.low.clone(), "high": self.high.clone(), "eps": self.eps}

    @classmethod
    def from_state_dict(cls, state: dict) -> "MinMaxNormalizer":
        return cls(state["low"], state["high"], state.get("eps", 1e-6))
