"""Simulation-cost benchmark: ``python -m srdp_bench.bench``.

Measures, in one process:

(a) the control-step time of a task env and of ManiSkill's ``TwoRobotStackCube-v1`` (baseline),
    both made with ``obs_mode="state"``, ``sim_backend="physx_cpu"``, ``render_backend="none"`` and
    stepped with seeded random actions from ``env.action_space``. Repeats alternate between the envs
    (A, B, A, B, ...) so that drifts in machine load hit both alike. Each repeat resets the env,
    runs ``warmup`` untimed steps, then times ``steps`` calls of ``env.step`` (a reset on episode end
    is not timed). The figure per env is the median over repeats of the per-step mean; the ratio
    ours / baseline (ratio of the medians) is checked against ``STEP_BUDGET_RATIO``; the median
    of the per-repeat ratios (ours / baseline for each back-to-back pair of repeats) is
    reported too: on a noisy machine it is the steadier figure.
(b) unless ``--skip-expert``: the wall time of full scripted-expert episodes (reset, expert
    construction and every step until ``terminated | truncated``), checked against
    ``EXPERT_BUDGET_S`` per episode.

(c) with ``--policy NAME [NAME ...]`` (e.g. ``--policy dp``): each policy's action-chunk latency
    (p50/p95 over ``--chunks`` chunks after ``--chunk-warmup`` untimed ones, in the task env, one
    torch thread as in evaluation) and its training throughput (samples/s of the real training
    step over ``--train-steps`` steps after ``--train-warmup``, ``--train-threads`` threads), from
    ``--checkpoint`` (``PATH``, or ``NAME=PATH`` per policy) or the policy's shipped checkpoint;
    see :mod:`srdp_bench.policy_bench`. Chunks are sampled with the frozen denoiser graph
    (:mod:`srdp_bench.diffusion.frozen`); ``--sampling frozen eager`` times both backends in one run.
    Several names are measured in the same run, their latency chunks interleaved (one chunk of each
    policy in turn, each in its own env) so that load drift hits them alike; latency is measured
    from the entry state of ``--latency-stage`` (default: the first polishing stage, where SRDP's
    guidance and projection run), with SRDP's guidance and projection timed separately, and every
    policy's p50 is reported as a ratio to DP's when DP is among them. ``--skip-step`` leaves out (a).

It prints a table and, with ``--json PATH``, writes every raw timing plus hardware, platform and
library versions. Budgets are reported, not enforced: the exit status is 0 whenever it ran.

The env and expert timings are :mod:`srdp_bench.step_timing`, the policy timings
:mod:`srdp_bench.policy_bench`, the projected comparison :mod:`srdp_bench.comparison_time`.
"""

from __future__ import annotations

import dataclasses
import json as _json
import os
import statistics
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

# Idle OpenMP threads sleep rather than spin (matters for the multi-threaded training-throughput
# figure on a shared machine; the env timings run on one thread). Set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
import tyro  # noqa: E402

from srdp_bench.comparison_time import project_comparison, render_measured, render_projection  # noqa: E402
from srdp_bench.diffusion.frozen import SAMPLING_BACKENDS  # noqa: E402
from srdp_bench.step_timing import (BASELINE_ENV_ID, ENV_KWARGS, measure_step_times, run_expert_episodes,  # noqa: E402
                                    system_info)
from srdp_bench.tasks import TASK_ENV_IDS, make_expert  # noqa: E402  (registers the envs)

STEP_BUDGET_RATIO = 1.2  # ours / baseline, median control-step time
EXPERT_BUDGET_S = 10.0  # wall time of one scripted-expert episode


