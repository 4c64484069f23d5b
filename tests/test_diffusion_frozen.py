"""Frozen-graph sampling: the same samples as eager, fresh weights after training, eager as the fallback."""

import copy

import pytest
import torch
from torch import nn

from srdp_bench.diffusion.frozen import SAMPLING_ENV_VAR, FrozenModule, default_sampling_backend, sampling_backend
from srdp_bench.diffusion.model import DiffusionConfig, DiffusionModel

torch.set_num_threads(1)
SMALL = DiffusionConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16)


def _model(extra: int = 0) -> DiffusionModel:
    torch.manual_seed(0)
    return DiffusionModel(SMALL, (7,), 5, extra_cond_dim=extra).eval()


def _sample(model, B, extra, backend, seed=3):
    torch.manual_seed(1)
    obs, e = torch.randn(B, 2, 7), (torch.randn(B, extra) if extra else None)
    return model.sample(obs, e, generator=torch.Generator().manual_seed(seed), backend=backend)


@pytest.mark.parametrize("extra", [0, 4])
@pytest.mark.parametrize("B", [1, 3])
def test_frozen_sampling_equals_eager_bit_for_bit(extra, B):
    m = _model(extra)
    eager = _sample(m, B, extra, "eager")
    frozen = _sample(m, B, extra, "frozen")
    assert torch.equal(eager, frozen)
    assert len(m.frozen_denoiser._graphs) == 1, "the frozen backend must have built (and used) a graph"


def test_a_weight_update_rebuilds_the_graph():
    m = _model()
    before = _sample(m, 1, 0, "frozen")
    with torch.no_grad():                       # an optimizer step or load_state_dict: in place
        for p in m.denoiser.parameters():
            p.mul_(1.01)
    after = _sample(m, 1, 0, "frozen")
    assert not torch.equal(before, after)
    assert torch.equal(after, _sample(m, 1, 0, "eager"))
    state = copy.deepcopy(_model().state_dict())
    m.load_state_dict(state)
    assert torch.equal(_sample(m, 1, 0, "frozen"), before)


def test_training_mode_grad_and_copies_use_the_right_module():
    m = _model()
    x, k, c = torch.randn(1, 16, 5), torch.tensor([3]), torch.randn(1, 14)
    m.train()
    assert m.frozen_denoiser.runner(x, k, c, None) is m.denoiser
    m.eval()
    assert m.frozen_denoiser.runner(x, k, c, None) is m.denoiser, "grad is enabled here: eager"
    ref = _sample(m, 1, 0, "frozen")
    m2 = copy.deepcopy(m)
    assert m2.frozen_denoiser.net is m2.denoiser and not m2.frozen_denoiser._graphs
    assert torch.equal(_sample(m2, 1, 0, "frozen"), ref)


def test_backend_selection_and_its_errors(monkeypatch):
    monkeypatch.delenv(SAMPLING_ENV_VAR, raising=False)
    assert default_sampling_backend() == "frozen"
    monkeypatch.setenv(SAMPLING_ENV_VAR, "eager")
    assert default_sampling_backend() == "eager"
    m = _model()
    _sample(m, 1, 0, None)
    assert not m.frozen_denoiser._graphs, f"{SAMPLING_ENV_VAR}=eager must not build graphs"
    with sampling_backend("frozen"):
        assert default_sampling_backend() == "frozen"
    monkeypatch.setenv(SAMPLING_ENV_VAR, "jit")
    with pytest.raises(ValueError, match=f"{SAMPLING_ENV_VAR}='jit'.*frozen, eager"):
        default_sampling_backend()
    with pytest.raises(ValueError, match="unknown sampling backend 'jit'"):
        m.sample(torch.randn(1, 2, 7), backend="jit")


class _Untraceable(nn.Module):
    def forward(self, x):
        return x * 2, "not a tensor"


def test_an_untraceable_module_warns_once_and_runs_eagerly():
    f = FrozenModule(_Untraceable().eval())
    x = torch.ones(2)
    with torch.no_grad():
        with pytest.warns(UserWarning, match="eager"):
            out = f(x)
        assert torch.equal(out[0], x * 2)
        assert f.runner(x) is f.net


@pytest.mark.parametrize("B", [1, 3, 8])
def test_srdp_stage_embedding_frozen_equals_eager_bit_for_bit(B):
    """SRDP computes its stage condition e = MLP_s(z) through a frozen graph at every chunk; it must
    be eager's."""
    from srdp_bench.baselines.srdp import SRDPModel

    torch.manual_seed(0)
    m = SRDPModel(SMALL, (7,), 5, num_stages=4, stage_history=8, stage_hidden=16, stage_embed_dim=4).eval()
    z = torch.softmax(torch.randn(B, 4), -1)
    with torch.no_grad():
        with sampling_backend("eager"):
            want = m.condition(z)
        with sampling_backend("frozen"):
            got = m.condition(z)
    assert torch.equal(got, want) and m.frozen_stage_embed._graphs, "the frozen graph must have been used"
    m.train()                                          # training: the eager module, with gradients
    assert m.condition(z).requires_grad and m.frozen_stage_embed.runner(z) is m.stage_embed
