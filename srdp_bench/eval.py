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
Building and running the runs is :mod:`srdp_bench.evaluation.launch`; everything else lives in
:mod:`srdp_bench.evaluation`. The user guide is ``docs/evaluation.md``.

One module, over 400 lines, because the configs' field docstrings are the CLI's ``--help`` text
and the plan's checks name those fields; building and running the runs is
:mod:`srdp_bench.evaluation.launch`.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import tyro

from srdp_bench.evaluation import launch as L
from srdp_bench.evaluation.launch import UsageError, say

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
    """the ablation study: protocol ablation and, unless --compare is given, the policies that protocol names
    (the shipped file: srdp and its three ablations)"""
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


def _protocol(cfg: EvalConfig):
    """The protocol, the ``--seeds`` override (or None) and the ``--shard`` (or None)."""
    from srdp_bench.evaluation import protocol as P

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
    return proto, seeds, shard


def _check_options(cfg: EvalConfig, shard) -> None:
    """Refuse flags that exclude each other or need what is not installed."""
    if cfg.workers < 1:
        raise UsageError("--workers must be >= 1")
    if shard and cfg.workers > 1:
        raise UsageError("--shard and --workers > 1 exclude each other (the workers are the shards)")
    if cfg.executor not in EXECUTORS:
        raise UsageError(f"unknown executor {cfg.executor!r}; valid: {', '.join(EXECUTORS)}")
    if cfg.ray_address and cfg.executor != "ray":
        raise UsageError("--ray-address names the cluster of --executor ray; give --executor ray too")
    if cfg.executor == "ray":
        _check_ray(cfg, shard)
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


def _check_ray(cfg: EvalConfig, shard) -> None:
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


def _tasks(cfg: EvalConfig, proto, seeds) -> list[str]:
    from srdp_bench.evaluation.runner import task_env_ids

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
    return tasks


def _policies(cfg: EvalConfig, proto, shard) -> list[str]:
    if cfg.compare:
        policies = [p.strip() for p in cfg.compare.split(",") if p.strip()]
        if not policies or len(set(policies)) != len(policies):
            raise UsageError(f"--compare {cfg.compare!r}: give distinct comma-separated policy names")
    elif cfg.ablation:
        policies = list(proto.policies)
        if not policies:
            raise UsageError(f"protocol {proto.name!r} ({proto.path}) names no policies for its study: give --compare")
    else:
        policies = [cfg.policy]
    if (cfg.compare or cfg.ablation) and cfg.checkpoint:
        raise UsageError("--checkpoint applies to one policy: run each policy with its checkpoint into "
                         "--out/<policy> first, then --compare reads those results")
    if (cfg.compare or cfg.ablation) and shard:
        raise UsageError("--shard runs one policy; use --workers with --compare")
    return policies


@dataclass
class _Plan:
    """What one invocation runs: the runs (``specs``, policy -> one per task) and how."""

    proto: object
    tasks: list[str]
    policies: list[str]
    specs: dict
    comparing: bool
    resume: bool
    retry: int
    shard: tuple[int, int] | None
    root: Path
    to_run: int = 0

    def base_of(self, policy: str) -> Path:
        return self.root / policy if self.comparing else self.root


def _plan(cfg: EvalConfig, proto, seeds, shard, tasks: list[str], policies: list[str]) -> _Plan:
    from srdp_bench.evaluation import session as S

    ckpts = _checkpoints(cfg.checkpoint, tasks)
    for path in {c for c in ckpts.values() if c}:
        if Path(path).is_dir():
            raise UsageError(f"--checkpoint {path}: is a directory, not a checkpoint file")
        if not Path(path).exists():
            raise UsageError(f"--checkpoint {path}: no such file")
    comparing = bool(cfg.compare) or cfg.ablation
    resume = (cfg.resume or comparing) and not cfg.overwrite
    plan = _Plan(proto, tasks, policies, {}, comparing, resume, cfg.retry_errors if resume else 0, shard, Path(cfg.out))
    for p in policies:
        plan.specs[p] = []
        for t in tasks:
            d = plan.base_of(p) / t if len(tasks) > 1 else plan.base_of(p)
            plan.specs[p].append(S.RunSpec(policy=p, task=t, checkpoint=ckpts[t], protocol=proto,
                                           episodes=proto.episodes(t, quick=cfg.quick, seeds=seeds), run_dir=d,
                                           prompting=cfg.prompting, seeds_source="override" if seeds else "protocol"))
    _check_run_dirs(cfg, plan)
    return plan


def _check_run_dirs(cfg: EvalConfig, plan: _Plan) -> None:
    """Check every run directory against the plan (fresh, or resumable) and count the episodes to run;
    a policy with episodes to run must be registered."""
    from srdp_bench.evaluation import rows as R
    from srdp_bench.evaluation import session as S
    from srdp_bench.policies import UnknownPolicyError, available_policies

    known = None
    for p in plan.policies:
        for sp in plan.specs[p]:
            try:
                S.writable_dir(sp.run_dir)
                if plan.resume:
                    S.check_manifest(sp.run_dir, sp.manifest())
                else:
                    S.check_fresh(sp, overwrite=cfg.overwrite, shard=plan.shard)
                missing = S.todo(sp, resume=plan.resume, shard=plan.shard, retry_errors=plan.retry)
            except (R.RowsFileError, S.ResumeMismatch) as exc:
                raise UsageError(str(exc)) from None
            plan.to_run += len(missing)
            if missing:
                known = known if known is not None else available_policies()
                if p not in known:
                    raise UsageError(str(UnknownPolicyError(f"unknown policy {p!r}; valid: {', '.join(known)}")))


