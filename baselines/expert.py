"""``expert``: the task's scripted expert (the paper's "Human" row), the only privileged policy."""

from __future__ import annotations

from pathlib import Path

import torch

from srdp_bench.policies import Policy, register_policy


class ExpertPolicy(Policy):
    """Wraps the scripted expert of the env's task; it reads the env's privileged state."""

    privileged = True

    def __init__(self, env):
        from srdp_bench.tasks import make_expert

        self.expert = make_expert(env.unwrapped, seed=0)

    def reset(self, seed: int | None = None) -> None:
        self.expert.reset(seed)

    def on_prompt(self, stage: int) -> None:
        """Restart the expert's plan at the prompted stage's first phase."""
        self.expert.on_prompt(stage)

    def act(self, obs) -> torch.Tensor:
        return self.expert.act(obs)


@register_policy("expert")
def make_expert_policy(env, task: str, checkpoint: Path | None) -> ExpertPolicy:
    if checkpoint is not None:
        raise ValueError("the scripted expert takes no checkpoint")
    return ExpertPolicy(env)
