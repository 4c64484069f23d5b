"""Leaderboard: the committed records validate; add/validate/render on hand-made runs; every rejection kind."""

from __future__ import annotations

import copy
import gzip
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from srdp_bench import leaderboard as LB
from srdp_bench.evaluation.metrics import summarize

REPO = Path(__file__).resolve().parent.parent
STAGES = ["stabilise", "polish", "clean"]


# ----------------------------------------------------------------------------- hand-made runs
def make_row(task: str, group: int, trial: int, seed: int, *, policy: str = "toy", protocol: str = "toyproto",
             version: str = "toy-1", fail_polish: bool = False, fail_transition: bool = False) -> dict:
    succ = {s: True for s in STAGES}
    trans = {s: True for s in STAGES[1:]}
    failures = []
    if fail_transition:
        trans["polish"] = False
        failures.append({"kind": "transition", "stage": "polish", "category": "STF", "reason": "out_of_order",
                         "activity": ["clean"]})
    if fail_polish:
        succ["polish"] = False
        failures.append({"kind": "stage", "stage": "polish", "category": "PPF", "flags": ["under_polished"],
                         "signals": {}})
    return {"schema": 1, "task": task, "group": group, "trial": trial, "seed": seed, "policy": policy,
            "checkpoint": None, "protocol": protocol, "protocol_version": version, "env_id": "Toy-v1",
            "task_version": "toy-task-1", "workflow": STAGES, "skipped": [], "status": "ok", "error": None,
            "wall_s": 1.5, "steps": 100, "sim_time_s": 5.0, "terminated": True, "truncated": False,
            "prompted": ["polish"] if fail_transition else [],
            "prompt_reason": {"polish": "failed_transition"} if fail_transition else {},
            "success": succ, "transition": trans, "stages": {}, "transitions": {}, "failures": failures,
            "ra_points": {"band": {"stage": "polish", "target": 1.0, "log_tolerance": 0.2,
                                   "initial": [3.0, 3.1], "final": [1.05, 0.7 if fail_polish else 0.95]}},
            "process": {}, "action_nonfinite": 0, "action_clipped": 0}


def write_protocol(path: Path, tasks: dict[str, list[list[int]]], name: str = "toyproto", version: str = "toy-1") -> Path:
    lines = [f'version = "{version}"', f"[protocol.{name}]", f"groups = {len(next(iter(tasks.values())))}",
             f"trials = {len(next(iter(tasks.values()))[0])}"]
    for t, seeds in tasks.items():
        lines += [f"[protocol.{name}.task.{t}]", f"seeds = {seeds}"]
    path.write_text("\n".join(lines) + "\n")
    return path


def make_run(d: Path, task: str = "alpha", *, policy: str = "toy", protocol: str = "toyproto", groups: int = 2,
             trials: int = 2, seed0: int = 100, fails: int = 0, drop_last: bool = False, provenance: dict | None = None,
             proto_file: Path | None = None) -> Path:
    """A harness-like run directory: run.json, episodes.jsonl (``fails`` episodes with a failed polish)."""
    d.mkdir(parents=True, exist_ok=True)
    seeds = [[seed0 + g * trials + t for t in range(trials)] for g in range(groups)]
    pf = proto_file or write_protocol(d / "protocol.toml", {task: seeds}, name=protocol)
    rows, i = [], 0
    for g, grp in enumerate(seeds):
        for t, s in enumerate(grp):
            rows.append(make_row(task, g, t, s, policy=policy, protocol=protocol, fail_polish=i < fails,
                                 fail_transition=i == 1))
            i += 1
    if drop_last:
        rows = rows[:-1]
    (d / "episodes.jsonl").write_text("".join(json.dumps(r, separators=(",", ":")) + "\n" for r in rows))
    man = {"schema": 1, "policy": policy, "checkpoint": None, "task": task, "protocol": protocol,
           "protocol_version": "toy-1", "protocol_file": str(pf), "workflow": None, "prompting": True,
           "max_episode_steps": 50, "seeds": "protocol", "srdp_bench_version": "0.1.0",
           "created": "2026-01-02T03:04:05+00:00"}
    if provenance is not None:
        man["provenance"] = provenance
    (d / "run.json").write_text(json.dumps(man, indent=2))
    # a summary.json that lies: the leaderboard must not read it
    (d / "summary.json").write_text(json.dumps({"average": {"success": {"mean": 1.0}}}))
    return d


