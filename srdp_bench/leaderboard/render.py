"""Rendering ``leaderboard/README.md`` from the records, and refreshing their summaries.

Rendering the repository's own leaderboard (:func:`default_root`) also rewrites the generated
blocks of ``README.md`` (:func:`readme_block`) and ``docs/results.md`` (:func:`results_block`): the
lines between :data:`BEGIN_GENERATED` and :data:`END_GENERATED`, everything outside them kept
byte for byte (:func:`replace_generated`).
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


def render_markdown(records: list[dict]) -> str:
    """``leaderboard/README.md`` for ``records`` (deterministic: no timestamps of its own)."""
    tasks = sorted({t for r in records for t in r["tasks"]})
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
    gone = superseded(records)
    for t in tasks:
        live = [r for r in records if t in r["tasks"] and r["run_id"] not in gone.get(t, {})]
        # runs on different versions of a task's data measure different tasks: never ranked together
        versions = sorted({r["results"][t]["task_version"] for r in live}, key=_version_key, reverse=True)
        for n, version in enumerate(versions):
            recs = [r for r in live if r["results"][t]["task_version"] == version]
            comp = [r for r in recs if r["protocol"]["kind"] == "comparison"]
            abl = [r for r in recs if r["protocol"]["kind"] == "ablation"]
            env = (comp or abl)[0]["results"][t]["env_id"]
            out += [f"## {t} (`{env}`, task data `{version}`)", ""]
            if n:
                out += [f"Runs on an earlier version of the task data than `{versions[0]}`: not comparable with the "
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


# ----------------------------------------------------------------------------- generated blocks in the docs
BEGIN_GENERATED = "<!-- BEGIN GENERATED: srdp-leaderboard render (do not edit) -->"
END_GENERATED = "<!-- END GENERATED -->"


def _newest(records: list[dict]) -> list[tuple[str, str, str, list[dict], list[dict]]]:
    """Per task (sorted by name): ``(task, env_id, task_version, comparison records, ablation
    records)`` on the task's newest task data version, superseded records left out."""
    gone = superseded(records)
    out = []
    for t in sorted({t for r in records for t in r["tasks"]}):
        live = [r for r in records if t in r["tasks"] and r["run_id"] not in gone.get(t, {})]
        if not live:
            continue
        version = max({r["results"][t]["task_version"] for r in live}, key=_version_key)
        recs = [r for r in live if r["results"][t]["task_version"] == version]
        comp = [r for r in recs if r["protocol"]["kind"] == "comparison"]
        abl = [r for r in recs if r["protocol"]["kind"] == "ablation"]
        out.append((t, (comp or abl)[0]["results"][t]["env_id"], version, comp, abl))
    return out


def _newest_protocol(recs: list[dict]) -> tuple[str | None, list[dict]]:
    """The newest protocol version among ``recs`` and the records under it."""
    if not recs:
        return None, []
    version = max({r["protocol"]["version"] for r in recs}, key=_version_key)
    return version, [r for r in recs if r["protocol"]["version"] == version]


def _names(recs: list[dict]) -> str:
    return ", ".join(f"`{n}`" for n in sorted({r["protocol"]["name"] for r in recs}))


def readme_block(records: list[dict]) -> str:
    """``README.md``'s generated block: per task, on its newest task data and protocol version, the
    comparison records nobody superseded (mean ± std over groups, no interval), ranked as in
    ``leaderboard/README.md``, and one line ranking the ablation records."""
    out = ["Generated by `python -m srdp_bench.leaderboard render` from the records in",
           "[`leaderboard/runs/`](leaderboard/runs/), newest task data of each task only. Cells: mean ± std",
           "over the protocol's groups, in %; *all subtasks*: episodes with every subtask successful. Ranked",
           "by average subtask success, then average transition success. Intervals, per-stage rates, failure",
           "types: [docs/results.md](docs/results.md); every run: [leaderboard/README.md](leaderboard/README.md).", ""]
    if not records:
        return "\n".join(out + ["No runs yet.", ""])
    flagged = []
    for t, env, version, comp, abl in _newest(records):
        pv, recs = _newest_protocol(comp)
        if recs:
            out += [f"**{t}** (`{env}`, task data `{version}`, protocol {_names(recs)} `{pv}`):", "",
                    "| policy | avg subtask success % | avg transition success % | all subtasks | episodes | record |",
                    "|---|---|---|---|---:|---|"]
            for r in sorted(recs, key=lambda r: _sort_key(r, t)):
                s = r["results"][t]["summary"]
                wf = s["workflow_success"]
                mark = "" if r["protocol"]["complete"] else " ‡"
                err = f" ({s['errors']} errors §)" if s["errors"] else ""
                flagged += [r] if mark or err else []
                out.append(f"| {r['policy']} | {_short(s['average']['success'])} | "
                           f"{_short(s['average']['transition'])} | {wf['k']}/{wf['n']} | {s['episodes']}{err}{mark} | "
                           f"[{r['run_id']}](leaderboard/runs/{r['run_id']}.json) |")
            out.append("")
        else:
            out += [f"**{t}** (`{env}`, task data `{version}`): no comparison runs yet.", ""]
        pv, recs = _newest_protocol(abl)
        if recs:
            cells = []
            for r in sorted(recs, key=lambda r: _sort_key(r, t)):
                s = r["results"][t]["summary"]
                wf = s["workflow_success"]
                flag = ("" if r["protocol"]["complete"] else " ‡") + (" §" if s["errors"] else "")
                flagged += [r] if flag else []
                cells.append(f"{r['policy']} {_pct(s['average']['success']['mean'])} / "
                             f"{_pct(s['average']['transition']['mean'])}, {wf['k']}/{wf['n']}{flag}")
            out += [f"Ablations on {t} (protocol {_names(recs)} `{pv}`, the paper's simplified workflow; avg subtask /",
                    "transition success %, means over groups, then all subtasks):", "; ".join(cells) + ".", ""]
    if flagged:
        out += ["‡ not the complete protocol; § error rows, each a failure of every stage it did not finish "
                "([leaderboard/README.md](leaderboard/README.md)).", ""]
    return "\n".join(out)


