"""Conditional 1-D convolutional U-Net with FiLM conditioning (the shared denoiser).

The architecture of Chi et al.'s Diffusion Policy (``ConditionalUnet1D``), written anew: the action
chunk ``(B, Tp, A)`` is treated as an ``A``-channel sequence of length ``Tp``; every residual block
is two (conv, GroupNorm, Mish) layers, and a FiLM layer between them scales and shifts each channel
from the conditioning vector ``c = [step embedding, global conditioning]``. The global conditioning
is the observation feature, optionally followed by an *extra* vector (``extra_cond_dim`` > 0) that
methods built on the core add, e.g. SRDP's stage embedding ``e_t``; with the same size settings
every method gets the same network.

Downsampling halves the sequence length at every level but the last, so ``Tp`` must be divisible
by ``2 ** (len(down_dims) - 1)``.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalPosEmb(nn.Module):
    """Transformer-style sinusoidal embedding of the (integer) diffusion timestep."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"timestep embedding dim must be even, got {dim}")
        self.dim = dim

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=k.device, dtype=torch.float32) * (-math.log(10000.0) / (half - 1)))
        arg = k.float()[:, None] * freq[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish, length-preserving."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class FiLMResBlock(nn.Module):
    """Residual block whose hidden features are modulated per channel: ``h = scale(c) * h + shift(c)``."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel, groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        scale, shift = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.block2(scale * h + shift)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """``eps = net(x_k (B, Tp, A), k (B,), global_cond (B, G), extra_cond (B, E) | None) -> (B, Tp, A)``.

    Args:
        action_dim: channels of the denoised sequence (A).
        global_cond_dim: size of the observation feature (G).
        extra_cond_dim: size of an extra conditioning vector appended to it (E, 0 = none).
        down_dims: channels per U-Net level; the first level keeps the full length.
        kernel_size, n_groups: conv kernel and GroupNorm groups (every entry of ``down_dims`` must be
            divisible by ``n_groups``).
        step_embed_dim: size of the timestep embedding.
    """

    def __init__(self, action_dim: int, global_cond_dim: int, extra_cond_dim: int = 0,
                 down_dims: tuple[int, ...] = (64, 128, 256), kernel_size: int = 5, n_groups: int = 8,
                 step_embed_dim: int = 64):
        super().__init__()
        if not down_dims:
            raise ValueError("down_dims must not be empty")
        bad = [d for d in down_dims if d % n_groups]
        if bad:
            raise ValueError(f"down_dims {tuple(down_dims)} must be divisible by n_groups={n_groups}")
        self.action_dim, self.global_cond_dim, self.extra_cond_dim = action_dim, global_cond_dim, extra_cond_dim
        self.down_dims = tuple(down_dims)
        self.step_embed = nn.Sequential(SinusoidalPosEmb(step_embed_dim), nn.Linear(step_embed_dim, 4 * step_embed_dim),
                                        nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim))
        cond_dim = step_embed_dim + global_cond_dim + extra_cond_dim
        dims = [action_dim, *down_dims]
        blk = dict(cond_dim=cond_dim, kernel=kernel_size, groups=n_groups)
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == len(down_dims) - 1
            self.down.append(nn.ModuleList([
                FiLMResBlock(c_in, c_out, **blk), FiLMResBlock(c_out, c_out, **blk),
                nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) if not last else nn.Identity()]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([FiLMResBlock(mid, mid, **blk), FiLMResBlock(mid, mid, **blk)])
        self.up = nn.ModuleList()
        rev = list(reversed(down_dims))
        for i, (c_out, c_in) in enumerate(zip(rev[1:], rev[:-1])):
            self.up.append(nn.ModuleList([
                FiLMResBlock(2 * c_in, c_out, **blk), FiLMResBlock(c_out, c_out, **blk),
                nn.ConvTranspose1d(c_out, c_out, 4, stride=2, padding=1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   nn.Conv1d(down_dims[0], action_dim, 1))

    @property
    def length_multiple(self) -> int:
        return 2 ** (len(self.down_dims) - 1)

    def forward(self, x: torch.Tensor, k: torch.Tensor | int, global_cond: torch.Tensor,
                extra_cond: torch.Tensor | None = None) -> torch.Tensor:
        if x.dim() != 3 or x.shape[-1] != self.action_dim:
            raise ValueError(f"expected x of shape (B, T, {self.action_dim}), got {tuple(x.shape)}")
        if x.shape[1] % self.length_multiple:
            raise ValueError(f"sequence length {x.shape[1]} must be divisible by {self.length_multiple}")
        b = x.shape[0]
        if not torch.is_tensor(k):
            k = torch.tensor([k], device=x.device)
        k = k.to(x.device).reshape(-1).expand(b) if k.numel() == 1 else k.to(x.device)
        parts = [self.step_embed(k), global_cond]
        if self.extra_cond_dim:
            if extra_cond is None or extra_cond.shape[-1] != self.extra_cond_dim:
                raise ValueError(f"this denoiser needs extra_cond of size {self.extra_cond_dim}")
            parts.append(extra_cond)
        elif extra_cond is not None:
            raise ValueError("this denoiser was built without extra conditioning (extra_cond_dim=0)")
        cond = torch.cat(parts, dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            h = res2(res1(h, cond), cond)
            skips.append(h)
            h = down(h)
        for res in self.mid:
            h = res(h, cond)
        for res1, res2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(res2(res1(h, cond), cond))
        return self.final(h).transpose(1, 2)