@dataclass
class BenchConfig:
    """Time control steps of a task env against ManiSkill's TwoRobotStackCube-v1, and a
    scripted-expert episode."""

    task: Annotated[
        str, tyro.conf.arg(help="task name, one of: " + ", ".join(sorted(TASK_ENV_IDS)))
    ] = "coating"
    steps: int = 200
    """timed control steps per repeat"""
    repeats: int = 5
    """repeats per env, interleaved between the envs"""
    warmup: int = 20
    """untimed steps after the reset that opens each repeat"""
    episodes: int = 1
    """scripted-expert episodes to time (seeds seed, seed+1, ...)"""
    skip_expert: bool = False
    """do not time the scripted expert"""
    seed: int = 0
    """base seed for resets and random actions (repeat i uses seed+i)"""
    json: Path | None = None
    """write all raw timings and system info to this JSON file"""
    policy: tuple[str, ...] = ()
    """also time these policies' action-chunk latency and training throughput (e.g. dp)"""
    checkpoint: tuple[str, ...] = ()
    """checkpoints for --policy: PATH (with one policy) or NAME=PATH per policy (default: the policy's
    shipped checkpoint for the task)"""
    sampling: tuple[str, ...] = ("frozen",)
    """denoiser backends to time each policy's chunks with (frozen, eager); with both, the chunks of
    every policy under each backend are interleaved in the same run"""
    chunks: int = 50
    """timed action chunks per policy"""
    latency_stage: str | None = "auto"
    """stage whose entry state every latency episode starts in ("auto": the task's first polishing stage,
    where SRDP's guidance and projection run; "none": the workflow's start)"""
    chunk_warmup: int = 5
    """untimed chunks before them"""
    train_steps: int = 30
    """timed training steps per policy"""
    train_warmup: int = 5
    train_threads: int = 2
    """torch threads for the training-throughput figure"""
    skip_step: bool = False
    """do not time the env control step"""
    comparison_workers: int = 2
    """workers the projected full comparison (with --policy) runs on"""
    comparison_protocol: str = "paper"
    """protocol (in the shipped protocol file) whose planned episodes the projection counts"""
    comparison_run: Path | None = None
    """an srdp-eval output directory (e.g. of --compare): print the wall-clock it logged"""


LATENCY_BUDGET_RATIO = 1.15   # a constrained policy's chunk latency / DP's, p50 in the same run
CHUNK_BUDGET_MS = 20.0        # DP's chunk latency p50 on one torch thread (frozen sampling)
PROJECTION_BUDGET_MS = 1.0    # SRDP's projection time per chunk, p95


def policy_checkpoints(cfg: "BenchConfig") -> dict[str, Path]:
    """``{policy: checkpoint}`` from ``--checkpoint`` (PATH with one policy, else NAME=PATH entries)."""
    if not cfg.checkpoint:
        return {}
    if not cfg.policy:
        raise ValueError("--checkpoint needs --policy")
    if len(cfg.checkpoint) == 1 and "=" not in cfg.checkpoint[0]:
        if len(cfg.policy) != 1:
            raise ValueError("--checkpoint PATH needs exactly one --policy; give NAME=PATH per policy")
        return {cfg.policy[0]: Path(cfg.checkpoint[0])}
    out: dict[str, Path] = {}
    for entry in cfg.checkpoint:
        name, sep, path = entry.partition("=")
        if not sep or not path:
            raise ValueError(f"--checkpoint {entry!r}: with several entries each must be NAME=PATH")
        if name not in cfg.policy:
            raise ValueError(f"--checkpoint {entry!r}: {name!r} is not one of --policy {' '.join(cfg.policy)}")
        out[name] = Path(path)
    return out


def latency_stage(cfg: "BenchConfig") -> str | None:
    """The stage latency episodes start in (see ``BenchConfig.latency_stage``)."""
    if cfg.latency_stage in (None, "none"):
        return None
    if cfg.latency_stage != "auto":
        return cfg.latency_stage
    from srdp_bench.tasks.task_config import PROCESS_KINDS, load_task_config
    stages = load_task_config(cfg.task).stages
    return next(st.name for st in stages if st.kind in PROCESS_KINDS)


