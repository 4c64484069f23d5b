"""Run directories: fresh start or resume, shard files, worker processes, final outputs.

A *run directory* holds one task x one policy: ``run.json`` (what was run: policy, checkpoint,
protocol and version, workflow, prompting, step limit), ``episodes.jsonl`` (the rows),
``summary.json``, ``tables.md`` and the PNGs. Everything but ``run.json`` and the rows is
recomputed from the rows by :func:`finalize`.

* Fresh start (no ``--resume``): existing rows (main and shard files) are kept in
  ``episodes.prev.jsonl`` and the derived outputs are removed.
* ``--resume``: ``run.json`` must match (else :class:`ResumeMismatch`), shard files are folded in,
  a torn last line is cut off, and only the planned episodes without a row are run.
* ``--shard i/n``: runs episodes i, i+n, ... that have no row, appending to
  ``episodes.shard-i-of-n.jsonl``; ``merge`` (:func:`srdp_bench.evaluation.rows.merge_dir` +
  :func:`finalize`) folds the shards in.
* ``--workers N``: :func:`run_workers` starts N ``--shard i/N`` processes of the same command,
  shows one progress bar over their shard files, then merges.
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

from . import rows as R
from .protocol import Episode, Protocol, select_shard

MANIFEST = "run.json"
DERIVED = ("summary.json", "tables.md", "failure_types.png", "success_transition.png", "roughness_points.png",
           "chamfer_widths.png")
RESUME_KEYS = ("policy", "checkpoint", "task", "protocol", "protocol_version", "workflow", "prompting",
               "max_episode_steps")


class ResumeMismatch(ValueError):
    """``--resume`` on a directory whose ``run.json`` describes a different run."""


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

    @property
    def workflow(self):
        return self.protocol.task(self.task).workflow if self.task in self.protocol.tasks else None

    @property
    def max_episode_steps(self):
        return self.protocol.task(self.task).max_episode_steps if self.task in self.protocol.tasks else None

    def manifest(self) -> dict:
        from srdp_bench import __version__
        from srdp_bench.provenance import collect

        return {"schema": 1, "policy": self.policy, "checkpoint": self.checkpoint, "task": self.task,
                "protocol": self.protocol.name, "protocol_version": self.protocol.version,
                "protocol_file": _shown_path(self.protocol.path),
                "workflow": list(self.workflow) if self.workflow else None, "prompting": self.prompting,
                "max_episode_steps": self.max_episode_steps, "seeds": self.seeds_source,
                "srdp_bench_version": __version__, "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "provenance": collect(argv=sys.argv, checkpoint=self.checkpoint)}

    def row_meta(self) -> dict:
        return {"policy": self.policy, "checkpoint": self.checkpoint, "protocol": self.protocol.name,
                "protocol_version": self.protocol.version}


def _shown_path(path) -> str:
    """``path`` relative to the package's parent folder when it lies inside it (no machine paths in
    run records), else as given."""
    root = Path(__file__).resolve().parents[2]
    try:
        return str(Path(path).resolve().relative_to(root))
    except ValueError:
        return str(path)


def check_manifest(run_dir: Path, manifest: dict) -> None:
    path = Path(run_dir) / MANIFEST
    if not path.exists():
        return
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ResumeMismatch(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    diff = [f"{k}: {old.get(k)!r} there, {manifest.get(k)!r} now" for k in RESUME_KEYS if old.get(k) != manifest.get(k)]
    if diff:
        raise ResumeMismatch(f"refusing to resume {run_dir}: it holds a different run ({'; '.join(diff)}); "
                             f"use another --out or drop --resume to start afresh")


def done_keys(run_dir: Path) -> set:
    return {R.row_key(r) for r in R.all_rows(run_dir)}


def todo(spec: RunSpec, *, resume: bool, shard: tuple[int, int] | None = None) -> list[Episode]:
    """Planned episodes of this process that still need a row (read-only)."""
    eps = select_shard(spec.episodes, *shard) if shard else list(spec.episodes)
    if not resume:
        return eps
    done = done_keys(spec.run_dir)
    return [e for e in eps if e.key() not in done]


def start_fresh(run_dir: Path) -> int:
    """Keep old rows in ``episodes.prev.jsonl``, remove rows, shards and derived outputs; returns #rows kept."""
    run_dir = Path(run_dir)
    old = R.all_rows(run_dir) if run_dir.exists() else []
    if old:
        R.write_rows(run_dir / "episodes.prev.jsonl", old)
    for p in [run_dir / R.ROWS_FILE, *R.shard_files(run_dir), *(run_dir / d for d in DERIVED)]:
        if p.exists():
            p.unlink()
    return len(old)


def prepare(spec: RunSpec, *, resume: bool, shard: tuple[int, int] | None = None) -> Path:
    """Side effects before running: manifest, fresh start or resume repair. Returns the rows file."""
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
        if shard:
            if target.exists():
                target.replace(target.with_name(target.name.replace(".jsonl", ".prev.jsonl")))
        else:
            kept = start_fresh(d)
            if kept:
                print(f"note: {kept} earlier row(s) of {d} moved to {d / 'episodes.prev.jsonl'}", file=sys.stderr)
        R.write_text_atomic(d / MANIFEST, json.dumps(man, indent=2) + "\n")
    return target


def run_spec(spec: RunSpec, policy, env, episodes: list[Episode], rows_file: Path, *, progress: bool) -> list[dict]:
    """Run ``episodes`` with a built policy/env, appending each row to ``rows_file``."""
    from .runner import run_episodes

    return run_episodes(env, policy, episodes, workflow=spec.workflow, prompting=spec.prompting,
                        meta=spec.row_meta(), progress=progress, on_row=lambda r: R.append_row(rows_file, r),
                        desc=f"{spec.task}/{spec.policy}", max_steps=spec.max_episode_steps)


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
    start = {d: {R.row_key(r) for r in R.all_rows(d)} for d in run_dirs}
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
