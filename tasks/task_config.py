"""Typed view of a task's data file (``tasks/data/<task>.toml``): layout, process law, stage table.

Stage time limits come from the scripted expert's durations: each stage records
``expert_longest_s``, the longest time the expert spent on the stage's clock over the seeds named
in ``[stage_timeouts]`` (measured with ``srdp-stage-times``, docs/evaluation.md), and its
``time_limit`` is ``max(min_s, factor * expert_longest_s)`` rounded up to a whole control step.
``max_episode_steps`` must leave room for every stage to run to its transition and time limits,
so that the cap never ends an episode before its last stage is judged.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DATA_DIR = Path(__file__).resolve().parent / "data"
STAGE_KINDS = ("stabilise", "polish", "grasp", "clean", "transport", "chamfer")
#: the stage kinds that run the material-removal process (roughness law, force and feed bands)
PROCESS_KINDS = ("polish", "chamfer")
FAILURE_CATEGORIES = ("STF", "CSF", "PPF", "OTH")

_PROCESS = ("region", "spindle_rpm", "stage_factor", "target_ra", "log_tolerance", "force_band", "feed_band",
            "force_rate", "feed_rate", "band", "coverage_required", "min_dwell", "depth_limit",
            "edge_cut_distance", "force_cv_limit", "contact_loss_limit", "n_points", "leave_time")
_REQUIRED = {
    "stabilise": ("support_force", "hold_time", "max_vibration"),
    "polish": _PROCESS,
    "chamfer": _PROCESS + ("cell_spacing", "cell_span", "removal_gain", "burr_height", "initial_width",
                           "width_per_um", "width_band", "width_std_limit", "burr_limit", "points_per_edge",
                           "point_spread"),
    "grasp": ("hold_time",),
    "clean": ("regions", "residual_dust"),
    "transport": ("lift_clearance", "rest_force", "hold_time"),
}


@dataclass(frozen=True)
class StageSpec:
    """One row of the stage table. ``params`` holds the kind-specific thresholds (units in the TOML)."""

    index: int
    name: str
    kind: str
    time_limit: float
    transition_limit: float
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if self.kind not in STAGE_KINDS:
            raise ValueError(f"stage {self.name!r}: unknown kind {self.kind!r}; valid: {', '.join(STAGE_KINDS)}")
        missing = [k for k in _REQUIRED.get(self.kind, ()) if k not in self.params]
        if missing:
            raise ValueError(f"stage {self.name!r} ({self.kind}) is missing {', '.join(missing)}")
        if self.time_limit <= 0 or self.transition_limit <= 0:
            raise ValueError(f"stage {self.name!r}: time limits must be positive")

    def __getitem__(self, key: str) -> Any:
        return self.params[key]


class StagesView:
    """Read-only views of a task's stage table and clock, shared by :class:`TaskConfig` and the
    published :class:`~.task_spec.TaskSpec` (both have ``stages`` and ``control_freq``)."""

    stages: tuple[StageSpec, ...]
    control_freq: int

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return 1.0 / self.control_freq

    @property
    def stage_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.stages)

    @property
    def stage_kinds(self) -> tuple[str, ...]:
        return tuple(s.kind for s in self.stages)

    @property
    def process_stages(self) -> tuple[StageSpec, ...]:
        """The polishing and chamfer stages (kinds in ``PROCESS_KINDS``), in workflow order."""
        return tuple(s for s in self.stages if s.kind in PROCESS_KINDS)

    def stage(self, name: str) -> StageSpec:
        """The row of stage ``name``; an unknown name raises listing the valid ones."""
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(f"no stage {name!r}; valid: {', '.join(self.stage_names)}")


@dataclass(frozen=True)
class TaskConfig(StagesView):
    """A parsed task file. Sections other than the stage table stay plain dicts (see the TOML)."""

    path: Path
    version: str
    control_freq: int
    sim_freq: int
    max_episode_steps: int
    sections: dict[str, dict[str, Any]]
    stages: tuple[StageSpec, ...]
    failure_rules: tuple[tuple[str, str], ...]

    def __getitem__(self, section: str) -> dict[str, Any]:
        return self.sections[section]


@dataclass(frozen=True)
class StageTimeouts:
    """``[stage_timeouts]``: a stage's limit is ``max(min_s, factor * expert_longest_s)``."""

    factor: float
    min_s: float
    expert_seeds: str

    def __post_init__(self):
        if not self.factor >= 1.0 or not self.min_s > 0:
            raise ValueError(f"[stage_timeouts] needs factor >= 1 and min_s > 0, got {self.factor}, {self.min_s}")

    def limit(self, expert_longest_s: float, control_freq: int) -> float:
        """The stage time limit (s), rounded up to a whole control step."""
        return _whole_steps(max(self.min_s, self.factor * expert_longest_s), control_freq) / control_freq


