"""Exponential moving average of a model's weights (the weights that ship and act).

Decay warms up as in Diffusion Policy's ``EMAModel``: ``decay(n) = 1 - (1 + n / inv_gamma) ** -power``
clamped to ``[min_decay, max_decay]`` (``n`` = optimiser steps so far), so early averages follow the
fast-moving weights and late ones average over roughly ``(n / inv_gamma) ** power`` steps.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    """Holds ``averaged``, a frozen copy of the model updated by :meth:`update` after each step."""

    def __init__(self, model: nn.Module, power: float = 0.75, inv_gamma: float = 1.0, min_decay: float = 0.0,
                 max_decay: float = 0.9999):
        if not 0.0 <= min_decay <= max_decay < 1.0:
            raise ValueError(f"need 0 <= min_decay <= max_decay < 1, got {min_decay}, {max_decay}")
        self.averaged = copy.deepcopy(model).eval()
        self.averaged.requires_grad_(False)
        self.power, self.inv_gamma, self.min_decay, self.max_decay = power, inv_gamma, min_decay, max_decay
        self.steps = 0

    def decay(self, step: int) -> float:
        if step <= 0:
            return 0.0
        value = 1.0 - (1.0 + step / self.inv_gamma) ** -self.power
        return float(min(max(value, self.min_decay), self.max_decay))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.steps += 1
        d = self.decay(self.steps)
        avg = dict(self.averaged.named_parameters())
        for name, p in model.named_parameters():
            avg[name].mul_(d).add_(p.detach(), alpha=1.0 - d)
        avg_buf = dict(self.averaged.named_buffers())
        for name, b in model.named_buffers():
            avg_buf[name].copy_(b)

    def state_dict(self) -> dict:
        return {"steps": self.steps, "averaged": self.averaged.state_dict(),
                "settings": dict(power=self.power, inv_gamma=self.inv_gamma, min_decay=self.min_decay,
                                 max_decay=self.max_decay)}

    def load_state_dict(self, state: dict) -> None:
        self.steps = int(state["steps"])
        self.averaged.load_state_dict(state["averaged"])
