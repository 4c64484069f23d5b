"""The leaderboard: validated run records recomputed from their per-episode rows.

    python -m srdp_bench.leaderboard add runs/expert_all [--run-id ID] [--command "python -m ..."]
    python -m srdp_bench.leaderboard add runs/expert_again --supersedes OLD_RUN_ID   # a re-measurement
    python -m srdp_bench.leaderboard validate [PATH ...]       # default: leaderboard/
    python -m srdp_bench.leaderboard render                    # writes leaderboard/README.md
    python -m srdp_bench.leaderboard refresh                   # recompute summaries after a metrics change

Layout (``leaderboard/``):

* ``schema/run-record.schema.json``: the JSON Schema (draft 2020-12, no extra fields) of a record;
* ``runs/<run-id>.json``: one record per run (one policy under one protocol on one or more tasks);
* ``runs/<run-id>.rows.jsonl.gz``: that run's per-episode rows (the harness's ``episodes.jsonl``
  rows of every task, protocol order, one compact JSON object per line), gzip-compressed;
* ``README.md``: the rendered tables (:func:`render_markdown`).

A record's results are never copied from a run's ``summary.json``: :func:`build_record` computes
them from the rows with :func:`srdp_bench.evaluation.metrics.summarize` (the leaderboard keeps the
part of that summary that :func:`leaderboard_summary` selects), and :func:`validate` recomputes
them again, together with the rows' SHA-256 (of the decompressed text), the seed manifest hash and
every other field that follows from the rows. ``validate`` reports, naming the file and the field:
schema violations (missing/extra field, wrong type, bad enum value, ...), results that do not match
the rows, a rows file whose hash differs from the record's (tampered), a record whose file name is
not its run id, and duplicated runs (two records with one run id, with the same rows, or with the
same *identity* on a task without one superseding the other).

A record's identity on a task (:func:`identities`) is what makes two records the same measurement:
policy, checkpoint hash, protocol (name, version, prompting), the task's seed plan and task
version. A second record with the identity of an earlier one (a re-measurement: other wall times,
other rows) is refused unless it names the earlier one in ``supersedes``; the rendered tables then
show only the newer one. Records with error rows, and incomplete ones, are marked and ranked below
every complete run without errors.

``add`` is atomic and safe to run concurrently: it takes an exclusive ``flock`` on ``runs/``,
refuses a run id that exists, rows identical to an existing record's or an identity taken by a
record it does not supersede, writes the rows file and then the record, each through a temporary
file linked into place (create-exclusive). ``refresh`` rewrites (atomically) the summaries of
records whose rows give other figures under the current metrics; rows, hashes and provenance stay.

Provenance comes from the run's ``run.json`` ``provenance`` (:func:`srdp_bench.provenance.collect`
layout) where the harness recorded it; what it did not record is captured when the run is added
and listed in ``provenance.captured_at_add`` (the README marks such records).
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import gzip
import json
import os
import re
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Annotated, Iterator, Optional

import tyro

from srdp_bench import provenance as PV

FORMAT = "srdp-bench-leaderboard-run"
FORMAT_VERSION = 1
REPO_ROOT = PV.REPO_ROOT
SCHEMA_PATH = REPO_ROOT / "leaderboard" / "schema" / "run-record.schema.json"
RUNS = "runs"
ROWS_SUFFIX = ".rows.jsonl.gz"
ABLATION_PROTOCOLS = ("ablation",)
#: test hook: seconds to wait between add's duplicate checks and its writes (the window the lock protects)
HOLD_ENV = "SRDP_BENCH_LEADERBOARD_HOLD_LOCK_S"


def default_root() -> Path:
    """``leaderboard/`` of this checkout, else ``./leaderboard``."""
    here = REPO_ROOT / "leaderboard"
    return here if (here / "schema").is_dir() else Path.cwd() / "leaderboard"


class LeaderboardError(ValueError):
    """A run that cannot be added (the message says why)."""


@dataclass(frozen=True)
class Problem:
    """One validation failure: ``file``, ``field`` (dotted path, ``-`` for the whole file), message."""

    file: str
    field: str
    message: str

    def __str__(self) -> str:
        return f"{self.file}: {self.field}: {self.message}"


# ----------------------------------------------------------------------------- derived content
def leaderboard_summary(s: dict) -> dict:
    """The part of a :func:`~srdp_bench.evaluation.metrics.summarize` result that a record keeps."""
    viol = ((s.get("violations") or {}).get("all") or {}).get("rates", {}).get("any")
    return {
        "stages": list(s["stages"]), "episodes": s["episodes"], "ok": s["ok"], "errors": len(s["errors"]),
        "groups": s["groups"],
        "success": s["success"], "transition": s["transition"], "average": s["average"],
        "workflow_success": s["workflow_success"], "all_transitions": s["all_transitions"],
        "autonomous_success": s["autonomous_success"], "prompted": s["prompted"],
        "failure_types": s["failure_types"]["counts"], "dominant_failure": s["dominant_failure"]["counts"],
        "roughness_in_band": {reg: r.get("in_band") for reg, r in (s.get("roughness") or {}).items()},
        "chamfer_in_band": (s.get("chamfer") or {}).get("in_band"),
        "violation_rate": viol["mean"] if viol else None,
        "steps_mean": (s.get("timing") or {}).get("steps_mean"),
    }


def rows_text(rows: list[dict]) -> bytes:
    """Canonical JSON Lines of ``rows`` (the harness's compact format), protocol order."""
    from srdp_bench.evaluation.rows import sort_rows

    return "".join(json.dumps(r, allow_nan=False, separators=(",", ":")) + "\n" for r in sort_rows(rows)).encode()


def parse_rows_text(data: bytes, source: str) -> list[dict]:
    rows = []
    for i, line in enumerate(data.decode().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise LeaderboardError(f"{source}:{i}: not valid JSON ({exc.msg})") from None
    return rows


def seed_manifest(rows: list[dict]) -> list[list]:
    from srdp_bench.evaluation.rows import row_key, sort_rows

    return [list(row_key(r)) for r in sort_rows(rows)]


def seed_manifest_sha256(rows: list[dict]) -> str:
    return PV.sha256_bytes(json.dumps(seed_manifest(rows), separators=(",", ":")).encode())


def _tasks_of(rows: list[dict]) -> list[str]:
    seen: list[str] = []
    for r in rows:
        if r["task"] not in seen:
            seen.append(r["task"])
    return sorted(seen)


def _single(rows: list[dict], key: str, where: str):
    vals = {json.dumps(r.get(key)) for r in rows}
    if len(vals) != 1:
        raise LeaderboardError(f"{where}: rows disagree on {key!r} ({', '.join(sorted(vals))})")
    return rows[0].get(key)


def derive(rows: list[dict], where: str = "rows") -> dict:
    """Every record field that follows from the rows alone (what :func:`validate` checks)."""
    from srdp_bench.evaluation.metrics import summarize

    if not rows:
        raise LeaderboardError(f"{where}: no rows")
    out = {"policy": _single(rows, "policy", where), "tasks": _tasks_of(rows),
           "protocol_name": _single(rows, "protocol", where), "protocol_version": _single(rows, "protocol_version", where),
           "episodes": len(rows), "seed_manifest_sha256": seed_manifest_sha256(rows), "results": {}}
    for t in out["tasks"]:
        tr = [r for r in rows if r["task"] == t]
        s = summarize(tr, task=t)
        out["results"][t] = {"env_id": _single(tr, "env_id", f"{where} ({t})"),
                             "task_version": _single(tr, "task_version", f"{where} ({t})"),
                             "skipped": list(_single(tr, "skipped", f"{where} ({t})") or []),
                             "summary": _jsonable(leaderboard_summary(s))}
    return out


def _jsonable(x):
    return json.loads(json.dumps(x, allow_nan=False))


IDENTITY_FIELDS = "policy, checkpoint, protocol (name, version, prompting), seeds and task version"


def identities(rec: dict, rows: list[dict]) -> dict[str, str]:
    """``{task: identity}``: per task, the JSON of what makes two records the same measurement."""
    out = {}
    for t in rec["tasks"]:
        ck = rec["provenance"]["checkpoints"].get(t)
        out[t] = json.dumps([rec["policy"], t, ck["sha256"] if ck else None, rec["protocol"]["name"],
                             rec["protocol"]["version"], rec["protocol"]["prompting"],
                             seed_manifest([r for r in rows if r["task"] == t]), rec["results"][t]["task_version"]])
    return out


def _record_rows(runs_dir: Path, rec: dict) -> list[dict] | None:
    """A record's rows, or None where its rows file is missing or unreadable (validate reports it)."""
    try:
        return parse_rows_text(gzip.decompress((runs_dir / rec["rows"]["file"]).read_bytes()), rec["rows"]["file"])
    except (OSError, EOFError, KeyError, TypeError, LeaderboardError, UnicodeDecodeError):
        return None


# ----------------------------------------------------------------------------- reading a run
def _run_dirs(path: Path) -> list[Path]:
    """``path`` itself if it is a harness run directory, else its task sub-directories that are."""
    path = Path(path)
    if (path / "run.json").is_file():
        return [path]
    if path.is_dir():
        subs = sorted(d for d in path.iterdir() if d.is_dir() and (d / "run.json").is_file())
        if subs:
            return subs
    raise LeaderboardError(f"{path}: not a run directory (no run.json there or in its task folders); "
                           f"make one with `python -m srdp_bench.eval ... --out {path}`")


def _load_manifest(d: Path) -> dict:
    try:
        return json.loads((d / "run.json").read_text())
    except json.JSONDecodeError as exc:
        raise LeaderboardError(f"{d / 'run.json'}: not valid JSON ({exc.msg}, line {exc.lineno})") from None


def _planned_keys(man: dict, task: str) -> set | None:
    """The protocol's planned episode keys for ``task``, or None when they cannot be known."""
    from srdp_bench.evaluation.protocol import ProtocolError, load_protocol

    try:
        proto = load_protocol(man["protocol"], man.get("protocol_file") if man.get("protocol_file") and
                              Path(man["protocol_file"]).is_file() else None)
    except ProtocolError:
        return None
    if proto.version != man.get("protocol_version") or task not in proto.tasks:
        return None
    return {e.key() for e in proto.episodes(task)}


def _checkpoint_for(man: dict, policy: str, task: str) -> tuple[dict | None, bool]:
    """(checkpoint info, captured now?) for one task's run."""
    prov = man.get("provenance") or {}
    if prov.get("checkpoint"):            # recorded at run time (None: a default the run did not resolve)
        return prov["checkpoint"], False
    given = man.get("checkpoint")
    if given:
        p = Path(given)
        if not p.is_absolute() and not p.exists():
            p = REPO_ROOT / p
        if not p.is_file():
            raise LeaderboardError(f"run checkpoint {given} does not exist any more: cannot hash it")
        return PV.checkpoint_info(p), True
    shipped = REPO_ROOT / "srdp_bench" / "data" / "checkpoints" / f"{policy}_{task}.pt"
    return (PV.checkpoint_info(shipped) if shipped.is_file() else None), True


def _make_run_id(policy: str, protocol: str, tasks: list[str], created: str, sha: str) -> str:
    import re

    stem = f"{policy}-{protocol}-{'+'.join(tasks)}-{created[:10].replace('-', '')}-{sha[:8]}".lower()
    return re.sub(r"[^a-z0-9._+-]", "-", stem)


def build_record(run_path: Path, *, run_id: str | None = None, command: str | None = None,
                 allow_incomplete: bool = False, now: datetime | None = None,
                 supersedes: tuple[str, ...] = ()) -> tuple[dict, bytes]:
    """The record of the run in ``run_path`` (one task's run dir, or a ``--task all`` dir) and its rows text."""
    from srdp_bench.evaluation.rows import RowsFileError, dedupe, read_rows, shard_files

    dirs = _run_dirs(Path(run_path))
    mans, rows = [], []
    for d in dirs:
        if shard_files(d):
            raise LeaderboardError(f"{d}: unmerged shard files; run `python -m srdp_bench.eval merge --out {d}` first")
        try:
            r = dedupe(read_rows(d / "episodes.jsonl"))[0]     # a retried episode: its newest row counts
        except RowsFileError as exc:
            raise LeaderboardError(str(exc)) from None
        if not r:
            raise LeaderboardError(f"{d}: no rows in episodes.jsonl")
        man = _load_manifest(d)
        bad = [k for k in ("policy", "task", "protocol", "protocol_version") if any(x.get(k) != man.get(k) for x in r)]
        if bad:
            raise LeaderboardError(f"{d}: rows do not match run.json on {', '.join(bad)}")
        mans.append(man)
        rows += r
    for key in ("policy", "protocol", "protocol_version", "prompting", "seeds"):
        vals = {json.dumps(m.get(key)) for m in mans}
        if len(vals) > 1:
            raise LeaderboardError(f"{run_path}: its task runs differ in {key!r} ({', '.join(sorted(vals))}); "
                                   "add them one by one")
    tasks = [m["task"] for m in mans]
    if len(set(tasks)) != len(tasks):
        raise LeaderboardError(f"{run_path}: two run directories for one task ({tasks})")
    der = derive(rows, str(run_path))
    text = rows_text(rows)
    man0 = mans[0]

    complete = man0.get("seeds", "protocol") == "protocol"
    for m in mans:
        planned = _planned_keys(m, m["task"])
        have = {tuple(k) for k in seed_manifest([r for r in rows if r["task"] == m["task"]])}
        if planned is None or planned != have:
            complete = False
    if not complete and not allow_incomplete:
        raise LeaderboardError(f"{run_path}: the rows are not the complete protocol {man0['protocol']!r} "
                               f"({man0['protocol_version']}) of every task (a --quick, --seeds or unfinished run); "
                               f"finish it with --resume, or pass --allow-incomplete")

    captured: list[str] = []
    provs = [m.get("provenance") or {} for m in mans]

    def pick(field, fallback):
        vals = [p[field] for p in provs if field in p]
        if len(vals) == len(provs):
            if any(json.dumps(v, sort_keys=True) != json.dumps(vals[0], sort_keys=True) for v in vals):
                raise LeaderboardError(f"{run_path}: its task runs record different {field!r}; add them one by one")
            return vals[0]
        captured.append(field)
        return fallback()

    git = pick("git", PV.git_state)
    pkg = pick("package_version", lambda: man0.get("srdp_bench_version") or PV.package_version())
    if "package_version" in captured and man0.get("srdp_bench_version"):
        captured.remove("package_version")      # run.json's srdp_bench_version is the run's own
    hw = pick("hardware", PV.hardware)
    vers = pick("versions", PV.versions)
    cmd = pick("command", lambda: command)
    cmd = PV.shareable_command(cmd) if cmd else cmd      # runs made before run.json showed paths so
    ckpts, ck_now = {}, False
    for m in mans:
        ckpts[m["task"]], now_ = _checkpoint_for(m, der["policy"], m["task"])
        ck_now = ck_now or now_
    if ck_now:
        captured.append("checkpoints")

    created = min(m.get("created") or "" for m in mans) or None
    if not created:
        raise LeaderboardError(f"{run_path}: run.json has no 'created' time")
    added = (now or datetime.now(timezone.utc)).isoformat(timespec="seconds")
    sha = PV.sha256_bytes(text)
    rid = run_id or _make_run_id(der["policy"], der["protocol_name"], der["tasks"], created, sha)
    record = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "run_id": rid, "policy": der["policy"],
        "tasks": der["tasks"],
        "protocol": {"name": der["protocol_name"], "version": der["protocol_version"],
                     "kind": "ablation" if der["protocol_name"] in ABLATION_PROTOCOLS else "comparison",
                     "prompting": bool(man0.get("prompting", True)), "seeds": man0.get("seeds", "protocol"),
                     "complete": complete, "episodes": der["episodes"]},
        "created": created, "added": added,
        "results": {t: {"env_id": der["results"][t]["env_id"], "task_version": der["results"][t]["task_version"],
                        "workflow": next(m.get("workflow") for m in mans if m["task"] == t),
                        "skipped": der["results"][t]["skipped"],
                        "max_episode_steps": next(m.get("max_episode_steps") for m in mans if m["task"] == t),
                        "summary": der["results"][t]["summary"]} for t in der["tasks"]},
        "provenance": {"git": git, "package_version": pkg, "protocol_version": der["protocol_version"],
                       "seed_manifest_sha256": der["seed_manifest_sha256"], "checkpoints": ckpts, "hardware": hw,
                       "versions": vers, "command": cmd, "captured_at_add": captured},
        "rows": {"file": rid + ROWS_SUFFIX, "sha256": sha, "count": len(rows)},
    }
    if supersedes:
        record["supersedes"] = list(dict.fromkeys(supersedes))
    return record, text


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


def _record_files(runs_dir: Path) -> list[Path]:
    return sorted(p for p in runs_dir.glob("*.json") if not p.name.startswith("."))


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


# ----------------------------------------------------------------------------- validation
def _load_schema(path: Path | None = None) -> dict:
    path = Path(path) if path is not None else SCHEMA_PATH
    return json.loads(path.read_text())


def _field(path) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "-"


def _json_type(x) -> str:
    return {dict: "object", list: "array", str: "string", bool: "boolean", type(None): "null",
            int: "integer", float: "number"}.get(type(x), type(x).__name__)


def check_schema(doc, file: str, schema: Path | None = None) -> list[Problem]:
    """Schema violations of ``doc``, one :class:`Problem` each, in a stable order."""
    from jsonschema import Draft202012Validator

    validator = Draft202012Validator(_load_schema(schema))
    out = []
    for err in sorted(validator.iter_errors(doc), key=lambda e: (list(map(str, e.absolute_path)), e.validator)):
        out += _problems_of(err, file)
    return out


def _problems_of(err, file: str) -> list[Problem]:
    """Problems of one jsonschema error. For a ``oneOf``/``anyOf`` (e.g. null or an object) the branch that
    fits the value's type reports, so a malformed object says which of its fields is wrong."""
    if err.validator in ("oneOf", "anyOf") and err.context:
        fitting = [e for e in err.context if not (e.validator == "type" and not e.relative_path)]
        if fitting and len({e.schema_path[0] for e in fitting}) == 1:
            return [p for e in fitting for p in _problems_of(e, file)]
        from jsonschema.exceptions import best_match

        return _problems_of(best_match(err.context), file)
    path, inst = list(err.absolute_path), err.instance
    if err.validator == "required":
        return [Problem(file, _field(path + [k]), "missing field")
                for k in err.validator_value if isinstance(inst, dict) and k not in inst]
    if err.validator == "additionalProperties" and err.validator_value is False:
        allowed = set(err.schema.get("properties", {}))
        return [Problem(file, _field(path + [k]), "extra field (not in the schema)") for k in sorted(set(inst) - allowed)]
    if err.validator == "type":
        want = err.validator_value if isinstance(err.validator_value, str) else " or ".join(err.validator_value)
        msg = f"wrong type: expected {want}, got {_json_type(inst)} {json.dumps(inst)[:60]}"
    elif err.validator == "enum":
        msg = f"bad value {json.dumps(inst)[:60]}: expected one of {', '.join(map(json.dumps, err.validator_value))}"
    elif err.validator == "const":
        msg = f"bad value {json.dumps(inst)[:60]}: expected {json.dumps(err.validator_value)}"
    else:
        msg = err.message
    return [Problem(file, _field(path), msg)]


def _diff(a, b, path: str, out: list[str], limit: int = 40) -> None:
    """Dotted paths where ``a`` (record) and ``b`` (recomputed) differ, with both values."""
    if len(out) >= limit:
        return
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            sub = f"{path}.{k}" if path else str(k)
            if k not in a:
                out.append(f"{sub}: missing in the record (rows give {json.dumps(b[k])[:60]})")
            elif k not in b:
                out.append(f"{sub}: in the record but not derivable from the rows")
            else:
                _diff(a[k], b[k], sub, out, limit)
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, f"{path}[{i}]", out, limit)
    elif json.dumps(a) != json.dumps(b):
        out.append(f"{path}: record {json.dumps(a)[:60]}, rows give {json.dumps(b)[:60]}")


