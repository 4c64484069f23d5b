"""``python -m srdp_bench.stage_times ROWS [ROWS ...]``: how long each stage took, against its time limit.

A stage's clock (the one its time limit, from the task data file, bounds) starts when the previous
stage ends, restarts when the harness prompts the stage after a failed transition, and stops when
the stage ends. :func:`stage_clock` reads that time back from a result row: the previous stage's
``end_step`` (0 for the first stage, and for a stage the harness skipped to), or the step at which
the failed transition was judged and the prompt came (``transitions[stage].step``), up to the
stage's own ``end_step``.

The command prints, per task data version, policy and stage: how many episodes judged the stage,
how many passed it, the longest and median time of the passes, how many ended on the time limit,
the limit, and (when the rows hold the scripted expert's) the longest pass as a multiple of the
expert's longest.
That is the measurement a stage time limit is set from (docs/evaluation.md, "Stage time limits").
``ROWS`` is an eval ``--out`` folder (searched for ``episodes.jsonl`` and the shard files of a run
still going), an ``episodes.jsonl`` file, or a leaderboard rows file
(``leaderboard/runs/<id>.rows.jsonl.gz``).
"""

from __future__ import annotations

import gzip
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

from srdp_bench.evaluation.rows import ROWS_FILE, RowsFileError, all_rows, dedupe, read_rows, sort_rows


@dataclass(frozen=True)
class StageClock:
    """One judged stage of one episode: ``steps`` on its clock (control steps), and how it ended."""

    steps: int
    success: bool
    timed_out: bool
    prompted: bool


def stage_clock(row: dict) -> dict[str, StageClock]:
    """The judged stages of a result row, in workflow order, with the control steps on each one's clock."""
    out: dict[str, StageClock] = {}
    prev_end = 0
    reasons = row.get("prompt_reason") or {}
    for name in row.get("workflow") or []:
        st = (row.get("stages") or {}).get(name) or {}
        end = st.get("end_step")
        if not st.get("done") or end is None:
            break
        start = prev_end
        transition = (row.get("transitions") or {}).get(name) or {}
        if reasons.get(name) == "failed_transition" and transition.get("step") is not None:
            start = int(transition["step"])
        out[name] = StageClock(int(end) - start, bool(st.get("success")), "timeout" in (st.get("flags") or []),
                               reasons.get(name) == "failed_transition")
        prev_end = int(end)
    return out


def load_rows(source: Path) -> list[dict]:
    """Rows of an eval folder (every ``episodes.jsonl`` below it), a rows file, or a ``.jsonl.gz``."""
    source = Path(source)
    if source.is_dir():
        files = sorted({p.parent for p in source.rglob("episodes*.jsonl")})   # shard files of a running one too
        if not files:
            raise FileNotFoundError(f"{source}: no {ROWS_FILE} in it or below it")
        return [r for d in files for r in all_rows(d)]
    if not source.is_file():
        raise FileNotFoundError(f"{source}: no such file or folder")
    if source.name.endswith(".gz"):
        from srdp_bench.leaderboard import LeaderboardError, parse_rows_text

        try:
            rows = parse_rows_text(gzip.decompress(source.read_bytes()), str(source))
        except (OSError, EOFError, UnicodeDecodeError) as exc:
            raise RowsFileError(f"{source}: not a gzipped rows file ({exc})") from None
        except LeaderboardError as exc:
            raise RowsFileError(str(exc)) from None
        try:
            return sort_rows(dedupe(rows)[0])
        except (KeyError, TypeError, ValueError):
            raise RowsFileError(f"{source}: a row lacks task/group/trial/seed") from None
    return sort_rows(dedupe(read_rows(source))[0])


def _installed_limits(task_version: str) -> dict[str, int]:
    """Each stage's time limit in control steps from the installed task data file; {} where that
    file is not of ``task_version`` (e.g. ``coating-1.2``)."""
    from srdp_bench.tasks.task_config import load_task_config

    try:
        cfg = load_task_config(task_version.rsplit("-", 1)[0])
    except (FileNotFoundError, ValueError):
        return {}
    if cfg.version != task_version:
        return {}
    return {s.name: round(s.time_limit * cfg.control_freq) for s in cfg.stages}


def table(rows: list[dict]) -> str:
    """The Markdown table of the module docstring, one block per task data version (times in control
    steps); the expert's longest pass is taken from the expert rows of the same version."""
    groups: dict[tuple[str, str], dict[str, list[StageClock]]] = {}
    for row in rows:
        if row.get("status") != "ok":
            continue
        version = str(row.get("task_version") or row["task"])
        per = groups.setdefault((version, str(row.get("policy"))), {})
        for name, clock in stage_clock(row).items():
            per.setdefault(name, []).append(clock)
    expert_longest = {(version, name): max((c.steps for c in clocks if c.success), default=None)
                      for (version, policy), per in groups.items() if policy == "expert"
                      for name, clocks in per.items()}
    out = []
    for version in sorted({v for v, _ in groups}):
        limits = _installed_limits(version)
        out += [f"{version} (control steps; limit: the installed task data file's, where it is this version)", "",
                "| policy | stage | judged | passed | longest pass | median pass | timed out | limit | "
                "longest pass / expert's longest |", "|---|---|---|---|---|---|---|---|---|"]
        for (v, policy), per in sorted(groups.items()):
            if v != version:
                continue
            for name, clocks in per.items():
                passes = [c.steps for c in clocks if c.success]
                ref = expert_longest.get((version, name))
                ratio = f"{max(passes) / ref:.2f}" if passes and ref else ""
                limit = limits.get(name)
                out.append(f"| {policy} | {name} | {len(clocks)} | {len(passes)} | {max(passes) if passes else ''} | "
                           f"{round(statistics.median(passes)) if passes else ''} | "
                           f"{sum(c.timed_out for c in clocks)} | {'' if limit is None else limit} | {ratio} |")
        out.append("")
    return "\n".join(out)


@dataclass
class StageTimesConfig:
    """Time on each stage's clock, from result rows, against the task data's time limits."""

    rows: tyro.conf.Positional[tuple[Path, ...]]
    """eval --out folders, episodes.jsonl files or leaderboard .rows.jsonl.gz files"""


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(StageTimesConfig, args=argv, prog="python -m srdp_bench.stage_times")
    try:
        rows = [r for source in cfg.rows for r in load_rows(source)]
    except (FileNotFoundError, RowsFileError) as exc:
        print(f"srdp_bench.stage_times: {exc}", file=sys.stderr)
        return 2
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
