"""On-policy relabelling (``srdp-demos --policy``): the policy drives the expert's traverses, the expert labels."""

import json

import h5py
import numpy as np
import pytest
import torch

from srdp_bench.demos import DemoConfig, main, record
from srdp_bench.policies import Policy, register_policy
from srdp_bench.tasks import make_expert

OFFSET = torch.tensor([0.0, 0.004, 0.0])   # m, on the spindle arm's target: a policy that errs sideways


class SidewaysExpert(Policy):
    """The scripted expert with a constant 4 mm error on its polishing target, as a learned policy's chunk
    error (test double: it reads the scene, which a learned policy may not)."""

    def __init__(self, env):
        self.env, self.calls = env.unwrapped, 0
        self.expert = make_expert(self.env, seed=0)

    def reset(self, seed=None):
        self.expert.reset(seed)

    def act(self, obs):
        self.calls += 1
        a = self.expert.act(obs).clone()
        a[:, 3:6] += OFFSET
        return a


class StallingExpert(SidewaysExpert):
    """The expert's commands with the polishing arm held where it is: a policy that stops on the path."""

    def act(self, obs):
        self.calls += 1
        a = self.expert.act(obs).clone()
        a[:, 3:6] = self.env.controller.ref_pos[:, 1].to(a)
        return a


@register_policy("test-sideways-expert")
def _make(env, task, checkpoint):
    return SidewaysExpert(env)


@register_policy("test-stalling-expert")
def _make_stalling(env, task, checkpoint):
    return StallingExpert(env)


def test_the_policy_runs_the_traverses_and_the_expert_labels_every_step(tmp_path):
    record(DemoConfig(task="coating", n=1, out=tmp_path, seed=24, policy="test-sideways-expert", policy_share=1.0))
    meta = json.loads((tmp_path / "coating_expert.json").read_text())
    assert meta["relabel"] == dict(policy="test-sideways-expert", share=1.0, checkpoint=None, checkpoint_sha256=None)
    with h5py.File(tmp_path / "coating_expert.h5", "r") as f:
        g = f["traj_0"]
        executed, label, drove = g["actions"][()], g["expert_actions"][()], g["policy_drove"][()]
        stage, process = g["stage"][()], g["process"][()]
    assert drove.shape == (len(executed),) and 100 < drove.sum() < len(executed)
    shift = executed[:, 3:6] - label[:, 3:6]
    np.testing.assert_allclose(shift[drove], np.broadcast_to(OFFSET.numpy(), shift[drove].shape), atol=1e-6)
    assert np.array_equal(executed[~drove], label[~drove]), "the expert runs its own commands elsewhere"
    # the policy drives only while polishing: a process stage, the spindle on, the disc pressed
    polish = [i for i, n in enumerate(meta["stage_names"]) if n.endswith("_polishing")]
    assert set(np.unique(stage[:-1][drove])) <= set(polish)
    assert (label[drove, 15] > 0).all() and (process[:-1][drove, 0] > 0.5).mean() > 0.9


def test_the_labels_stay_near_a_tool_that_stops(tmp_path):
    """The expert's traverse point may lead the tool a little (around corners), but does not run away
    from a tool that stands still: its label is a way back from the state the policy left."""
    record(DemoConfig(task="coating", n=1, out=tmp_path, seed=25, policy="test-stalling-expert", policy_share=1.0))
    with h5py.File(tmp_path / "coating_expert.h5", "r") as f:
        executed, label, drove = f["traj_0/actions"][()], f["traj_0/expert_actions"][()], f["traj_0/policy_drove"][()]
    assert drove.sum() > 100
    lead = np.linalg.norm(label[drove, 3:6] - executed[drove, 3:6], axis=1)
    assert lead.max() < 0.015, f"the label runs {lead.max() * 1000:.0f} mm ahead of the stalled tool"


def test_bad_relabelling_options_are_refused_in_one_line(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"--policy-share must lie in \(0, 1\]"):
        DemoConfig(policy="dp", policy_share=0.0)
    with pytest.raises(ValueError, match="--checkpoint needs --policy"):
        DemoConfig(checkpoint=tmp_path / "x.pt")
    with pytest.raises(ValueError, match="choose one"):
        DemoConfig(policy="dp", noise_mm=2.0)
    with pytest.raises(ValueError, match="not the expert"):
        DemoConfig(policy="expert")
    with pytest.raises(ValueError, match="no such file"):
        DemoConfig(policy="dp", checkpoint=tmp_path / "missing.pt")
    assert main(DemoConfig(policy="no-such-policy", out=tmp_path / "out")) == 2
    err = capsys.readouterr().err
    assert "unknown policy 'no-such-policy'; valid:" in err and "dp" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "coating_expert.h5").exists()
