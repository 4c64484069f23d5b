"""Rendering ``leaderboard/README.md`` from the records, and refreshing their summaries.

Rendering the repository's own leaderboard (:func:`default_root`) also rewrites the generated
blocks of ``README.md`` and ``docs/results.md`` (:mod:`.doc_blocks`).
"""


from __future__ import annotations

import copy
import gzip
import json
import re
from pathlib import Path


from srdp_bench import provenance as PV


from .record import RUNS, LeaderboardError, _record_files, default_root, derive, parse_rows_text
from .store import _locked, record_json
from .validate import superseded, validate


# ----------------------------------------------------------------------------- rendering
def load_records(root: Path | None = None) -> list[dict]:
    runs = (Path(root) if root is not None else default_root()) / RUNS
    return [json.loads(p.read_text()) for p in _record_files(runs)] if runs.is_dir() else []


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def _err(r: dict) -> str:
    return f" ({r['errors']} err)" if r.get("errors") else ""


def _rate_cell(r: dict | None) -> str:
    if not r or r.get("mean") is None:
        return "–"
    std = f" ± {_pct(r['std'])}" if r.get("std") is not None else ""
    ci = f" [{_pct(r['ci95'][0])}, {_pct(r['ci95'][1])}]" if r.get("ci95") else ""
    return f"{_pct(r['mean'])}{std}{ci}{_err(r)}"


def _short(r: dict | None) -> str:
    if not r or r.get("mean") is None:
        return "–"
    return _pct(r["mean"]) + (f" ± {_pct(r['std'])}" if r.get("std") is not None else "") + _err(r)


def _commit(rec: dict) -> str:
    g = rec["provenance"]["git"]
    c = (g["commit"] or "unknown")[:8]
    return f"`{c}`" + ("+dirty" if g["dirty"] else "") + (" †" if "git" in rec["provenance"]["captured_at_add"] else "")


def _flawed(rec: dict, task: str) -> bool:
    """Error rows on ``task``, or not the complete protocol: ranked below every run without either."""
    return bool(rec["results"][task]["summary"]["errors"]) or not rec["protocol"]["complete"]


def _sort_key(rec: dict, task: str):
    a = rec["results"][task]["summary"]["average"]
    s, t = a["success"]["mean"], a["transition"]["mean"]
    return (_flawed(rec, task), -(s if s is not None else -1), -(t if t is not None else -1), rec["run_id"])


def _task_tables(task: str, recs: list[dict], title: str, *, level: int = 3, runs: str = "runs/") -> list[str]:
    """Ranked table, per-stage table and failure table of ``recs`` on ``task``, under a heading of
    ``level``; ``runs`` is the relative link to ``leaderboard/runs/`` from the rendered file."""
    recs = sorted(recs, key=lambda r: _sort_key(r, task))
    lines = [f"{'#' * level} {title}", "",
             "| # | policy | avg subtask success % | avg transition success % | all subtasks | autonomous | "
             "episodes | protocol | date | commit | run |",
             "|---:|---|---|---|---|---|---:|---|---|---|---|"]
    for i, r in enumerate(recs, 1):
        s = r["results"][task]["summary"]
        wf, au = s["workflow_success"], s["autonomous_success"]
        proto = f"{r['protocol']['name']} ({r['protocol']['version']})" + ("" if r["protocol"]["complete"] else " ‡")
        if not r["protocol"]["prompting"]:
            proto += ", no prompting"
        eps = f"{s['episodes']}" + (f" ({s['errors']} errors §)" if s["errors"] else "")
        lines.append(f"| {i} | {r['policy']} | {_rate_cell(s['average']['success'])} | "
                     f"{_rate_cell(s['average']['transition'])} | {wf['k']}/{wf['n']} | {au['k']}/{au['n']} | "
                     f"{eps} | {proto} | "
                     f"{r['created'][:10]} | {_commit(r)} | [{r['run_id']}]({runs}{r['run_id']}.json) |")
    stages = recs[0]["results"][task]["summary"]["stages"] if recs else []
    if recs and all(r["results"][task]["summary"]["stages"] == stages for r in recs):
        lines += ["", "Per stage, subtask success % / transition success % into the stage (mean ± std over groups):", "",
                  "| policy | " + " | ".join(f"{j + 1}. {st}" for j, st in enumerate(stages)) + " |",
                  "|---|" + "---|" * len(stages)]
        for r in recs:
            s = r["results"][task]["summary"]
            cells = [_short(s["success"].get(st)) + (f" / {_short(s['transition'].get(st))}" if j else "")
                     for j, st in enumerate(stages)]
            lines.append(f"| {r['policy']} | " + " | ".join(cells) + " |")
        ft = ["| policy | STF | CSF | PPF | OTH | prompted after a failed transition |", "|---|---:|---:|---:|---:|---:|"]
        for r in recs:
            s = r["results"][task]["summary"]
            c = s["failure_types"]
            ft.append(f"| {r['policy']} | {c['STF']} | {c['CSF']} | {c['PPF']} | {c['OTH']} | {sum(s['prompted'].values())} |")
        lines += ["", "Failure events by category (each failed subtask and each failed transition):", "", *ft]
    return lines + [""]


