"""Leaderboard records: the constants and errors, what a record derives from its rows, and building a
record from a harness run (see the package docstring)."""


from __future__ import annotations

import gzip
import json
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path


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


def read_run_rows(d: Path) -> list[dict]:
    """The rows of run directory ``d``, the newest row of each retried episode; unmerged shard files
    or an unreadable ``episodes.jsonl`` are a :class:`LeaderboardError`."""
    from srdp_bench.evaluation.rows import RowsFileError, dedupe, read_rows, shard_files

    if shard_files(d):
        raise LeaderboardError(f"{d}: unmerged shard files; run `python -m srdp_bench.eval merge --out {d}` first")
    try:
        return dedupe(read_rows(d / "episodes.jsonl"))[0]
    except RowsFileError as exc:
        raise LeaderboardError(str(exc)) from None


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

    stem = f"{policy}-{protocol}-{'+'.join(tasks)}-{created[:10].replace('-', '')}-{sha[:8]}".lower()
    return re.sub(r"[^a-z0-9._+-]", "-", stem)


def build_record(run_path: Path, *, run_id: str | None = None, command: str | None = None,
                 allow_incomplete: bool = False, now: datetime | None = None,
                 supersedes: tuple[str, ...] = ()) -> tuple[dict, bytes]:
    """The record of the run in ``run_path`` (one task's run dir, or a ``--task all`` dir) and its rows text."""
    dirs = _run_dirs(Path(run_path))
    mans, rows = [], []
    for d in dirs:
        r = read_run_rows(d)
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


def _record_files(runs_dir: Path) -> list[Path]:
    return sorted(p for p in runs_dir.glob("*.json") if not p.name.startswith("."))