@pytest.fixture
def lb(tmp_path):
    return tmp_path / "leaderboard"


def added(tmp_path, lb, name="r1", **kw) -> tuple[Path, dict]:
    path = LB.add(make_run(tmp_path / name, **kw), lb, run_id=kw.pop("run_id", None) or name)
    return path, json.loads(path.read_text())


def problems(paths) -> list[str]:
    return [str(p) for p in LB.validate(paths)[0]]


# ----------------------------------------------------------------------------- the committed leaderboard (CI)
def test_committed_leaderboard_validates_and_readme_is_current():
    root = REPO / "leaderboard"
    probs, n = LB.validate([root])
    assert not probs, "\n".join(map(str, probs))
    assert n >= 1
    assert (root / "README.md").read_text() == LB.render_markdown(LB.load_records(root)), \
        "leaderboard/README.md is stale: run python -m srdp_bench.leaderboard render"


def test_committed_generated_blocks_of_readme_and_results_are_current():
    records = LB.load_records(REPO / "leaderboard")
    for path, text in LB.generated_docs(REPO, records).items():
        assert path.read_bytes().decode("utf-8") == text, \
            f"the generated block of {path.relative_to(REPO)} is stale: run python -m srdp_bench.leaderboard render"
    readme = LB.readme_block(records)
    assert "[docs/results.md](docs/results.md)" in readme and "](leaderboard/runs/" in readme
    results = LB.results_block(records)
    assert "](../leaderboard/runs/" in results and "](runs/" not in results
    assert "### Provenance of these records" in results


def _doc_copy(tmp_path: Path) -> Path:
    """A copy of the repository's leaderboard, README.md and docs/results.md under ``tmp_path``."""
    shutil.copytree(REPO / "leaderboard", tmp_path / "leaderboard")
    (tmp_path / "docs").mkdir()
    for rel in LB.GENERATED_DOCS:
        shutil.copyfile(REPO / rel, tmp_path / rel)
    return tmp_path


def test_render_replaces_a_stale_block_and_keeps_every_byte_outside_it(tmp_path):
    repo = _doc_copy(tmp_path)
    before, after = "# Doc\r\n\ntext before ünïcode\n\n", "\ntext after\n  trailing spaces  \n"
    stale = f"{LB.BEGIN_GENERATED}\nold table | 1 |\n{LB.END_GENERATED}\n"
    for rel in LB.GENERATED_DOCS:
        (repo / rel).write_bytes((before + stale + after).encode("utf-8"))
    written = LB.render_files(repo / "leaderboard", docs=True)
    records = LB.load_records(repo / "leaderboard")
    assert set(written) == {repo / "leaderboard" / "README.md", *(repo / rel for rel in LB.GENERATED_DOCS)}
    for rel, fn in LB.GENERATED_DOCS.items():
        text = (repo / rel).read_bytes().decode("utf-8")
        assert text.startswith(before + LB.BEGIN_GENERATED + "\n") and text.endswith(LB.END_GENERATED + "\n" + after)
        assert "old table" not in text and fn(records).strip("\n") in text
    # current blocks: nothing rewritten but the leaderboard's own README
    assert LB.render_files(repo / "leaderboard", docs=True) == [repo / "leaderboard" / "README.md"]
    # a leaderboard other than this checkout's leaves the docs next to it alone
    (repo / "README.md").write_text("no markers\n")
    LB.render(repo / "leaderboard")
    assert (repo / "README.md").read_text() == "no markers\n"


