"""DDPM noise schedule, training-time noising, and DDPM / DDIM reverse steps.

Our own implementation (not ``diffusers``), for three reasons: the SRDP sampler needs every step's
``x0`` prediction and a place to change the sample between steps (guidance and projection hooks,
see :mod:`srdp_bench.diffusion.sampler`), which is a plain loop here; it keeps the runtime
dependencies at torch; and the whole scheduler is ~150 lines that tests can pin down.

It follows the conventions of ``diffusers``' ``DDPMScheduler`` / ``DDIMScheduler`` as Diffusion
Policy uses them (``beta_schedule="squaredcos_cap_v2"``, ``prediction_type="epsilon"``,
``clip_sample=True`` with range 1, DDPM ``variance_type="fixed_small"``, DDIM
``set_alpha_to_one=True``, ``steps_offset=0``, ``timestep_spacing="leading"``), so a model trained
here samples the same way there. ``tests/test_diffusion_scheduler.py`` checks the known properties
(monotone schedule, exact recovery of a point mass with the true noise, DDIM with eta=0 being
deterministic) against reference values recorded from ``diffusers`` 0.35, and against a live
``diffusers`` install when one is importable (it is not a dependency).

Notation: ``K`` training steps (100), timesteps ``k`` in ``0..K-1`` (``k = 0`` is the least noisy),
``abar[k] = prod_{i<=k} (1 - beta_i)``; ``x_k = sqrt(abar[k]) x0 + sqrt(1 - abar[k]) eps``.
"""

from __future__ import annotations

import math

import torch

BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")


def make_betas(num_train_steps: int, schedule: str = "squaredcos_cap_v2", beta_start: float = 1e-4,
               beta_end: float = 2e-2) -> torch.Tensor:
    """(K,) float64 betas. ``squaredcos_cap_v2`` is the cosine schedule of Nichol & Dhariwal (2021),
    ``abar(t) = cos^2(((t + 0.008) / 1.008) pi / 2)``, with each beta capped at 0.999."""
    if num_train_steps < 1:
        raise ValueError(f"num_train_steps must be >= 1, got {num_train_steps}")
    if schedule == "squaredcos_cap_v2":
        def abar(t: float) -> float:
            return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
        n = num_train_steps
        return torch.tensor([min(1 - abar((i + 1) / n) / abar(i / n), 0.999) for i in range(n)],
                            dtype=torch.float64)
    if schedule == "linear":
        return torch.linspace(beta_start, beta_end, num_train_steps, dtype=torch.float64)
    raise ValueError(f"unknown beta schedule {schedule!r}; valid: {', '.join(BETA_SCHEDULES)}")


