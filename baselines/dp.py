"""``dp``: Diffusion Policy (Chi et al., 2023) on the shared diffusion core: no stage model, no constraints.

Checkpoint: ``--checkpoint PATH`` or, by default, the shipped ``srdp_bench/data/checkpoints/dp_<task>.pt``
(trained with ``python -m srdp_bench.train --policy dp --task <task>``; see ``docs/training.md``).
"""

from __future__ import annotations

from srdp_bench.diffusion.policy import DiffusionPolicy
from srdp_bench.training import MethodTrainer, register_method

NAME = "dp"


class DPPolicy(DiffusionPolicy):
    """The plain receding-horizon diffusion policy (everything is in :class:`DiffusionPolicy`)."""


@register_method(NAME)
class DPTrainer(MethodTrainer):
    """Noise-prediction loss of the bare core; the defaults of :class:`MethodTrainer` are DP."""

    policy_cls = DPPolicy