@pytest.mark.parametrize("body", ["no markers at all\n", "{B}\nonly the beginning\n", "{E}\n{B}\n",
                                  "{B}\n{E}\n{B}\n{E}\n"])
def test_missing_or_unbalanced_markers_are_a_one_line_error_naming_the_file(tmp_path, body):
    repo = _doc_copy(tmp_path)
    results = repo / "docs" / "results.md"
    results.write_text(body.format(B=LB.BEGIN_GENERATED, E=LB.END_GENERATED))
    readme = (repo / "README.md").read_bytes()
    board = (repo / "leaderboard" / "README.md").read_bytes()
    with pytest.raises(LB.LeaderboardError) as exc:
        LB.render_files(repo / "leaderboard", docs=True)
    msg = str(exc.value)
    assert "\n" not in msg and str(results) in msg and "markers" in msg
    # nothing was written: the check comes before any write
    assert (repo / "README.md").read_bytes() == readme and (repo / "leaderboard" / "README.md").read_bytes() == board
    with pytest.raises(LB.LeaderboardError, match="README.md: generated-block markers"):
        LB.replace_generated("text\n", "block", "README.md")


def test_committed_schema_is_valid_draft_2020_12():
    from jsonschema import Draft202012Validator

    schema = json.loads(LB.SCHEMA_PATH.read_text())
    Draft202012Validator.check_schema(schema)

    def walk(node, where):      # every object with fixed fields closes them
        if isinstance(node, dict):
            if "properties" in node:
                assert node.get("additionalProperties") is False, f"{where} allows extra fields"
            for k, v in node.items():
                walk(v, f"{where}.{k}")
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, f"{where}[{i}]")

    walk(schema, "schema")
    assert schema["additionalProperties"] is False


# ----------------------------------------------------------------------------- add / validate / render
def test_add_recomputes_from_rows_and_validates(tmp_path, lb):
    path, rec = added(tmp_path, lb, fails=1)
    assert path == lb / "runs" / "r1.json" and (lb / "runs" / "r1.rows.jsonl.gz").is_file()
    rows = [json.loads(x) for x in gzip.decompress((lb / "runs" / "r1.rows.jsonl.gz").read_bytes()).splitlines()]
    assert len(rows) == 4 == rec["rows"]["count"]
    want = LB.leaderboard_summary(summarize(rows, task="alpha"))
    assert rec["results"]["alpha"]["summary"] == json.loads(json.dumps(want))
    assert rec["results"]["alpha"]["summary"]["success"]["polish"]["k"] == 3     # not summary.json's lie
    assert rec["protocol"] == {"name": "toyproto", "version": "toy-1", "kind": "comparison", "prompting": True,
                               "seeds": "protocol", "complete": True, "episodes": 4}
    prov = rec["provenance"]
    assert prov["protocol_version"] == "toy-1" and len(prov["seed_manifest_sha256"]) == 64
    assert prov["checkpoints"] == {"alpha": None} and prov["command"] is None
    assert set(prov["captured_at_add"]) == {"git", "hardware", "versions", "command", "checkpoints"}
    assert prov["versions"]["python"] and prov["hardware"]["cores"] >= 1
    assert prov["versions"]["daqp"] and prov["versions"]["osqp"]          # the projection's solvers
    assert problems([lb]) == []


def test_provenance_recorded_by_the_run_is_kept(tmp_path, lb):
    ckpt = tmp_path / "m.pt"
    ckpt.write_bytes(b"weights")
    from srdp_bench import provenance as PV

    prov = PV.collect(["srdp_bench/eval.py", "--policy", "toy"], checkpoint=ckpt)
    _, rec = added(tmp_path, lb, provenance=prov)
    p = rec["provenance"]
    assert p["captured_at_add"] == []
    assert p["command"] == "python -m srdp_bench.eval --policy toy"
    assert p["checkpoints"]["alpha"]["sha256"] == PV.sha256_file(ckpt)
    assert p["git"] == prov["git"] and p["hardware"] == prov["hardware"]
    assert problems([lb]) == []


