"""Run directories: fresh start or resume, shard files, worker processes, final outputs.

A *run directory* holds one task x one policy: ``run.json`` (what was run: policy, checkpoint and
its hash, protocol and version, workflow, prompting, step limit, task version, the seed plan),
``episodes.jsonl`` (the rows), ``summary.json``, ``tables.md`` and the PNGs. Everything but
``run.json`` and the rows is recomputed from the rows by :func:`finalize`.

* Fresh start (no ``--resume``): a directory that already holds a run (rows or derived outputs)
  is refused (:class:`OutDirError`) unless ``overwrite``: then the earlier run moves, whole, to
  ``previous/<UTC time>/`` inside the directory (:func:`move_aside`); nothing is deleted.
* ``--resume``: ``run.json`` and the rows must match what is asked (:func:`check_manifest`, else
  :class:`ResumeMismatch` listing every difference; the seed plan may grow, never change), shard
  files are folded in, a torn last line is cut off, and the planned episodes without a row run,
  as do those whose row is an error (up to ``retry_errors`` times; the new row keeps the earlier
  errors in ``earlier_errors``).
* ``--shard i/n``: runs episodes i, i+n, ... that have no row, appending to
  ``episodes.shard-i-of-n.jsonl``; ``merge`` (:func:`srdp_bench.evaluation.rows.merge_dir` +
  :func:`finalize`) folds the shards in.
* ``--workers N``: :func:`run_workers` starts N ``--shard i/N`` processes of the same command,
  shows one progress bar over their shard files, then merges.
* ``--executor ray``: :func:`run_spec_with` with the ``run`` of
  :class:`srdp_bench.evaluation.ray_executor.ActorPool`; rows append to ``episodes.jsonl`` here.

One module, over 400 lines, because a run directory's life cycle (fresh start, resume, shards,
workers, merge, finalize) shares one manifest and one set of file conventions.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from srdp_bench.atomic_io import FolderError, check_writable_folder

from . import rows as R
from .protocol import Episode, Protocol, select_shard

MANIFEST = "run.json"
PREVIOUS = "previous"
DERIVED = ("summary.json", "tables.md", "failure_types.png", "success_transition.png", "roughness_points.png",
           "chamfer_widths.png")
RESUME_KEYS = ("policy", "checkpoint", "task", "protocol", "protocol_version", "workflow", "prompting",
               "max_episode_steps")
#: compared on --resume where both run.json files know them (older run directories lack them; a shipped
#: default checkpoint's SHA-256 is known once the policy is built)
RESUME_KEYS_IF_RECORDED = ("checkpoint_sha256", "task_version")


class ResumeMismatch(ValueError):
    """``--resume`` on a directory whose ``run.json`` or rows describe a different run."""


class OutDirError(ValueError):
    """An ``--out`` directory that cannot be used as asked (not a folder, not writable, holds a run)."""


@dataclass
class RunSpec:
    policy: str
    task: str
    checkpoint: str | None
    protocol: Protocol
    episodes: list[Episode]
    run_dir: Path
    prompting: bool = True
    seeds_source: str = "protocol"
    #: the file the policy was loaded from when ``checkpoint`` is None (its shipped default), once built
    loaded_checkpoint: Path | None = None

    @property
    def workflow(self):
        return self.protocol.task(self.task).workflow if self.task in self.protocol.tasks else None

    @property
    def max_episode_steps(self):
        return self.protocol.task(self.task).max_episode_steps if self.task in self.protocol.tasks else None

    def plan(self) -> list[list[int]]:
        """The planned episodes as ``[group, trial, seed]`` (the task is the run directory's)."""
        return [[e.group, e.trial, e.seed] for e in self.episodes]

    def manifest(self) -> dict:
        from srdp_bench import __version__
        from srdp_bench.provenance import collect

        ckpt = Path(self.checkpoint) if self.checkpoint else self.loaded_checkpoint
        prov = collect(argv=sys.argv, checkpoint=ckpt if ckpt is not None and ckpt.is_file() else None)
        return {"schema": 1, "policy": self.policy, "checkpoint": self.checkpoint,
                "checkpoint_sha256": prov["checkpoint"]["sha256"] if prov["checkpoint"] else None,
                "task": self.task, "task_version": task_version(self.task),
                "protocol": self.protocol.name, "protocol_version": self.protocol.version,
                "protocol_file": _shown_path(self.protocol.path),
                "workflow": list(self.workflow) if self.workflow else None, "prompting": self.prompting,
                "max_episode_steps": self.max_episode_steps, "seeds": self.seeds_source, "plan": self.plan(),
                "srdp_bench_version": __version__, "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "provenance": prov}

    def row_meta(self) -> dict:
        return {"policy": self.policy, "checkpoint": self.checkpoint, "protocol": self.protocol.name,
                "protocol_version": self.protocol.version}


def task_version(task: str) -> str | None:
    """The version in the task's data file (what the rows will carry), None for a task without one."""
    try:
        from srdp_bench.tasks.task_config import load_task_config

        return str(load_task_config(task).version)
    except Exception:  # noqa: BLE001 - a task registered by a plugin may have no data file
        return None


def _shown_path(path) -> str:
    """``path`` relative to the package's parent folder when it lies inside it (no machine paths in
    run records), else as given."""
    root = Path(__file__).resolve().parents[2]
    try:
        return str(Path(path).resolve().relative_to(root))
    except ValueError:
        return str(path)


# ---------------------------------------------------------------------------- checks
def writable_dir(d: Path) -> None:
    """:func:`srdp_bench.atomic_io.check_writable_folder` for ``--out`` (:class:`OutDirError` if not)."""
    try:
        check_writable_folder(d, "--out")
    except FolderError as exc:
        raise OutDirError(str(exc)) from None


def earlier_run(run_dir: Path, shard: tuple[int, int] | None = None) -> list[Path]:
    """Files of ``run_dir`` that a fresh run would replace: rows files that hold something and derived
    outputs (with ``shard``: the main rows file and that shard's file only; the other shards are
    the same run's)."""
    d = Path(run_dir)
    rows = [d / R.ROWS_FILE, *([R.shard_file(d, *shard)] if shard else R.shard_files(d))]
    out = [p for p in rows if p.is_file() and p.stat().st_size > 0]
    if not shard:
        out += [d / name for name in DERIVED if (d / name).exists()]
    return out


def _other_shards(run_dir: Path, shard: tuple[int, int] | None) -> list[Path]:
    """Shard files of ``run_dir`` other than ``shard``'s ([] without a shard)."""
    return [f for f in R.shard_files(run_dir) if f != R.shard_file(run_dir, *shard)] if shard else []


def check_fresh(spec: RunSpec, *, overwrite: bool, shard: tuple[int, int] | None = None) -> None:
    """Refuse a fresh run into a directory that holds an earlier run (unless ``overwrite``); a fresh
    shard beside other shards' files must be their run."""
    held = earlier_run(spec.run_dir, shard)
    if held and not overwrite:
        n = sum(p.read_bytes().count(b"\n") for p in held if p.name.endswith(".jsonl"))
        raise OutDirError(f"--out {spec.run_dir}: it holds an earlier run ({n} row(s); {held[0].name}"
                          f"{' and more' if len(held) > 1 else ''}); use --resume to continue it, or --overwrite "
                          f"to move it to {Path(spec.run_dir) / PREVIOUS}/ and start afresh")
    if _other_shards(spec.run_dir, shard):
        check_manifest(spec.run_dir, spec.manifest())


def _describe_plan(keys: list) -> str:
    seeds = [k[-1] for k in keys]
    shown = ", ".join(map(str, seeds[:6])) + (", ..." if len(seeds) > 6 else "")
    return f"{len(keys)} episode(s), seeds {shown}"


def manifest_diff(old: dict, new: dict, rows: list[dict]) -> list[str]:
    """What differs between an earlier run (its run.json and rows) and the run asked for now."""
    diff = [f"{k}: {old.get(k)!r} there, {new.get(k)!r} now" for k in RESUME_KEYS if old.get(k) != new.get(k)]
    diff += [f"{k}: {old[k]!r} there, {new.get(k)!r} now" for k in RESUME_KEYS_IF_RECORDED
             if old.get(k) is not None and new.get(k) is not None and old[k] != new[k]]
    plan = {tuple(k) for k in new["plan"]}
    outside = [k for k in old.get("plan") or [] if tuple(k) not in plan]
    outside += [[r["group"], r["trial"], r["seed"]] for r in rows
                if (r["group"], r["trial"], r["seed"]) not in plan and [r["group"], r["trial"], r["seed"]] not in outside]
    if outside:
        diff.append(f"seed plan: {_describe_plan(outside)} of the earlier run are not in this plan "
                    f"({_describe_plan(new['plan'])})")
    versions = sorted({str(r.get("task_version")) for r in rows} - {str(new.get("task_version"))})
    if new.get("task_version") is not None and versions and "task_version" not in old:
        diff.append(f"task_version: {', '.join(versions)} in the rows, {new['task_version']!r} now")
    return diff


def check_manifest(run_dir: Path, manifest: dict) -> None:
    """:class:`ResumeMismatch` listing every difference between ``run_dir``'s run and ``manifest``."""
    path = Path(run_dir) / MANIFEST
    if not path.exists():
        return
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ResumeMismatch(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    diff = manifest_diff(old, manifest, R.all_rows(run_dir))
    if diff:
        raise ResumeMismatch(f"refusing to resume {run_dir}: it holds a different run ({'; '.join(diff)}); "
                             f"use another --out, or --overwrite to move it aside and start afresh")


def _update_plan(run_dir: Path, manifest: dict) -> None:
    """After a resume with a larger plan: run.json records the new plan (and the new fields it lacked)."""
    path = Path(run_dir) / MANIFEST
    old = json.loads(path.read_text())
    new = dict(old)
    for k in ("plan", "seeds", *RESUME_KEYS_IF_RECORDED):
        new.setdefault(k, manifest.get(k))
    new["plan"], new["seeds"] = manifest["plan"], manifest["seeds"]
    if new != old:
        R.write_text_atomic(path, json.dumps(new, indent=2) + "\n")


# ---------------------------------------------------------------------------- what to run
def latest_rows(run_dir: Path) -> dict:
    """``{key: newest row}`` of ``run_dir`` (read-only)."""
    return {R.row_key(r): r for r in R.all_rows(run_dir)}


def todo(spec: RunSpec, *, resume: bool, shard: tuple[int, int] | None = None, retry_errors: int = 0) -> list[Episode]:
    """Planned episodes of this process that still need a row (read-only); with ``retry_errors``,
    also those whose row is an error."""
    eps = select_shard(spec.episodes, *shard) if shard else list(spec.episodes)
    if not resume:
        return eps
    latest = latest_rows(spec.run_dir)
    return [e for e in eps if e.key() not in latest
            or (retry_errors > 0 and latest[e.key()].get("status") != "ok")]


def previous_dir(run_dir: Path) -> Path:
    """A new, empty ``run_dir/previous/<UTC time>[-i]/`` for an earlier run's files."""
    d = Path(run_dir)
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    dest, i = d / PREVIOUS / stamp, 1
    while dest.exists():
        i += 1
        dest = d / PREVIOUS / f"{stamp}-{i}"
    dest.mkdir(parents=True)
    return dest


def move_aside(run_dir: Path) -> Path | None:
    """Move everything in ``run_dir`` (but ``previous/``) to ``run_dir/previous/<UTC time>/``."""
    d = Path(run_dir)
    items = [p for p in d.iterdir() if p.name != PREVIOUS] if d.is_dir() else []
    if not items:
        return None
    dest = previous_dir(d)
    for p in items:
        os.rename(p, dest / p.name)
    return dest


def prepare(spec: RunSpec, *, resume: bool, shard: tuple[int, int] | None = None, overwrite: bool = False) -> Path:
    """Side effects before running: manifest, fresh start (moving an earlier run aside with
    ``overwrite``) or resume repair. Returns the rows file."""
    d = Path(spec.run_dir)
    d.mkdir(parents=True, exist_ok=True)
    man = spec.manifest()
    target = R.shard_file(d, *shard) if shard else d / R.ROWS_FILE
    if resume:
        check_manifest(d, man)
        if not shard:
            R.merge_dir(d)
        R.read_rows(target, repair=True)
        if not (d / MANIFEST).exists():
            R.write_text_atomic(d / MANIFEST, json.dumps(man, indent=2) + "\n")
        else:
            _update_plan(d, man)
        return target
    check_fresh(spec, overwrite=overwrite, shard=shard)
    if overwrite and earlier_run(d, shard):
        print(f"note: --overwrite: the earlier run in {d} moved to {move_aside(d)}", file=sys.stderr)
    if not _other_shards(d, shard):      # beside other shards, run.json is already this run's
        R.write_text_atomic(d / MANIFEST, json.dumps(man, indent=2) + "\n")
    return target


def earlier_errors(row: dict) -> list[dict]:
    """The errors of ``row`` and of the attempts before it, without tracebacks."""
    err = row.get("error") or {}
    return [*row.get("earlier_errors", []),
            {**{k: err.get(k) for k in ("where", "step", "type", "message")}, "wall_s": row.get("wall_s")}]


def run_spec(spec: RunSpec, policy, env, episodes: list[Episode], rows_file: Path, *, progress: bool,
             retry_errors: int = 0) -> list[dict]:
    """Run ``episodes`` with a built policy/env, appending each row to ``rows_file``. An episode whose
    row was an error is run up to ``retry_errors`` times, until it gives an ``ok`` row."""
    from .runner import run_episodes

    def run(pending: list[Episode], on_row) -> None:
        run_episodes(env, policy, pending, workflow=spec.workflow, prompting=spec.prompting, meta=spec.row_meta(),
                     progress=progress, on_row=on_row, desc=f"{spec.task}/{spec.policy}",
                     max_steps=spec.max_episode_steps)

    return run_spec_with(spec, run, episodes, rows_file, retry_errors=retry_errors)


def run_spec_with(spec: RunSpec, run, episodes: list[Episode], rows_file: Path, *, retry_errors: int = 0) -> list[dict]:
    """:func:`run_spec` for any executor: ``run(pending, on_row)`` runs the episodes ``pending`` (in
    any order) and calls ``on_row`` with each row as soon as it exists; each is appended to
    ``rows_file`` (:func:`srdp_bench.evaluation.rows.append_row`) before the next is taken."""
    earlier = {k: r for k, r in latest_rows(spec.run_dir).items() if r.get("status") != "ok"} if retry_errors else {}
    latest: dict = {}

    def record(row: dict) -> None:
        old = earlier.get(R.row_key(row))
        if old is not None:         # before any errors the executor itself recorded (a lost Ray actor)
            row["earlier_errors"] = [*earlier_errors(old), *row.get("earlier_errors", [])]
        R.append_row(rows_file, row)
        latest[R.row_key(row)] = row

    pending = list(episodes)
    for _ in range(max(retry_errors, 1)):
        run(pending, record)
        pending = [e for e in pending if e.key() in earlier and latest[e.key()].get("status") != "ok"]
        if not pending:
            break
        earlier.update({e.key(): latest[e.key()] for e in pending})
    if earlier and Path(rows_file).name == R.ROWS_FILE:
        R.merge_dir(spec.run_dir)        # one row per key again (the retries' earlier errors ride along)
    return [latest[e.key()] for e in episodes]


def finalize(run_dir: Path, *, plots: bool = True) -> tuple[dict, str] | None:
    """Recompute summary.json, tables.md and the PNGs of a run directory from its rows."""
    from .metrics import summarize
    from .plots import write_run_plots
    from .tables import run_tables

    run_dir = Path(run_dir)
    rows = R.all_rows(run_dir)
    if not rows:
        return None
    summary = summarize(rows)
    text = run_tables(summary)
    R.write_text_atomic(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    R.write_text_atomic(run_dir / "tables.md", text)
    if plots:
        write_run_plots(summary, rows, run_dir)
    return summary, text


def is_run_dir(path: Path) -> bool:
    p = Path(path)
    return (p / MANIFEST).exists() or (p / R.ROWS_FILE).exists() or bool(R.shard_files(p))


# ---------------------------------------------------------------------------- worker processes
def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Linux: the child gets SIGTERM when the parent dies, so a killed run leaves no orphan workers."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - best effort; elsewhere orphans finish their shard and exit
        pass


def run_workers(child_args: list[str], n: int, run_dirs: list[Path], total: int, *, progress: bool,
                log_dir: Path) -> int:
    """Start ``n`` children ``python -m srdp_bench.eval <child_args> --shard i/n``; wait; return worst rc."""
    log_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    procs = []
    for i in range(n):
        log = open(log_dir / f"worker-{i}-of-{n}.log", "w")
        cmd = [sys.executable, "-m", "srdp_bench.eval", *child_args, "--shard", f"{i}/{n}"]
        procs.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                       preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None),
                      log, i))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"eval x{n} workers", unit="ep", dynamic_ncols=True)
    start = {d: {R.row_key(r) for r in R.all_rows(d) if r.get("status") == "ok"} for d in run_dirs}
    try:
        while True:
            alive = [p for p, _, _ in procs if p.poll() is None]
            if bar is not None:
                new = []
                for d in run_dirs:
                    for f in R.shard_files(d):
                        new += [r for r in R.read_rows(f) if R.row_key(r) not in start[d]]
                bar.n = min(len(new), total)
                from .runner import running_postfix

                bar.set_postfix(running_postfix(new), refresh=False)
                bar.refresh()
            if not alive:
                break
            time.sleep(0.5)
    except KeyboardInterrupt:
        for p, _, _ in procs:
            p.terminate()
        raise
    finally:
        if bar is not None:
            bar.close()
        for _, log, _ in procs:
            log.close()
    worst = 0
    for p, _, i in procs:
        if p.returncode != 0:
            worst = max(worst, p.returncode if p.returncode > 0 else 1)
            tail = (log_dir / f"worker-{i}-of-{n}.log").read_text().splitlines()[-15:]
            print(f"worker {i}/{n} exited with {p.returncode}; last lines of its log:\n  " + "\n  ".join(tail),
                  file=sys.stderr)
    return worst