def _stage_limit(path: Path, row: dict, timeouts: StageTimeouts, control_freq: int) -> float:
    name = row.get("name")
    if "time_limit" in row:
        raise ValueError(f"{path}: stage {name!r} sets time_limit; it is derived from the stage's "
                         f"expert_longest_s and [stage_timeouts]")
    longest = row.get("expert_longest_s")
    if isinstance(longest, bool) or not isinstance(longest, (int, float)) or longest <= 0:
        raise ValueError(f"{path}: stage {name!r} needs expert_longest_s > 0 (s), the scripted expert's longest "
                         f"time in the stage (srdp-stage-times)")
    row["expert_longest_s"] = float(longest)     # kept in the stage's params
    return timeouts.limit(float(longest), control_freq)


def load_task_config(name_or_path: str | Path) -> TaskConfig:
    """Load ``tasks/data/<name>.toml`` (or a path); raises with the file name on any problem."""
    path = Path(name_or_path)
    if not path.suffix:
        path = DATA_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        known = sorted(p.stem for p in DATA_DIR.glob("*.toml"))
        raise FileNotFoundError(f"task file {path} not found; known tasks: {', '.join(known)}")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from exc
    try:
        try:
            timeouts = StageTimeouts(**raw["stage_timeouts"])
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        stages = []
        for i, row in enumerate(raw.pop("stage")):
            row = dict(row)
            limit = _stage_limit(path, row, timeouts, int(raw["control_freq"]))
            stages.append(StageSpec(index=i, name=row.pop("name"), kind=row.pop("kind"), time_limit=limit,
                                    transition_limit=float(row.pop("transition_limit")), params=row))
        rules = tuple((r["signal"], r["category"]) for r in raw.pop("failure_rule"))
        bad = [c for _, c in rules if c not in FAILURE_CATEGORIES]
        if bad:
            raise ValueError(f"unknown failure categories {bad}; valid: {', '.join(FAILURE_CATEGORIES)}")
        scalars = {k: raw.pop(k) for k in ("version", "control_freq", "sim_freq", "max_episode_steps")}
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path}: malformed task file ({exc!r})") from exc
    worst = worst_case_steps(stages, scalars["control_freq"])
    if scalars["max_episode_steps"] < worst:
        raise ValueError(f"{path}: max_episode_steps = {scalars['max_episode_steps']} would end an episode before "
                         f"its last stage is judged; the stages' transition and time limits need up to {worst}")
    return TaskConfig(path=path, stages=tuple(stages), failure_rules=rules, sections=raw, **scalars)


def worst_case_steps(stages: tuple[StageSpec, ...] | list[StageSpec], control_freq: int) -> int:
    """Control steps an episode needs at most for every one of ``stages`` to be judged: each stage's
    time limit, and the transition limit of each stage after the task's first (the wait before the
    harness prompts it), plus one step per stage for the step that ends it. ``stages`` may be a
    subset of the task's (a protocol's simplified workflow: the stages it jumps over take no steps)."""
    seconds = sum(s.time_limit for s in stages) + sum(s.transition_limit for s in stages if s.index > 0)
    return _whole_steps(seconds, control_freq) + len(stages)


def _whole_steps(seconds: float, control_freq: int) -> int:
    """Control steps covering ``seconds``, rounded up (after rounding off float noise: 8.1 s is 162)."""
    return math.ceil(round(seconds * control_freq, 6))
