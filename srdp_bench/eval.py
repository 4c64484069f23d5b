"""``python -m srdp_bench.eval``: evaluate policies under the paper's protocol (thin CLI).

    python -m srdp_bench.eval --policy expert --task coating --quick --out runs/eval_quick
    python -m srdp_bench.eval --policy dp --task all --workers 2 --out runs/dp
    python -m srdp_bench.eval --compare dp,hil,acp,srdp --task coating --out runs/compare
    python -m srdp_bench.eval --ablation --task all --out runs/ablation
    python -m srdp_bench.eval merge --out runs/dp          # after --shard i/n runs
    python -m srdp_bench.eval --policy dp --task all --executor ray --ray-address auto --workers 16 --out runs/dp
    python -m srdp_bench.eval --policy expert --task coating --quick --video 1 --out runs/v

Outputs per run directory (one task x one policy; ``DIR`` for one task, ``DIR/<task>`` for
``--task all``, ``DIR/<policy>[/<task>]`` under ``--compare``/``--ablation``): ``episodes.jsonl``,
``run.json``, ``summary.json``, ``tables.md`` and PNG figures; comparisons add ``DIR/tables.md``,
``DIR/compare.json`` and comparison PNGs; ``--video N`` adds ``<run dir>/videos/*.mp4``
(:mod:`srdp_bench.evaluation.video`). Every invocation that runs episodes appends its wall-clock
to ``DIR/wall_clock.json`` (:mod:`srdp_bench.evaluation.wall_clock`). Exit status 2, with one line naming the flag or file and
the cause, for an unknown policy, task or protocol, bad flags (empty ``--seeds`` included), a
missing, corrupt or directory checkpoint, an unusable ``--out`` (a file, under a file, not
writable, or holding an earlier run without ``--resume``/``--overwrite``), a corrupt results file,
a resume that does not match (the message lists what differs), ``--video`` without a render
device, or ``--executor ray`` without Ray installed. Ctrl-C stops the run with the
rows written so far kept (exit status 130).
Everything else lives in :mod:`srdp_bench.evaluation`; the user guide is ``docs/evaluation.md``.
"""

from __future__ import annotations

import functools
import importlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import tyro

ABLATION_POLICIES = ("srdp", "srdp-no-stage", "srdp-no-rough", "srdp-no-feas")
EXECUTORS = ("local", "ray")


@dataclass
class EvalConfig:
    """Evaluate one policy (or compare several) on the tasks under a protocol."""

    policy: str = "srdp"
    """policy name (registered names: see the error for an unknown one)"""
    task: str = "coating"
    """task name (coating, inner, ...) or all"""
    checkpoint: Optional[str] = None
    """checkpoint PATH for every task, or task=PATH,task=PATH (default: the policy's shipped one)"""
    protocol: Optional[str] = None
    """protocol name in the protocol file (default: paper; ablation with --ablation)"""
    protocol_file: Optional[Path] = None
    """protocol TOML (default: the shipped srdp_bench/data/protocol.toml)"""
    quick: bool = False
    """1 group x 2 trials (the protocol's first two seeds)"""
    seeds: Optional[str] = None
    """episode seeds (a,b,c-d), cut into groups of the protocol's trials; overrides the protocol's seeds"""
    out: Path = Path("runs/eval")
    """output directory"""
    resume: bool = False
    """continue the run in --out: run the planned episodes that have no row yet (and retry error rows)"""
    overwrite: bool = False
    """start afresh in an --out that holds an earlier run, moving that run to --out/previous/<time>/"""
    retry_errors: int = 1
    """with --resume: run an episode whose row is an error again up to N times (0: keep error rows)"""
    shard: Optional[str] = None
    """i/n: run only every n-th planned episode starting at i, into a shard file (then: merge)"""
    workers: int = 1
    """run N shard processes and merge them (with --executor ray: N Ray actors)"""
    executor: str = "local"
    """where episodes run: local (this process, or --workers shard processes) or ray (actors on a Ray cluster)"""
    ray_address: Optional[str] = None
    """with --executor ray: the cluster to join, auto or HOST:PORT (default: start a local one)"""
    compare: Optional[str] = None
    """comma-separated policies: run (or read) each under --out/<policy>/ and write comparison tables/plots"""
    ablation: bool = False
    """the ablation study: protocol ablation and, unless --compare is given, srdp and its three ablations"""
    prompting: bool = True
    """prompt the next stage after a failed transition (the paper's protocol)"""
    progress: bool = True
    """show a progress bar"""
    plots: bool = True
    """write PNG figures"""
    plugin: tuple[str, ...] = ()
    """modules to import first (each may register policies)"""
    video: int = 0
    """record the first N planned episodes of each policy and task as MP4 in <run dir>/videos/ (needs a Vulkan device)"""


