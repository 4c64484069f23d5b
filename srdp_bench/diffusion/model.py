"""The diffusion core every method shares: configuration, observation encoder + denoiser, loss, sampling.

:class:`DiffusionConfig` is the one place that fixes horizons, schedule and network size, so every
method built on :class:`DiffusionModel` gets the same network. Methods add conditioning through
``extra_cond_dim`` / ``extra_cond`` (SRDP's stage embedding) and change sampling through the hooks
of :func:`srdp_bench.diffusion.sampler.denoise`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .encoder import OBS_ENCODERS, build_obs_encoder
from .frozen import FrozenModule, sampling_backend
from .sampler import StepHook, denoise
from .scheduler import BETA_SCHEDULES, NoiseScheduler
from .unet import ConditionalUnet1D


@dataclass
class DiffusionConfig:
    """Horizons, noise schedule and network size of the diffusion core (shared by every method)."""

    obs_horizon: int = 2
    """T_o: observations the policy conditions on"""
    action_horizon: int = 8
    """T_a: actions executed from each predicted chunk before predicting again"""
    pred_horizon: int = 16
    """T_p: actions per predicted chunk"""
    num_train_steps: int = 100
    """K: DDPM diffusion steps in training"""
    num_inference_steps: int = 16
    """DDIM steps at deployment"""
    sampler: str = "ddim"
    """ddim (num_inference_steps) or ddpm (all K steps, ancestral)"""
    eta: float = 0.0
    """DDIM stochasticity: 0 deterministic DDIM, 1 DDPM-like noise at the same steps"""
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    """clip the x0 prediction to the normalised range [-1, 1]"""
    down_dims: tuple[int, ...] = (64, 128)
    """U-Net channels per level"""
    kernel_size: int = 3
    n_groups: int = 8
    step_embed_dim: int = 64
    obs_encoder: str = "state"
    """observation encoder (see srdp_bench.diffusion.encoder)"""
    obs_feature_dim: int = 0
    """0: the denoiser sees the flattened normalised history; > 0: an MLP feature of this size"""

    def __post_init__(self):
        self.down_dims = tuple(int(d) for d in self.down_dims)
        for name in ("obs_horizon", "action_horizon", "pred_horizon", "num_train_steps", "num_inference_steps",
                     "kernel_size", "n_groups", "step_embed_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.action_horizon > self.pred_horizon:
            raise ValueError(f"action_horizon ({self.action_horizon}) must be <= pred_horizon ({self.pred_horizon})")
        if self.num_inference_steps > self.num_train_steps:
            raise ValueError(f"num_inference_steps ({self.num_inference_steps}) must be <= num_train_steps "
                             f"({self.num_train_steps})")
        if not 0.0 <= self.eta <= 1.0:
            raise ValueError(f"eta must be in [0, 1], got {self.eta}")
        if self.sampler not in ("ddim", "ddpm"):
            raise ValueError(f"sampler must be ddim or ddpm, got {self.sampler!r}")
        if self.beta_schedule not in BETA_SCHEDULES:
            raise ValueError(f"beta_schedule must be one of {BETA_SCHEDULES}, got {self.beta_schedule!r}")
        if not self.down_dims or any(d < 1 or d % self.n_groups for d in self.down_dims):
            raise ValueError(f"down_dims {self.down_dims} must be positive multiples of n_groups={self.n_groups}")
        if self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd, got {self.kernel_size}")
        if self.step_embed_dim % 2:
            raise ValueError(f"step_embed_dim must be even, got {self.step_embed_dim}")
        mult = 2 ** (len(self.down_dims) - 1)
        if self.pred_horizon % mult:
            raise ValueError(f"pred_horizon ({self.pred_horizon}) must be divisible by 2**(levels-1) = {mult}")
        if self.obs_encoder not in OBS_ENCODERS:
            raise ValueError(f"unknown obs_encoder {self.obs_encoder!r}; valid: {', '.join(sorted(OBS_ENCODERS))}")
        if self.obs_feature_dim < 0:
            raise ValueError(f"obs_feature_dim must be >= 0, got {self.obs_feature_dim}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["down_dims"] = list(self.down_dims)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DiffusionConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown diffusion config fields: {', '.join(sorted(unknown))}")
        return cls(**d)

    def make_scheduler(self) -> NoiseScheduler:
        return NoiseScheduler(self.num_train_steps, self.beta_schedule, self.clip_sample)


class DiffusionModel(nn.Module):
    """Observation encoder + conditional U-Net + noise schedule, in normalised units.

    ``obs`` is the normalised history ``(B, To, D)`` (or what the chosen encoder takes), actions the
    normalised chunk ``(B, Tp, A)``.
    """

    def __init__(self, cfg: DiffusionConfig, obs_shape: tuple[int, ...] | int, action_dim: int,
                 extra_cond_dim: int = 0):
        super().__init__()
        self.cfg = cfg
        obs_shape = (obs_shape,) if isinstance(obs_shape, int) else tuple(obs_shape)
        self.obs_shape, self.action_dim, self.extra_cond_dim = obs_shape, int(action_dim), int(extra_cond_dim)
        self.obs_encoder = build_obs_encoder(cfg.obs_encoder, obs_shape, cfg.obs_horizon, cfg.obs_feature_dim)
        self.denoiser = ConditionalUnet1D(self.action_dim, self.obs_encoder.out_dim, self.extra_cond_dim,
                                          cfg.down_dims, cfg.kernel_size, cfg.n_groups, cfg.step_embed_dim)
        self.scheduler = cfg.make_scheduler()
        self.frozen_denoiser = FrozenModule(self.denoiser)

    def encode(self, obs) -> torch.Tensor:
        return self.obs_encoder(obs)

    def loss(self, obs, action: torch.Tensor, extra_cond: torch.Tensor | None = None,
             generator: torch.Generator | None = None, reduction: str = "mean") -> torch.Tensor:
        """Noise-prediction MSE ``|| eps - eps_theta(x_k, k, c) ||^2`` with ``k`` uniform, one per sample.

        ``reduction="none"`` gives the per-sample loss ``(B,)`` (mean over the chunk).
        """
        b = action.shape[0]
        noise = torch.randn(action.shape, generator=generator, device=action.device, dtype=action.dtype)
        k = self.scheduler.sample_timesteps(b, generator=generator, device=action.device)
        x_k = self.scheduler.add_noise(action, noise, k)
        pred = self.denoiser(x_k, k, self.encode(obs), extra_cond)
        per = F.mse_loss(pred, noise, reduction="none").flatten(1).mean(1)
        return per.mean() if reduction == "mean" else per

    @torch.no_grad()
    def sample(self, obs, extra_cond: torch.Tensor | None = None, *, noise: torch.Tensor | None = None,
               generator: torch.Generator | None = None, num_inference_steps: int | None = None,
               method: str | None = None, eta: float | None = None, guide: StepHook | None = None,
               project: StepHook | None = None, k_c: int = -1, batch_size: int | None = None,
               backend: str | None = None) -> torch.Tensor:
        """Normalised action chunk ``(B, Tp, A)`` (see :func:`denoise` for the hooks).

        ``backend``: ``frozen`` runs the denoiser as a frozen TorchScript graph (bit-identical to eager,
        about half the time per call at batch one on a CPU; :mod:`.frozen`), ``eager`` as the module;
        ``None``: the ``SRDP_BENCH_SAMPLING`` environment variable's choice, else ``frozen``.
        """
        if backend is not None:
            with sampling_backend(backend):
                return self.sample(obs, extra_cond, noise=noise, generator=generator,
                                   num_inference_steps=num_inference_steps, method=method, eta=eta, guide=guide,
                                   project=project, k_c=k_c, batch_size=batch_size)
        cond = self.encode(obs)
        b = batch_size or cond.shape[0]
        shape = (b, self.cfg.pred_horizon, self.action_dim)
        net = None

        def eps_fn(x: torch.Tensor, k: int) -> torch.Tensor:
            nonlocal net
            kt = torch.full((x.shape[0],), k, device=x.device, dtype=torch.long)
            if net is None:
                net = self.frozen_denoiser.runner(x, kt, cond, extra_cond)
            return net(x, kt, cond, extra_cond)

        return denoise(eps_fn, self.scheduler, shape, noise=noise, generator=generator,
                       num_inference_steps=num_inference_steps or self.cfg.num_inference_steps,
                       method=method or self.cfg.sampler, eta=self.cfg.eta if eta is None else eta, guide=guide,
                       project=project, k_c=k_c, device=cond.device, dtype=cond.dtype)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