def _execute(cfg: EvalConfig, plan: _Plan) -> int:
    """Run every missing episode (Ray actors, shard workers or this process); 2 when a worker refused."""
    from srdp_bench.evaluation import session as S

    if cfg.executor == "ray":
        L.run_on_ray(cfg, plan.specs, resume=plan.resume, retry=plan.retry)
        return 0
    for p in plan.policies:
        specs = plan.specs[p]
        todo_total = sum(len(S.todo(sp, resume=plan.resume, retry_errors=plan.retry)) for sp in specs)
        if cfg.workers > 1 and todo_total:
            if L.run_with_workers(cfg, p, specs, plan.base_of(p), plan.proto.name, resume=plan.resume,
                                  retry=plan.retry, todo_total=todo_total) == 2:
                return 2
            continue
        L.run_here(cfg, p, specs, resume=plan.resume, shard=plan.shard, retry=plan.retry)
    return 0


def _report(cfg: EvalConfig, plan: _Plan) -> None:
    """Summaries and tables of every run (and the comparison's, when comparing)."""
    from srdp_bench.evaluation import rows as R
    from srdp_bench.evaluation import session as S

    summaries: dict[str, dict[str, dict]] = {t: {} for t in plan.tasks}
    all_rows: dict[str, dict[str, list]] = {t: {} for t in plan.tasks}
    for p in plan.policies:
        texts = []
        for sp in plan.specs[p]:
            res = S.finalize(sp.run_dir, plots=cfg.plots)
            if res is None:
                continue
            summaries[sp.task][p] = res[0]
            all_rows[sp.task][p] = R.all_rows(sp.run_dir)
            texts.append(res[1])
            if not plan.comparing:
                say("\n" + res[1])
                say(f"wrote {sp.run_dir / 'summary.json'}, {sp.run_dir / 'tables.md'}")
        if len(plan.tasks) > 1 and texts:
            R.write_text_atomic(plan.base_of(p) / "tables.md", "\n".join(texts))
    if plan.comparing:
        _report_comparison(cfg, plan, summaries, all_rows)


def _report_comparison(cfg: EvalConfig, plan: _Plan, summaries: dict, all_rows: dict) -> None:
    from srdp_bench.evaluation import rows as R
    from srdp_bench.evaluation.plots import write_compare_plots
    from srdp_bench.evaluation.tables import compare_tables

    root = plan.root
    text = compare_tables(summaries, plan.policies, ablation=cfg.ablation)
    R.write_text_atomic(root / "tables.md", text)
    R.write_text_atomic(root / "compare.json", json.dumps(
        {"protocol": plan.proto.name, "protocol_version": plan.proto.version, "policies": plan.policies,
         "tasks": summaries}, indent=2) + "\n")
    if cfg.plots:
        write_compare_plots(summaries, all_rows, plan.policies, root, ablation=cfg.ablation)
    say("\n" + text)
    say(f"wrote {root / 'tables.md'}, {root / 'compare.json'}")


def run_main(cfg: EvalConfig) -> int:
    from srdp_bench.evaluation import rows as R

    L.import_plugins(cfg.plugin)
    proto, seeds, shard = _protocol(cfg)
    _check_options(cfg, shard)
    tasks = _tasks(cfg, proto, seeds)
    plan = _plan(cfg, proto, seeds, shard, tasks, _policies(cfg, proto, shard))
    root = plan.root
    if cfg.overwrite and not shard and all(Path(sp.run_dir) != root for sps in plan.specs.values() for sp in sps):
        from srdp_bench.evaluation.wall_clock import set_aside

        set_aside(root)     # a run directory of its own (one policy, one task) is moved aside whole
    started, t0 = time.time(), time.perf_counter()
    if _execute(cfg, plan) == 2:
        return 2
    if plan.to_run and not shard:
        from srdp_bench.evaluation.wall_clock import record_invocation

        took = record_invocation(root, started=started, elapsed_s=time.perf_counter() - t0, episodes=plan.to_run,
                                 workers=cfg.workers, executor=cfg.executor, policies=plan.policies, tasks=tasks)
        say(f"ran {plan.to_run} episode(s) in {took['elapsed_s'] / 60:.1f} min of wall-clock on {cfg.workers} "
            f"worker(s) (logged in {root / 'wall_clock.json'})")
    if shard:
        for sps in plan.specs.values():
            for sp in sps:
                f = R.shard_file(sp.run_dir, *shard)
                say(f"shard {shard[0]}/{shard[1]}: {len(R.read_rows(f))} row(s) in {f}")
        say(f"when every shard is done: python -m srdp_bench.eval merge --out {root}")
        return 0
    _report(cfg, plan)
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
        say(f"{d}: {len(rows)} row(s)")
        if res:
            texts.append(res[1])
            say("\n" + res[1])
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
