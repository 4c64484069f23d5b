"""Does a run reproduce a leaderboard record? ``srdp-leaderboard reproduce RUN_DIR --record RUN_ID``.

Compares the rows of a harness run (one task's run directory, or a ``--task all`` / ``--compare``
policy directory of them) with the rows of a committed record, episode by episode on
``(task, group, trial, seed)``: every field of the row except :data:`UNCOMPARED` (how long it
took, where the checkpoint file lay, the retry history). An episode of the run that the record
lacks is reported, and so are the record's episodes that the run did not play (a ``--quick`` run
plays two per task). Exit status 0 when every compared row is identical, 1 when one differs or
the run has an episode the record lacks, 2 for bad input.
"""

from __future__ import annotations

import json
from pathlib import Path

from .record import RUNS, LeaderboardError, _record_rows, _run_dirs, default_root, read_run_rows

#: row fields that may differ between two runs of the same episodes
UNCOMPARED = frozenset({"wall_s", "checkpoint", "earlier_errors"})


def run_rows(run_path: Path) -> list[dict]:
    """The rows (newest row per episode) of every run directory in ``run_path`` (as ``add`` reads them)."""
    return [r for d in _run_dirs(Path(run_path)) for r in read_run_rows(d)]


def record_rows(run_id: str, root: Path | None = None) -> list[dict]:
    """The rows of record ``run_id`` in the leaderboard at ``root`` (default: this checkout's)."""
    runs = (Path(root) if root is not None else default_root()) / RUNS
    path = runs / f"{run_id}.json"
    if not path.is_file():
        raise LeaderboardError(f"no record {run_id!r} in {runs} (the run ids are the file names there, "
                               "and the last column of leaderboard/README.md's Runs table)")
    rows = _record_rows(runs, json.loads(path.read_text()))
    if rows is None:
        raise LeaderboardError(f"{path}: its rows file is missing or unreadable")
    return rows


def compare(run: list[dict], record: list[dict]) -> tuple[list[tuple[tuple, list[str] | None]], list[tuple]]:
    """``(per run episode: (key, differing fields, or None where the record lacks the episode),
    the record's episode keys the run did not play)``, keys ``(task, group, trial, seed)`` in order."""
    from srdp_bench.evaluation.rows import row_key, sort_rows

    theirs = {row_key(r): r for r in record}
    out = []
    for r in sort_rows(run):
        k = row_key(r)
        other = theirs.get(k)
        if other is None:
            out.append((k, None))
            continue
        fields = sorted((set(r) | set(other)) - UNCOMPARED)
        out.append((k, [f for f in fields if r.get(f) != other.get(f)]))
    played = {k for k, _ in out}
    return out, sorted(k for k in theirs if k not in played)


def report(run_path: Path, run_id: str, root: Path | None = None, log=print) -> bool:
    """Print the comparison of the run at ``run_path`` with record ``run_id``; True when it reproduces."""
    results, unplayed = compare(run_rows(run_path), record_rows(run_id, root))
    same = 0
    for key, diff in results:
        name = "{} group {} trial {} seed {}".format(*key)
        if diff is None:
            log(f"{name}: not in the record")
        elif diff:
            log(f"{name}: differs in {', '.join(diff)}")
        else:
            same += 1
            log(f"{name}: identical")
    log(f"{same}/{len(results)} row(s) identical to {run_id} (every field but {', '.join(sorted(UNCOMPARED))})"
        + (f"; {len(unplayed)} of the record's episode(s) not in the run" if unplayed else ""))
    return same == len(results) and bool(results)
