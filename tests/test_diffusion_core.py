"""Diffusion core: U-Net shapes, normaliser, EMA, action codec, history/queue, sampling and its hooks, learning."""

import math

import pytest
import torch

from srdp_bench.diffusion.codec import ActionCodec, axis_angle_to_matrix, matrix_to_axis_angle
from srdp_bench.diffusion.ema import EMA
from srdp_bench.diffusion.model import DiffusionConfig, DiffusionModel
from srdp_bench.diffusion.normalizer import MinMaxNormalizer
from srdp_bench.diffusion.queue import ActionQueue, ObsHistory
from srdp_bench.diffusion.unet import ConditionalUnet1D

torch.set_num_threads(1)
SMALL = dict(down_dims=(16, 32), n_groups=4, step_embed_dim=16)


@pytest.mark.parametrize("down_dims,T", [((16, 32), 16), ((16, 32, 64), 16), ((16,), 7)])
@pytest.mark.parametrize("extra", [0, 5])
def test_unet_output_shapes(down_dims, T, extra):
    net = ConditionalUnet1D(action_dim=6, global_cond_dim=10, extra_cond_dim=extra, down_dims=down_dims, n_groups=4,
                            step_embed_dim=16)
    for b in (1, 3):
        x = torch.randn(b, T, 6)
        out = net(x, torch.randint(0, 100, (b,)), torch.randn(b, 10), torch.randn(b, extra) if extra else None)
        assert out.shape == (b, T, 6)
    assert net(torch.randn(2, T, 6), 7, torch.randn(2, 10), torch.randn(2, extra) if extra else None).shape == (2, T, 6)


def test_unet_conditioning_errors_and_effect():
    net = ConditionalUnet1D(4, 3, extra_cond_dim=2, down_dims=(8, 16), n_groups=4, step_embed_dim=8)
    x, k, c = torch.randn(2, 8, 4), torch.tensor([3, 4]), torch.randn(2, 3)
    with pytest.raises(ValueError, match="extra_cond"):
        net(x, k, c)
    with pytest.raises(ValueError, match="divisible"):
        net(torch.randn(2, 7, 4), k, c, torch.randn(2, 2))
    a = net(x, k, c, torch.zeros(2, 2))
    b = net(x, k, c, torch.ones(2, 2))
    assert not torch.allclose(a, b), "the extra conditioning must reach the output"
    with pytest.raises(ValueError, match="without extra"):
        ConditionalUnet1D(4, 3, down_dims=(8,), n_groups=4, step_embed_dim=8)(x, k, c, torch.zeros(2, 2))


def test_config_validation():
    with pytest.raises(ValueError, match="divisible"):
        DiffusionConfig(pred_horizon=10, down_dims=(16, 32, 64), n_groups=4)
    with pytest.raises(ValueError, match="action_horizon"):
        DiffusionConfig(action_horizon=17)
    with pytest.raises(ValueError, match="num_inference_steps"):
        DiffusionConfig(num_inference_steps=200)
    cfg = DiffusionConfig()
    assert (cfg.obs_horizon, cfg.action_horizon, cfg.pred_horizon, cfg.num_train_steps, cfg.num_inference_steps) == (
        2, 8, 16, 100, 16)
    assert DiffusionConfig.from_dict(cfg.to_dict()) == cfg


def test_normalizer_round_trip_and_range():
    g = torch.Generator().manual_seed(0)
    data = torch.randn(500, 5, generator=g) * torch.tensor([1.0, 100.0, 1e-3, 5.0, 0.0]) + torch.tensor([0, 3, -2, 7, 4.2])
    n = MinMaxNormalizer.fit(data)
    y = n.normalize(data)
    assert torch.allclose(y[:, :4].min(0).values, torch.full((4,), -1.0), atol=1e-5)
    assert torch.allclose(y[:, :4].max(0).values, torch.full((4,), 1.0), atol=1e-5)
    assert torch.all(y[:, 4] == 0), "a constant dimension maps to 0"
    back = n.unnormalize(y)
    span = data.max(0).values - data.min(0).values
    assert torch.all((back - data).abs() <= 1e-6 * span + 1e-6), "round trip to float32 precision of each range"
    n2 = MinMaxNormalizer.from_state_dict(n.state_dict())
    assert torch.equal(n2.normalize(data), y)
    with pytest.raises(ValueError):
        MinMaxNormalizer.fit(torch.tensor([[float("nan")]]))


