"""Observation encoders: normalised observation history ``(B, To, ...)`` -> feature ``(B, G)``.

``state`` (the one the state-observation tasks use) flattens the normalised state history, as Diffusion
Policy's low-dimensional variant does, optionally followed by an MLP (``obs_feature_dim`` > 0).

Image encoders plug in here: register a class with :func:`register_obs_encoder` whose constructor
takes ``(obs_shape, obs_horizon, feature_dim)`` and whose ``forward`` takes the history the policy
keeps for that observation (a tensor, or a dict of tensors such as ``{"state": (B, To, D),
"rgb": (B, To, 3, H, W)}`` from an ``rgb`` observation mode) and returns ``(B, out_dim)``; then
select it with ``DiffusionConfig.obs_encoder``. The denoiser only sees ``out_dim``.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn

OBS_ENCODERS: dict[str, type[nn.Module]] = {}


def register_obs_encoder(name: str) -> Callable[[type[nn.Module]], type[nn.Module]]:
    def wrap(cls: type[nn.Module]) -> type[nn.Module]:
        OBS_ENCODERS[name] = cls
        return cls
    return wrap


@register_obs_encoder("state")
class StateObsEncoder(nn.Module):
    """Flat state history ``(B, To, D)`` -> ``(B, To * D)`` or, with ``feature_dim`` > 0, an MLP of it."""

    def __init__(self, obs_shape: tuple[int, ...], obs_horizon: int, feature_dim: int = 0):
        super().__init__()
        if len(obs_shape) != 1:
            raise ValueError(f"the state encoder needs flat observations, got shape {obs_shape}")
        self.obs_dim, self.obs_horizon = int(obs_shape[0]), int(obs_horizon)
        flat = self.obs_dim * self.obs_horizon
        if feature_dim > 0:
            self.mlp = nn.Sequential(nn.Linear(flat, 2 * feature_dim), nn.Mish(), nn.Linear(2 * feature_dim, feature_dim))
            self.out_dim = feature_dim
        else:
            self.mlp = nn.Identity()
            self.out_dim = flat

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.dim() != 3 or obs.shape[1:] != (self.obs_horizon, self.obs_dim):
            raise ValueError(f"expected obs history (B, {self.obs_horizon}, {self.obs_dim}), got {tuple(obs.shape)}")
        return self.mlp(obs.flatten(1))


def build_obs_encoder(name: str, obs_shape: tuple[int, ...], obs_horizon: int, feature_dim: int = 0) -> nn.Module:
    if name not in OBS_ENCODERS:
        raise ValueError(f"unknown observation encoder {name!r}; valid: {', '.join(sorted(OBS_ENCODERS))}")
    enc = OBS_ENCODERS[name](tuple(obs_shape), obs_horizon, feature_dim)
    if not isinstance(getattr(enc, "out_dim", None), int):
        raise TypeError(f"observation encoder {name!r} must set an integer out_dim")
    return enc
