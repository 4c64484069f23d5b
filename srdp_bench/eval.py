"""First evaluation harness: ``python -m srdp_bench.eval --policy expert --task coating``.

Runs episodes, prints per-stage success and transition success, and writes ``DIR/summary.json``:
``{"task", "policy", "stages": [...], "success": {stage: {"mean", "n"}},
"transition": {stage: {"mean", "n"}}}`` plus ``DIR/episodes.jsonl`` (one row per episode).
The paper's full protocol (groups, prompting, shards, tables, plots) is a separate issue.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import torch
import tyro
from tqdm import tqdm

TASK_ENV_IDS = {"coating": "CoatingPolishing-v1"}
POLICIES = ("expert",)
DEFAULT_SEEDS = (1001, 1002, 1003, 1004)


@dataclass
class EvalConfig:
    """Options of ``python -m srdp_bench.eval``."""

    policy: str = "expert"
    """policy name (valid: expert)"""
    task: str = "coating"
    """task name (valid: coating)"""
    seeds: str = ""
    """comma-separated episode seeds; overrides the default seeds"""
    quick: bool = False
    """run 2 episodes only"""
    out: Path = Path("runs/eval")
    """output directory"""


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def run_episode(env, seed: int) -> dict:
    """One expert episode; returns the row written to episodes.jsonl."""
    from srdp_bench.tasks.coating_expert import CoatingExpert

    t0 = time.time()
    obs, info = env.reset(seed=seed)
    expert = CoatingExpert(env.unwrapped, seed=seed)
    steps = 0
    while True:
        obs, _, term, trunc, info = env.step(expert.act(obs, info))
        steps += 1
        if bool(term.any()) or bool(trunc.any()):
            break
    u = env.unwrapped
    names = u.stage_names
    cat_names = ("", "STF", "CSF", "PPF", "OTH")
    row = dict(seed=seed, steps=steps, wall_s=round(time.time() - t0, 3),
               success={n: bool(info["stage_success"][0, i]) for i, n in enumerate(names)},
               transition={n: bool(info["transition_success"][0, i]) for i, n in enumerate(names) if i > 0},
               failure={n: cat_names[int(info["stage_category"][0, i])] for i, n in enumerate(names)},
               flags={n: [f for f, b in zip(u.flag_names, info["stage_flags"][0, i].tolist()) if b]
                      for i, n in enumerate(names)},
               action_nonfinite=int(info["action_nonfinite"][0]), action_clipped=int(info["action_clipped"][0]))
    for key in ("ra_points_square", "ra_points_circle"):
        if key in info:
            row[key] = [round(float(x), 4) for x in info[key][0]]
    return row


def summarize(task: str, policy: str, stages: list[str], rows: list[dict]) -> dict:
    """Aggregate rows into the summary.json layout (means over episodes)."""
    def rate(key, stage):
        vals = [r[key][stage] for r in rows if stage in r[key]]
        return {"mean": (sum(vals) / len(vals)) if vals else None, "n": len(vals)}
    return {"task": task, "policy": policy, "stages": stages,
            "success": {s: rate("success", s) for s in stages},
            "transition": {s: rate("transition", s) for s in stages[1:]}}


def print_table(summary: dict) -> None:
    print(f"\n{summary['task']} / {summary['policy']}")
    print(f"{'stage':<28}{'success':>10}{'transition':>12}{'n':>5}")
    for s in summary["stages"]:
        succ = summary["success"][s]
        tr = summary["transition"].get(s)
        tr_txt = "--" if tr is None else f"{tr['mean']:.2f}"
        print(f"{s:<28}{succ['mean']:>10.2f}{tr_txt:>12}{succ['n']:>5}")


def main(cfg: EvalConfig) -> int:
    if cfg.task not in TASK_ENV_IDS:
        print(f"unknown task {cfg.task!r}; valid: {', '.join(TASK_ENV_IDS)}", file=sys.stderr)
        return 2
    if cfg.policy not in POLICIES:
        print(f"unknown policy {cfg.policy!r}; valid: {', '.join(POLICIES)}", file=sys.stderr)
        return 2
    try:
        seeds = [int(s) for s in cfg.seeds.split(",") if s.strip()] or list(DEFAULT_SEEDS)
    except ValueError:
        print(f"--seeds must be comma-separated integers, got {cfg.seeds!r}", file=sys.stderr)
        return 2
    if cfg.quick:
        seeds = seeds[:2]
    import srdp_bench.tasks  # noqa: F401  (registers the envs)

    env = gym.make(TASK_ENV_IDS[cfg.task], obs_mode="state", sim_backend="physx_cpu", render_backend="none")
    stages = list(env.unwrapped.stage_names)
    rows = []
    bar = tqdm(seeds, desc=f"{cfg.task}/{cfg.policy}")
    for seed in bar:
        rows.append(run_episode(env, seed))
        ok = sum(all(r["success"].values()) for r in rows)
        bar.set_postfix(workflow_success=f"{ok}/{len(rows)}")
    env.close()
    summary = summarize(cfg.task, cfg.policy, stages, rows)
    _write_atomic(cfg.out / "episodes.jsonl", "".join(json.dumps(r) + "\n" for r in rows))
    _write_atomic(cfg.out / "summary.json", json.dumps(summary, indent=2) + "\n")
    print_table(summary)
    print(f"\nwrote {cfg.out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)
    sys.exit(main(tyro.cli(EvalConfig)))