def latency_ratios(policies: dict[str, dict]) -> dict[str, float]:
    """p50 chunk latency of every non-DP chunked policy over DP's with the same sampling backend, when
    DP was measured in the same run (keys ``name`` or ``name@backend``, as
    :func:`srdp_bench.policy_bench.latency_key` makes them)."""
    out = {}
    for key, r in policies.items():
        name, sep, backend = key.partition("@")
        base = policies.get("dp" + sep + backend)
        if name != "dp" and base is not None:
            out[key] = r["chunk_latency"]["p50_ms"] / base["chunk_latency"]["p50_ms"]
    return out


def task_env_id(task: str) -> str:
    """Env id for a task name; ``ValueError`` listing the valid names if unknown."""
    try:
        return TASK_ENV_IDS[task]
    except KeyError:
        valid = ", ".join(sorted(TASK_ENV_IDS))
        raise ValueError(f"unknown task {task!r}; valid tasks: {valid}") from None


def _verdict(ok: bool) -> str:
    return "OK" if ok else "OVER BUDGET"


def run(cfg: BenchConfig) -> dict[str, Any]:
    """Run the benchmark described by ``cfg``; print the results and return the JSON record."""
    env_id = task_env_id(cfg.task)
    record: dict[str, Any] = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(cfg).items()},
        "env_id": env_id,
        "baseline_env_id": BASELINE_ENV_ID,
        "env_kwargs": ENV_KWARGS,
        "system": system_info(),
    }
    if not cfg.skip_step:
        record["step"] = _time_step(cfg, env_id)
    if not cfg.skip_expert:
        print(f"scripted-expert episodes: {cfg.episodes} on {env_id}")
        ex = run_expert_episodes(env_id, make_expert, episodes=cfg.episodes, seed=cfg.seed)
        ex.update(budget_s=EXPERT_BUDGET_S, within_budget=ex["max_s"] <= EXPERT_BUDGET_S)
        record["expert"] = ex
    if cfg.policy:
        record["policies"] = _time_policies(cfg)
    if "step" in record:
        _print_step(record["step"])
    if "expert" in record:
        _print_expert(record["expert"])
    if "policies" in record:
        record["latency_ratio_vs_dp"] = _print_policies(cfg, record["policies"])
    if "policies" in record and "step" in record:
        proj = comparison_projection(cfg, record)
        record["comparison_projection"] = proj
        print()
        print(render_projection(proj, cfg.task, cfg.comparison_protocol))
    if cfg.comparison_run is not None:
        print()
        print(render_measured(cfg.comparison_run))
    if cfg.json is not None:
        cfg.json.parent.mkdir(parents=True, exist_ok=True)
        cfg.json.write_text(_json.dumps(record, indent=1) + "\n")
        print(f"\nwrote {cfg.json}")
    return record


def _time_step(cfg: BenchConfig, env_id: str) -> dict[str, Any]:
    """(a): the control-step times of the task env and the baseline, and their ratios."""
    print(f"control-step timing: {env_id} vs {BASELINE_ENV_ID}, {cfg.repeats} interleaved repeats "
          f"x {cfg.steps} steps after {cfg.warmup} warm-up")
    ours, base = measure_step_times(
        [env_id, BASELINE_ENV_ID], steps=cfg.steps, repeats=cfg.repeats, warmup=cfg.warmup,
        seed=cfg.seed, log=print,
    )
    ratio = ours["median_s"] / base["median_s"]
    # Back-to-back repeats share the machine's state, so their ratio is steadier than the ratio
    # of medians on a noisy (virtual) machine; recorded alongside, the verdict uses ``ratio``.
    paired = [a["mean_s"] / b["mean_s"] for a, b in zip(ours["repeats"], base["repeats"])]
    return {
        "ours": ours, "baseline": base, "ratio": ratio, "paired_ratios": paired,
        "paired_ratio_median": statistics.median(paired), "budget_ratio": STEP_BUDGET_RATIO,
        "within_budget": ratio <= STEP_BUDGET_RATIO,
    }


