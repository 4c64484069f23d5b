"""``python -m srdp_bench.leaderboard`` (``srdp-leaderboard``): add, validate, render, refresh, reproduce."""


from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import tyro



from .record import LeaderboardError, ROWS_SUFFIX
from .render import refresh, render_files
from .store import add
from .validate import validate


# ----------------------------------------------------------------------------- CLI
@dataclass
class AddCmd:
    """Add a harness run (DIR with run.json + episodes.jsonl, or a --task all DIR of them) to the leaderboard."""

    run_dir: Annotated[Path, tyro.conf.Positional]
    """run directory written by python -m srdp_bench.eval"""
    run_id: Optional[str] = None
    """record id (default: <policy>-<protocol>-<tasks>-<date>-<rows hash>)"""
    command: Optional[str] = None
    """the run's command line, for runs whose run.json did not record it"""
    allow_incomplete: bool = False
    """accept rows that are not the complete protocol (marked in the README)"""
    supersedes: tuple[str, ...] = ()
    """run ids this run replaces in the tables (a re-measurement of the same policy, checkpoint, protocol, seeds)"""
    root: Optional[Path] = None
    """leaderboard directory (default: leaderboard/ of this checkout)"""


@dataclass
class ValidateCmd:
    """Re-derive every record from its rows and check it against the schema."""

    paths: Annotated[tuple[Path, ...], tyro.conf.Positional] = ()
    """records, runs/ folders or leaderboard folders (default: leaderboard/)"""
    schema: Optional[Path] = None
    """schema file (default: leaderboard/schema/run-record.schema.json)"""


@dataclass
class RefreshCmd:
    """Recompute every record's summaries from its rows with the current metrics (after a metrics change)."""

    root: Optional[Path] = None
    """leaderboard directory (default: leaderboard/ of this checkout)"""


@dataclass
class RenderCmd:
    """Validate, then write README.md (per task: comparison and ablation tables); for leaderboard/ of this
    checkout also the generated blocks of the repository's README.md and docs/results.md."""

    root: Optional[Path] = None
    """leaderboard directory (default: leaderboard/ of this checkout)"""


@dataclass
class ReproduceCmd:
    """Compare a harness run's rows with a record's, episode by episode (exit 1 when one differs)."""

    run_dir: Annotated[Path, tyro.conf.Positional]
    """run directory written by python -m srdp_bench.eval (one task's, or a --task all one)"""
    record: str
    """run id of the record (e.g. srdp-paper-coating+inner-20261221-9af941c2)"""
    root: Optional[Path] = None
    """leaderboard directory (default: leaderboard/ of this checkout)"""


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    cmd = tyro.extras.subcommand_cli_from_dict({"add": AddCmd, "validate": ValidateCmd, "render": RenderCmd,
                                                "refresh": RefreshCmd, "reproduce": ReproduceCmd},
                                               args=argv, prog="python -m srdp_bench.leaderboard")
    try:
        if isinstance(cmd, AddCmd):
            path = add(cmd.run_dir, cmd.root, run_id=cmd.run_id, command=cmd.command,
                       allow_incomplete=cmd.allow_incomplete, supersedes=cmd.supersedes)
            print(f"added {path} (rows: {path.with_name(path.stem + ROWS_SUFFIX)}); "
                  f"now: python -m srdp_bench.leaderboard render")
            return 0
        if isinstance(cmd, ValidateCmd):
            probs, n = validate(list(cmd.paths) or None, schema=cmd.schema)
            for p in probs:
                print(f"error: {p}", file=sys.stderr)
            print(f"{n} record(s) checked, {len(probs)} problem(s)", file=sys.stderr if probs else sys.stdout)
            return 1 if probs else 0
        if isinstance(cmd, ReproduceCmd):
            from .reproduce import report

            return 0 if report(cmd.run_dir, cmd.record, cmd.root) else 1
        if isinstance(cmd, RefreshCmd):
            ids = refresh(cmd.root)
            print(f"refreshed {len(ids)} record(s)" + (": " + ", ".join(ids) if ids else "")
                  + ("; now: python -m srdp_bench.leaderboard render" if ids else ""))
            return 0
        for path in render_files(cmd.root):
            print(f"wrote {path}")
        return 0
    except LeaderboardError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2 if isinstance(cmd, (AddCmd, RefreshCmd, ReproduceCmd)) else 1