@dataclass
class MergeConfig:
    """Fold shard files into episodes.jsonl and recompute summary, tables and plots."""

    out: Path = Path("runs/eval")
    """run directory (or a --task all directory holding one per task)"""
    plots: bool = True
    """write PNG figures"""


class UsageError(Exception):
    """Bad input: printed as ``error: ...``, exit status 2."""


def _checkpoints(text: str | None, tasks: list[str]) -> dict[str, str | None]:
    if not text:
        return dict.fromkeys(tasks)
    if "=" not in text:
        return dict.fromkeys(tasks, text)
    out: dict[str, str | None] = dict.fromkeys(tasks)
    for part in text.split(","):
        task, sep, path = part.partition("=")
        if not sep or task.strip() not in tasks:
            raise UsageError(f"--checkpoint {text!r}: expected PATH or task=PATH for tasks {', '.join(tasks)}")
        out[task.strip()] = path.strip()
    return out


def _say(text: str) -> None:
    print(text, flush=True)


def _child_args(cfg: EvalConfig, policy: str, out: Path, protocol: str, retry: int) -> list[str]:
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


def _import_plugins(mods) -> None:
    """Import each ``--plugin`` module (:class:`UsageError` naming the one that fails)."""
    for mod in mods:
        try:
            importlib.import_module(mod)
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # noqa: BLE001 - sys.exit in a plugin included
            raise UsageError(f"--plugin {mod!r} failed to import: {type(exc).__name__}: {exc}") from None


def _build_policy(name, env, sp, make_policy, UnknownPolicyError, PolicyLoadError):
    """The policy for run ``sp`` in ``env`` (after checking the run's workflow against the env)."""
    from srdp_bench.evaluation.runner import TaskInfo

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


def _check_builds(name: str, specs) -> None:
    """Build (and close) each run's env and policy here, so that a bad checkpoint or workflow fails
    before any worker starts."""
    from srdp_bench.evaluation.runner import make_task_env
    from srdp_bench.policies import PolicyLoadError, UnknownPolicyError, make_policy

    for sp in specs:
        env = make_task_env(sp.task, max_episode_steps=sp.max_episode_steps)
        try:
            _build_policy(name, env, sp, make_policy, UnknownPolicyError, PolicyLoadError)
        finally:
            env.close()


def _actor_build(name: str, plugins: tuple[str, ...], sp):
    """``(env, policy)`` of run ``sp`` on a Ray actor, built as in this process (the plugins imported
    first); :class:`UsageError` with a one-line message when they do not build."""
    from srdp_bench.evaluation.runner import make_task_env
    from srdp_bench.policies import PolicyLoadError, UnknownPolicyError, make_policy

    _import_plugins(plugins)
    try:
        env = make_task_env(sp.task, max_episode_steps=sp.max_episode_steps)
    except Exception as exc:  # noqa: BLE001 - told to the driver in one line
        raise UsageError(f"cannot make the env of task {sp.task!r}: {type(exc).__name__}: {exc}") from None
    try:
        return env, _build_policy(name, env, sp, make_policy, UnknownPolicyError, PolicyLoadError)
    except BaseException:
        env.close()
        raise


def _run_on_ray(cfg: EvalConfig, specs: dict, *, resume: bool, retry: int) -> None:
    """Every policy's planned episodes on Ray actors (:mod:`srdp_bench.evaluation.ray_executor`); the
    rows go to each run's ``episodes.jsonl``, sorted into protocol order at the end as after ``--workers``."""
    from srdp_bench.evaluation import ray_executor as RX
    from srdp_bench.evaluation import rows as R
    from srdp_bench.evaluation import session as S

    work = {p: [sp for sp in sps if S.todo(sp, resume=resume, retry_errors=retry)] for p, sps in specs.items()}
    for p, sps in specs.items():
        if resume and not work[p]:
            for sp in sps:
                S.prepare(sp, resume=True)
    if not any(work.values()):
        return
    for p, runs in work.items():
        _check_builds(p, runs)       # fail here, before the cluster and in no actor, on a bad checkpoint or workflow
    try:
        with RX.cluster(cfg.ray_address) as ray:
            for p, runs in work.items():
                if not runs:
                    continue
                for sp in specs[p]:
                    S.prepare(sp, resume=resume, overwrite=cfg.overwrite)
                build = functools.partial(_actor_build, p, tuple(cfg.plugin))
                for sp in runs:
                    missing = S.todo(sp, resume=resume, retry_errors=retry)
                    with RX.ActorPool(ray, sp, build, cfg.workers, progress=cfg.progress) as pool:
                        S.run_spec_with(sp, pool.run, missing, sp.run_dir / R.ROWS_FILE, retry_errors=retry)
                    R.merge_dir(sp.run_dir)
                    if pool.lost:
                        _say(f"{sp.run_dir}: {pool.lost} Ray actor(s) died during an episode (their episodes' "
                             f"rows list them in earlier_errors)")
    except RX.RayExecutorError as exc:
        raise UsageError(str(exc)) from None


