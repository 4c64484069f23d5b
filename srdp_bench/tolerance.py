"""``python -m srdp_bench.tolerance``: how much target precision each stage of a task demands.

    python -m srdp_bench.tolerance --task coating --sigma-mm 0 1 3 10
    python -m srdp_bench.tolerance --task all --workers 2 --out runs/tolerance

The scripted expert runs under the evaluation harness (paper rules: prompting after a failed
transition), with its targets perturbed per chunk of ``chunk_steps`` control steps as a learned
policy's open-loop chunk errors would perturb them: Gaussian offsets of sigma mm on both TCP
position targets, a small orientation noise and a force-command noise (scales and seeds in
``srdp_bench/data/tolerance.toml``). It prints per-stage success for each sigma with the most
frequent failure flag, and with ``--out`` writes ``tolerance.json`` (every row's per-stage
outcome) and ``tolerance.md``.
"""

from __future__ import annotations

import json
import sys
import tomllib
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import tyro

DEFAULT_FILE = Path(__file__).resolve().parent / "data" / "tolerance.toml"


@dataclass(frozen=True)
class NoiseModel:
    """Per-chunk target noise: sigma_mm (position, per axis), rotation and force scales per mm."""

    sigma_mm: float
    chunk_steps: int = 8
    rot_deg_per_mm: float = 0.25
    force_n_per_mm: float = 0.3
    arms: tuple[int, ...] = (0, 1)
    """the arms whose targets get offsets: 0 the gripper (support) arm, 1 the spindle arm (whose
    noise also carries the force noise)"""

    def __post_init__(self):
        if self.sigma_mm < 0 or self.chunk_steps < 1:
            raise ValueError(f"sigma_mm must be >= 0 and chunk_steps >= 1, got {self.sigma_mm}, {self.chunk_steps}")
        object.__setattr__(self, "arms", tuple(sorted({int(a) for a in self.arms})))   # frozen dataclass
        if not self.arms or any(a not in (0, 1) for a in self.arms):
            raise ValueError(f"arms must name 0 (gripper) and/or 1 (spindle), got {self.arms}")


class NoisyExpert:
    """The task's scripted expert with per-chunk offsets on its targets (a harness policy).

    It reads the env's privileged state as the expert does, except that it sees the spindle arm's
    reference without the offset it was given. Where the expert holds an arm still (its target
    equals the live TCP or reference position), the point held is latched when the hold begins so
    the offset does not integrate into a drift.
    """

    privileged = True

    def __init__(self, env, noise: NoiseModel):
        from srdp_bench.tasks import make_expert
        from srdp_bench.tasks import process_controller as pc

        self.env, self.noise, self.pc = env.unwrapped, noise, pc
        self.expert = make_expert(self.env, seed=0)
        self.rng = np.random.default_rng(0)
        self.step = 0
        self.offsets = np.zeros((2, 6))
        self.held: list[torch.Tensor | None] = [None, None]

    def reset(self, seed: int | None = None) -> None:
        self.expert.reset(seed)
        self.rng = np.random.default_rng([int(seed or 0), int(round(self.noise.sigma_mm * 1000))])
        self.step, self.held = 0, [None, None]

    def on_prompt(self, stage: int) -> None:
        self.expert.on_prompt(stage)
        self.held = [None, None]

    def _draw(self) -> None:
        n = self.noise
        pos = self.rng.normal(0.0, n.sigma_mm * 1e-3, size=(2, 3))
        rot = self.rng.normal(0.0, np.radians(n.rot_deg_per_mm * n.sigma_mm), size=(2, 3))
        self.offsets = np.concatenate([pos, rot], axis=1)
        self.force_offset = float(self.rng.normal(0.0, n.force_n_per_mm * n.sigma_mm))
        for arm in {0, 1} - set(n.arms):      # drawn all the same: the other arm's noise is unchanged
            self.offsets[arm] = 0.0
            if arm == 1:
                self.force_offset = 0.0

    def act(self, obs) -> torch.Tensor:
        return self.act_labelled(obs)[0]

    def act_labelled(self, obs) -> tuple[torch.Tensor, torch.Tensor]:
        """(executed, label), each (1, 18): the perturbed action the env runs, and the expert's own
        command, its target on its path before the offset (the label a noise-injected demonstration
        records: from the perturbed state it points back to that path)."""
        pc = self.pc
        if self.noise.sigma_mm == 0:
            a = self.expert.act(obs)
            return a, a.clone()
        u = self.env
        # the expert judges its progress on the spindle arm's reference without the offset it was
        # given (a policy does not see its own chunk error): otherwise its millimetre checks stall
        ref = u.controller.ref_pos
        shift = torch.as_tensor(self.offsets[1, :3], dtype=ref.dtype)
        ref[0, 1] -= shift
        try:
            a = self.expert.act(obs).clone()
            live = (u.left.tcp.pose.p[0], ref[0, 1].clone())
        finally:
            ref[0, 1] += shift
        label = a.clone()
        if self.step % self.noise.chunk_steps == 0:
            self._draw()
        self.step += 1
        for arm, (sl_p, sl_r) in enumerate(((pc.SL_P_LEFT, pc.SL_R_LEFT), (pc.SL_P_RIGHT, pc.SL_R_RIGHT))):
            if arm not in self.noise.arms:    # runs the expert's own targets
                continue
            target = a[0, sl_p]
            if torch.equal(target, live[arm].to(target)):
                if self.held[arm] is None:
                    self.held[arm] = target.clone()
                target = self.held[arm]
            else:
                self.held[arm] = None
            label[0, sl_p] = target
            a[0, sl_p] = target + torch.as_tensor(self.offsets[arm, :3], dtype=a.dtype)
            a[0, sl_r] = _compose(a[0, sl_r], torch.as_tensor(self.offsets[arm, 3:], dtype=a.dtype))
        if float(a[0, pc.I_FORCE]) >= pc.PROCESS_MODE_MIN_FORCE:
            a[0, pc.I_FORCE] = max(float(a[0, pc.I_FORCE]) + self.force_offset, pc.PROCESS_MODE_MIN_FORCE)
        return a, label


