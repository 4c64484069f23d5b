"""The reverse-diffusion loop, with the hooks methods built on the core plug into.

``denoise`` runs ``x_K ~ N(0, I) -> x_0`` with a noise-prediction function ``eps_fn(x_k, k)``. After
the scheduler's step at timestep ``k`` has produced the candidate ``x`` for the next, less noisy
sample (the paper's bar-A^{k-1}) and the step's clean-sample prediction ``x0_pred``:

* ``guide(k, x, x0_pred) -> x`` runs when ``k > k_c`` (SRDP: gradient steps on its energies);
* ``project(k, x, x0_pred) -> x`` runs when ``k <= k_c`` (SRDP: the feasible-set projection).

``k`` is the training-scale timestep (``0..K-1``; a 16-step DDIM run visits 90, 84, ..., 0, so the
last step always has ``k = 0`` and is projected whenever ``k_c >= 0``). Samples are in the
normalised action space ``(B, Tp, A)`` in [-1, 1]; a hook that works in physical units unnormalises
with the policy's normaliser (an affine map, so gradients only rescale). The loop runs under
``torch.no_grad``; a gradient hook enables grad itself (``with torch.enable_grad(): ...``).
"""

from __future__ import annotations

from typing import Callable, Protocol

import torch

from .scheduler import NoiseScheduler


class StepHook(Protocol):
    def __call__(self, k: int, x: torch.Tensor, x0_pred: torch.Tensor) -> torch.Tensor: ...


@torch.no_grad()
def denoise(eps_fn: Callable[[torch.Tensor, int], torch.Tensor], scheduler: NoiseScheduler,
            shape: tuple[int, ...], *, noise: torch.Tensor | None = None, generator: torch.Generator | None = None,
            num_inference_steps: int | None = 16, method: str = "ddim", eta: float = 0.0,
            guide: StepHook | None = None, project: StepHook | None = None, k_c: int = -1,
            device=None, dtype=torch.float32) -> torch.Tensor:
    """Sample ``shape`` from ``x_K``: ``noise`` if given (else drawn from ``generator``), then the steps.

    ``method="ddim"`` uses ``num_inference_steps`` timesteps (deterministic for ``eta = 0``);
    ``method="ddpm"`` is the ancestral sampler over all ``K`` training steps.
    """
    if method not in ("ddim", "ddpm"):
        raise ValueError(f"unknown sampling method {method!r}; valid: ddim, ddpm")
    if noise is not None:
        if tuple(noise.shape) != tuple(shape):
            raise ValueError(f"noise has shape {tuple(noise.shape)}, expected {tuple(shape)}")
        x = noise.to(device=device or noise.device, dtype=dtype)
    else:
        x = torch.randn(shape, generator=generator, device=device, dtype=dtype)
    steps = scheduler.timesteps(None if method == "ddpm" else num_inference_steps)
    for i, k in enumerate(steps):
        eps = eps_fn(x, k)
        if method == "ddpm":
            x, x0 = scheduler.ddpm_step(eps, k, x, generator=generator)
        else:
            prev_k = steps[i + 1] if i + 1 < len(steps) else -1
            x, x0 = scheduler.ddim_step(eps, k, x, prev_k, eta=eta, generator=generator)
        if k > k_c and guide is not None:
            x = guide(k, x, x0)
        elif k <= k_c and project is not None:
            x = project(k, x, x0)
    return x