def _check_against_rows(rec: dict, file: str, runs_dir: Path) -> list[Problem]:
    probs: list[Problem] = []
    rows_file = runs_dir / rec["rows"]["file"]
    if rec["rows"]["file"] != rec["run_id"] + ROWS_SUFFIX:
        probs.append(Problem(file, "rows.file", f"must be {rec['run_id'] + ROWS_SUFFIX} (the run id + {ROWS_SUFFIX})"))
    if not rows_file.is_file():
        return probs + [Problem(file, "rows.file", f"rows file {rows_file} does not exist")]
    try:
        text = gzip.decompress(rows_file.read_bytes())
    except (OSError, EOFError, gzip.BadGzipFile) as exc:
        return probs + [Problem(file, "rows.file", f"rows file {rows_file} is not readable gzip ({exc})")]
    sha = PV.sha256_bytes(text)
    if sha != rec["rows"]["sha256"]:
        return probs + [Problem(file, "rows.sha256", f"rows file {rows_file} has SHA-256 {sha}, the record says "
                                                     f"{rec['rows']['sha256']}: the rows were changed (tampered) "
                                                     "after the run was added")]
    try:
        rows = parse_rows_text(text, str(rows_file))
        if rows_text(rows) != text:
            probs.append(Problem(file, "rows.file",
                                 f"rows file {rows_file} is not in canonical form (protocol order, compact JSON)"))
        der = derive(rows, str(rows_file))
    except (LeaderboardError, KeyError, TypeError, ValueError) as exc:
        return probs + [Problem(file, "rows.file", f"cannot recompute the results from {rows_file}: {exc}")]

    def same(field: str, have, want) -> None:
        if json.dumps(have) != json.dumps(want):
            probs.append(Problem(file, field, f"record {json.dumps(have)[:80]}, its rows give {json.dumps(want)[:80]}"))

    same("rows.count", rec["rows"]["count"], len(rows))
    same("policy", rec["policy"], der["policy"])
    same("tasks", rec["tasks"], der["tasks"])
    same("protocol.name", rec["protocol"]["name"], der["protocol_name"])
    same("protocol.version", rec["protocol"]["version"], der["protocol_version"])
    same("protocol.episodes", rec["protocol"]["episodes"], der["episodes"])
    same("protocol.kind", rec["protocol"]["kind"],
         "ablation" if der["protocol_name"] in ABLATION_PROTOCOLS else "comparison")
    same("provenance.protocol_version", rec["provenance"]["protocol_version"], der["protocol_version"])
    same("provenance.seed_manifest_sha256", rec["provenance"]["seed_manifest_sha256"], der["seed_manifest_sha256"])
    same("results", sorted(rec["results"]), sorted(der["results"]))
    for t, res in rec["results"].items():
        d = der["results"].get(t)
        if d is None:
            continue
        for k in ("env_id", "task_version", "skipped"):
            same(f"results.{t}.{k}", res[k], d[k])
        diffs: list[str] = []
        _diff(res["summary"], d["summary"], f"results.{t}.summary", diffs)
        for line in diffs:
            fld, _, msg = line.partition(": ")
            probs.append(Problem(file, fld, f"summary does not match the rows: {msg}"))
        if res["workflow"] is not None and list(res["workflow"]) != d["summary"]["stages"]:
            probs.append(Problem(file, f"results.{t}.workflow", "differs from the stages the rows measured"))
    if rec["protocol"]["complete"]:
        planned = _planned_current(rec)
        if planned is not None:
            have = {tuple(k) for k in seed_manifest(rows)}
            if planned != have:
                probs.append(Problem(file, "protocol.complete", "true, but the rows are not the protocol's planned episodes"))
    return probs