def _time_policies(cfg: BenchConfig) -> dict[str, dict]:
    """(c): every ``--policy``'s chunk latency (interleaved) and training throughput."""
    from srdp_bench.policy_bench import latency_key, measure_chunk_latencies, measure_train_throughput

    names = list(dict.fromkeys(cfg.policy))
    print(f"policies {', '.join(names)}: action-chunk latency ({cfg.chunks} chunks after {cfg.chunk_warmup} "
          f"warm-up, interleaved chunk by chunk)")
    checkpoints = policy_checkpoints(cfg)
    backends = list(dict.fromkeys(cfg.sampling))
    lats = measure_chunk_latencies(names, cfg.task, checkpoints, chunks=cfg.chunks, warmup=cfg.chunk_warmup,
                                   seed=cfg.seed, env_kwargs=ENV_KWARGS, stage=latency_stage(cfg),
                                   backends=backends)
    out = {}
    for name in names:
        print(f"policy {name}: training throughput ({cfg.train_steps} steps, {cfg.train_threads} threads)")
        thr = measure_train_throughput(name, cfg.task, checkpoints.get(name), steps=cfg.train_steps,
                                       warmup=cfg.train_warmup, threads=cfg.train_threads)
        for key in (latency_key(name, backend, backends) for backend in backends):
            out[key] = {"chunk_latency": lats[key], "train_throughput": thr}
    return out


def _print_step(step: dict) -> None:
    ours, base, ratio = step["ours"], step["baseline"], step["ratio"]
    print()
    print(f"{'env':<26}{'median ms/step':>15}{'min':>9}{'max':>9}{'make s':>9}")
    for res in (ours, base):
        print(f"{res['env_id']:<26}{res['median_s'] * 1e3:>15.3f}{res['min_s'] * 1e3:>9.3f}"
              f"{res['max_s'] * 1e3:>9.3f}{res['make_s']:>9.2f}")
    print(f"ratio ours/baseline: {ratio:.2f}x (budget {STEP_BUDGET_RATIO:.2f}x) {_verdict(step['within_budget'])}")
    print(f"median of per-repeat ratios: {step['paired_ratio_median']:.2f}x")


def _print_expert(ex: dict) -> None:
    print()
    print(f"{'expert episode':<26}{'wall s':>9}{'steps':>8}{'success':>9}")
    for ep in ex["episodes"]:
        print(f"{'seed ' + str(ep['seed']):<26}{ep['wall_s']:>9.2f}{ep['steps']:>8}{str(ep['success']):>9}")
    print(f"slowest episode: {ex['max_s']:.2f} s (budget {EXPERT_BUDGET_S:.0f} s) {_verdict(ex['within_budget'])}")


def _print_policies(cfg: BenchConfig, policies: dict[str, dict]) -> dict[str, float]:
    """The policy table, the parts' times and the budgets; returns the latency ratios to DP."""
    print()
    print(f"{'policy':<20}{'chunk p50 ms':>13}{'p95 ms':>9}{'ms/step':>9}{'threads':>9}"
          f"{'train samples/s':>17}{'threads':>9}")
    for name, r in policies.items():
        lat, thr = r["chunk_latency"], r["train_throughput"]
        print(f"{name:<20}{lat['p50_ms']:>13.2f}{lat['p95_ms']:>9.2f}{lat['per_step_ms']:>9.2f}{lat['threads']:>9}"
              f"{thr['samples_per_s']:>17.1f}{thr['threads']:>9}")
    print(f"(latency episodes start in: {latency_stage(cfg) or 'the workflow start'}; ms/step = mean over every act call)")
    for name, r in policies.items():
        for part, st in r["chunk_latency"].get("parts", {}).items():
            line = (f"{name} {part} per chunk: p50 {st['p50_ms']:.3f} ms, p95 {st['p95_ms']:.3f} ms, "
                    f"max {st['max_ms']:.3f} ms")
            if part == "projection":
                line += f" (budget {PROJECTION_BUDGET_MS:.0f} ms at p95) {_verdict(st['p95_ms'] <= PROJECTION_BUDGET_MS)}"
            print(line)
    for name, r in policies.items():
        lat = r["chunk_latency"]
        if lat["policy"] == "dp" and lat["sampling"] == "frozen" and lat["threads"] == 1:
            print(f"chunk latency {name} p50: {lat['p50_ms']:.1f} ms (budget {CHUNK_BUDGET_MS:.0f} ms) "
                  f"{_verdict(lat['p50_ms'] <= CHUNK_BUDGET_MS)}")
    ratios = latency_ratios(policies)
    for name, ratio in ratios.items():
        print(f"chunk latency {name} / dp (p50, same run): {ratio:.2f}x (budget {LATENCY_BUDGET_RATIO:.2f}x) "
              f"{_verdict(ratio <= LATENCY_BUDGET_RATIO)}")
    return ratios