def _to_record(sp, missing, n: int) -> list:
    from srdp_bench.evaluation.video import episodes_to_record

    return episodes_to_record(sp.episodes, missing, n)


def _run_recorded(sp, policy, env, missing, target, record, *, progress: bool, retry: int) -> None:
    """``run_spec`` through an :class:`~srdp_bench.evaluation.video.EpisodeRecorder` around ``env``
    that records the episodes ``record`` into ``<run dir>/videos/`` (an unfinished one is dropped)."""
    from srdp_bench.evaluation import session as S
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
            _say(f"wrote {len(rec.saved)} video(s): {shown}")


def run_main(cfg: EvalConfig) -> int:
    from srdp_bench.evaluation import protocol as P
    from srdp_bench.evaluation import rows as R
    from srdp_bench.evaluation import session as S
    from srdp_bench.policies import PolicyLoadError, UnknownPolicyError, available_policies, make_policy

    _import_plugins(cfg.plugin)
    proto_name = cfg.protocol or ("ablation" if cfg.ablation else "paper")
    try:
        proto = P.load_protocol(proto_name, cfg.protocol_file)
    except P.ProtocolError as exc:
        raise UsageError(str(exc)) from None
    try:
        seeds = P.parse_seeds(cfg.seeds) if cfg.seeds is not None else None
        shard = P.parse_shard(cfg.shard) if cfg.shard else None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if cfg.workers < 1:
        raise UsageError("--workers must be >= 1")
    if shard and cfg.workers > 1:
        raise UsageError("--shard and --workers > 1 exclude each other (the workers are the shards)")
    if cfg.executor not in EXECUTORS:
        raise UsageError(f"unknown executor {cfg.executor!r}; valid: {', '.join(EXECUTORS)}")
    if cfg.ray_address and cfg.executor != "ray":
        raise UsageError("--ray-address names the cluster of --executor ray; give --executor ray too")
    if cfg.executor == "ray":
        if shard:
            raise UsageError("--shard and --executor ray exclude each other (the Ray actors share out the episodes)")
        if cfg.video:
            raise UsageError("--video records in this process; run it without --executor ray")
        from srdp_bench import MissingExtraError
        from srdp_bench.evaluation.ray_executor import import_ray

        try:
            import_ray()
        except MissingExtraError as exc:
            raise UsageError(str(exc)) from None
    if cfg.retry_errors < 0:
        raise UsageError(f"--retry-errors must be >= 0, got {cfg.retry_errors}")
    if cfg.overwrite and cfg.resume:
        raise UsageError("--overwrite and --resume exclude each other (move the earlier run aside, or continue it)")
    if cfg.overwrite and shard:
        raise UsageError("--overwrite moves a whole run aside: use it without --shard (e.g. with --workers)")
    if cfg.video < 0:
        raise UsageError(f"--video must be >= 0 (episodes to record per policy and task), got {cfg.video}")
    if cfg.video:
        from srdp_bench.evaluation.video import render_device_message

        why = render_device_message()
        if why:
            raise UsageError(why)

    from srdp_bench.evaluation.runner import make_task_env, task_env_ids

    ids = task_env_ids()
    if cfg.task == "all":
        tasks = list(ids)
    elif cfg.task in ids:
        tasks = [cfg.task]
    else:
        raise UsageError(f"unknown task {cfg.task!r}; valid: {', '.join([*ids, 'all'])}")
    for t in tasks:
        if seeds is None and t not in proto.tasks:
            raise UsageError(f"protocol {proto.name!r} has no task {t!r}; it defines: {', '.join(proto.tasks)} "
                             f"(or give --seeds)")
    comparing = bool(cfg.compare) or cfg.ablation
    if cfg.compare:
        policies = [p.strip() for p in cfg.compare.split(",") if p.strip()]
        if not policies or len(set(policies)) != len(policies):
            raise UsageError(f"--compare {cfg.compare!r}: give distinct comma-separated policy names")
    elif cfg.ablation:
        policies = list(ABLATION_POLICIES)
    else:
        policies = [cfg.policy]
    if comparing and cfg.checkpoint:
        raise UsageError("--checkpoint applies to one policy: run each policy with its checkpoint into "
                         "--out/<policy> first, then --compare reads those results")
    if comparing and shard:
        raise UsageError("--shard runs one policy; use --workers with --compare")
    ckpts = _checkpoints(cfg.checkpoint, tasks)
    for path in {c for c in ckpts.values() if c}:
        if Path(path).is_dir():
            raise UsageError(f"--checkpoint {path}: is a directory, not a checkpoint file")
        if not Path(path).exists():
            raise UsageError(f"--checkpoint {path}: no such file")
    resume = (cfg.resume or comparing) and not cfg.overwrite
    retry = cfg.retry_errors if resume else 0
    root = Path(cfg.out)

    def base_of(p: str) -> Path:
        return root / p if comparing else root

    specs: dict[str, list[S.RunSpec]] = {}
    for p in policies:
        specs[p] = []
        for t in tasks:
            eps = proto.episodes(t, quick=cfg.quick, seeds=seeds)
            d = base_of(p) / t if len(tasks) > 1 else base_of(p)
            specs[p].append(S.RunSpec(policy=p, task=t, checkpoint=ckpts[t], protocol=proto, episodes=eps,
                                      run_dir=d, prompting=cfg.prompting,
                                      seeds_source="override" if seeds else "protocol"))
    known, to_run = None, 0
    for p in policies:
        for sp in specs[p]:
            try:
                S.writable_dir(sp.run_dir)
                if resume:
                    S.check_manifest(sp.run_dir, sp.manifest())
                else:
                    S.check_fresh(sp, overwrite=cfg.overwrite, shard=shard)
                missing = S.todo(sp, resume=resume, shard=shard, retry_errors=retry)
            except R.RowsFileError as exc:
                raise UsageError(str(exc)) from None
            except S.ResumeMismatch as exc:
                raise UsageError(str(exc)) from None
            to_run += len(missing)
            if missing:
                known = known if known is not None else available_policies()
                if p not in known:
                    raise UsageError(str(UnknownPolicyError(f"unknown policy {p!r}; valid: {', '.join(known)}")))

    if cfg.overwrite and not shard and all(Path(sp.run_dir) != root for p in policies for sp in specs[p]):
        from srdp_bench.evaluation.wall_clock import set_aside

        set_aside(root)     # a run directory of its own (one policy, one task) is moved aside whole
    started, t0 = time.time(), time.perf_counter()
    if cfg.executor == "ray":
        _run_on_ray(cfg, specs, resume=resume, retry=retry)
    for p in policies if cfg.executor == "local" else ():      # this process, or --workers shard processes
        todo_total = sum(len(S.todo(sp, resume=resume, retry_errors=retry)) for sp in specs[p])
        if cfg.workers > 1 and todo_total:
            _check_builds(p, specs[p])     # fail here, not in every worker, on a bad checkpoint or workflow
            for sp in specs[p]:
                S.prepare(sp, resume=resume, overwrite=cfg.overwrite)
            n = min(cfg.workers, todo_total)
            rc = S.run_workers(_child_args(cfg, p, base_of(p), proto.name, retry), n, [sp.run_dir for sp in specs[p]],
                               todo_total, progress=cfg.progress, log_dir=base_of(p) / ".logs")
            if rc == 2:
                return 2
            if rc:
                raise UsageError(f"a worker failed (logs in {base_of(p) / '.logs'}); rerun with --resume")
            for sp in specs[p]:
                R.merge_dir(sp.run_dir)
                vids = sorted((sp.run_dir / "videos").glob("*.mp4")) if cfg.video else []
                if vids:
                    _say(f"{len(vids)} video(s) in {sp.run_dir / 'videos'}")
            continue
        built = []      # every env and policy first, so that a bad checkpoint fails before any episode runs
        try:
            for sp in specs[p]:
                missing = S.todo(sp, resume=resume, shard=shard, retry_errors=retry)
                if not missing:
                    if resume and not shard:
                        S.prepare(sp, resume=True)
                    continue
                if cfg.video and _to_record(sp, missing, cfg.video):
                    from srdp_bench.evaluation.video import make_recording_env

                    env = make_recording_env(sp.task, max_episode_steps=sp.max_episode_steps)
                else:
                    env = make_task_env(sp.task, max_episode_steps=sp.max_episode_steps)
                built.append((sp, env, None))
                built[-1] = (sp, env, _build_policy(p, env, sp, make_policy, UnknownPolicyError, PolicyLoadError))
            for sp, env, policy in built:
                target = S.prepare(sp, resume=resume, shard=shard, overwrite=cfg.overwrite)
                missing = S.todo(sp, resume=resume, shard=shard, retry_errors=retry)
                record = _to_record(sp, missing, cfg.video) if cfg.video else []
                if not record:
                    S.run_spec(sp, policy, env, missing, target, progress=cfg.progress, retry_errors=retry)
                    continue
                _run_recorded(sp, policy, env, missing, target, record, progress=cfg.progress, retry=retry)
        finally:
            for _, env, _ in built:
                env.close()
    if to_run and not shard:
        from srdp_bench.evaluation.wall_clock import record_invocation

        took = record_invocation(root, started=started, elapsed_s=time.perf_counter() - t0, episodes=to_run,
                                 workers=cfg.workers, executor=cfg.executor, policies=policies, tasks=tasks)
        _say(f"ran {to_run} episode(s) in {took['elapsed_s'] / 60:.1f} min of wall-clock on {cfg.workers} "
             f"worker(s) (logged in {root / 'wall_clock.json'})")
    if shard:
        for p in policies:
            for sp in specs[p]:
                f = R.shard_file(sp.run_dir, *shard)
                _say(f"shard {shard[0]}/{shard[1]}: {len(R.read_rows(f))} row(s) in {f}")
        _say(f"when every shard is done: python -m srdp_bench.eval merge --out {root}")
        return 0

    summaries: dict[str, dict[str, dict]] = {t: {} for t in tasks}
    all_rows: dict[str, dict[str, list]] = {t: {} for t in tasks}
    for p in policies:
        texts = []
        for sp in specs[p]:
            res = S.finalize(sp.run_dir, plots=cfg.plots)
            if res is None:
                continue
            summaries[sp.task][p] = res[0]
            all_rows[sp.task][p] = R.all_rows(sp.run_dir)
            texts.append(res[1])
            if not comparing:
                _say("\n" + res[1])
                _say(f"wrote {sp.run_dir / 'summary.json'}, {sp.run_dir / 'tables.md'}")
        if len(tasks) > 1 and texts:
            R.write_text_atomic(base_of(p) / "tables.md", "\n".join(texts))
    if comparing:
        from srdp_bench.evaluation.plots import write_compare_plots
        from srdp_bench.evaluation.tables import compare_tables

        text = compare_tables(summaries, policies, ablation=cfg.ablation)
        R.write_text_atomic(root / "tables.md", text)
        R.write_text_atomic(root / "compare.json", json.dumps(
            {"protocol": proto.name, "protocol_version": proto.version, "policies": policies,
             "tasks": summaries}, indent=2) + "\n")
        if cfg.plots:
            write_compare_plots(summaries, all_rows, policies, root, ablation=cfg.ablation)
        _say("\n" + text)
        _say(f"wrote {root / 'tables.md'}, {root / 'compare.json'}")
    return 0