def superseded(records: list[dict]) -> dict[str, dict[str, str]]:
    """``{task: {run_id: superseding run_id}}``: records that a record of the same task supersedes."""
    out: dict[str, dict[str, str]] = {}
    for r in records:
        for old in r.get("supersedes", []):
            for t in r["tasks"]:
                out.setdefault(t, {})[old] = r["run_id"]
    return out


def _identity_problems(valid: list[tuple[str, dict, list[dict] | None]]) -> list[Problem]:
    """Unknown ``supersedes`` ids, and two records with one identity on a task, neither superseded."""
    probs = []
    ids = {rec["run_id"] for _, rec, _ in valid}
    gone = superseded([rec for _, rec, _ in valid])
    seen: dict[tuple[str, str], str] = {}
    for name, rec, rows in valid:
        for old in rec.get("supersedes", []):
            if old not in ids:
                probs.append(Problem(name, "supersedes", f"names run {old!r}, which is not in the leaderboard"))
        try:
            mine = identities(rec, rows) if rows is not None else {}
        except (KeyError, TypeError):
            continue                    # results that do not match the tasks: reported by the row checks
        for t, ident in mine.items():
            if rec["run_id"] in gone.get(t, {}):
                continue
            if (t, ident) in seen:
                probs.append(Problem(name, "-", f"duplicated run: the same {IDENTITY_FIELDS} on {t} as "
                                                f"{seen[(t, ident)]}; a re-measurement must supersede it "
                                                f"(add --supersedes)"))
            else:
                seen[(t, ident)] = name
    return probs


