"""Per-episode result rows on disk: JSON Lines, appended atomically, resumable, shardable.

* :func:`append_row` writes one complete line with a single ``write`` on an ``O_APPEND`` file
  descriptor and ``fsync``\\ s it, so a killed run leaves either the whole row or (at worst, on a
  crash of the machine) a torn last line without its newline.
* :func:`read_rows` parses a file. A torn last line (no trailing newline, not valid JSON) is the
  trace of an interrupted append: with ``repair=True`` it is cut off (the episode is re-run), else
  it is ignored. Any other bad line is corruption and raises :class:`RowsFileError` naming the
  file and the line number.
* Rows are identified by :func:`row_key` = ``(task, group, trial, seed)``. A key has one row,
  except after a ``--resume`` retried an error row: the retry appends a newer row (which carries
  the earlier errors in ``earlier_errors``), and the newest row of a key is the one that counts.
* Shard runs append to ``episodes.shard-<i>-of-<n>.jsonl`` beside ``episodes.jsonl``;
  :func:`merge_dir` folds every shard file into ``episodes.jsonl`` (deduplicated by key, a shard's
  row winning over an older one in ``episodes.jsonl``; protocol order), replacing it atomically,
  then removes the shard files.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from srdp_bench.atomic_io import atomic_write_text

ROWS_FILE = "episodes.jsonl"
SHARD_RE = re.compile(r"^episodes\.shard-(\d+)-of-(\d+)\.jsonl$")


class RowsFileError(ValueError):
    """A results file that cannot be read; the message names the file and the line."""


def row_key(row: dict) -> tuple[str, int, int, int]:
    return (str(row["task"]), int(row["group"]), int(row["trial"]), int(row["seed"]))


def sort_rows(rows: list[dict]) -> list[dict]:
    """Protocol order: task, group, trial, seed."""
    return sorted(rows, key=row_key)


def shard_file(run_dir: Path, index: int, count: int) -> Path:
    return Path(run_dir) / f"episodes.shard-{index}-of-{count}.jsonl"


def shard_files(run_dir: Path) -> list[Path]:
    d = Path(run_dir)
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if SHARD_RE.match(p.name))


def append_row(path: Path, row: dict) -> None:
    """Append ``row`` as one line, atomically with respect to kills (one write, then fsync)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = (json.dumps(row, allow_nan=False, separators=(",", ":")) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]
        os.fsync(fd)
    finally:
        os.close(fd)


def read_rows(path: Path, *, repair: bool = False) -> list[dict]:
    """Rows of ``path`` ([] if it does not exist); see the module docstring for torn/corrupt lines."""
    path = Path(path)
    if not path.exists():
        return []
    data = path.read_bytes()
    rows: list[dict] = []
    lines = data.split(b"\n")
    torn = lines[-1] if lines[-1].strip() else None   # text after the last newline
    body = lines[:-1]
    for i, line in enumerate(body, start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            row_key(row)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RowsFileError(f"{path}:{i}: corrupt results line ({exc.msg if hasattr(exc, 'msg') else exc}); "
                                f"fix or delete that line, then --resume") from None
        except (KeyError, TypeError, ValueError, AttributeError):
            raise RowsFileError(f"{path}:{i}: results line lacks task/group/trial/seed") from None
        rows.append(row)
    if torn is not None:
        try:
            row = json.loads(torn)
            row_key(row)
            rows.append(row)          # complete row whose newline was lost: keep it
            if repair:
                with open(path, "ab") as f:
                    f.write(b"\n")
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError, AttributeError):
            if repair:                # interrupted append: drop the fragment, the episode runs again
                os.truncate(path, len(data) - len(torn))
    return rows


def write_rows(path: Path, rows: list[dict]) -> None:
    """Replace ``path`` by ``rows`` atomically (:func:`srdp_bench.atomic_io.atomic_write_text`)."""
    atomic_write_text(path, "".join(json.dumps(row, allow_nan=False, separators=(",", ":")) + "\n" for row in rows))


def write_text_atomic(path: Path, text: str) -> None:
    """Replace ``path`` by ``text`` atomically (:func:`srdp_bench.atomic_io.atomic_write_text`)."""
    atomic_write_text(path, text)


def dedupe(rows: list[dict]) -> tuple[list[dict], int]:
    """Keep the last (newest) row of every key; returns (rows, number dropped)."""
    latest: dict = {}
    for r in rows:
        latest[row_key(r)] = r
    return list(latest.values()), len(rows) - len(latest)


def all_rows(run_dir: Path, *, repair: bool = False) -> list[dict]:
    """Rows of ``episodes.jsonl`` and every shard file in ``run_dir``, deduplicated, protocol order.

    A key present in a shard file and in ``episodes.jsonl`` keeps the shard's row (the newer run);
    a key twice in one file keeps its later row (a retry of an error row).
    """
    run_dir = Path(run_dir)
    rows = read_rows(run_dir / ROWS_FILE, repair=repair)
    for p in shard_files(run_dir):
        rows += read_rows(p, repair=repair)
    return sort_rows(dedupe(rows)[0])


def rows_count(run_dir: Path) -> int:
    """Number of rows (lines) in ``episodes.jsonl`` and the shard files of ``run_dir`` (read-only)."""
    run_dir = Path(run_dir)
    return sum(len(read_rows(p)) for p in [run_dir / ROWS_FILE, *shard_files(run_dir)])


def merge_dir(run_dir: Path) -> list[dict]:
    """Fold the shard files of ``run_dir`` into ``episodes.jsonl``; returns the merged rows."""
    run_dir = Path(run_dir)
    shards = shard_files(run_dir)
    rows = all_rows(run_dir)
    if shards or (run_dir / ROWS_FILE).exists():
        write_rows(run_dir / ROWS_FILE, rows)
    for p in shards:
        p.unlink()
    return rows
