"""On-policy relabelling (DAgger; Ross et al., 2011): a learned policy drives, the scripted expert labels.

A policy trained on the expert's demonstrations errs a little in every chunk and, in closed loop,
reaches states no demonstration shows; it never learns the way back from them. Here the expert runs
the episode, and wherever its command is a feedback law of the scene (the process traverses:
:meth:`~srdp_bench.tasks.expert_common.ScriptedExpert.follows_scene`) a learned policy takes over
chunk by chunk with probability ``share``. The env runs the policy's action; the label is the
expert's own command from the state the policy left, which points back to its path. Outside those
phases the expert drives, because its phase checks (reach this point, then descend) assume it moved
the arms itself.

The policy is called every step, whoever drives, so its observation history (and SRDP's stage
belief) is the one it would have in an evaluation, and its action queue refills on the same steps:
a takeover starts exactly where the policy samples a fresh chunk.
"""

from __future__ import annotations

import numpy as np
import torch

from srdp_bench.policies import Policy

DEFAULT_CHUNK_STEPS = 8    # takeover decisions for a policy that does not say its action horizon


class OnPolicyExpert:
    """The task's scripted expert with ``policy`` taking over its scene-following phases.

    ``env``: the task env (one sub-env); ``share``: probability in (0, 1] that the policy runs a
    chunk that starts inside such a phase.
    """

    def __init__(self, env, policy: Policy, share: float):
        from srdp_bench.tasks import make_expert

        if not 0.0 < share <= 1.0:
            raise ValueError(f"the policy's share of the chunks must lie in (0, 1], got {share}")
        self.env = env.unwrapped
        if self.env.num_envs != 1:
            raise ValueError(f"on-policy relabelling runs one env at a time, got num_envs={self.env.num_envs}")
        self.policy, self.share = policy, float(share)
        self.expert = make_expert(self.env, seed=0)
        self.chunk = int(getattr(getattr(policy, "cfg", None), "action_horizon", DEFAULT_CHUNK_STEPS))
        self.rng = np.random.default_rng(0)
        self.step = 0
        self.driving = False

    def reset(self, seed: int | None = None) -> None:
        self.expert.reset(seed)
        self.policy.reset(seed)
        self.rng = np.random.default_rng([int(seed or 0), int(round(self.share * 1000))])
        self.step, self.driving = 0, False

    def act_labelled(self, obs) -> tuple[torch.Tensor, torch.Tensor, bool]:
        """(executed, label, policy_drove): the action the env runs and the expert's command, each
        (1, 18), and whether the executed one is the policy's."""
        label = self.expert.act(obs)
        proposed = self.policy.act(obs).to(label)
        feedback = self.expert.follows_scene(0)
        if self.step % self.chunk == 0:
            self.driving = feedback and bool(self.rng.random() < self.share)
        self.driving = self.driving and feedback    # the expert takes back as soon as it leaves the phase
        self.step += 1
        if self.driving:
            return proposed, label.clone(), True
        return label, label.clone(), False