def _planned_current(rec: dict) -> set | None:
    """Planned keys under the shipped protocol file, when its version is the record's (else unknown)."""
    from srdp_bench.evaluation.protocol import ProtocolError, load_protocol

    try:
        proto = load_protocol(rec["protocol"]["name"])
    except ProtocolError:
        return None
    if proto.version != rec["protocol"]["version"] or any(t not in proto.tasks for t in rec["tasks"]):
        return None
    return {e.key() for t in rec["tasks"] for e in proto.episodes(t)}


def _collect(paths: list[Path]) -> tuple[list[Path], list[Path]]:
    """(record files, runs dirs scanned) under ``paths`` (records, runs dirs or leaderboard dirs)."""
    files, dirs = [], []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            d = p / RUNS if (p / RUNS).is_dir() else p
            dirs.append(d)
            files += _record_files(d)
        else:
            files.append(p)
    return sorted(dict.fromkeys(files)), dirs


def validate(paths: list[Path] | None = None, *, schema: Path | None = None) -> tuple[list[Problem], int]:
    """Check every record under ``paths`` (default: the leaderboard); returns (problems, records checked)."""
    files, dirs = _collect(paths or [default_root()])
    probs: list[Problem] = []
    by_id: dict[str, str] = {}
    by_sha: dict[str, str] = {}
    valid: list[tuple[str, dict, list[dict] | None]] = []
    for f in files:
        name = str(f)
        try:
            rec = json.loads(Path(f).read_text())
        except FileNotFoundError:
            probs.append(Problem(name, "-", "file does not exist"))
            continue
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            probs.append(Problem(name, "-", f"not valid JSON ({exc})"))
            continue
        sp = check_schema(rec, name, schema)
        if sp:
            probs += sp
            continue
        if Path(f).name != rec["run_id"] + ".json":
            probs.append(Problem(name, "run_id", f"{rec['run_id']!r} but the file is {Path(f).name} (must be <run_id>.json)"))
        dup = False
        if rec["run_id"] in by_id:
            probs.append(Problem(name, "run_id", f"duplicated run: run id {rec['run_id']!r} is also {by_id[rec['run_id']]}"))
            dup = True
        else:
            by_id[rec["run_id"]] = name
        sha = rec["rows"]["sha256"]
        if sha in by_sha:
            probs.append(Problem(name, "rows.sha256", f"duplicated run: the same rows as {by_sha[sha]}"))
            dup = True
        else:
            by_sha[sha] = name
        probs += _check_against_rows(rec, name, Path(f).parent)
        if not dup:                     # reported already
            valid.append((name, rec, _record_rows(Path(f).parent, rec)))
    probs += _identity_problems(valid)
    for d in dirs:
        ids = {Path(f).stem for f in files if Path(f).parent == d}
        for g in sorted(d.glob("*" + ROWS_SUFFIX)):
            if g.name[: -len(ROWS_SUFFIX)] not in ids:
                probs.append(Problem(str(g), "-", "rows file without a record (remove it, or add its run again)"))
    return probs, len(files)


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