def test_ema_decay_and_update():
    lin = torch.nn.Linear(2, 1, bias=False)
    ema = EMA(lin, power=0.75, max_decay=0.9999)
    assert ema.decay(0) == 0.0
    assert ema.decay(10) == pytest.approx(1 - 11 ** -0.75)
    assert ema.decay(10 ** 9) == 0.9999
    with torch.no_grad():
        lin.weight.fill_(1.0)
    ema.update(lin)  # step 1: decay = 1 - 2^-0.75
    d = 1 - 2 ** -0.75
    w0 = ema.averaged.weight.clone()
    with torch.no_grad():
        lin.weight.fill_(3.0)
    ema.update(lin)
    d2 = 1 - 3 ** -0.75
    assert torch.allclose(ema.averaged.weight, d2 * w0 + (1 - d2) * 3.0)
    assert not ema.averaged.weight.requires_grad
    e2 = EMA(torch.nn.Linear(2, 1, bias=False))
    e2.load_state_dict(ema.state_dict())
    assert e2.steps == 2 and torch.equal(e2.averaged.weight, ema.averaged.weight)
    assert d > 0


def test_axis_angle_codec_round_trip_near_pi():
    g = torch.Generator().manual_seed(0)
    axes = torch.nn.functional.normalize(torch.randn(200, 3, generator=g), dim=-1)
    angles = torch.cat([torch.rand(150, generator=g) * math.pi, torch.full((30,), math.pi - 1e-4),
                        torch.full((10,), math.pi), torch.full((10,), 1e-9)])
    v = (axes * angles[:, None]).double()
    R = axis_angle_to_matrix(v)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(200, 3, 3), atol=1e-9)
    back = matrix_to_axis_angle(R)
    assert torch.allclose(axis_angle_to_matrix(back), R, atol=1e-6)
    # the two axis-angle branches at pi (what the expert's right-arm target flips between) encode alike
    codec = ActionCodec(18, (6, 9))
    a = torch.zeros(2, 18)
    a[0, 9:12] = torch.tensor([math.pi - 1e-3, 0.02, 0.0])
    a[1, 9:12] = -a[0, 9:12] * (2 * math.pi - a[0, 9:12].norm()) / a[0, 9:12].norm()
    e = codec.encode(a)
    assert e.shape == (2, 24) and torch.allclose(e[0], e[1], atol=1e-5)
    x = torch.randn(50, 18, generator=g)
    x[:, 6:12] = torch.nn.functional.normalize(x[:, 6:12].reshape(50, 2, 3), dim=-1).reshape(50, 6) * 2.0
    y = codec.decode(codec.encode(x))
    keep = [i for i in range(18) if not 6 <= i < 12]
    assert torch.allclose(y[:, keep], x[:, keep])
    assert torch.allclose(axis_angle_to_matrix(y[:, 9:12]), axis_angle_to_matrix(x[:, 9:12]), atol=1e-5)
    assert codec.encoded_index(14) == 20 and codec.encoded_index(3) == 3
    with pytest.raises(ValueError):
        codec.encoded_index(7)


def test_binary_dims_snap_to_the_demonstrated_values():
    demo = torch.zeros(6, 18)
    demo[:, 15] = torch.tensor([0.0, 1, 0, 1, 1, 0])     # spindle: off 0, on 1 (off sits at the env's threshold)
    demo[:, 16] = torch.tensor([-1.0, 0, 1, 1, -1, 0])   # gripper: -1 and 0 open, 1 closed
    codec = ActionCodec.fit(demo, (6, 9), binary_dims=(15, 16))
    assert codec.binary == {15: (0.0, 1.0), 16: (-1.0, 1.0)}
    e = codec.encode(demo)
    e[:, codec.encoded_index(15)] = torch.tensor([0.04, 0.49, 0.5, 0.93, -0.2, 1.1])
    e[:, codec.encoded_index(16)] = torch.tensor([-0.9, -0.01, 0.0, 0.3, 0.97, -1.0])
    out = codec.decode(e)
    assert out[:, 15].tolist() == [0, 0, 1, 1, 0, 1]
    assert out[:, 16].tolist() == [-1, -1, 1, 1, 1, -1]
    assert ActionCodec.from_state_dict(codec.state_dict()).binary == codec.binary
    with pytest.raises(ValueError, match="constant"):
        ActionCodec.fit(demo, (6, 9), binary_dims=(17,))