def test_a_run_that_did_not_resolve_its_default_checkpoint_gets_it_captured_at_add(tmp_path, lb, monkeypatch):
    from srdp_bench import provenance as PV

    shipped = tmp_path / "repo" / "srdp_bench" / "data" / "checkpoints" / "toy_alpha.pt"
    shipped.parent.mkdir(parents=True)
    shipped.write_bytes(b"shipped weights")
    monkeypatch.setattr(LB.record, "REPO_ROOT", tmp_path / "repo")   # where build_record looks for shipped files
    prov = PV.collect(["srdp_bench/eval.py", "--policy", "toy"], checkpoint=None)   # older runs recorded None
    _, rec = added(tmp_path, lb, provenance=prov)
    p = rec["provenance"]
    assert p["checkpoints"]["alpha"]["sha256"] == PV.sha256_file(shipped) and p["captured_at_add"] == ["checkpoints"]


def test_task_all_run_dir_makes_one_record_with_both_tasks(tmp_path, lb):
    top = tmp_path / "all"
    pf = write_protocol(tmp_path / "p.toml", {"alpha": [[1, 2], [3, 4]], "beta": [[5, 6], [7, 8]]})
    make_run(top / "alpha", "alpha", seed0=1, proto_file=pf)
    make_run(top / "beta", "beta", seed0=5, fails=2, proto_file=pf)
    rec = json.loads(LB.add(top, lb).read_text())
    assert rec["tasks"] == ["alpha", "beta"] and rec["protocol"]["episodes"] == 8 and rec["protocol"]["complete"]
    assert rec["run_id"].startswith("toy-toyproto-alpha+beta-20260102-")
    assert rec["results"]["beta"]["summary"]["success"]["polish"]["k"] == 2
    assert problems([lb]) == []


def test_add_refuses_duplicate_id_and_identical_content(tmp_path, lb):
    added(tmp_path, lb, "r1")
    with pytest.raises(LB.LeaderboardError, match="run id 'r1' is already in the leaderboard"):
        LB.add(make_run(tmp_path / "other", seed0=500), lb, run_id="r1")
    with pytest.raises(LB.LeaderboardError, match="same rows are already in the leaderboard as run 'r1'"):
        LB.add(tmp_path / "r1", lb, run_id="r1-again")
    assert sorted(p.name for p in (lb / "runs").iterdir()) == ["r1.json", "r1.rows.jsonl.gz"]


def test_add_refuses_incomplete_runs_unless_allowed(tmp_path, lb):
    run = make_run(tmp_path / "part", drop_last=True)
    with pytest.raises(LB.LeaderboardError, match="not the complete protocol"):
        LB.add(run, lb)
    rec = json.loads(LB.add(run, lb, run_id="part", allow_incomplete=True).read_text())
    assert rec["protocol"]["complete"] is False
    assert problems([lb]) == []
    assert "‡" in LB.render_markdown(LB.load_records(lb))


def test_add_refuses_unmerged_shards_and_non_run_dirs(tmp_path, lb):
    run = make_run(tmp_path / "r")
    (run / "episodes.shard-0-of-2.jsonl").write_text("")
    with pytest.raises(LB.LeaderboardError, match="unmerged shard files"):
        LB.add(run, lb)
    with pytest.raises(LB.LeaderboardError, match="not a run directory"):
        LB.add(tmp_path / "nothing", lb)


def test_render_sorts_by_success_then_transition_and_separates_ablation(tmp_path, lb):
    added(tmp_path, lb, "weak", policy="weak", fails=3, seed0=10)
    added(tmp_path, lb, "strong", policy="strong", fails=0, seed0=20)
    added(tmp_path, lb, "abl", policy="strong-no-x", protocol="ablation", fails=1, seed0=30)
    assert problems([lb]) == []
    LB.render(lb)
    text = (lb / "README.md").read_text()
    comp = text.split("### Comparison")[1].split("### Ablation")[0]
    assert comp.index("| strong |") < comp.index("| weak |")
    abl = text.split("### Ablation (simplified workflows)")[1]
    assert "strong-no-x" in abl and "strong-no-x" not in comp
    # mean ± std over groups [episode-level interval]: strong = 12/12 stage outcomes of 4 episodes, all alike,
    # so the interval is the Wilson interval of 4/4 episodes (not the [75.8, 100] of 12 independent outcomes)
    assert "| 1 | strong | 100.0 ± 0.0 [51.0, 100.0] |" in comp
    assert "[abl](runs/abl.json)" in abl and "2026-01-02" in comp


