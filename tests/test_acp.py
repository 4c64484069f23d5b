"""ACP: stiffness rule, admittance law, labels, trainer and policy on a tiny synthetic demo file (fast, CPU)."""

import json
import math
from types import SimpleNamespace

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch

from _tiny_training import tiny_config, tiny_run
from srdp_bench.dataset import DemoDataset, write_synthetic_demos
from srdp_bench.diffusion.checkpoint import save_checkpoint
from srdp_bench.policies import PolicyLoadError, available_policies, make_policy
from srdp_bench.training import available_trainers, get_trainer

from srdp_bench.baselines.acp import (ACPPolicy, ACPTrainConfig, StiffnessRule, acp_labels, acp_to_env,
                                      admittance_force, stiffness_from_force, tool_axis)

torch.set_num_threads(1)
DOWN = torch.tensor([math.pi, 0.0, 0.0])   # rotation by pi about x: tool z axis = world -z


class FakeEnv:
    """The spaces, spec id and task version a learned policy may read; force bound ``force_max``."""

    def __init__(self, obs_dim=6, act_dim=18, force_max=25.0):
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        hi = np.ones(act_dim, np.float32)
        if act_dim > 14:
            hi[14] = force_max
        self.single_action_space = gym.spaces.Box(-hi, hi, dtype=np.float32)
        self.spec = SimpleNamespace(id="CoatingPolishing-v1")
        self.cfg = {"version": "synthetic-0"}

    @property
    def unwrapped(self):
        return self


# ---------------------------------------------------------------------- stiffness rule
def test_stiffness_rule_values_and_monotone():
    rule = StiffnessRule(f_low=1.0, f_high=10.0, k_max=2000.0, k_min=400.0)
    F = torch.tensor([0.0, 0.5, 1.0, 5.5, 10.0, 12.0, 100.0, -0.5, -5.5, -20.0])
    k = stiffness_from_force(F, rule)
    want = torch.tensor([2000.0, 2000.0, 2000.0, 1200.0, 400.0, 400.0, 400.0, 2000.0, 1200.0, 400.0])
    assert torch.allclose(k, want)
    grid = torch.linspace(0, 20, 401)
    kg = stiffness_from_force(grid, rule)
    assert (kg[1:] <= kg[:-1]).all() and (kg[1:] < kg[:-1]).any()
    assert torch.allclose(stiffness_from_force(torch.tensor([3.0]), StiffnessRule(k_min=700.0, k_max=700.0)),
                          torch.tensor([700.0]))


@pytest.mark.parametrize("kw, match", [(dict(f_low=10.0, f_high=10.0), "f_low"), (dict(k_min=3000.0), "k_min"),
                                       (dict(f_low=-1.0), "f_low"), (dict(k_max=float("nan")), "k_max"),
                                       (dict(f_high=float("inf")), "f_high"), (dict(k_min=0.0), "k_min")])
def test_stiffness_rule_rejects_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        StiffnessRule(**kw)


# ---------------------------------------------------------------------- admittance
def test_admittance_force_along_the_tool_axis():
    assert torch.allclose(tool_axis(DOWN), torch.tensor([0.0, 0.0, -1.0]), atol=1e-6)
    p = torch.tensor([0.1, -0.2, 0.3])
    k = torch.tensor(1000.0)
    below = p + torch.tensor([0.0, 0.0, -0.005])                          # 5 mm into the surface
    assert math.isclose(float(admittance_force(p, DOWN, below, k, 40.0)), 5.0, rel_tol=1e-4)
    side = p + torch.tensor([0.004, -0.003, 0.0])                          # perpendicular to the axis
    assert abs(float(admittance_force(p, DOWN, side, k, 40.0))) < 1e-6
    above = p + torch.tensor([0.0, 0.0, 0.005])                            # pulling away: no force
    assert float(admittance_force(p, DOWN, above, k, 40.0)) == 0.0
    deep = p + torch.tensor([0.0, 0.0, -1.0])
    assert float(admittance_force(p, DOWN, deep, k, 40.0)) == 40.0
    assert float(admittance_force(p, DOWN, deep, k, 25.0)) == 25.0
    assert float(admittance_force(p, DOWN, above, torch.tensor(-1000.0), 40.0)) == 0.0   # k < 0 counts as 0
    # a tilted axis: the offset is projected on it
    r = torch.tensor([0.0, 0.3, 0.0])
    ax = tool_axis(r)
    got = admittance_force(p, r, p + 0.01 * ax + 0.02 * torch.linalg.cross(ax, torch.tensor([1.0, 0, 0])), k, 40.0)
    assert math.isclose(float(got), 10.0, rel_tol=1e-4)