def _command(rec: dict) -> str:
    c = rec["provenance"]["command"]
    return f"`{c}`" if c else "not recorded"


def _hardware(rec: dict) -> str:
    """The record's ``cpu, N cores[, gpu]`` (a GPU only where the record names one)."""
    hw = rec["provenance"]["hardware"]
    return f"{hw['cpu']}, {hw['cores']} cores{', ' + hw['gpu'] if hw['gpu'] else ''}"


def _provenance_table(records: list[dict]) -> list[str]:
    gone = {old: new for by_task in superseded(records).values() for old, new in by_task.items()}
    lines = ["## Runs", "",
             "| run | policy | tasks | command | checkpoints (SHA-256) | hardware | python / torch / mani-skill / sapien "
             "| seed manifest (SHA-256) |", "|---|---|---|---|---|---|---|---|"]
    for r in sorted(records, key=lambda r: r["run_id"]):
        p = r["provenance"]
        ck = ", ".join(f"{t}: `{c['path']}` `{c['sha256'][:12]}`" if c else f"{t}: none"
                       for t, c in p["checkpoints"].items())
        v = p["versions"]
        mark = " †" if set(p["captured_at_add"]) & {"command", "hardware", "versions", "checkpoints"} else ""
        rid = r["run_id"] + (f" (superseded by {gone[r['run_id']]})" if r["run_id"] in gone else "")
        lines.append(f"| {rid} | {r['policy']} | {', '.join(r['tasks'])} | {_command(r)} | {ck} | "
                     f"{_hardware(r)}{mark} | "
                     f"{v['python']} / {v['torch']} / {v['mani_skill']} / {v['sapien']} | "
                     f"`{p['seed_manifest_sha256'][:12]}` |")
    return lines + [""]


def _version_key(version: str) -> tuple:
    """Sort key of a task data version like ``coating-1.1`` (numeric parts compared as numbers)."""
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"[.-]", str(version)))


def _tables_by_protocol_version(task: str, recs: list[dict], title: str, *, level: int = 3,
                                runs: str = "runs/") -> list[str]:
    """One ranked table per protocol version, newest first: runs under different versions of a
    protocol were measured differently and are never ranked together."""
    versions = sorted({r["protocol"]["version"] for r in recs}, key=_version_key, reverse=True)
    out = []
    for n, version in enumerate(versions):
        heading = title if n == 0 else f"{title}, protocol `{version}`"
        lines = _task_tables(task, [r for r in recs if r["protocol"]["version"] == version], heading,
                             level=level, runs=runs)
        if n:
            lines[1:1] = ["", f"Runs under an earlier version of the protocol than `{versions[0]}`: not comparable "
                          "with the table above."]
        out += lines
    return out


def task_groups(records: list[dict]) -> dict[str, list[tuple[str, str, list[dict], list[dict]]]]:
    """Per task (sorted by name): ``(task_version, env_id, comparison records, ablation records)``
    for every version of its task data, newest first, superseded records left out. Runs on
    different versions of a task's data measure different tasks and are never ranked together."""
    gone = superseded(records)
    out = {}
    for t in sorted({t for r in records for t in r["tasks"]}):
        live = [r for r in records if t in r["tasks"] and r["run_id"] not in gone.get(t, {})]
        groups = []
        for version in sorted({r["results"][t]["task_version"] for r in live}, key=_version_key, reverse=True):
            recs = [r for r in live if r["results"][t]["task_version"] == version]
            comp = [r for r in recs if r["protocol"]["kind"] == "comparison"]
            abl = [r for r in recs if r["protocol"]["kind"] == "ablation"]
            groups.append((version, (comp or abl)[0]["results"][t]["env_id"], comp, abl))
        out[t] = groups
    return out


def render_markdown(records: list[dict]) -> str:
    """``leaderboard/README.md`` for ``records`` (deterministic: no timestamps of its own)."""
    out = ["# srdp-bench leaderboard", "",
           "Generated by `python -m srdp_bench.leaderboard render` from the records in [`runs/`](runs/); do not edit by hand.",
           "Every number is recomputed from the run's per-episode rows (`runs/<run-id>.rows.jsonl.gz`) by",
           "`python -m srdp_bench.leaderboard validate`, which CI runs (`tests/test_leaderboard.py`). Record format:",
           "[`schema/run-record.schema.json`](schema/run-record.schema.json), described in",
           "[`docs/leaderboard.md`](../docs/leaderboard.md); harness and metrics: [`docs/evaluation.md`](../docs/evaluation.md).",
           "",
           "Rows are sorted by average subtask success, then average transition success (the paper's Average",
           "columns: mean over stages of the per-stage rate, each the mean over groups); runs with error rows or",
           "not the complete protocol come after every complete run without errors. Cells: mean ± std over",
           "groups [95% interval with the episode as the unit]; `(E err)`: E error rows among the episodes, each",
           "counted as a failure of every stage it did not finish. *all subtasks*: episodes with every subtask",
           "successful; *autonomous*: every subtask and transition successful without a prompt. A record that",
           "another supersedes (a re-measurement) is left out of the tables and listed under Runs.",
           ""]
    if not records:
        out += ["No runs yet: `python -m srdp_bench.leaderboard add RUN_DIR`.", ""]
    for t, groups in task_groups(records).items():
        for n, (version, env, comp, abl) in enumerate(groups):
            out += [f"## {t} (`{env}`, task data `{version}`)", ""]
            if n:
                out += [f"Runs on an earlier version of the task data than `{groups[0][0]}`: not comparable with the "
                        "tables above.", ""]
            if comp:
                out += _tables_by_protocol_version(t, comp, "Comparison")
            else:
                out += ["### Comparison", "", "No comparison runs yet.", ""]
            if abl:
                out += _tables_by_protocol_version(t, abl, "Ablation (simplified workflows)")
    if records:
        out += _provenance_table(records)
    return "\n".join(out + _marks(records))


