"""Policy-side benchmarks used by ``python -m srdp_bench.bench --policy NAME``.

* :func:`measure_chunk_latency`: wall time of the ``act`` calls that predict a new action chunk
  (observation normalisation, the sampling loop with every hook the policy uses, unnormalisation,
  decoding), as the harness sees them, in the task env with the bench's settings. The env is
  stepped with the policy's own actions between chunks (untimed), so the observations are real;
  the first ``warmup`` chunks are dropped. ``stage`` starts every episode in that stage's entry
  state (``env.skip_to_stage``), e.g. a polishing stage, where SRDP's constraints are active.
  Reports p50/p95/mean/max in ms, the mean over *every* ``act`` call (per-step work such as SRDP's
  stage filter included) and the torch threads. A policy that sets ``chunk_timing`` (seconds spent
  in named parts of the last chunk, e.g. SRDP's ``guidance_s`` / ``projection_s``) gets those
  parts' statistics too.
* :func:`measure_train_throughput`: training samples per second of the method's real training step
  (:class:`srdp_bench.training.Run`: batch gather, normalisation, loss, backward, AdamW, EMA) with
  the network size and batch of the policy's checkpoint (or the defaults), on the demo file when
  it exists, else on a synthetic file of the same shapes (the step cost does not depend on values).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from srdp_bench.diffusion.frozen import sampling_backend
from srdp_bench.evaluation.metrics import quantile


def latency_key(name: str, backend: str, backends: list[str]) -> str:
    """The result key of a policy's latency: its name, or ``name@backend`` when several backends ran."""
    return name if len(backends) == 1 else f"{name}@{backend}"


def _stats_ms(xs: list[float]) -> dict[str, float]:
    return {"p50_ms": 1e3 * quantile(xs, 0.5), "p95_ms": 1e3 * quantile(xs, 0.95),
            "mean_ms": 1e3 * statistics.fmean(xs), "max_ms": 1e3 * max(xs), "n": len(xs)}


class _ChunkTimer:
    """One policy driving its own env: :meth:`next_chunk` steps it (untimed env steps, timed ``act``
    calls) up to and including the next ``act`` that predicts a chunk, and records the timings."""

    def __init__(self, policy_name: str, task: str, checkpoint: Path | None, seed: int, env_kwargs: dict,
                 stage: str | None, backend: str = "frozen", key: str | None = None):
        import gymnasium as gym

        import srdp_bench.tasks  # noqa: F401  (registers the envs)
        from srdp_bench.policies import make_policy
        from srdp_bench.tasks import TASK_ENV_IDS

        self.name, self.seed, self.backend, self.key = policy_name, seed, backend, key or policy_name
        self.env = gym.make(TASK_ENV_IDS[task], **env_kwargs)
        self.policy = make_policy(policy_name, self.env, task, checkpoint)
        if not hasattr(self.policy, "queue"):
            self.env.close()
            raise ValueError(f"policy {policy_name!r} does not predict action chunks")
        self.stage_idx = None
        if stage is not None:
            names = list(self.env.unwrapped.task_spec.stage_names)
            if stage not in names:
                self.env.close()
                raise ValueError(f"unknown stage {stage!r} for task {task!r}; valid: {', '.join(names)}")
            self.stage_idx = names.index(stage)
        self.chunks: list[float] = []
        self.acts: list[float] = []
        self.parts: dict[str, list[float]] = {}
        self.steps = 0
        self.obs = self._start(seed)

    def _start(self, reset_seed: int):
        obs, _ = self.env.reset(seed=reset_seed)
        if self.stage_idx is not None:
            self.env.unwrapped.skip_to_stage(self.stage_idx)
            obs = self.env.unwrapped.get_obs()
        self.policy.reset(seed=reset_seed)
        return obs

    def next_chunk(self, record: bool) -> None:
        while True:
            new_chunk = self.policy.queue.empty
            with sampling_backend(self.backend):
                t0 = time.perf_counter()
                action = self.policy.act(self.obs)
                dt = time.perf_counter() - t0
            if record:
                self.acts.append(dt)
                if new_chunk:
                    self.chunks.append(dt)
                    for k, v in (getattr(self.policy, "chunk_timing", None) or {}).items():
                        if k.endswith("_s"):
                            self.parts.setdefault(k[:-2], []).append(float(v))
            self.obs, _, term, trunc, _ = self.env.step(action)
            self.steps += 1
            if bool(term.any()) or bool(trunc.any()):
                self.obs = self._start(self.seed + self.steps)
            if new_chunk:
                return

    def result(self, task: str, checkpoint: Path | None, stage: str | None, threads: int, warmup: int) -> dict[str, Any]:
        cfg = getattr(self.policy, "cfg", None)
        out = {"policy": self.name, "sampling": self.backend, "task": task,
               "checkpoint": str(checkpoint) if checkpoint else "default",
               "stage": stage, "threads": threads, "warmup_chunks": warmup, "env_steps": self.steps,
               **_stats_ms(self.chunks), "per_step_ms": 1e3 * statistics.fmean(self.acts), "chunk_s": self.chunks,
               "parts": {k: _stats_ms(v) for k, v in self.parts.items()}}
        if cfg is not None:
            out.update(sampler=cfg.sampler, inference_steps=cfg.num_inference_steps,
                       action_horizon=cfg.action_horizon, pred_horizon=cfg.pred_horizon)
        return out