def merge_main(cfg: MergeConfig) -> int:
    from srdp_bench.evaluation import rows as R
    from srdp_bench.evaluation import session as S

    root = Path(cfg.out)
    dirs = [root] if S.is_run_dir(root) else sorted(d for d in root.iterdir() if d.is_dir() and S.is_run_dir(d)) \
        if root.is_dir() else []
    if not dirs:
        raise UsageError(f"no results under {root} (expected episodes*.jsonl there or in its task folders)")
    texts = []
    for d in dirs:
        try:
            rows = R.merge_dir(d)
            res = S.finalize(d, plots=cfg.plots)
        except R.RowsFileError as exc:
            raise UsageError(str(exc)) from None
        _say(f"{d}: {len(rows)} row(s)")
        if res:
            texts.append(res[1])
            _say("\n" + res[1])
    if len(dirs) > 1 and texts:
        R.write_text_atomic(root / "tables.md", "\n".join(texts))
    return 0


def main(argv: list[str] | None = None) -> int:
    import torch

    from srdp_bench.evaluation.protocol import ProtocolError
    from srdp_bench.evaluation.rows import RowsFileError
    from srdp_bench.evaluation.session import OutDirError, ResumeMismatch

    torch.set_num_threads(1)
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        if argv and argv[0] == "merge":
            return merge_main(tyro.cli(MergeConfig, args=argv[1:], prog="python -m srdp_bench.eval merge"))
        return run_main(tyro.cli(EvalConfig, args=argv, prog="python -m srdp_bench.eval"))
    except (UsageError, ProtocolError, RowsFileError, ResumeMismatch, OutDirError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: the rows written so far are kept; continue with --resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