def test_render_never_ranks_runs_of_two_protocol_versions_together(tmp_path, lb):
    _, new = added(tmp_path, lb, "new", policy="weak", fails=3, seed0=10)
    _, old = added(tmp_path, lb, "old", policy="strong", fails=0, seed0=20)
    old["protocol"]["version"] = "toy-0"
    text = LB.render_markdown([new, old])
    latest, earlier = text.split("### Comparison, protocol `toy-0`")
    assert "| weak |" in latest and "| strong |" not in latest.split("## Runs")[0]
    assert "earlier version of the protocol than `toy-1`" in earlier and "| 1 | strong |" in earlier


def test_render_refuses_an_invalid_leaderboard(tmp_path, lb):
    path, rec = added(tmp_path, lb)
    rec["policy"] = 5
    path.write_text(json.dumps(rec))
    with pytest.raises(LB.LeaderboardError, match="does not validate"):
        LB.render(lb)


# ----------------------------------------------------------------------------- rejections
def _mutate(rec, kind):
    if kind == "missing":
        del rec["provenance"]["hardware"]["cpu"]
        return "provenance.hardware.cpu", "missing field"
    if kind == "extra":
        rec["results"]["alpha"]["summary"]["bonus"] = 1
        return "results.alpha.summary.bonus", "extra field"
    if kind == "wrong_type":
        rec["provenance"]["hardware"]["cores"] = "two"
        return "provenance.hardware.cores", 'wrong type: expected integer, got string "two"'
    if kind == "bad_enum":
        rec["protocol"]["kind"] = "tournament"
        return "protocol.kind", 'bad value "tournament": expected one of "comparison", "ablation"'
    if kind == "bad_nested_rate":
        del rec["results"]["alpha"]["summary"]["success"]["polish"]["ci95"]
        return "results.alpha.summary.success.polish.ci95", "missing field"
    if kind == "bad_checkpoint":
        rec["provenance"]["checkpoints"]["alpha"] = {"path": "x.pt"}
        return "provenance.checkpoints.alpha.sha256", "missing field"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["missing", "extra", "wrong_type", "bad_enum", "bad_nested_rate", "bad_checkpoint"])
def test_validate_rejects_schema_violations_naming_file_and_field(tmp_path, lb, kind):
    path, rec = added(tmp_path, lb)
    field, msg = _mutate(rec, kind)
    path.write_text(json.dumps(rec))
    assert problems([lb]) == [f"{path}: {field}: {msg}" + ("" if kind != "extra" else " (not in the schema)")]


def test_validate_rejects_a_summary_that_does_not_match_the_rows(tmp_path, lb):
    path, rec = added(tmp_path, lb, fails=1)
    rec["results"]["alpha"]["summary"]["success"]["polish"]["k"] = 4      # schema-valid, but not what the rows say
    rec["results"]["alpha"]["summary"]["average"]["success"]["mean"] = 1.0
    path.write_text(json.dumps(rec))
    got = problems([lb])
    assert f"{path}: results.alpha.summary.success.polish.k: summary does not match the rows: record 4, rows give 3" in got
    assert any(p.startswith(f"{path}: results.alpha.summary.average.success.mean: summary does not match") for p in got)


