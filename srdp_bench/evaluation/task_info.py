"""What the harness knows of a task env (:class:`TaskInfo`, from what the task publishes) and the
constants of a result row."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Iterable

import numpy as np

if TYPE_CHECKING:
    from srdp_bench.tasks.task_spec import TaskSpec

ROW_SCHEMA = 1
CATEGORY_NAMES = ("", "STF", "CSF", "PPF", "OTH")
TRANSITION_REASONS = {0: "ok", 1: "out_of_order", 2: "not_started"}
VIOLATIONS = ("force_band", "feed_band", "force_rate", "feed_rate", "roughness_band")
CHAMFER_KEY = "chamfer_width_mm"
RA_PREFIX = "ra_points_"


def _r(x: float, digits: int = 6) -> float | None:
    """Round to ``digits`` significant digits; None for non-finite values (JSON has no NaN)."""
    x = float(x)
    if not math.isfinite(x):
        return None
    return float(f"{x:.{digits}g}")


# ---------------------------------------------------------------------------- task description
@dataclass
class TaskInfo:
    """What the harness needs to know about a task env (read once per env): the task's published
    :class:`~srdp_bench.tasks.task_spec.TaskSpec` (stages, limits, nominal law, action layout) and
    what only the env instance says (its id, flag and raw signal names, action bounds)."""

    task: str
    env_id: str
    spec: "TaskSpec"
    flag_names: tuple[str, ...]
    raw_names: tuple[str, ...]
    act_low: np.ndarray
    act_high: np.ndarray

    @classmethod
    def from_env(cls, task: str, env) -> "TaskInfo":
        """From what the env publishes: its ``task_spec`` (:mod:`srdp_bench.tasks.task_spec`), flag and
        raw signal names, action space and gymnasium spec."""
        u = env.unwrapped
        space = u.single_action_space
        return cls(task=task, env_id=u.spec.id if u.spec is not None else type(u).__name__, spec=u.task_spec,
                   flag_names=tuple(u.flag_names), raw_names=tuple(getattr(u, "raw_names", ())),
                   act_low=np.asarray(space.low, dtype=np.float64), act_high=np.asarray(space.high, dtype=np.float64))

    # the spec's facts the rows name (read once)
    @cached_property
    def version(self) -> str:
        return str(self.spec.version)

    @cached_property
    def stages(self) -> tuple:
        return tuple(self.spec.stages)

    @cached_property
    def stage_names(self) -> tuple[str, ...]:
        return tuple(self.spec.stage_names)

    @cached_property
    def kinds(self) -> tuple[str, ...]:
        return tuple(self.spec.stage_kinds)

    @cached_property
    def dt(self) -> float:
        return float(self.spec.dt)

    @cached_property
    def law(self):
        return self.spec.law

    def workflow_indices(self, workflow: Iterable[str] | None) -> list[int]:
        if workflow is None:
            return list(range(len(self.stage_names)))
        idx = []
        for name in workflow:
            if name not in self.stage_names:
                raise ValueError(f"workflow stage {name!r} is not a stage of {self.env_id}; "
                                 f"stages: {', '.join(self.stage_names)}")
            idx.append(self.stage_names.index(name))
        if idx != sorted(set(idx)):
            raise ValueError(f"workflow {list(workflow)} must list distinct stages in workflow order")
        return idx

    def region_stage(self, region: str) -> int | None:
        for st in self.stages:
            if st.params.get("region") == region:
                return st.index
        return None