def test_history_padding_and_action_queue():
    h = ObsHistory(3)
    h.push(torch.tensor([[1.0], [10.0]]))
    assert torch.equal(h.get()[:, :, 0], torch.tensor([[1.0, 1, 1], [10, 10, 10]]))
    h.push(torch.tensor([[2.0], [20.0]]))
    assert torch.equal(h.get()[:, :, 0], torch.tensor([[1.0, 1, 2], [10, 10, 20]]))
    h.clear()
    h.push(torch.tensor([[5.0], [6.0]]))
    assert torch.equal(h.get()[:, :, 0], torch.tensor([[5.0, 5, 5], [6, 6, 6]]))
    q = ActionQueue()
    assert q.empty
    q.push(torch.arange(8.0).reshape(2, 4, 1))
    assert [q.pop()[:, 0].tolist() for _ in range(4)] == [[0, 4], [1, 5], [2, 6], [3, 7]]
    assert q.empty
    with pytest.raises(RuntimeError):
        q.pop()


def _model(obs_dim=3, act_dim=2, **kw):
    torch.manual_seed(0)
    return DiffusionModel(DiffusionConfig(**SMALL, **kw), obs_dim, act_dim).eval()


def test_ddim_sampling_reproducible():
    m = _model()
    obs = torch.randn(4, 2, 3)
    noise = torch.randn(4, 16, 2)
    a = m.sample(obs, noise=noise)
    b = m.sample(obs, noise=noise)
    assert a.shape == (4, 16, 2) and torch.equal(a, b)
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    assert torch.equal(m.sample(obs, generator=g1), m.sample(obs, generator=g2))
    assert not torch.equal(m.sample(obs, generator=torch.Generator().manual_seed(8)), m.sample(obs, generator=g1))
    assert a.abs().max() <= 1.0 + 1e-6, "clip_sample keeps the final sample in the normalised range"
    ddpm = m.sample(obs, noise=noise, method="ddpm", generator=torch.Generator().manual_seed(1))
    assert ddpm.shape == a.shape


def test_sampling_hooks_called_on_the_right_steps():
    m = _model()
    calls = []

    def guide(k, x, x0):
        calls.append(("guide", k))
        assert x.shape == x0.shape == (1, 16, 2)
        return x

    def project(k, x, x0):
        calls.append(("project", k))
        return torch.zeros_like(x)

    out = m.sample(torch.randn(1, 2, 3), noise=torch.randn(1, 16, 2), guide=guide, project=project, k_c=12)
    assert [k for n, k in calls if n == "guide"] == [90, 84, 78, 72, 66, 60, 54, 48, 42, 36, 30, 24, 18]
    assert [k for n, k in calls if n == "project"] == [12, 6, 0]
    assert torch.all(out == 0), "the projection of the last step is what comes out"
    calls.clear()
    m.sample(torch.randn(1, 2, 3), noise=torch.randn(1, 16, 2), guide=guide)
    assert len(calls) == 16 and all(n == "guide" for n, _ in calls)


def test_loss_falls_on_a_tiny_dataset():
    """Actions are a deterministic function of the observation; the noise-prediction loss must fall."""
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(256, 2, 3, generator=g) * 2 - 1
    t = torch.linspace(0, 1, 16)
    act = torch.stack([torch.sin(3 * obs[:, -1, :1] + t), torch.cos(2 * obs[:, -1, 1:2] - t)], dim=-1)
    m = _model().train()
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(1)
    losses = []
    for step in range(300):
        idx = torch.randint(0, 256, (64,), generator=gen)
        loss = m.loss(obs[idx], act[idx], generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    assert last < 0.35 * first, (first, last)
