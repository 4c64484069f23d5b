"""Checkpoints: save/load gives identical actions; every broken or mismatched file is a PolicyLoadError naming it."""

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

from srdp_bench.diffusion.checkpoint import load_checkpoint, make_payload, save_checkpoint
from srdp_bench.diffusion.codec import ActionCodec
from srdp_bench.diffusion.model import DiffusionConfig, DiffusionModel
from srdp_bench.diffusion.normalizer import MinMaxNormalizer
from srdp_bench.diffusion.policy import DiffusionPolicy
from srdp_bench.policies import PolicyLoadError, make_policy

torch.set_num_threads(1)
OBS, ACT = 5, 18


class FakeEnv:
    """What a learned policy may read from the env: spaces, spec id, the task version it publishes."""

    def __init__(self, obs_dim=OBS, act_dim=ACT, env_id="CoatingPolishing-v1", version="synthetic-0"):
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.single_action_space = gym.spaces.Box(-1, 1, (act_dim,), np.float32)
        self.spec = SimpleNamespace(id=env_id)
        self.task_spec = SimpleNamespace(version=version)

    @property
    def unwrapped(self):
        return self


def payload(dtype=torch.float32, policy="dp"):
    cfg = DiffusionConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16)
    codec = ActionCodec(ACT, (6, 9))
    torch.manual_seed(0)
    model = DiffusionModel(cfg, OBS, codec.encoded_dim)
    g = torch.Generator().manual_seed(0)
    norm = {"obs": MinMaxNormalizer.fit(torch.randn(100, OBS, generator=g)),
            "action": MinMaxNormalizer.fit(codec.encode(torch.rand(100, ACT, generator=g)))}
    return make_payload(policy, model_config=cfg.to_dict(), obs_shape=(OBS,), action_dim=ACT, normalizers=norm,
                        model_state=model.state_dict(), action_codec=codec.state_dict(), dtype=dtype,
                        meta={"env_id": "srdp_bench.tasks:CoatingPolishing-v1", "task_version": "synthetic-0"})


def rollout(policy, seed=3, steps=20):
    policy.reset(seed=seed)
    g = torch.Generator().manual_seed(11)
    return torch.stack([policy.act(torch.randn(2, OBS, generator=g)) for _ in range(steps)])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_save_load_gives_identical_actions(tmp_path, dtype):
    p = payload(dtype)
    path = save_checkpoint(tmp_path / "ck.pt", p)
    a = rollout(DiffusionPolicy.from_payload(p, FakeEnv()))
    b = rollout(DiffusionPolicy.from_payload(load_checkpoint(path, policy="dp"), FakeEnv(), source=str(path)))
    assert a.shape == (20, 2, ACT) and torch.isfinite(a).all()
    assert torch.equal(a, b)
    pol = DiffusionPolicy.from_payload(p, FakeEnv())
    assert torch.equal(rollout(pol, seed=3), rollout(pol, seed=3)), "reset(seed) makes an episode repeatable"
    assert not torch.equal(rollout(pol, seed=3), rollout(pol, seed=4))
    assert pol.chunks == 4 * 3, "20 steps with Ta=8 need 3 chunks per episode"


def test_dp_loads_through_the_registry(tmp_path):
    path = save_checkpoint(tmp_path / "dp.pt", payload())
    pol = make_policy("dp", FakeEnv(), "coating", checkpoint=path)
    assert rollout(pol, steps=2).shape == (2, 2, ACT)
    with pytest.raises(PolicyLoadError, match="srdp"):
        make_policy("dp", FakeEnv(), "coating", checkpoint=save_checkpoint(tmp_path / "s.pt", payload(policy="srdp")))


def test_missing_default_checkpoint_names_where_it_looked():
    with pytest.raises(PolicyLoadError, match=r"dp_nosuchtask\.pt"):
        make_policy("dp", FakeEnv(), "nosuchtask")


def test_corrupt_and_truncated_files(tmp_path):
    good = save_checkpoint(tmp_path / "good.pt", payload()).read_bytes()
    cases = {
        "truncated.pt": good[: len(good) // 2],
        "garbage.pt": bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)),
        "empty.pt": b"",
    }
    for name, data in cases.items():
        f = tmp_path / name
        f.write_bytes(data)
        with pytest.raises(PolicyLoadError, match=name):
            make_policy("dp", FakeEnv(), "coating", checkpoint=f)
    with pytest.raises(PolicyLoadError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(PolicyLoadError, match="not an srdp-bench policy checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")


def test_mismatched_checkpoints(tmp_path):
    p = payload()
    with pytest.raises(PolicyLoadError, match="shape"):
        DiffusionPolicy.from_payload(p, FakeEnv(obs_dim=OBS + 1), source="x.pt")
    with pytest.raises(PolicyLoadError, match="InnerCavity"):
        DiffusionPolicy.from_payload(p, FakeEnv(env_id="InnerCavityFinishing-v1"), source="x.pt")
    bad = dict(p, model_config=dict(p["model_config"], down_dims=[16, 32, 64]))
    path = save_checkpoint(tmp_path / "bad.pt", bad)
    with pytest.raises(PolicyLoadError, match=r"bad\.pt.*does not fit"):
        make_policy("dp", FakeEnv(), "coating", checkpoint=path)
    with pytest.warns(UserWarning, match="task version"):
        DiffusionPolicy.from_payload(p, FakeEnv(version="coating-9.9"))
