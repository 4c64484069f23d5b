"""Evaluation protocols: which episodes a run consists of.

A protocol lives in a versioned TOML file (``srdp_bench/data/protocol.toml`` by default; layout
documented at the top of that file and in ``docs/evaluation.md``). It names, per task, the episode
seeds of each group (``groups`` x ``trials``), optionally the *workflow* (the stage names that are
run and measured; the paper's ablation uses simplified workflows) and ``max_episode_steps``.

    proto = load_protocol("paper")
    eps = proto.episodes("coating")                # [Episode(task, group, trial, seed), ...]
    eps = proto.episodes("coating", quick=True)    # 1 group x 2 trials
    mine = select_shard(eps, 0, 2)                 # every other episode, starting at the first

An episode is identified by ``(task, group, trial, seed)`` (see :func:`Episode.key`); result rows
carry the same four fields, which is what makes resume, sharding and merging exact.
"""

from __future__ import annotations

import re
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_PROTOCOL_FILE = Path(__file__).resolve().parent.parent / "data" / "protocol.toml"
QUICK_TRIALS = 2


class ProtocolError(ValueError):
    """A protocol file or name that cannot be used; the message says which and lists valid names."""


class ProtocolWarning(UserWarning):
    """A protocol that loads but cannot measure everything it names (a step cap that ends episodes
    before their last workflow stage can be judged)."""


@dataclass(frozen=True)
class Episode:
    """One planned episode."""

    task: str
    group: int
    trial: int
    seed: int

    def key(self) -> tuple[str, int, int, int]:
        return (self.task, self.group, self.trial, self.seed)


@dataclass(frozen=True)
class TaskProtocol:
    """The part of a protocol for one task."""

    seeds: tuple[tuple[int, ...], ...]
    workflow: tuple[str, ...] | None = None
    max_episode_steps: int | None = None


@dataclass(frozen=True)
class Protocol:
    name: str
    version: str
    description: str
    groups: int
    trials: int
    tasks: dict[str, TaskProtocol] = field(default_factory=dict)
    path: Path = DEFAULT_PROTOCOL_FILE
    policies: tuple[str, ...] = ()     # the policies its study compares when a command names none

    def task(self, task: str) -> TaskProtocol:
        if task not in self.tasks:
            raise ProtocolError(f"protocol {self.name!r} has no task {task!r}; it defines: {', '.join(self.tasks)}")
        return self.tasks[task]

    def episodes(self, task: str, *, quick: bool = False, seeds: list[int] | None = None) -> list[Episode]:
        """Planned episodes of ``task`` in protocol order (group-major).

        ``seeds`` replaces the protocol's seeds; they are cut into groups of ``trials`` in order.
        ``quick`` keeps the first group's first two trials.
        """
        if seeds is not None:
            groups = [tuple(seeds[i:i + self.trials]) for i in range(0, len(seeds), self.trials)]
        else:
            groups = list(self.task(task).seeds)
        if quick:
            groups = [groups[0][:QUICK_TRIALS]] if groups else []
        return [Episode(task, g, t, int(s)) for g, grp in enumerate(groups) for t, s in enumerate(grp)]


def _protocol_file(path: Path | str | None) -> Path:
    return DEFAULT_PROTOCOL_FILE if path is None else Path(path)


def _read(path: Path) -> dict:
    if not path.is_file():
        raise ProtocolError(f"protocol file {path} not found")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(f"{path}: not valid TOML: {exc}") from exc


def available_protocols(path: Path | str | None = None) -> list[str]:
    """Names of the protocols in the file (default: the shipped one)."""
    return sorted(_read(_protocol_file(path)).get("protocol", {}))


def load_protocol(name: str, path: Path | str | None = None) -> Protocol:
    """Parse protocol ``name``; raises :class:`ProtocolError` naming the file and the problem."""
    path = _protocol_file(path)
    raw = _read(path)
    protos = raw.get("protocol", {})
    if name not in protos:
        raise ProtocolError(f"unknown protocol {name!r}; valid: {', '.join(sorted(protos)) or '(none)'} (file {path})")
    p = protos[name]
    try:
        version = str(p.get("version", raw["version"]))     # a protocol's own version, else the file's
        groups, trials = int(p["groups"]), int(p["trials"])
        policies = p.get("policies", [])
        if not isinstance(policies, list) or not all(isinstance(x, str) and x for x in policies):
            raise ProtocolError(f"{path}: protocol {name!r}: policies must be a list of policy names, got {policies!r}")
        tasks = {}
        for task, t in p.get("task", {}).items():
            seeds = tuple(tuple(int(s) for s in grp) for grp in t["seeds"])
            if len(seeds) != groups or any(len(grp) != trials for grp in seeds):
                raise ProtocolError(f"{path}: protocol {name!r} task {task!r}: seeds must be {groups} lists of "
                                    f"{trials} (got {[len(g) for g in seeds]})")
            flat = [s for grp in seeds for s in grp]
            if len(set(flat)) != len(flat):
                raise ProtocolError(f"{path}: protocol {name!r} task {task!r}: repeated seeds")
            wf = t.get("workflow")
            tasks[task] = TaskProtocol(seeds=seeds, workflow=tuple(wf) if wf is not None else None,
                                       max_episode_steps=int(t["max_episode_steps"]) if "max_episode_steps" in t else None)
            _check_task(path, name, task, tasks[task])
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, ProtocolError):
            raise
        raise ProtocolError(f"{path}: protocol {name!r} is malformed ({exc!r})") from exc
    return Protocol(name=name, version=version, description=str(p.get("description", "")), groups=groups,
                    trials=trials, tasks=tasks, path=path, policies=tuple(policies))


