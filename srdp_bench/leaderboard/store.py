"""Writing records: an exclusive lock on ``runs/`` and create-exclusive, fsynced writes (``add``)."""


from __future__ import annotations

import contextlib
import fcntl
import gzip
import json
import os
import time
from pathlib import Path
from typing import Iterator




from .record import (HOLD_ENV, IDENTITY_FIELDS, RUNS, LeaderboardError, _record_files, _record_rows, build_record,
                     default_root, identities, parse_rows_text)
from .validate import check_schema


# ----------------------------------------------------------------------------- writing
@contextlib.contextmanager
def _locked(directory: Path) -> Iterator[None]:
    """Exclusive ``flock`` on the directory itself (released when the process ends, however it ends)."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _write_exclusive(path: Path, data: bytes) -> None:
    """Write ``path`` atomically and only if it does not exist (temp file, fsync, hard link, unlink)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.link(tmp, path)          # FileExistsError if another writer got there first
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def record_json(record: dict) -> str:
    return json.dumps(record, indent=2, allow_nan=False) + "\n"


def _check_identity(record: dict, rows: list[dict], others: list[tuple[Path, dict]], runs: Path, where) -> None:
    """Refuse an identity taken by a record that ``record`` does not supersede, and a ``supersedes``
    naming no record of one of its tasks."""
    sup = set(record.get("supersedes", []))
    mine = identities(record, rows)
    for rid in sorted(sup):
        if not any(o.get("run_id") == rid and set(o.get("tasks", [])) & set(record["tasks"]) for _, o in others):
            raise LeaderboardError(f"--supersedes {rid}: no record of that run id for {', '.join(record['tasks'])} "
                                   f"in {runs}")
    for p, other in others:
        if other.get("run_id") in sup or not isinstance(other.get("tasks"), list):
            continue
        theirs = _record_rows(runs, other)
        if theirs is None:
            continue
        try:
            same = [t for t, i in identities(other, theirs).items() if mine.get(t) == i]
        except (KeyError, TypeError, AttributeError):
            continue                # a malformed record: validate reports it
        if same:
            raise LeaderboardError(f"{where}: run {other['run_id']!r} ({p}) already measures the same {IDENTITY_FIELDS} "
                                   f"on {', '.join(same)}; a re-measurement must say --supersedes {other['run_id']}")


def add(run_path: Path, root: Path | None = None, *, run_id: str | None = None, command: str | None = None,
        allow_incomplete: bool = False, schema: Path | None = None, supersedes: tuple[str, ...] = ()) -> Path:
    """Add the run in ``run_path`` to the leaderboard in ``root``; returns the record's path."""
    root = Path(root) if root is not None else default_root()
    runs = root / RUNS
    runs.mkdir(parents=True, exist_ok=True)
    record, text = build_record(run_path, run_id=run_id, command=command, allow_incomplete=allow_incomplete,
                                supersedes=supersedes)
    problems = check_schema(record, "<new record>", schema)
    if problems:
        raise LeaderboardError("the new record does not fit the schema: " + "; ".join(map(str, problems)))
    rid = record["run_id"]
    target, rows_target = runs / f"{rid}.json", runs / record["rows"]["file"]
    with _locked(runs):
        others = []
        for p in _record_files(runs):
            if p == target:
                raise LeaderboardError(f"run id {rid!r} is already in the leaderboard ({p}); pick another --run-id")
            try:
                other = json.loads(p.read_text())
            except (OSError, json.JSONDecodeError):
                continue            # validate reports it
            if isinstance(other, dict) and other.get("run_id") == rid:
                raise LeaderboardError(f"run id {rid!r} is already in the leaderboard ({p}); pick another --run-id")
            if isinstance(other, dict) and (other.get("rows") or {}).get("sha256") == record["rows"]["sha256"]:
                raise LeaderboardError(f"{run_path}: the same rows are already in the leaderboard as run "
                                       f"{other.get('run_id')!r} ({p})")
            if isinstance(other, dict):
                others.append((p, other))
        _check_identity(record, parse_rows_text(text, str(run_path)), others, runs, run_path)
        if rows_target.exists():
            raise LeaderboardError(f"{rows_target} exists without a record (an interrupted add?); remove it first")
        hold = float(os.environ.get(HOLD_ENV) or 0)
        if hold > 0:            # test hook: widen the window between the checks and the writes
            time.sleep(hold)
        try:
            _write_exclusive(rows_target, gzip.compress(text, compresslevel=9, mtime=0))
            _write_exclusive(target, record_json(record).encode())
        except FileExistsError as exc:
            raise LeaderboardError(f"{exc.filename} appeared while adding; run id {rid!r} is taken") from None
        except BaseException:
            if not target.exists():
                with contextlib.suppress(FileNotFoundError):
                    rows_target.unlink()
            raise
        _fsync_dir(runs)
    return target