def results_block(records: list[dict]) -> str:
    """``docs/results.md``'s generated block: per task, on its newest task data, the comparison and
    ablation tables as ``leaderboard/README.md`` renders them, then the provenance of those records."""
    out = ["Generated by `python -m srdp_bench.leaderboard render` from the records in",
           "[`leaderboard/runs/`](../leaderboard/runs/): the tables of [leaderboard/README.md](../leaderboard/README.md)",
           "for the newest task data of each task (earlier task data and superseded records are there). Cells:",
           "mean ± std over groups [95% interval with the episode as the unit], in %; *all subtasks*: episodes",
           "with every subtask successful; *autonomous*: every subtask and transition successful without a prompt.",
           ""]
    if not records:
        return "\n".join(out + ["No runs yet.", ""])
    shown: dict[str, dict] = {}
    for t, env, version, comp, abl in _newest(records):
        out += [f"### {t} (`{env}`, task data `{version}`)", ""]
        if comp:
            out += _tables_by_protocol_version(t, comp, "Comparison", level=4, runs="../leaderboard/runs/")
        else:
            out += ["#### Comparison", "", "No comparison runs yet.", ""]
        if abl:
            out += _tables_by_protocol_version(t, abl, "Ablation (simplified workflows)", level=4,
                                               runs="../leaderboard/runs/")
        shown.update((r["run_id"], r) for r in comp + abl)
    recs = [shown[k] for k in sorted(shown)]
    out += ["### Provenance of these records", "",
            "What each record names: the commit the run was measured at (`+dirty`: uncommitted changes),",
            "the command, the machine (`provenance.hardware`) and the run's start. The records hold no wall",
            "time of the run; the measured ones are in the narratives below.", "",
            "| run | policy | tasks | commit | command | hardware | started |", "|---|---|---|---|---|---|---|"]
    for r in recs:
        p = r["provenance"]
        mark = " †" if set(p["captured_at_add"]) & {"command", "hardware"} else ""
        out.append(f"| [{r['run_id']}](../leaderboard/runs/{r['run_id']}.json) | {r['policy']} | "
                   f"{', '.join(r['tasks'])} | {_commit(r)} | {_command(r)} | {_hardware(r)}{mark} | "
                   f"{r['created'][:10]} |")
    out.append("")
    return "\n".join(out + _marks(recs))


GENERATED_DOCS = {"README.md": readme_block, "docs/results.md": results_block}
"""Files (relative to the repository root) with a generated block, and what renders it."""


def replace_generated(text: str, block: str, where: object) -> str:
    """``text`` with the lines between its :data:`BEGIN_GENERATED` and :data:`END_GENERATED` marker
    lines replaced by ``block``; every byte outside them (the marker lines included) is kept.
    ``where`` names the file in the error for missing or unbalanced markers."""
    lines = text.splitlines(keepends=True)
    begins = [i for i, line in enumerate(lines) if line.rstrip("\r\n") == BEGIN_GENERATED]
    ends = [i for i, line in enumerate(lines) if line.rstrip("\r\n") == END_GENERATED]
    if len(begins) != 1 or len(ends) != 1 or ends[0] < begins[0]:
        found = f"found {len(begins)} and {len(ends)}" + (", end first" if begins and ends and ends[0] < begins[0] else "")
        raise LeaderboardError(f"{where}: generated-block markers missing or unbalanced: needs one line "
                               f"{BEGIN_GENERATED} and, after it, one line {END_GENERATED} ({found})")
    b, e = begins[0], ends[0]
    nl = "\r\n" if lines[b].endswith("\r\n") else "\n"
    body = "\n" + block.strip("\n") + "\n\n"
    return "".join(lines[:b + 1]) + body.replace("\n", nl) + "".join(lines[e:])


def generated_docs(repo: Path, records: list[dict]) -> dict[Path, str]:
    """``{path: new text}`` of every file in :data:`GENERATED_DOCS` under ``repo``, its block
    re-rendered from ``records`` (raises :class:`LeaderboardError` naming a missing file or a
    file whose markers are missing or unbalanced)."""
    out = {}
    for rel, fn in GENERATED_DOCS.items():
        path = Path(repo) / rel
        try:
            text = path.read_bytes().decode("utf-8")       # no newline translation: bytes outside stay
        except (OSError, UnicodeDecodeError) as exc:
            raise LeaderboardError(f"{path}: cannot read it ({getattr(exc, 'strerror', None) or exc})") from None
        out[path] = replace_generated(text, fn(records), path)
    return out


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
