"""What a task publishes to policies, the constraint library, the trainer and the harness.

``task_spec("coating")`` is built from the task's data file (``tasks/data/<task>.toml``) and the
process controller's action layout; nothing outside the ``srdp_bench.tasks`` package needs an
env's private attributes or its config object to know a task. It names

* the flat action layout by name (:class:`ActionLayout`: slices of the position and axis-angle
  targets, indices of omega, v, F and the tool modes), shared by both tasks;
* the stages: names, kinds, the process stage kinds (``PROCESS_KINDS``, defined once in
  :mod:`.task_config`), each stage's row (limits and thresholds, :class:`~.task_config.StageSpec`);
* the process presets (the task file's ``[process]`` section) and the nominal roughness law they
  define (``law``, a :class:`~.process_sim.RoughnessLaw`);
* the version, control frequency and the env id the task registers.

Envs publish the same object as ``env.unwrapped.task_spec``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

from . import process_controller as pc
from .process_sim import RoughnessLaw
from .task_config import DATA_DIR, StagesView, StageSpec, TaskConfig, load_task_config

#: short task names -> env ids (the ids the task modules register with gymnasium)
TASK_ENV_IDS = {"coating": "CoatingPolishing-v1", "inner": "InnerCavityFinishing-v1"}


@dataclass(frozen=True)
class ActionLayout:
    """Where each command sits in the env's flat action (N, ``dim``), world frame, SI units."""

    dim: int = pc.ACTION_DIM
    p_left: slice = field(default_factory=lambda: pc.SL_P_LEFT)      # slices are unhashable: no plain default
    p_right: slice = field(default_factory=lambda: pc.SL_P_RIGHT)
    r_left: slice = field(default_factory=lambda: pc.SL_R_LEFT)
    r_right: slice = field(default_factory=lambda: pc.SL_R_RIGHT)
    omega: int = pc.I_OMEGA
    feed: int = pc.I_FEED
    force: int = pc.I_FORCE
    spindle: int = pc.I_SPINDLE
    grip: int = pc.I_GRIP
    vacuum: int = pc.I_VACUUM
    process_min_force: float = pc.PROCESS_MODE_MIN_FORCE
    """N: the spindle arm is in process mode when the spindle runs and F is at least this"""

    @property
    def rotvec_starts(self) -> tuple[int, int]:
        """Indices where the two axis-angle triplets start (left, right)."""
        return (self.r_left.start, self.r_right.start)

    @property
    def tool_modes(self) -> tuple[int, int, int]:
        """Indices of the two-valued tool modes (spindle on, gripper close, vacuum on; > 0 is on)."""
        return (self.spindle, self.grip, self.vacuum)


#: the flat action both tasks take
ACTION_LAYOUT = ActionLayout()


@dataclass(frozen=True)
class TaskSpec(StagesView):
    """The published facts of one task (see the module docstring)."""

    name: str
    env_id: str
    version: str
    control_freq: int
    stages: tuple[StageSpec, ...]
    process: dict[str, Any]
    action: ActionLayout = ACTION_LAYOUT

    @property
    def law(self) -> RoughnessLaw:
        """The task file's nominal roughness law (the paper's values; the env perturbs it per episode)."""
        return RoughnessLaw.from_process(self.process)

    @classmethod
    def from_config(cls, name: str, cfg: TaskConfig) -> "TaskSpec":
        return cls(name=name, env_id=TASK_ENV_IDS.get(name, ""), version=str(cfg.version),
                   control_freq=int(cfg.control_freq), stages=tuple(cfg.stages), process=dict(cfg["process"]))


@lru_cache(maxsize=None)
def _spec(path: Path, mtime_ns: int) -> TaskSpec:
    return TaskSpec.from_config(path.stem, load_task_config(path))


def task_spec(name: str) -> TaskSpec:
    """The :class:`TaskSpec` of task ``name`` (``coating``, ``inner``), read from its data file
    (cached until the file changes); an unknown name raises listing the known tasks."""
    path = DATA_DIR / f"{name}.toml"
    if not path.is_file():
        known = sorted(p.stem for p in DATA_DIR.glob("*.toml"))
        raise KeyError(f"unknown task {name!r}; known: {', '.join(known)}")
    return _spec(path, path.stat().st_mtime_ns)
