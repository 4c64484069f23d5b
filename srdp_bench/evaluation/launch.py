"""Building and running the evaluation CLI's runs: policies and envs, in this process, in shard
worker processes (``--workers``) or on Ray actors (``--executor ray``).

Every entry point takes the CLI's ``EvalConfig`` (``cfg``) and the runs of one policy
(:class:`~srdp_bench.evaluation.session.RunSpec`, one per task); bad input raises
:class:`UsageError` with a one-line message, which the CLI prints with exit status 2.
"""

from __future__ import annotations

import functools
import importlib
from pathlib import Path

from srdp_bench.evaluation import rows as R
from srdp_bench.evaluation import session as S


class UsageError(Exception):
    """Bad input: printed as ``error: ...``, exit status 2."""


def say(text: str) -> None:
    print(text, flush=True)


def import_plugins(mods) -> None:
    """Import each ``--plugin`` module (:class:`UsageError` naming the one that fails)."""
    for mod in mods:
        try:
            importlib.import_module(mod)
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # noqa: BLE001 - sys.exit in a plugin included
            raise UsageError(f"--plugin {mod!r} failed to import: {type(exc).__name__}: {exc}") from None


def build_policy(name: str, env, sp):
    """The policy ``name`` for run ``sp`` in ``env`` (after checking the run's workflow against the env)."""
    from srdp_bench.evaluation.runner import TaskInfo
    from srdp_bench.policies import PolicyLoadError, UnknownPolicyError, make_policy

    try:
        TaskInfo.from_env(sp.task, env).workflow_indices(sp.workflow)
    except ValueError as exc:
        raise UsageError(f"protocol {sp.protocol.name!r}, task {sp.task!r}: {exc}") from None
    try:
        policy = make_policy(name, env, sp.task, sp.checkpoint)
        sp.loaded_checkpoint = getattr(policy, "checkpoint_path", None)   # run.json records its SHA-256
        return policy
    except UnknownPolicyError as exc:
        raise UsageError(str(exc)) from None
    except (PolicyLoadError, FileNotFoundError) as exc:
        raise UsageError(f"cannot load policy {name!r}: {exc}") from None
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # noqa: BLE001 - e.g. no expert for this task, a checkpoint given to it, sys.exit
        raise UsageError(f"cannot build policy {name!r} for task {sp.task!r}: {type(exc).__name__}: {exc}") from None


def check_builds(name: str, specs) -> None:
    """Build (and close) each run's env and policy here, so that a bad checkpoint or workflow fails
    before any worker starts."""
    from srdp_bench.evaluation.runner import make_task_env

    for sp in specs:
        env = make_task_env(sp.task, max_episode_steps=sp.max_episode_steps)
        try:
            build_policy(name, env, sp)
        finally:
            env.close()


# ----------------------------------------------------------------------------- this process
def _make_env(sp, record: bool):
    if record:
        from srdp_bench.evaluation.video import make_recording_env

        return make_recording_env(sp.task, max_episode_steps=sp.max_episode_steps)
    from srdp_bench.evaluation.runner import make_task_env

    return make_task_env(sp.task, max_episode_steps=sp.max_episode_steps)


def to_record(sp, missing, n: int) -> list:
    """The episodes of ``missing`` among the first ``n`` planned ones of ``sp`` (``--video n``)."""
    from srdp_bench.evaluation.video import episodes_to_record

    return episodes_to_record(sp.episodes, missing, n)


def run_here(cfg, name: str, specs, *, resume: bool, shard, retry: int) -> None:
    """Run policy ``name``'s missing episodes of every run in ``specs`` in this process. Every env
    and policy is built first, so that a bad checkpoint fails before any episode runs."""
    built = []
    try:
        for sp in specs:
            missing = S.todo(sp, resume=resume, shard=shard, retry_errors=retry)
            if not missing:
                if resume and not shard:
                    S.prepare(sp, resume=True)
                continue
            env = _make_env(sp, bool(cfg.video and to_record(sp, missing, cfg.video)))
            built.append((sp, env, None))
            built[-1] = (sp, env, build_policy(name, env, sp))
        for sp, env, policy in built:
            target = S.prepare(sp, resume=resume, shard=shard, overwrite=cfg.overwrite)
            missing = S.todo(sp, resume=resume, shard=shard, retry_errors=retry)
            record = to_record(sp, missing, cfg.video) if cfg.video else []
            if not record:
                S.run_spec(sp, policy, env, missing, target, progress=cfg.progress, retry_errors=retry)
                continue
            run_recorded(sp, policy, env, missing, target, record, progress=cfg.progress, retry=retry)
    finally:
        for _, env, _ in built:
            env.close()


def run_recorded(sp, policy, env, missing, target, record, *, progress: bool, retry: int) -> None:
    """``run_spec`` through an :class:`~srdp_bench.evaluation.video.EpisodeRecorder` around ``env``
    that records the episodes ``record`` into ``<run dir>/videos/`` (an unfinished one is dropped)."""
    from srdp_bench.evaluation.video import VIDEO_DIR, EpisodeRecorder

    rec = EpisodeRecorder(env, sp.run_dir / VIDEO_DIR, record)
    try:
        S.run_spec(sp, policy, rec, missing, target, progress=progress, retry_errors=retry)
        rec.finish()
    except BaseException:
        rec.discard()
        raise
    finally:
        if rec.saved:
            shown = ", ".join(str(v) for v in rec.saved)
            say(f"wrote {len(rec.saved)} video(s): {shown}")