class NoiseScheduler:
    """DDPM forward process plus DDPM (ancestral) and DDIM reverse steps, batched over samples.

    The tensors live on CPU in float32 (computed in float64); ``to(device)`` moves them.
    """

    def __init__(self, num_train_steps: int = 100, beta_schedule: str = "squaredcos_cap_v2",
                 clip_sample: bool = True, clip_range: float = 1.0):
        self.num_train_steps = int(num_train_steps)
        self.beta_schedule = beta_schedule
        self.clip_sample = bool(clip_sample)
        self.clip_range = float(clip_range)
        betas = make_betas(self.num_train_steps, beta_schedule)
        alphas = 1.0 - betas
        abar = torch.cumprod(alphas, dim=0)
        abar_prev = torch.cat([torch.ones(1, dtype=torch.float64), abar[:-1]])
        self.betas = betas.float()
        self.alphas = alphas.float()
        self.alphas_cumprod = abar.float()
        self._abar64 = abar
        # DDPM posterior q(x_{k-1} | x_k, x0) variance ("fixed_small"), floored like diffusers.
        self.posterior_variance = (betas * (1 - abar_prev) / (1 - abar)).clamp(min=1e-20).float()
        self._abar_prev64 = abar_prev

    # ------------------------------------------------------------------ training
    def to(self, device) -> "NoiseScheduler":
        for name in ("betas", "alphas", "alphas_cumprod", "posterior_variance"):
            setattr(self, name, getattr(self, name).to(device))
        return self

    def _gather(self, values: torch.Tensor, k: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        v = values.to(like.device)[k.to(like.device).long()].to(like.dtype)
        return v.reshape(-1, *([1] * (like.dim() - 1)))

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """``x_k = sqrt(abar[k]) x0 + sqrt(1 - abar[k]) noise`` with one timestep per sample (``k`` (B,))."""
        a = self._gather(self.alphas_cumprod, k, x0)
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def sample_timesteps(self, batch: int, generator: torch.Generator | None = None, device=None) -> torch.Tensor:
        """(B,) int64 timesteps uniform in ``0..K-1``."""
        return torch.randint(0, self.num_train_steps, (batch,), generator=generator, device=device)

    # ------------------------------------------------------------------ sampling
    def timesteps(self, num_inference_steps: int | None = None) -> list[int]:
        """Descending timesteps of a sampling run. ``None`` or ``K``: every step (DDPM); fewer: DDIM's
        "leading" spacing ``(arange(n) * (K // n))[::-1]`` (K=100, n=16: 90, 84, ..., 6, 0)."""
        n = self.num_train_steps if num_inference_steps is None else int(num_inference_steps)
        if not 1 <= n <= self.num_train_steps:
            raise ValueError(f"num_inference_steps must be in 1..{self.num_train_steps}, got {n}")
        ratio = self.num_train_steps // n
        return [i * ratio for i in range(n)][::-1]

    def predict_x0(self, x_k: torch.Tensor, eps: torch.Tensor, k: int) -> torch.Tensor:
        """The x0 implied by a noise prediction at timestep ``k`` (clipped when ``clip_sample``)."""
        a = float(self._abar64[k])
        x0 = (x_k - math.sqrt(1 - a) * eps) / math.sqrt(a)
        return x0.clamp(-self.clip_range, self.clip_range) if self.clip_sample else x0

    def ddim_step(self, eps: torch.Tensor, k: int, x_k: torch.Tensor, prev_k: int, eta: float = 0.0,
                  generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """One DDIM step from ``k`` to ``prev_k`` (< 0 means the end, abar = 1). Returns (x_prev, x0_pred).

        With ``eta = 0`` it is deterministic; ``eta = 1`` is DDPM-like. Like diffusers, the direction
        term uses the model's (unclipped) noise prediction.
        """
        a_t = float(self._abar64[k])
        a_prev = float(self._abar64[prev_k]) if prev_k >= 0 else 1.0
        x0 = self.predict_x0(x_k, eps, k)
        var = (1 - a_prev) / (1 - a_t) * (1 - a_t / a_prev)
        std = eta * math.sqrt(max(var, 0.0))
        x_prev = math.sqrt(a_prev) * x0 + math.sqrt(max(1 - a_prev - std ** 2, 0.0)) * eps
        if eta > 0 and std > 0:
            x_prev = x_prev + std * torch.randn(x_k.shape, generator=generator, dtype=x_k.dtype, device=x_k.device)
        return x_prev, x0

    def ddpm_step(self, eps: torch.Tensor, k: int, x_k: torch.Tensor,
                  generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """One ancestral DDPM step from ``k`` to ``k - 1`` (posterior mean + fixed-small noise; no noise
        at ``k = 0``). Returns (x_prev, x0_pred)."""
        a_t = float(self._abar64[k])
        a_prev = float(self._abar_prev64[k])
        beta_t = 1 - a_t / a_prev
        x0 = self.predict_x0(x_k, eps, k)
        mean = (math.sqrt(a_prev) * beta_t / (1 - a_t)) * x0 + (math.sqrt(1 - beta_t) * (1 - a_prev) / (1 - a_t)) * x_k
        if k > 0:
            std = math.sqrt(float(self.posterior_variance[k]))
            mean = mean + std * torch.randn(x_k.shape, generator=generator, dtype=x_k.dtype, device=x_k.device)
        return mean, x0

    def config(self) -> dict:
        return dict(num_train_steps=self.num_train_steps, beta_schedule=self.beta_schedule,
                    clip_sample=self.clip_sample, clip_range=self.clip_range)