def test_acp_to_env_drops_the_virtual_target_and_zeroes_non_finite_forces():
    acp = torch.zeros(2, 3, 21)
    acp[..., 9:12] = DOWN
    acp[..., 14] = 800.0
    acp[..., 15:18] = torch.tensor([1.0, 0.0, 1.0])
    acp[..., 18:21] = acp[..., 3:6] + torch.tensor([0.0, 0.0, -0.01])      # 10 mm -> 8 N
    acp[1, 2, 18] = float("nan")
    env, bad = acp_to_env(acp, 40.0)
    assert env.shape == (2, 3, 18) and bad.shape == (2, 3)
    assert int(bad.sum()) == 1 and bool(bad[1, 2])
    assert float(env[1, 2, 14]) == 0.0
    want = torch.full((2, 3), 8.0)
    want[1, 2] = 0.0
    assert torch.allclose(env[..., 14], want, atol=1e-4)
    mask = torch.ones(18, dtype=torch.bool)
    mask[14] = False
    assert torch.equal(env[..., mask], acp[..., :18][..., mask])


# ---------------------------------------------------------------------- labels
def _random_actions(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(n, 18, generator=g) - 0.5
    a[:, 6:12] = 3.0 * (torch.rand(n, 6, generator=g) - 0.5)             # arbitrary orientations
    a[:, 14] = 99.0                                                      # the command force is not used
    return a, g


def test_labels_round_trip_to_the_measured_force():
    a, g = _random_actions(200)
    F = 30.0 * torch.rand(200, generator=g)
    F[:20] = 0.0
    F[20:25] = 60.0                                                      # beyond force_max
    rule = StiffnessRule()
    lab = acp_labels(a, F, rule)
    assert lab.shape == (200, 21)
    keep = torch.ones(18, dtype=torch.bool)
    keep[14] = False
    assert torch.equal(lab[:, :18][:, keep], a[:, keep])
    assert torch.allclose(lab[:, 14], stiffness_from_force(F, rule))
    assert torch.allclose(lab[:20, 18:21], a[:20, 3:6])                  # no force: virtual target = reference
    Fc = admittance_force(lab[:, 3:6], lab[:, 9:12], lab[:, 18:21], lab[:, 14], 40.0)
    assert torch.allclose(Fc, F.clamp(max=40.0), atol=1e-3)
    assert torch.allclose(acp_to_env(lab, 40.0)[0][:, 14], F.clamp(max=40.0), atol=1e-3)
    with pytest.raises(ValueError, match="not finite"):
        acp_labels(a[:2], torch.tensor([1.0, float("nan")]))
    with pytest.raises(ValueError, match="18"):
        acp_labels(a[:, :17], F)


# ---------------------------------------------------------------------- trainer / policy
def _force_profile(T, j):
    """Measured force (T+1,) N: free space, a contact ramp, 10-17 N polishing, release."""
    t = np.arange(T + 1)
    F = np.where((t > T // 4) & (t < 3 * T // 4), 13.0 + 3.5 * np.sin(0.4 * t + j), 0.0)
    F[T // 4 + 1] = 4.0
    return F.astype(np.float32)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = write_synthetic_demos(tmp_path_factory.mktemp("demos") / "coating_expert.h5", lengths=(30, 34),
                                 obs_dim=6, action_dim=18, num_stages=3, pattern="smooth", seed=2)
    with h5py.File(path, "r+") as f:
        for j, key in enumerate(sorted(f)):
            a = f[key]["actions"][()]
            a[:, 3:6] = 0.2 + 0.05 * a[:, 3:6]                           # right-arm positions (m)
            a[:, 9:12] = DOWN.numpy() + 0.05 * a[:, 9:12]                 # tool roughly pointing down
            a[:, 15:18] = (a[:, 15:18] > 0).astype(np.float32)           # two-valued tool modes
            f[key]["actions"][...] = a
            proc = f[key]["process"][()]
            proc[:, 0] = _force_profile(len(a), j)
            f[key]["process"][...] = proc
    meta_path = path.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    meta["process_signals"] = {"force": "N", "b": "1", "c": "1"}
    meta_path.write_text(json.dumps(meta))
    return path


def make_cfg(demos, tmp_path, **kw):
    return tiny_config(ACPTrainConfig, "acp", demos, tmp_path, **{"steps": 6, **kw})


@pytest.fixture(scope="module")
def trained(demos, tmp_path_factory):
    return tiny_run(make_cfg(demos, tmp_path_factory.mktemp("train")))[0]


def test_registered():
    assert "acp" in available_policies() and "acp" in available_trainers()


@pytest.mark.parametrize("kw, flag", [(dict(f_low=12.0), "--f-low"), (dict(k_min=5000.0), "--k-min"),
                                      (dict(k_max=-1.0), "--k-max"), (dict(f_high=float("nan")), "--f-high")])
def test_config_validation(demos, tmp_path, kw, flag):
    with pytest.raises(ValueError, match=flag):
        make_cfg(demos, tmp_path, **kw)


def test_dataset_holds_acp_labels_from_measured_force(trained, demos):
    ds = trained.ds
    raw = DemoDataset(demos)
    force = raw.signal_after_actions("force")
    assert ds.action_dim == 21 and force.abs().max() > 10
    assert torch.allclose(ds.actions, acp_labels(raw.actions, force, StiffnessRule()))
    assert trained.codec.raw_dim == 21 and trained.codec.encoded_dim == 27
    assert set(trained.codec.binary) == {15, 16, 17}
    payload = trained.payload("export")
    assert payload["action_dim"] == 21
    mc = payload["method_config"]
    assert mc["env_action_dim"] == 18 and mc["force_max"] == 40.0
    assert (mc["f_low"], mc["f_high"], mc["k_max"], mc["k_min"]) == (1.0, 10.0, 2000.0, 400.0)


def test_demos_without_force_signal_fail_clearly(tmp_path):
    path = write_synthetic_demos(tmp_path / "coating_expert.h5", lengths=(20,), obs_dim=6, action_dim=18,
                                 pattern="smooth")
    with pytest.raises(ValueError, match="force"):
        get_trainer("acp").dataset(make_cfg(path, tmp_path))


def test_policy_maps_chunks_through_the_admittance_law(trained, tmp_path):
    payload = trained.payload("export")
    pol = ACPPolicy.from_payload(payload, FakeEnv(force_max=25.0))
    assert pol.force_max == 25.0                                         # the env's action bound
    assert ACPPolicy.from_payload(payload, None).force_max == 40.0       # else the task file's, from training
    obs = trained.ds.get_batch(torch.arange(3) * 9)["obs"]
    noise = torch.randn(3, 16, pol.codec.encoded_dim, generator=torch.Generator().manual_seed(4))
    env = pol.predict_chunk(obs, noise=noise)
    acp = pol.last_acp_chunk
    assert env.shape == (3, 16, 18) and acp.shape == (3, 16, 21)
    want = admittance_force(acp[..., 3:6], acp[..., 9:12], acp[..., 18:21], acp[..., 14], 25.0)
    assert torch.isfinite(want).all() and pol.nonfinite_forces == 0
    assert torch.allclose(env[..., 14], want)
    assert not torch.allclose(env[..., 14], acp[..., 14])               # slot 14 is a force now, not k
    assert torch.equal(env[..., :14], acp[..., :14]) and torch.equal(env[..., 15:], acp[..., 15:18])
    # the shipped file and the registry give the same actions
    path = save_checkpoint(tmp_path / "acp_coating.pt", payload)
    pol2 = make_policy("acp", FakeEnv(force_max=25.0), "coating", path)
    assert isinstance(pol2, ACPPolicy)
    assert torch.equal(pol2.predict_chunk(obs, noise=noise), env)
    pol2.reset(seed=1)
    a = pol2.act(trained.ds.obs[:2])
    assert a.shape == (2, 18) and torch.isfinite(a).all() and (a[:, 14] >= 0).all() and (a[:, 14] <= 25).all()


def test_checkpoint_without_or_with_wrong_env_action_dim_is_rejected(trained):
    payload = trained.payload("export")
    bad = dict(payload, method_config={k: v for k, v in payload["method_config"].items() if k != "env_action_dim"})
    with pytest.raises(PolicyLoadError, match="env_action_dim"):
        ACPPolicy.from_payload(bad, FakeEnv())
    wrong = dict(payload, method_config=dict(payload["method_config"], env_action_dim=21))
    with pytest.raises(PolicyLoadError, match="env_action_dim 21"):
        ACPPolicy.from_payload(wrong, None)
    with pytest.raises(PolicyLoadError, match="18-d actions, the env takes 17"):
        ACPPolicy.from_payload(payload, FakeEnv(act_dim=17))
    norule = dict(payload, method_config=dict(payload["method_config"], k_min=9000.0))
    with pytest.raises(PolicyLoadError, match="stiffness rule"):
        ACPPolicy.from_payload(norule, None)
