"""What the harness knows of a task env (:class:`TaskInfo`, from what the task publishes) and the
constants of a result row."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import numpy as np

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
    """What the harness needs to know about a task env (read once per env)."""

    task: str
    env_id: str
    version: str
    stage_names: tuple[str, ...]
    kinds: tuple[str, ...]
    stages: tuple          # the env config's StageSpec rows
    flag_names: tuple[str, ...]
    raw_names: tuple[str, ...]
    dt: float
    process: dict
    act_low: np.ndarray
    act_high: np.ndarray

    @classmethod
    def from_env(cls, task: str, env) -> "TaskInfo":
        """From what the env publishes: its ``task_spec`` (:mod:`srdp_bench.tasks.task_spec`), flag and
        raw signal names, action space and gymnasium spec."""
        u = env.unwrapped
        spec = u.task_spec
        space = u.single_action_space
        return cls(task=task, env_id=u.spec.id if u.spec is not None else type(u).__name__,
                   version=str(spec.version), stage_names=tuple(spec.stage_names), kinds=tuple(spec.stage_kinds),
                   stages=tuple(spec.stages), flag_names=tuple(u.flag_names), raw_names=tuple(getattr(u, "raw_names", ())),
                   dt=float(spec.dt), process=dict(spec.process),
                   act_low=np.asarray(space.low, dtype=np.float64), act_high=np.asarray(space.high, dtype=np.float64))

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
