"""srdp-bench tasks (the ``srdp_bench.tasks`` package).

Importing this package registers every srdp-bench environment with gymnasium:
``CoatingPolishing-v1`` (``coating_polishing``) and ``InnerCavityFinishing-v1``
(``inner_cavity_finishing``). ``TASK_ENV_IDS`` maps the short task names used by
the CLIs to env ids; ``make_expert`` builds the scripted expert of an env's task.
"""

from . import coating_polishing, inner_cavity_finishing
from .coating_expert import CoatingExpert
from .inner_expert import InnerExpert
from .task_spec import ACTION_LAYOUT, TASK_ENV_IDS, ActionLayout, TaskSpec, task_spec
_EXPERTS = {"CoatingPolishing-v1": CoatingExpert, "InnerCavityFinishing-v1": InnerExpert}


def make_expert(env, seed: int = 0, faults: tuple[str, ...] = (), process_override=None):
    """Scripted expert for the unwrapped task env ``env``; ``faults`` and ``process_override``
    (process-stage name -> fixed (F N, v m/s, omega rpm)) as in ``tasks/expert_common.py``."""
    env_id = env.spec.id if env.spec is not None else None
    if env_id not in _EXPERTS:
        raise KeyError(f"no scripted expert for env {env_id!r}; known: {', '.join(_EXPERTS)}")
    return _EXPERTS[env_id](env, seed=seed, faults=faults, process_override=process_override)


__all__ = ["coating_polishing", "inner_cavity_finishing", "TASK_ENV_IDS", "make_expert", "task_spec", "TaskSpec",
           "ActionLayout", "ACTION_LAYOUT"]