# ----------------------------------------------------------------------------- shard workers
def child_args(cfg, policy: str, out: Path, protocol: str, retry: int) -> list[str]:
    """The CLI arguments of one ``--workers`` shard process of ``policy`` (it appends ``--shard i/n``)."""
    args = ["--policy", policy, "--task", cfg.task, "--protocol", protocol, "--out", str(out), "--resume",
            "--no-progress", "--workers", "1", "--no-plots", "--retry-errors", str(retry)]
    if cfg.protocol_file:
        args += ["--protocol-file", str(cfg.protocol_file)]
    if cfg.quick:
        args.append("--quick")
    if cfg.seeds is not None:
        args += ["--seeds", cfg.seeds]
    if cfg.checkpoint:
        args += ["--checkpoint", cfg.checkpoint]
    if not cfg.prompting:
        args.append("--no-prompting")
    if cfg.plugin:
        args += ["--plugin", *cfg.plugin]
    if cfg.video:
        args += ["--video", str(cfg.video)]
    return args


def run_with_workers(cfg, name: str, specs, base: Path, protocol: str, *, resume: bool, retry: int,
                     todo_total: int) -> int:
    """Run policy ``name``'s ``todo_total`` missing episodes in ``min(--workers, todo_total)`` shard
    processes and merge their rows; returns 2 when a worker refused its input, else 0."""
    check_builds(name, specs)     # fail here, not in every worker, on a bad checkpoint or workflow
    for sp in specs:
        S.prepare(sp, resume=resume, overwrite=cfg.overwrite)
    n = min(cfg.workers, todo_total)
    rc = S.run_workers(child_args(cfg, name, base, protocol, retry), n, [sp.run_dir for sp in specs],
                       todo_total, progress=cfg.progress, log_dir=base / ".logs")
    if rc == 2:
        return 2
    if rc:
        raise UsageError(f"a worker failed (logs in {base / '.logs'}); rerun with --resume")
    for sp in specs:
        R.merge_dir(sp.run_dir)
        vids = sorted((sp.run_dir / "videos").glob("*.mp4")) if cfg.video else []
        if vids:
            say(f"{len(vids)} video(s) in {sp.run_dir / 'videos'}")
    return 0


# ----------------------------------------------------------------------------- Ray actors
def actor_build(name: str, plugins: tuple[str, ...], sp):
    """``(env, policy)`` of run ``sp`` on a Ray actor, built as in this process (the plugins imported
    first); :class:`UsageError` with a one-line message when they do not build."""
    from srdp_bench.evaluation.runner import make_task_env

    import_plugins(plugins)
    try:
        env = make_task_env(sp.task, max_episode_steps=sp.max_episode_steps)
    except Exception as exc:  # noqa: BLE001 - told to the driver in one line
        raise UsageError(f"cannot make the env of task {sp.task!r}: {type(exc).__name__}: {exc}") from None
    try:
        return env, build_policy(name, env, sp)
    except BaseException:
        env.close()
        raise


def run_on_ray(cfg, specs: dict, *, resume: bool, retry: int) -> None:
    """Every policy's planned episodes on Ray actors (:mod:`srdp_bench.evaluation.ray_executor`); the
    rows go to each run's ``episodes.jsonl``, sorted into protocol order at the end as after ``--workers``."""
    from srdp_bench.evaluation import ray_executor as RX

    work = {p: [sp for sp in sps if S.todo(sp, resume=resume, retry_errors=retry)] for p, sps in specs.items()}
    for p, sps in specs.items():
        if resume and not work[p]:
            for sp in sps:
                S.prepare(sp, resume=True)
    if not any(work.values()):
        return
    for p, runs in work.items():
        check_builds(p, runs)       # fail here, before the cluster and in no actor, on a bad checkpoint or workflow
    try:
        with RX.cluster(cfg.ray_address) as ray:
            for p, runs in work.items():
                if not runs:
                    continue
                for sp in specs[p]:
                    S.prepare(sp, resume=resume, overwrite=cfg.overwrite)
                build = functools.partial(actor_build, p, tuple(cfg.plugin))
                for sp in runs:
                    missing = S.todo(sp, resume=resume, retry_errors=retry)
                    with RX.ActorPool(ray, sp, build, cfg.workers, progress=cfg.progress) as pool:
                        S.run_spec_with(sp, pool.run, missing, sp.run_dir / R.ROWS_FILE, retry_errors=retry)
                    R.merge_dir(sp.run_dir)
                    if pool.lost:
                        say(f"{sp.run_dir}: {pool.lost} Ray actor(s) died during an episode (their episodes' "
                            f"rows list them in earlier_errors)")
    except RX.RayExecutorError as exc:
        raise UsageError(str(exc)) from None
