"""Per-dimension min-max normalisation to [-1, 1], stored inside checkpoints.

``y = 2 (x - min) / (max - min) - 1``. A dimension whose range is below ``eps`` (a constant in the
data) maps to 0 and back to its constant, so it neither blows up nor carries noise.

``fit(data, quantile=q)`` takes the bounds at the q and 1 - q quantiles instead of the extremes,
so a few outlying values (a far approach target, a transient) do not stretch a dimension's range;
``clamp=c`` limits normalised values to [-c, c], so an input far outside what the demonstrations
show (a tilted body whose demonstrated range is 1e-5) cannot reach the network as -48.

An observation normaliser may carry a workpiece ``frame``
(:class:`~srdp_bench.diffusion.codec.PlanarFrame`): ``normalize`` first expresses the frame's
position triplets (the TCPs, the other objects) in it, so the network sees "the disc is 4 mm
left of the hole centre" instead of two world coordinates it would have to subtract; ``fit`` fits
the bounds on the localised data. ``unnormalize`` gives localised values back.
"""

from __future__ import annotations

import torch

from .codec import PlanarFrame


class MinMaxNormalizer:
    """Affine map of each last-axis dimension of ``x`` to [-1, 1] from the data's min and max."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor, eps: float = 1e-6, clamp: float | None = None,
                 frame: PlanarFrame | None = None):
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        if low.shape != high.shape or low.dim() != 1:
            raise ValueError(f"low and high must be 1-D of one shape, got {tuple(low.shape)}, {tuple(high.shape)}")
        if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
            raise ValueError("normaliser bounds must be finite")
        if (high < low).any():
            raise ValueError("normaliser high < low in some dimension")
        if clamp is not None and not clamp > 0:
            raise ValueError(f"clamp must be positive, got {clamp}")
        self.low, self.high, self.eps = low, high, float(eps)
        self.clamp = None if clamp is None else float(clamp)
        self.frame = frame
        span = high - low
        self._const = span < eps
        self._scale = torch.where(self._const, torch.zeros_like(span), 2.0 / span.clamp(min=eps))

    @classmethod
    def fit(cls, data: torch.Tensor, eps: float = 1e-6, *, quantile: float = 0.0, clamp: float | None = None,
            exact_dims: tuple[int, ...] = (), frame: PlanarFrame | None = None) -> "MinMaxNormalizer":
        """Bounds from ``data`` (..., D) over every leading axis (localised in ``frame`` first): the
        ``quantile`` and 1 - ``quantile`` quantiles (0: min and max); ``exact_dims`` always take min
        and max (two-valued commands)."""
        flat = torch.as_tensor(data, dtype=torch.float32).reshape(-1, data.shape[-1])
        if frame is not None:
            flat = frame.localize_obs(flat)
        if not torch.isfinite(flat).all():
            raise ValueError("cannot fit a normaliser to non-finite data")
        if not 0.0 <= quantile < 0.5:
            raise ValueError(f"quantile must lie in [0, 0.5), got {quantile}")
        low, high = flat.min(0).values, flat.max(0).values
        if quantile > 0:
            sample = flat[torch.linspace(0, len(flat) - 1, min(len(flat), 200_000)).long()].double()
            q = torch.quantile(sample, torch.tensor([quantile, 1.0 - quantile], dtype=torch.float64), dim=0).float()
            keep = torch.zeros(flat.shape[-1], dtype=torch.bool)
            keep[list(exact_dims)] = True
            low, high = torch.where(keep, low, q[0]), torch.where(keep, high, q[1])
        return cls(low, high, eps, clamp, frame)

    @property
    def dim(self) -> int:
        return self.low.numel()

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        if self.frame is not None:
            x = self.frame.localize_obs(x)
        low, scale = self.low.to(x.device, x.dtype), self._scale.to(x.device, x.dtype)
        y = (x - low) * scale - 1.0
        if self.clamp is not None:
            y = y.clamp(-self.clamp, self.clamp)
        return y.masked_fill(self._const.to(x.device), 0.0)

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        low, high = self.low.to(y.device, y.dtype), self.high.to(y.device, y.dtype)
        return (y + 1.0) * 0.5 * (high - low) + low

    def state_dict(self) -> dict:
        return {"low": self.low.clone(), "high": self.high.clone(), "eps": self.eps, "clamp": self.clamp,
                "frame": None if self.frame is None else self.frame.state_dict()}

    @classmethod
    def from_state_dict(cls, state: dict) -> "MinMaxNormalizer":
        return cls(state["low"], state["high"], state.get("eps", 1e-6), state.get("clamp"),
                   PlanarFrame.from_state_dict(state.get("frame")))