def comparison_projection(cfg: BenchConfig, record: dict[str, Any]) -> dict:
    """The full comparison's projected wall time on ``cfg.task`` from the timings in ``record``."""
    from srdp_bench.evaluation.protocol import load_protocol
    from srdp_bench.tasks.task_config import load_task_config

    proto = load_protocol(cfg.comparison_protocol)
    cap = proto.task(cfg.task).max_episode_steps or int(load_task_config(cfg.task).max_episode_steps)
    eps = record.get("expert", {}).get("episodes", [])
    low = statistics.fmean(e["steps"] for e in eps) if eps else None
    per_step = {name: r["chunk_latency"]["per_step_ms"] for name, r in record["policies"].items()}
    return project_comparison(record["step"]["ours"]["median_s"] * 1e3, per_step,
                              episodes=len(proto.episodes(cfg.task)), steps_low=low, steps_cap=cap,
                              workers=cfg.comparison_workers)


def main(argv: Sequence[str] | None = None) -> int:
    cfg = tyro.cli(BenchConfig, args=argv, prog="python -m srdp_bench.bench")
    try:
        task_env_id(cfg.task)
        if cfg.steps < 1 or cfg.repeats < 1 or cfg.warmup < 0 or cfg.episodes < 1:
            raise ValueError("need --steps >= 1, --repeats >= 1, --warmup >= 0, --episodes >= 1")
        if cfg.chunks < 1 or cfg.chunk_warmup < 0 or cfg.train_steps < 1 or cfg.train_warmup < 0 or cfg.train_threads < 1:
            raise ValueError("need --chunks >= 1, --chunk-warmup >= 0, --train-steps >= 1, --train-warmup >= 0, "
                             "--train-threads >= 1")
        policy_checkpoints(cfg)
        if cfg.comparison_workers < 1:
            raise ValueError("need --comparison-workers >= 1")
        if cfg.comparison_run is not None and not cfg.comparison_run.is_dir():
            raise ValueError(f"--comparison-run {cfg.comparison_run}: no such directory")
        if cfg.policy:
            from srdp_bench.evaluation.protocol import ProtocolError, load_protocol

            try:
                load_protocol(cfg.comparison_protocol).task(cfg.task)
            except (ProtocolError, KeyError) as exc:
                raise ValueError(f"--comparison-protocol {cfg.comparison_protocol}: {exc}") from None
        bad = [b for b in cfg.sampling if b not in SAMPLING_BACKENDS]
        if bad or not cfg.sampling:
            raise ValueError(f"--sampling {' '.join(bad)}: valid backends are {', '.join(SAMPLING_BACKENDS)}")
    except ValueError as e:
        print(f"srdp_bench.bench: {e}", file=sys.stderr)
        return 2
    # One env on the CPU backend: intra-op threads only add overhead to its many tiny tensor ops
    # (same setting for both envs, and the same as the eval and demos CLIs).
    torch.set_num_threads(1)
    from srdp_bench.policies import PolicyLoadError, UnknownPolicyError

    try:
        run(cfg)
    except (PolicyLoadError, UnknownPolicyError) as e:   # e.g. a checkpoint that does not fit the task
        print(f"srdp_bench.bench: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