def _task_tables(task: str, recs: list[dict], title: str) -> list[str]:
    recs = sorted(recs, key=lambda r: _sort_key(r, task))
    lines = [f"### {title}", "",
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
                     f"{r['created'][:10]} | {_commit(r)} | [{r['run_id']}](runs/{r['run_id']}.json) |")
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


def _provenance_table(records: list[dict]) -> list[str]:
    gone = {old: new for by_task in superseded(records).values() for old, new in by_task.items()}
    lines = ["## Runs", "",
             "| run | policy | tasks | command | checkpoints (SHA-256) | hardware | python / torch / mani-skill / sapien "
             "| seed manifest (SHA-256) |", "|---|---|---|---|---|---|---|---|"]
    for r in sorted(records, key=lambda r: r["run_id"]):
        p = r["provenance"]
        ck = ", ".join(f"{t}: `{c['path']}` `{c['sha256'][:12]}`" if c else f"{t}: none"
                       for t, c in p["checkpoints"].items())
        hw = p["hardware"]
        v = p["versions"]
        cmd = f"`{p['command']}`" if p["command"] else "not recorded"
        mark = " †" if set(p["captured_at_add"]) & {"command", "hardware", "versions", "checkpoints"} else ""
        rid = r["run_id"] + (f" (superseded by {gone[r['run_id']]})" if r["run_id"] in gone else "")
        lines.append(f"| {rid} | {r['policy']} | {', '.join(r['tasks'])} | {cmd} | {ck} | "
                     f"{hw['cpu']}, {hw['cores']} cores{', ' + hw['gpu'] if hw['gpu'] else ''}{mark} | "
                     f"{v['python']} / {v['torch']} / {v['mani_skill']} / {v['sapien']} | "
                     f"`{p['seed_manifest_sha256'][:12]}` |")
    return lines + [""]


