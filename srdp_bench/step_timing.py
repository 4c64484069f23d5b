"""Timing a gymnasium env's control step and a scripted expert's episodes (``srdp_bench.bench`` part (a)
and (b)), plus the machine facts a timing record carries.

The functions take env ids, so they can be called on any registered env, e.g.
``measure_step_times(["TwoRobotStackCube-v1", "TwoRobotStackCube-v1"], steps=50, repeats=2)``.
"""

from __future__ import annotations

import gc
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from importlib.metadata import PackageNotFoundError, version as _pkg_version
from pathlib import Path
from typing import Any

BASELINE_ENV_ID = "TwoRobotStackCube-v1"
ENV_KWARGS: dict[str, Any] = dict(obs_mode="state", sim_backend="physx_cpu", render_backend="none")


def make_env(env_id: str):
    """``gym.make(env_id)`` with the benchmark's settings (state obs, PhysX CPU, no renderer)."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers ManiSkill's envs)

    return gym.make(env_id, **ENV_KWARGS)


def _done(terminated: Any, truncated: Any) -> bool:
    """True when the (possibly batched, tensor-valued) episode flags say the episode ended."""
    flag = terminated | truncated
    return bool(flag.any()) if hasattr(flag, "any") else bool(flag)


def time_steps(env, *, steps: int, warmup: int, seed: int) -> dict[str, Any]:
    """One repeat: reset(seed), ``warmup`` untimed steps, then ``steps`` timed ``env.step`` calls.

    Actions are drawn beforehand from ``env.action_space`` seeded with ``seed``, so sampling is not
    timed. An episode that ends is reset (untimed) and stepping goes on.
    """
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(warmup + steps)]
    env.reset(seed=seed)
    step_s: list[float] = []
    resets = 0
    gc.collect()
    for i, action in enumerate(actions):
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        dt = time.perf_counter() - t0
        if i >= warmup:
            step_s.append(dt)
        if _done(terminated, truncated):
            env.reset()
            resets += 1
    return {"seed": seed, "mean_s": statistics.fmean(step_s), "resets": resets, "step_s": step_s}


def measure_step_times(
    env_ids: Sequence[str],
    *,
    steps: int = 200,
    repeats: int = 5,
    warmup: int = 20,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Control-step timing of each env id, repeats interleaved (A, B, A, B, ...).

    Returns one dict per entry of ``env_ids`` (the same id may appear twice), in order, with
    ``median_s`` (median over repeats of the per-step mean), ``make_s`` and the raw ``repeats``.
    """
    if steps < 1 or repeats < 1 or warmup < 0:
        raise ValueError("need steps >= 1, repeats >= 1, warmup >= 0")
    envs, results = [], []
    try:
        for env_id in env_ids:
            t0 = time.perf_counter()
            envs.append(make_env(env_id))
            results.append({"env_id": env_id, "make_s": time.perf_counter() - t0, "repeats": []})
        for r in range(repeats):
            for env, res in zip(envs, results):
                rep = time_steps(env, steps=steps, warmup=warmup, seed=seed + r)
                res["repeats"].append(rep)
                if log:
                    log(f"  repeat {r + 1}/{repeats} {res['env_id']}: {rep['mean_s'] * 1e3:.3f} ms/step")
    finally:
        for env in envs:
            env.close()
    for res in results:
        means = [rep["mean_s"] for rep in res["repeats"]]
        res.update(median_s=statistics.median(means), min_s=min(means), max_s=max(means))
    return results


def run_expert_episodes(
    env_id: str, make_expert: Callable[..., Any], *, episodes: int = 1, seed: int = 0
) -> dict[str, Any]:
    """Wall time of full scripted-expert episodes on one env (made once, untimed in the episodes).

    Each episode times ``reset(seed)``, ``make_expert(env.unwrapped, seed=seed)`` and the loop
    ``expert.act(obs, info)`` / ``env.step`` until ``terminated | truncated``.
    """
    t0 = time.perf_counter()
    env = make_env(env_id)
    out: dict[str, Any] = {"env_id": env_id, "make_s": time.perf_counter() - t0, "episodes": []}
    try:
        for e in range(episodes):
            s = seed + e
            gc.collect()
            t0 = time.perf_counter()
            obs, info = env.reset(seed=s)
            expert = make_expert(env.unwrapped, seed=s)
            out["expert"] = f"{type(expert).__module__}:{type(expert).__name__}"
            n = 0
            while True:
                action = expert.act(obs, info)
                obs, _, terminated, truncated, info = env.step(action)
                n += 1
                if _done(terminated, truncated):
                    break
            wall = time.perf_counter() - t0
            success = info.get("success") if isinstance(info, dict) else None
            if success is not None:
                success = bool(success.all()) if hasattr(success, "all") else bool(success)
            out["episodes"].append(
                {
                    "seed": s,
                    "wall_s": wall,
                    "steps": n,
                    "terminated": bool(terminated.any()) if hasattr(terminated, "any") else bool(terminated),
                    "truncated": bool(truncated.any()) if hasattr(truncated, "any") else bool(truncated),
                    "success": success,
                }
            )
    finally:
        env.close()
    walls = [ep["wall_s"] for ep in out["episodes"]]
    out.update(median_s=statistics.median(walls), max_s=max(walls))
    return out


def system_info() -> dict[str, Any]:
    """Hardware, platform and library versions, for the JSON record."""

    def ver(pkg: str) -> str | None:
        try:
            return _pkg_version(pkg)
        except PackageNotFoundError:
            return None

    def proc_field(path: str, key: str) -> str | None:
        try:
            for line in Path(path).read_text().splitlines():
                if line.startswith(key):
                    return line.split(":", 1)[1].strip()
        except OSError:
            pass
        return None

    info: dict[str, Any] = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_model": proc_field("/proc/cpuinfo", "model name") or platform.processor() or None,
        "cpu_count": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "mem_total": proc_field("/proc/meminfo", "MemTotal"),
        "python": sys.version.split()[0],
        "versions": {p: ver(p) for p in ("srdp-bench", "torch", "mani-skill", "sapien", "gymnasium", "numpy", "scipy",
                                         "osqp", "daqp", "qpsolvers")},
    }
    try:
        import torch

        info["torch_num_threads"] = torch.get_num_threads()
    except ImportError:
        pass
    return info
