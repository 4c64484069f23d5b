"""``dp``: Diffusion Policy (Chi et al., 2023) on the shared diffusion core: no stage model, no constraints.

Checkpoint: ``--checkpoint PATH`` or, by default, the shipped ``srdp_bench/data/checkpoints/dp_<task>.pt``
(trained with ``python -m srdp_bench.train --policy dp --task <task>``; see ``docs/training.md``).
"""

from __future__ import annotations

from pathlib import Path

from srdp_bench.diffusion.checkpoint import checkpoint_or_shipped, load_checkpoint
from srdp_bench.diffusion.policy import DiffusionPolicy
from srdp_bench.policies import register_policy
from srdp_bench.training import MethodTrainer, register_trainer

NAME = "dp"


class DPPolicy(DiffusionPolicy):
    """The plain receding-horizon diffusion policy (everything is in :class:`DiffusionPolicy`)."""


@register_trainer(NAME)
class DPTrainer(MethodTrainer):
    """Noise-prediction loss of the bare core; the defaults of :class:`MethodTrainer` are DP."""

    policy_cls = DPPolicy


def load_dp(env, path: Path) -> DPPolicy:
    payload = load_checkpoint(path, policy=NAME)
    return DPPolicy.from_payload(payload, env, source=str(path))


@register_policy(NAME)
def make_dp_policy(env, task: str, checkpoint: Path | None) -> DPPolicy:
    path = checkpoint_or_shipped(NAME, task, checkpoint)
    return load_dp(env, path)
