"""Validating records: the JSON Schema, the results re-derived from the rows, identities and supersession."""


from __future__ import annotations

import gzip
import json
from pathlib import Path


from srdp_bench import provenance as PV


from .record import (ABLATION_PROTOCOLS, IDENTITY_FIELDS, ROWS_SUFFIX, RUNS, SCHEMA_PATH, LeaderboardError, Problem,
                     _record_files, _record_rows, default_root, derive, identities, parse_rows_text, rows_text,
                     seed_manifest)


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