def _marks(records: list[dict]) -> list[str]:
    """The footnotes (†, ‡, §) that ``records`` need, after a rule; none when none applies."""
    marks = []
    if any(set(r["provenance"]["captured_at_add"]) & {"git", "command", "hardware", "versions"} for r in records):
        marks.append("† The run's `run.json` did not record this provenance: the commit and dirty flag (and the other "
                     "fields listed in the record's `provenance.captured_at_add`) are the checkout's when the run was "
                     "added, not necessarily the ones it ran with.")
    if any(not r["protocol"]["complete"] for r in records):
        marks.append("‡ Not the complete protocol (a `--quick`, `--seeds` or unfinished run).")
    if any(res["summary"]["errors"] for r in records for res in r["results"].values()):
        marks.append("§ Some episodes ended in an error (the policy or env raised): each counts as a failure of "
                     "every stage it did not finish, and the run ranks below every complete run without errors.")
    return ["---", "", *[m + "  " for m in marks[:-1]], marks[-1], ""] if marks else []


def render_files(root: Path | None = None, *, schema: Path | None = None, docs: bool | None = None) -> list[Path]:
    """Validate, then write ``ROOT/README.md`` and, with ``docs`` (default: when ``root`` is
    :func:`default_root`, the repository's own leaderboard), the generated blocks of
    :data:`GENERATED_DOCS` under ``ROOT``'s parent. Every text is rendered (and every file's markers
    checked) before anything is written; each file is replaced atomically, a doc only when its
    block changed. Returns the paths written, the leaderboard's README first."""
    root = Path(root) if root is not None else default_root()
    if docs is None:
        docs = root.resolve() == default_root().resolve()
    probs, _ = validate([root], schema=schema)
    if probs:
        raise LeaderboardError("the leaderboard does not validate:\n  " + "\n  ".join(map(str, probs)))
    from srdp_bench.atomic_io import atomic_write_text

    records = load_records(root)
    path = root / "README.md"
    texts = {path: render_markdown(records)}
    if docs:
        from .doc_blocks import generated_docs

        texts.update(generated_docs(root.resolve().parent, records))
    written = []
    for p, text in texts.items():
        if p == path or p.read_bytes() != text.encode("utf-8"):
            atomic_write_text(p, text)
            written.append(p)
    return written


def render(root: Path | None = None, *, schema: Path | None = None, docs: bool | None = None) -> Path:
    """:func:`render_files`; returns the path of the leaderboard's ``README.md``."""
    return render_files(root, schema=schema, docs=docs)[0]


def refresh(root: Path | None = None) -> list[str]:
    """Recompute every record's summaries from its rows with the current metrics and rewrite
    (atomically) the records whose summaries changed; rows, hashes and provenance stay. Returns the
    run ids rewritten. Refuses (before writing anything) a record whose rows do not match its hash."""
    from srdp_bench.atomic_io import atomic_write_text

    runs = (Path(root) if root is not None else default_root()) / RUNS
    if not runs.is_dir():
        raise LeaderboardError(f"{runs}: no such folder")
    updates = []
    with _locked(runs):
        for p in _record_files(runs):
            try:
                rec = json.loads(p.read_text())
                text = gzip.decompress((runs / rec["rows"]["file"]).read_bytes())
            except (OSError, EOFError, KeyError, TypeError, json.JSONDecodeError) as exc:
                raise LeaderboardError(f"{p}: cannot read the record or its rows ({exc})") from None
            if PV.sha256_bytes(text) != rec["rows"]["sha256"]:
                raise LeaderboardError(f"{p}: its rows do not match rows.sha256 (tampered?); not refreshing")
            der = derive(parse_rows_text(text, rec["rows"]["file"]), str(p))
            new = copy.deepcopy(rec)
            for t, res in new["results"].items():
                res["summary"] = der["results"][t]["summary"]
            if new != rec:
                updates.append((p, new))
        for p, new in updates:
            atomic_write_text(p, record_json(new))
    return [new["run_id"] for _, new in updates]