def protocol_seed_ranges(path: Path | str | None = None) -> list[tuple[int, int]]:
    """(first, last) of the episode seeds of each protocol and task in the file (default: the
    shipped one), sorted; the seeds other runs (calibration, say) must not reuse."""
    ranges = set()
    for name in available_protocols(path):
        for tp in load_protocol(name, path).tasks.values():
            flat = [s for grp in tp.seeds for s in grp]
            if flat:
                ranges.add((min(flat), max(flat)))
    return sorted(ranges)


def workflow_worst_case_steps(task: str, workflow: tuple[str, ...] | None) -> int | None:
    """Control steps an episode of ``task`` needs at most for every stage of ``workflow`` (None: all
    of the task's) to be judged (``tasks.task_config.worst_case_steps``); None for a task that has no
    task file. An unknown stage name raises :class:`ProtocolError` listing the task's stages."""
    from srdp_bench.tasks.task_config import DATA_DIR, load_task_config, worst_case_steps

    if not (DATA_DIR / f"{task}.toml").is_file():
        return None
    cfg = load_task_config(task)
    names = list(workflow) if workflow is not None else list(cfg.stage_names)
    unknown = [n for n in names if n not in cfg.stage_names]
    if unknown:
        raise ProtocolError(f"task {task!r} has no stage {', '.join(map(repr, unknown))}; "
                            f"valid: {', '.join(cfg.stage_names)}")
    return worst_case_steps([cfg.stage(n) for n in names], cfg.control_freq)


def _check_task(path: Path, name: str, task: str, tp: TaskProtocol) -> None:
    """Refuse a workflow stage the task does not have, and warn (:class:`ProtocolWarning`) when the
    protocol's ``max_episode_steps`` would truncate an episode before its last workflow stage is
    judged: a short cap is legitimate for a smoke run, but its rows count the unjudged stages as failed."""
    if tp.max_episode_steps is None and tp.workflow is None:
        return
    try:
        worst = workflow_worst_case_steps(task, tp.workflow)
    except ProtocolError as exc:
        raise ProtocolError(f"{path}: protocol {name!r} workflow: {exc}") from None
    if worst is not None and tp.max_episode_steps is not None and tp.max_episode_steps < worst:
        warnings.warn(f"{path}: protocol {name!r} task {task!r}: max_episode_steps = {tp.max_episode_steps} can end an "
                      f"episode before its last stage is judged (its stages' transition and time limits need up "
                      f"to {worst})", ProtocolWarning, stacklevel=4)


_SHARD = re.compile(r"^\s*(\d+)\s*/\s*(\d+)\s*$")


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` -> (i, n) with 0 <= i < n."""
    m = _SHARD.match(text or "")
    if not m:
        raise ValueError(f"--shard must look like i/n (e.g. 0/2), got {text!r}")
    i, n = int(m.group(1)), int(m.group(2))
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard {text!r}: need 0 <= i < n")
    return i, n


def select_shard(episodes: list[Episode], index: int, count: int) -> list[Episode]:
    """Shard ``index`` of ``count``: every count-th episode starting at ``index`` (round robin)."""
    return episodes[index::count]


def parse_seeds(text: str) -> list[int]:
    """``"1,2,5-8"`` -> [1, 2, 5, 6, 7, 8]; raises ValueError on anything else or on repeats."""
    out: list[int] = []
    for part in (text or "").split(","):
        part = part.strip()
        if not part:
            continue
        m = re.fullmatch(r"(-?\d+)\s*-\s*(-?\d+)", part)
        if m:
            a, b = int(m.group(1)), int(m.group(2))
            if b < a:
                raise ValueError(f"seed range {part!r} is empty")
            out.extend(range(a, b + 1))
        else:
            try:
                out.append(int(part))
            except ValueError:
                raise ValueError(f"--seeds must be comma-separated integers or ranges a-b, got {part!r}") from None
    if not out:
        raise ValueError("--seeds is empty")
    if len(set(out)) != len(out):
        raise ValueError("--seeds repeats a seed")
    return out
