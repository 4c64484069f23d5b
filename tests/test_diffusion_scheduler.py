"""The DDPM/DDIM scheduler: known properties, reference values recorded from diffusers 0.35.2, and a
live comparison when diffusers is importable (it is not a dependency)."""

import math

import pytest
import torch

from srdp_bench.diffusion.sampler import denoise
from srdp_bench.diffusion.scheduler import NoiseScheduler, make_betas

# diffusers 0.35.2, DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2").alphas_cumprod
REF_ABAR = {0: 0.9993687272071838, 1: 0.9982525110244751, 10: 0.9667166471481323, 50: 0.47826457023620605,
            90: 0.01954437419772148, 99: 2.4285407107527135e-07}
# diffusers 0.35.2 DDIMScheduler(100, "squaredcos_cap_v2", clip_sample=True, set_alpha_to_one=True,
# steps_offset=0), set_timesteps(16), from x = linspace(-1.5, 1.5, 24).reshape(2, 4, 3) with the fake
# noise model eps(x, k) = 0.5 x + 0.01 k sin(3x).
REF_DDIM_FINAL = [-0.000904, -0.008107, -0.098501, -0.148544, -0.819632, -0.108564, -0.297652, -0.987215,
                  -0.293193, -0.136406, -0.096358, 0.000233, -0.000233, 0.096358, 0.136406, 0.293193, 0.987215,
                  0.297652, 0.108564, 0.819632, 0.148544, 0.098501, 0.008107, 0.000904]


def fake_eps(x, k):
    return 0.5 * x + 0.01 * k * torch.sin(3 * x)


def run_ddim(s: NoiseScheduler, x: torch.Tensor, n: int = 16) -> torch.Tensor:
    ts = s.timesteps(n)
    for i, k in enumerate(ts):
        x, _ = s.ddim_step(fake_eps(x, k), k, x, ts[i + 1] if i + 1 < len(ts) else -1)
    return x


def test_schedule_properties_and_reference_values():
    s = NoiseScheduler(100)
    abar = s.alphas_cumprod
    assert abar.shape == (100,)
    assert torch.all(abar[1:] < abar[:-1]) and 0 < abar[-1] < abar[0] < 1
    assert torch.all(s.betas <= 0.999) and torch.all(s.betas > 0)
    for k, ref in REF_ABAR.items():
        assert abar[k].item() == pytest.approx(ref, rel=1e-5, abs=1e-7)
    assert torch.allclose(make_betas(10, "linear"), torch.linspace(1e-4, 2e-2, 10, dtype=torch.float64))


def test_ddim_leading_timesteps():
    s = NoiseScheduler(100)
    assert s.timesteps(16) == [90, 84, 78, 72, 66, 60, 54, 48, 42, 36, 30, 24, 18, 12, 6, 0]
    assert s.timesteps(None) == list(range(99, -1, -1))
    with pytest.raises(ValueError):
        s.timesteps(101)


def test_ddim_matches_recorded_diffusers_run():
    x = torch.linspace(-1.5, 1.5, 24).reshape(2, 4, 3)
    out = run_ddim(NoiseScheduler(100), x)
    assert torch.allclose(out.flatten(), torch.tensor(REF_DDIM_FINAL), atol=2e-6)


def test_add_noise_statistics():
    s = NoiseScheduler(100)
    g = torch.Generator().manual_seed(0)
    x0 = torch.full((20000, 1), 0.7)
    k = torch.full((20000,), 50)
    xk = s.add_noise(x0, torch.randn(x0.shape, generator=g), k)
    a = s.alphas_cumprod[50].item()
    assert xk.mean().item() == pytest.approx(math.sqrt(a) * 0.7, abs=0.02)
    assert xk.var().item() == pytest.approx(1 - a, rel=0.05)


@pytest.mark.parametrize("method,steps", [("ddim", 16), ("ddim", 5), ("ddpm", None)])
def test_true_noise_recovers_a_point_mass(method, steps):
    """If the data is one point x*, the exact noise prediction is eps = (x_k - sqrt(abar) x*) / sqrt(1 - abar);
    every sampler must then end exactly at x*, whatever the start noise."""
    s = NoiseScheduler(100)
    target = torch.tensor([[[0.3, -0.8], [0.5, 0.9]]])

    def oracle(x, k):
        a = s.alphas_cumprod[k].double()
        return ((x.double() - a.sqrt() * target) / (1 - a).sqrt()).float()

    g = torch.Generator().manual_seed(1)
    out = denoise(oracle, s, (3, 2, 2), generator=g, num_inference_steps=steps, method=method)
    assert torch.allclose(out, target.expand(3, 2, 2), atol=1e-4)


def test_clip_sample_bounds_x0():
    s = NoiseScheduler(100, clip_sample=True)
    x0 = s.predict_x0(torch.full((1, 4), 50.0), torch.zeros(1, 4), 50)
    assert torch.all(x0 == 1.0)
    assert torch.all(NoiseScheduler(100, clip_sample=False).predict_x0(torch.full((1, 4), 50.0), torch.zeros(1, 4), 50) > 1)


def test_against_live_diffusers():
    diffusers = pytest.importorskip("diffusers")
    ref = diffusers.DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                                  set_alpha_to_one=True, steps_offset=0, prediction_type="epsilon")
    ref.set_timesteps(16)
    x = torch.linspace(-1.5, 1.5, 24).reshape(2, 4, 3)
    y = x.clone()
    for t in ref.timesteps:
        y = ref.step(fake_eps(y, int(t)), t, y).prev_sample
    assert torch.allclose(run_ddim(NoiseScheduler(100), x), y, atol=1e-5)
    ddpm = diffusers.DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                                   variance_type="fixed_small", prediction_type="epsilon")
    ddpm.set_timesteps(100)
    ours = NoiseScheduler(100)
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    a, b = x.clone(), x.clone()
    for t in ddpm.timesteps:
        a = ddpm.step(fake_eps(a, int(t)), t, a, generator=g1).prev_sample
        b, _ = ours.ddpm_step(fake_eps(b, int(t)), int(t), b, generator=g2)
    assert torch.allclose(a, b, atol=1e-4)