def _compose(rotvec: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Axis-angle (3,) of the rotation ``exp(delta) @ exp(rotvec)``."""
    from srdp_bench.tasks.rotations import axis_angle_to_matrix, matrix_to_axis_angle

    R = axis_angle_to_matrix(delta.unsqueeze(0)) @ axis_angle_to_matrix(rotvec.unsqueeze(0))
    return matrix_to_axis_angle(R)[0]


# ---------------------------------------------------------------------------- study
@dataclass
class StudyFile:
    """The parsed tolerance data file."""

    version: str
    noise: dict
    sigmas: list[float]
    seeds: dict[str, list[int]]

    @classmethod
    def load(cls, path: Path) -> "StudyFile":
        try:
            data = tomllib.loads(Path(path).read_text())
            return cls(version=str(data["version"]),
                       noise=dict(chunk_steps=int(data["chunk_steps"]), rot_deg_per_mm=float(data["rot_deg_per_mm"]),
                                  force_n_per_mm=float(data["force_n_per_mm"])),
                       sigmas=[float(s) for s in data["default_sigmas_mm"]],
                       seeds={t: [int(s) for s in v["seeds"]] for t, v in data["task"].items()})
        except (OSError, tomllib.TOMLDecodeError, KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: not a usable tolerance file ({type(exc).__name__}: {exc})") from None


def run_one(task: str, sigma: float, seeds: list[int], noise: dict) -> list[dict]:
    """Rows of the noisy expert on ``task`` at ``sigma`` mm for ``seeds`` (one process, one env)."""
    torch.set_num_threads(1)
    from srdp_bench.evaluation.runner import evaluate_policy, make_task_env

    env = make_task_env(task)
    try:
        policy = NoisyExpert(env, NoiseModel(sigma, **noise))
        rows = evaluate_policy(policy, task, seeds, env=env, policy_name=f"expert+noise{sigma:g}mm")
    finally:
        env.close()
    for r in rows:
        r["sigma_mm"] = sigma
    return rows


def summarize(rows: list[dict]) -> dict:
    """{task: {sigma: {stage: {"ok": k, "n": n, "flags": Counter}}}} from the rows (errors fail every stage)."""
    out: dict = {}
    for r in rows:
        per = out.setdefault(r["task"], {}).setdefault(r["sigma_mm"], {})
        for name in r["workflow"]:
            rec = per.setdefault(name, {"ok": 0, "n": 0, "flags": Counter()})
            rec["n"] += 1
            st = r.get("stages", {}).get(name) if r.get("status") == "ok" else None
            if st and st["success"]:
                rec["ok"] += 1
            else:
                rec["flags"].update(st["flags"] if st else ["error"])
    return out


def render(summary: dict) -> str:
    """Markdown: one table per task, a row per sigma, a column per stage (k/n and the top flag)."""
    lines = []
    for task, by_sigma in summary.items():
        stages = list(next(iter(by_sigma.values())))
        lines += [f"**{task}**", "", "| sigma mm | " + " | ".join(stages) + " |",
                  "|---|" + "---|" * len(stages)]
        for sigma in sorted(by_sigma):
            cells = []
            for name in stages:
                rec = by_sigma[sigma][name]
                cell = f"{rec['ok']}/{rec['n']}"
                if rec["flags"]:
                    cell += " (" + ", ".join(f for f, _ in rec["flags"].most_common(2)) + ")"
                cells.append(cell)
            lines.append(f"| {sigma:g} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


@dataclass
class ToleranceConfig:
    """Run the scripted expert with per-chunk target noise and print per-stage success."""

    task: str = "coating"
    """task name (coating, inner) or all"""
    sigma_mm: tuple[float, ...] = ()
    """position noise levels in mm (default: the data file's default_sigmas_mm)"""
    seeds: Optional[str] = None
    """comma-separated episode seeds (default: the data file's dev seeds for the task)"""
    workers: int = 1
    """processes (one env each)"""
    out: Optional[Path] = None
    """directory for tolerance.json and tolerance.md"""
    file: Path = field(default_factory=lambda: DEFAULT_FILE)
    """tolerance data file"""

    def check(self) -> None:
        """Raise ValueError naming the flag for values the parser accepts but the study cannot use."""
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if any(s < 0 for s in self.sigma_mm):
            raise ValueError(f"--sigma-mm values must be >= 0, got {list(self.sigma_mm)}")


def main(argv: list[str] | None = None) -> int:
    from srdp_bench.atomic_io import atomic_write_text
    from srdp_bench.evaluation.runner import task_env_ids

    try:
        cfg = tyro.cli(ToleranceConfig, args=argv, prog="python -m srdp_bench.tolerance")
        cfg.check()
        study = StudyFile.load(cfg.file)
        valid = [t for t in task_env_ids() if t in study.seeds]
        tasks = valid if cfg.task == "all" else [cfg.task]
        if any(t not in valid for t in tasks):
            raise ValueError(f"--task: unknown task {cfg.task!r}; valid: {', '.join(valid)}, all")
        try:
            seeds = [int(s) for s in cfg.seeds.split(",")] if cfg.seeds is not None else None
        except ValueError:
            raise ValueError(f"--seeds: expected comma-separated integers, got {cfg.seeds!r}") from None
        if seeds is not None and not seeds:
            raise ValueError("--seeds: empty")
        if cfg.out is not None and cfg.out.exists() and not cfg.out.is_dir():
            raise ValueError(f"--out: {cfg.out} exists and is not a directory")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sigmas = list(cfg.sigma_mm) or study.sigmas
    jobs = [(t, s, seeds or study.seeds[t], study.noise) for t in tasks for s in sigmas]
    rows: list[dict] = []
    if cfg.workers == 1:
        for job in jobs:
            rows += run_one(*job)
            print(f"done: {job[0]} sigma={job[1]:g} mm", file=sys.stderr)
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn")) as pool:
            for job, got in zip(jobs, pool.map(run_one, *zip(*jobs))):
                rows += got
                print(f"done: {job[0]} sigma={job[1]:g} mm", file=sys.stderr)
    text = render(summarize(rows))
    print(text)
    if cfg.out is not None:
        cfg.out.mkdir(parents=True, exist_ok=True)
        slim = [{k: r.get(k) for k in ("task", "sigma_mm", "seed", "status", "task_version", "success",
                                       "transition", "prompted")}
                | {"flags": {n: s["flags"] for n, s in r.get("stages", {}).items()}} for r in rows]
        meta = {"file_version": study.version, "noise": study.noise, "sigmas_mm": sigmas}
        atomic_write_text(cfg.out / "tolerance.json", json.dumps({"meta": meta, "rows": slim}, indent=1) + "\n")
        atomic_write_text(cfg.out / "tolerance.md", text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