def test_validate_rejects_tampered_rows(tmp_path, lb):
    path, rec = added(tmp_path, lb)
    gz = lb / "runs" / "r1.rows.jsonl.gz"
    rows = [json.loads(x) for x in gzip.decompress(gz.read_bytes()).splitlines()]
    rows[0]["success"]["polish"] = False
    gz.write_bytes(gzip.compress(LB.rows_text(rows)))
    (got,) = problems([lb])
    assert got.startswith(f"{path}: rows.sha256: rows file {gz} has SHA-256 ") and "tampered" in got
    # tampered rows with the hash updated too: the summary no longer matches
    rec["rows"]["sha256"] = LB.PV.sha256_bytes(LB.rows_text(rows))
    path.write_text(json.dumps(rec))
    got = problems([lb])
    assert any("results.alpha.summary.success.polish.k: summary does not match the rows" in p for p in got)


def test_validate_rejects_duplicated_runs(tmp_path, lb):
    path, rec = added(tmp_path, lb)
    runs = lb / "runs"
    dup = copy.deepcopy(rec)                      # same rows under another id
    dup["run_id"], dup["rows"]["file"] = "r2", "r2.rows.jsonl.gz"
    (runs / "r2.json").write_text(json.dumps(dup))
    shutil.copy(runs / "r1.rows.jsonl.gz", runs / "r2.rows.jsonl.gz")
    assert problems([lb]) == [f"{runs / 'r2.json'}: rows.sha256: duplicated run: the same rows as {path}"]
    (runs / "r2.json").unlink()
    (runs / "r2.rows.jsonl.gz").unlink()
    (runs / "copy.json").write_text(json.dumps(rec))     # same run id in a second file
    got = problems([lb])
    assert f"{runs / 'r1.json'}: run_id: duplicated run: run id 'r1' is also {runs / 'copy.json'}" in got
    assert any(p.startswith(f"{runs / 'copy.json'}: run_id: 'r1' but the file is copy.json") for p in got)


def test_validate_rejects_missing_rows_orphans_and_bad_json(tmp_path, lb):
    path, _ = added(tmp_path, lb)
    runs = lb / "runs"
    (runs / "r1.rows.jsonl.gz").rename(runs / "orphan.rows.jsonl.gz")
    (runs / "broken.json").write_text("{not json")
    got = problems([lb])
    assert any(p.startswith(f"{path}: rows.file: rows file") and "does not exist" in p for p in got)
    assert f"{runs / 'orphan.rows.jsonl.gz'}: -: rows file without a record (remove it, or add its run again)" in got
    assert any(p.startswith(f"{runs / 'broken.json'}: -: not valid JSON") for p in got)


def test_validate_cli_exit_codes(tmp_path, lb):
    path, rec = added(tmp_path, lb)
    assert LB.main(["validate", str(lb)]) == 0
    rec["policy"] = ["x"]
    path.write_text(json.dumps(rec))
    assert LB.main(["validate", str(path)]) == 1