def measure_chunk_latencies(policy_names: list[str], task: str, checkpoints: dict[str, Path] | None = None, *,
                            chunks: int = 50, warmup: int = 5, seed: int = 0, threads: int = 1,
                            env_kwargs: dict | None = None, stage: str | None = None,
                            backends: list[str] | None = None) -> dict[str, dict[str, Any]]:
    """:func:`measure_chunk_latency` for several policies at once, interleaved chunk by chunk
    (A, B, C, A, B, C, ...; each policy in its own env), so that drifts in machine load hit every
    policy alike and their ratios are comparable. With several sampling ``backends`` (default:
    frozen) every (policy, backend) pair gets its own env and joins the interleaving. Returns
    ``{name: result}``, or ``{name@backend: result}`` with several backends."""
    if chunks < 1 or warmup < 0:
        raise ValueError("need chunks >= 1 and warmup >= 0")
    checkpoints = checkpoints or {}
    kw = env_kwargs or dict(obs_mode="state", sim_backend="physx_cpu", render_backend="none")
    old_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    timers: list[_ChunkTimer] = []
    try:
        backends = list(backends or ["frozen"])
        for name in policy_names:
            for backend in backends:
                timers.append(_ChunkTimer(name, task, checkpoints.get(name), seed, kw, stage, backend,
                                          latency_key(name, backend, backends)))
        with torch.inference_mode():
            for i in range(warmup + chunks):
                for t in timers:
                    t.next_chunk(record=i >= warmup)
    finally:
        for t in timers:
            t.env.close()
        torch.set_num_threads(old_threads)
    return {t.key: t.result(task, checkpoints.get(t.name), stage, threads, warmup) for t in timers}


def measure_chunk_latency(policy_name: str, task: str, checkpoint: Path | None = None, *, chunks: int = 50,
                          warmup: int = 5, seed: int = 0, threads: int = 1, env_kwargs: dict | None = None,
                          stage: str | None = None) -> dict[str, Any]:
    """One policy's chunk latency (see the module docstring)."""
    return measure_chunk_latencies([policy_name], task, {policy_name: checkpoint} if checkpoint else None,
                                   chunks=chunks, warmup=warmup, seed=seed, threads=threads,
                                   env_kwargs=env_kwargs, stage=stage)[policy_name]


def measure_train_throughput(policy_name: str, task: str, checkpoint: Path | None = None, *,
                             demos: Path | None = None, steps: int = 30, warmup: int = 5, threads: int = 2,
                             batch_size: int | None = None) -> dict[str, Any]:
    from srdp_bench.dataset import write_synthetic_demos
    from srdp_bench.demos import PROCESS_SIGNALS
    from srdp_bench.diffusion.checkpoint import default_checkpoint_path, load_checkpoint
    from srdp_bench.tasks import TASK_ENV_IDS
    from srdp_bench.training import Run, get_trainer, task_state_layout
    from srdp_bench.tasks.task_spec import ACTION_LAYOUT

    if steps < 1 or warmup < 0:
        raise ValueError("need steps >= 1 and warmup >= 0")
    trainer = get_trainer(policy_name)
    ck = checkpoint if checkpoint is not None else default_checkpoint_path(policy_name, task)
    stored: dict = {}
    if Path(ck).is_file():
        stored = load_checkpoint(ck, policy=policy_name)["meta"].get("train_config", {})
    demo_path = Path(demos) if demos else Path("demos") / task / f"{task}_expert.h5"
    tmp = None
    if not demo_path.is_file():
        tmp = tempfile.TemporaryDirectory(prefix="srdp-bench-")
        # the task's own sizes and signal names, so every method (ACP needs the force) trains on them
        obs_dim = max(stop for _, stop in task_state_layout(task).values())
        demo_path = write_synthetic_demos(Path(tmp.name) / "synthetic.h5", lengths=(300,) * 4, obs_dim=obs_dim,
                                          action_dim=ACTION_LAYOUT.dim, env_id=TASK_ENV_IDS[task], pattern="smooth",
                                          process_signals=PROCESS_SIGNALS)
    old_threads = torch.get_num_threads()
    try:
        # a fresh network: the stored run's initialisation (``init_from``, a path on the machine that
        # trained it) does not change the cost of a step
        over = dict(policy=policy_name, task=task, demos=(demo_path,), num_threads=threads, progress=False, out=None,
                    export=None, resume=False, init_from=None)
        if batch_size:
            over["batch_size"] = batch_size
        cfg = trainer.config_cls.from_dict(stored, **over)
        run = Run(cfg, trainer, log=lambda *_: None)
        for _ in range(warmup):
            run.train_step()
        t0 = time.perf_counter()
        per: list[float] = []
        for _ in range(steps):
            t1 = time.perf_counter()
            run.train_step()
            per.append(time.perf_counter() - t1)
        wall = time.perf_counter() - t0
    finally:
        torch.set_num_threads(old_threads)
        if tmp is not None:
            tmp.cleanup()
    return {"policy": policy_name, "task": task, "threads": threads, "batch_size": cfg.batch_size,
            "steps": steps, "warmup_steps": warmup, "samples_per_s": steps * cfg.batch_size / wall,
            "step_p50_ms": 1e3 * quantile(per, 0.5), "num_parameters": sum(p.numel() for p in run.model.parameters()),
            "data": "demos" if tmp is None else "synthetic", "config_from": str(ck) if stored else "defaults"}