def _version_key(version: str) -> tuple:
    """Sort key of a task data version like ``coating-1.1`` (numeric parts compared as numbers)."""
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"[.-]", str(version)))


def _tables_by_protocol_version(task: str, recs: list[dict], title: str) -> list[str]:
    """One ranked table per protocol version, newest first: runs under different versions of a
    protocol were measured differently and are never ranked together."""
    versions = sorted({r["protocol"]["version"] for r in recs}, key=_version_key, reverse=True)
    out = []
    for n, version in enumerate(versions):
        heading = title if n == 0 else f"{title}, protocol `{version}`"
        lines = _task_tables(task, [r for r in recs if r["protocol"]["version"] == version], heading)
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
    if marks:
        out += ["---", "", *[m + "  " for m in marks[:-1]], marks[-1], ""]
    return "\n".join(out)


def render(root: Path | None = None, *, schema: Path | None = None) -> Path:
    root = Path(root) if root is not None else default_root()
    probs, _ = validate([root], schema=schema)
    if probs:
        raise LeaderboardError("the leaderboard does not validate:\n  " + "\n  ".join(map(str, probs)))
    from srdp_bench.evaluation.rows import write_text_atomic

    path = root / "README.md"
    write_text_atomic(path, render_markdown(load_records(root)))
    return path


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
    """Validate, then write README.md (per task: comparison and ablation tables)."""

    root: Optional[Path] = None
    """leaderboard directory (default: leaderboard/ of this checkout)"""


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    cmd = tyro.extras.subcommand_cli_from_dict({"add": AddCmd, "validate": ValidateCmd, "render": RenderCmd,
                                                "refresh": RefreshCmd},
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
        if isinstance(cmd, RefreshCmd):
            ids = refresh(cmd.root)
            print(f"refreshed {len(ids)} record(s)" + (": " + ", ".join(ids) if ids else "")
                  + ("; now: python -m srdp_bench.leaderboard render" if ids else ""))
            return 0
        path = render(cmd.root)
        print(f"wrote {path}")
        return 0
    except LeaderboardError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2 if isinstance(cmd, (AddCmd, RefreshCmd)) else 1


if __name__ == "__main__":
    sys.exit(main())