# ----------------------------------------------------------------------------- concurrency
def _cli_add(run: Path, lb: Path, run_id: str, hold: float) -> subprocess.Popen:
    env = dict(os.environ, **{LB.HOLD_ENV: str(hold)})
    return subprocess.Popen([sys.executable, "-m", "srdp_bench.leaderboard", "add", str(run), "--root", str(lb),
                             "--run-id", run_id], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_concurrent_adds_keep_both_runs_and_refuse_a_racing_duplicate(tmp_path, lb):
    (lb / "runs").mkdir(parents=True)
    a, b = make_run(tmp_path / "a", seed0=1), make_run(tmp_path / "b", seed0=50, fails=2)
    # each holds the lock for 1 s: without the lock both would see an empty leaderboard
    procs = [_cli_add(a, lb, "run-a", 1.0), _cli_add(b, lb, "run-b", 1.0), _cli_add(a, lb, "run-a-twin", 1.0)]
    outs = [p.communicate(timeout=120) for p in procs]
    rcs = [p.returncode for p in procs]
    assert rcs[1] == 0, outs[1]
    assert sorted(rcs[::2]) == [0, 2], outs          # exactly one of the two adds of the same rows wins
    loser = outs[0] if rcs[0] else outs[2]
    assert "same rows are already in the leaderboard" in loser[1]
    records = sorted(p.name for p in (lb / "runs").glob("*.json"))
    assert len(records) == 2 and "run-b.json" in records
    assert not [p for p in (lb / "runs").iterdir() if p.name.startswith(".")]     # no temp files left
    assert problems([lb]) == []


def test_refresh_recomputes_summaries_from_the_rows_and_nothing_else(tmp_path, lb):
    path, rec = added(tmp_path, lb, fails=1)
    gz = lb / "runs" / "r1.rows.jsonl.gz"
    rows_before = gz.read_bytes()
    stale = copy.deepcopy(rec)                  # as a record made under older metrics
    s = stale["results"]["alpha"]["summary"]
    s["average"]["success"]["ci95"] = [0.5, 0.9]
    for r in s["success"].values():
        del r["errors"]
    path.write_text(LB.record_json(stale))
    assert problems([lb])
    assert LB.main(["refresh", "--root", str(lb)]) == 0
    assert json.loads(path.read_text()) == rec and gz.read_bytes() == rows_before
    assert problems([lb]) == [] and LB.refresh(lb) == []
    rows = [json.loads(x) for x in gzip.decompress(rows_before).splitlines()]
    rows[0]["wall_s"] = 99.0
    gz.write_bytes(gzip.compress(LB.rows_text(rows)))            # tampered: refresh refuses, writes nothing
    before = path.read_bytes()
    with pytest.raises(LB.LeaderboardError, match="tampered"):
        LB.refresh(lb)
    assert path.read_bytes() == before


def test_a_recorded_command_names_no_ones_machine(tmp_path, lb):
    from srdp_bench import provenance as PV

    home = tmp_path / "home"
    cmd = f"python -m srdp_bench.eval --out {home}/runs/x --checkpoint={PV.REPO_ROOT}/a.pt --seeds 1-3"
    assert PV.shareable_command(cmd, home=home) == "python -m srdp_bench.eval --out ~/runs/x --checkpoint=a.pt --seeds 1-3"
    assert PV.shareable_command("python -m x --out '/srv/a b'", home=home) == "python -m x --out '/srv/a b'"
    run = make_run(tmp_path / "r")
    rec = json.loads(LB.add(run, lb, run_id="r", command=f"python -m srdp_bench.eval --out {Path.home()}/r").read_text())
    assert rec["provenance"]["command"] == "python -m srdp_bench.eval --out ~/r"


# ----------------------------------------------------------------------------- reproduce
def test_reproduce_compares_a_run_with_a_record_episode_by_episode(tmp_path, capsys):
    """``srdp-leaderboard reproduce``: what a benchmarker runs to check a record on their machine."""
    rid = "expert-paper-coating+inner-20261221-dcc073c8"
    rows = [r for r in LB.record_rows(rid) if r["task"] == "coating"][:2]
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text("{}")

    def write(rs):
        (run / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rs))

    slower = [dict(r, wall_s=r["wall_s"] * 3, checkpoint="/elsewhere/x.pt") for r in rows]   # not compared
    write(slower)
    assert LB.main(["reproduce", str(run), "--record", rid]) == 0
    out = capsys.readouterr().out
    assert "2/2 row(s) identical" in out and "46 of the record's episode(s) not in the run" in out
    write([slower[0], dict(slower[1], steps=slower[1]["steps"] + 1)])
    assert LB.main(["reproduce", str(run), "--record", rid]) == 1
    assert f"seed {rows[1]['seed']}: differs in steps" in capsys.readouterr().out
    write([*slower, dict(slower[0], seed=1)])
    assert LB.main(["reproduce", str(run), "--record", rid]) == 1
    assert "seed 1: not in the record" in capsys.readouterr().out
    assert LB.main(["reproduce", str(run), "--record", "nope"]) == 2
    assert "no record 'nope'" in capsys.readouterr().err
    assert LB.main(["reproduce", str(tmp_path / "missing"), "--record", rid]) == 2
    assert "not a run directory" in capsys.readouterr().err
