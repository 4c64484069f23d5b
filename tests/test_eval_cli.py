"""``python -m srdp_bench.eval`` end to end on the real coating env with short episodes.

A test protocol file keeps episodes at 10 control steps; the policies come from ``_eval_fakes``
(``--plugin``). Runs are in-process (``main([...])``) except the ones that need processes: the
kill-and-resume run and ``--workers``.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import _eval_fakes  # noqa: F401  (registers the test policies)
from srdp_bench.eval import main
from srdp_bench.evaluation import rows as R

TESTS = Path(__file__).resolve().parent
PROTO = """
version = "test-protocol-1"
[protocol.paper]
groups = 2
trials = 2
[protocol.paper.task.coating]
max_episode_steps = 10
seeds = [[901, 902], [903, 904]]

[protocol.ablation]
groups = 1
trials = 2
[protocol.ablation.task.coating]
max_episode_steps = 10
workflow = ["auxiliary_stabilisation", "circular_hole_polishing"]
seeds = [[905, 906]]

[protocol.slow]
groups = 1
trials = 6
[protocol.slow.task.coating]
max_episode_steps = 10
seeds = [[911, 912, 913, 914, 915, 916]]
"""


@pytest.fixture(scope="module")
def proto(tmp_path_factory):
    p = tmp_path_factory.mktemp("proto") / "protocol.toml"
    p.write_text(PROTO)
    return p


def ev(proto, *args):
    return main([*args, "--protocol-file", str(proto), "--plugin", "_eval_fakes", "--no-progress"])


@pytest.fixture(scope="module")
def single(proto, tmp_path_factory):
    d = tmp_path_factory.mktemp("single")
    assert ev(proto, "--policy", "test-hold", "--task", "coating", "--out", str(d)) == 0
    return d


def strip(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def summary_wo_timing(d):
    s = json.loads((Path(d) / "summary.json").read_text())
    s.pop("timing")
    return s


def assert_png(path: Path, min_bytes: int = 8000):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    assert len(data) > min_bytes, (path, len(data))
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    assert img.shape[0] > 150 and img.shape[1] > 200
    assert img[..., :3].std() > 0.02          # not a blank canvas


def test_unknown_names_exit_2_and_list_the_valid_ones(proto, tmp_path, capsys, monkeypatch):
    import srdp_bench.diffusion.checkpoint as ck
    out = str(tmp_path / "x")
    monkeypatch.setattr(ck, "checkpoint_dir", lambda: tmp_path / "none")   # as if no checkpoint shipped
    assert main(["--out", out, "--no-progress"]) == 2          # the default policy is srdp
    assert "srdp_coating.pt" in capsys.readouterr().err
    monkeypatch.undo()
    assert main(["--policy", "nope", "--out", out, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "unknown policy 'nope'; valid:" in err and "expert" in err and "test-hold" in err
    assert ev(proto, "--policy", "test-hold", "--task", "nope", "--out", out) == 2
    err = capsys.readouterr().err
    assert "unknown task 'nope'; valid:" in err and "coating" in err and "all" in err
    assert ev(proto, "--policy", "test-hold", "--protocol", "nope", "--out", out) == 2
    assert "unknown protocol 'nope'; valid: ablation, paper, slow" in capsys.readouterr().err
    assert ev(proto, "--compare", "test-hold,nope", "--out", out) == 2
    assert "unknown policy 'nope'" in capsys.readouterr().err
    assert ev(proto, "--policy", "test-hold", "--shard", "2/2", "--out", out) == 2
    assert "--shard" in capsys.readouterr().err
    assert ev(proto, "--ablation", "--out", out) == 2      # the test file's ablation protocol names no policies
    assert "protocol 'ablation'" in (err := capsys.readouterr().err) and "names no policies" in err and "--compare" in err
    assert not (tmp_path / "x" / "episodes.jsonl").exists()


def test_missing_or_corrupt_checkpoint_names_the_file(proto, tmp_path, capsys):
    missing = tmp_path / "nothing.pt"
    assert ev(proto, "--policy", "test-ckpt", "--checkpoint", str(missing), "--out", str(tmp_path / "a")) == 2
    assert str(missing) in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_text("garbage")
    assert ev(proto, "--policy", "test-ckpt", "--checkpoint", str(bad), "--out", str(tmp_path / "a")) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "corrupt" in err


def test_run_writes_rows_summary_tables_and_pngs(single):
    rows = R.read_rows(single / "episodes.jsonl")
    assert [(r["group"], r["trial"], r["seed"]) for r in rows] == [(0, 0, 901), (0, 1, 902), (1, 0, 903), (1, 1, 904)]
    r = rows[0]
    for key in ("success", "transition", "stages", "transitions", "failures", "prompted", "ra_points", "process",
                "wall_s", "steps", "policy", "protocol", "protocol_version", "env_id", "status"):
        assert key in r
    assert r["steps"] == 10 and r["truncated"] and r["protocol_version"] == "test-protocol-1"
    s = json.loads((single / "summary.json").read_text())
    assert {"task", "policy", "stages", "success", "transition"} <= set(s)
    assert s["task"] == "coating" and s["policy"] == "test-hold" and len(s["stages"]) == 5
    rate = s["success"]["auxiliary_stabilisation"]
    assert set(rate) >= {"mean", "std", "n", "ci95"} and rate["n"] == 4 and len(rate["ci95"]) == 2
    assert json.loads((single / "run.json").read_text())["policy"] == "test-hold"
    text = (single / "tables.md").read_text()
    assert "| Task | Method | Metric | Auxiliary stabilisation | Square hole polishing" in text
    assert "Succ. Rate (↑)" in text and "Transition Succ (↑)" in text and "Roughness" in text
    for name in ("failure_types.png", "success_transition.png", "roughness_points.png"):
        assert_png(single / name)


def test_shards_plus_merge_equal_one_run(proto, single, tmp_path, capsys):
    d = tmp_path / "sharded"
    for i in range(2):
        assert ev(proto, "--policy", "test-hold", "--out", str(d), "--shard", f"{i}/2") == 0
    assert "merge" in capsys.readouterr().out
    assert len(R.shard_files(d)) == 2 and not (d / "episodes.jsonl").exists()
    assert main(["merge", "--out", str(d)]) == 0
    assert R.shard_files(d) == []
    assert strip(R.read_rows(d / "episodes.jsonl")) == strip(R.read_rows(single / "episodes.jsonl"))
    assert summary_wo_timing(d) == summary_wo_timing(single)


def test_killed_run_resumes_without_lost_or_repeated_rows(proto, tmp_path):
    d = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
    args = ["--policy", "test-slow", "--protocol", "slow", "--out", str(d), "--protocol-file", str(proto),
            "--plugin", "_eval_fakes", "--no-progress", "--no-plots"]
    proc = subprocess.Popen([sys.executable, "-m", "srdp_bench.eval", *args], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    f = d / "episodes.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and len(R.read_rows(f)) < 2:
        time.sleep(0.05)
    assert proc.poll() is None, f"run ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = R.read_rows(f)
    assert 2 <= len(before) < 6
    # and an append that a crash cut in half
    nxt = [s for s in range(911, 917) if s not in {r["seed"] for r in before}][0]
    with open(f, "a") as fh:
        fh.write(json.dumps({"task": "coating", "group": 0, "trial": nxt - 911, "seed": nxt, "status": "ok"})[:30])
    assert main([*args, "--resume"]) == 0
    after = R.read_rows(f)
    assert [R.row_key(r) for r in after] == [("coating", 0, t, 911 + t) for t in range(6)]   # none lost or repeated
    assert after[:len(before)] == before                                 # finished rows were not re-run
    assert json.loads((d / "summary.json").read_text())["episodes"] == 6


def test_workers_equal_one_run(proto, single, tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
    d = tmp_path / "workers"
    assert ev(proto, "--policy", "test-hold", "--out", str(d), "--workers", "2", "--no-plots") == 0
    assert R.shard_files(d) == []
    assert strip(R.read_rows(d / "episodes.jsonl")) == strip(R.read_rows(single / "episodes.jsonl"))
    assert summary_wo_timing(d) == summary_wo_timing(single)


def test_raising_policy_gives_error_rows_and_the_run_goes_on(proto, tmp_path):
    d = tmp_path / "raise"
    assert ev(proto, "--policy", "test-raise", "--out", str(d), "--no-plots") == 0
    rows = R.read_rows(d / "episodes.jsonl")
    assert [r["status"] for r in rows] == ["error", "ok", "error", "ok"]      # odd seeds raise at step 3
    e = rows[0]["error"]
    assert e["where"] == "policy.act" and e["step"] == 2 and "deliberate failure" in e["message"]
    assert any("_eval_fakes.py" in line for line in e["traceback"])
    s = json.loads((d / "summary.json").read_text())
    assert s["ok"] == 2 and len(s["errors"]) == 2 and s["success"]["auxiliary_stabilisation"]["n"] == 4
    assert s["success"]["auxiliary_stabilisation"]["errors"] == 2
    assert "Error rows" in (d / "tables.md").read_text()


def test_corrupt_results_and_mismatched_resume_exit_2(proto, single, tmp_path, capsys):
    d = tmp_path / "corrupt"
    shutil.copytree(single, d)
    lines = (d / "episodes.jsonl").read_text().splitlines(keepends=True)
    lines[1] = lines[1][:40] + "\n"
    (d / "episodes.jsonl").write_text("".join(lines))
    assert ev(proto, "--policy", "test-hold", "--out", str(d), "--resume") == 2
    assert f"{d / 'episodes.jsonl'}:2: corrupt" in capsys.readouterr().err
    assert main(["merge", "--out", str(d)]) == 2
    assert "episodes.jsonl:2" in capsys.readouterr().err
    d2 = tmp_path / "other"
    shutil.copytree(single, d2)
    assert ev(proto, "--policy", "test-hold2", "--out", str(d2), "--resume") == 2
    assert "refusing to resume" in capsys.readouterr().err
    # a fresh run in the same folder is refused; --overwrite moves the earlier run aside, whole
    before = (d2 / "episodes.jsonl").read_bytes()
    assert ev(proto, "--policy", "test-hold2", "--out", str(d2), "--quick", "--no-plots") == 2
    assert "--resume" in capsys.readouterr().err and (d2 / "episodes.jsonl").read_bytes() == before
    assert ev(proto, "--policy", "test-hold2", "--out", str(d2), "--quick", "--no-plots", "--overwrite") == 0
    (old,) = (d2 / "previous").iterdir()
    assert (old / "episodes.jsonl").read_bytes() == before and (old / "run.json").is_file()
    assert len(R.read_rows(d2 / "episodes.jsonl")) == 2


def test_compare_and_ablation(proto, tmp_path):
    d = tmp_path / "cmp"
    assert ev(proto, "--compare", "test-hold,test-hold2", "--out", str(d), "--quick") == 0
    for p in ("test-hold", "test-hold2"):
        assert len(R.read_rows(d / p / "episodes.jsonl")) == 2 and (d / p / "summary.json").exists()
    text = (d / "tables.md").read_text()
    assert "| coating | test-hold | Succ. Rate (↑)" in text and "|  | test-hold2 | Succ. Rate (↑)" in text
    cmp = json.loads((d / "compare.json").read_text())
    assert set(cmp["tasks"]["coating"]) == {"test-hold", "test-hold2"}
    for name in ("failure_types.png", "success_transition_coating.png", "roughness_points_coating.png"):
        assert_png(d / name)
    first = R.read_rows(d / "test-hold" / "episodes.jsonl")
    assert ev(proto, "--compare", "test-hold,test-hold2", "--out", str(d), "--quick", "--no-plots") == 0  # reads only
    assert R.read_rows(d / "test-hold" / "episodes.jsonl") == first
    # the comparison's wall-clock: one entry for the invocation that ran the 4 episodes, none for the
    # one that only read them; a fresh start (--overwrite) sets the log aside with the earlier run
    from srdp_bench.evaluation.wall_clock import measured_total, read_invocations

    (log,) = read_invocations(d)
    assert log["episodes"] == 4 and log["policies"] == ["test-hold", "test-hold2"] and log["elapsed_s"] > 0
    assert measured_total(d)["episodes"] == 4
    assert ev(proto, "--compare", "test-hold,test-hold2", "--out", str(d), "--quick", "--no-plots", "--overwrite") == 0
    assert len(read_invocations(d)) == 1 and list((d / "previous").glob("*/wall_clock.json"))

    a = tmp_path / "abl"
    assert ev(proto, "--ablation", "--compare", "test-hold,test-hold2", "--out", str(a), "--no-plots") == 0
    rows = R.read_rows(a / "test-hold" / "episodes.jsonl")
    assert [r["seed"] for r in rows] == [905, 906]
    assert rows[0]["workflow"] == ["auxiliary_stabilisation", "circular_hole_polishing"]
    text = (a / "tables.md").read_text()
    assert "Ablation summary" in text and "| test-hold2 | 0/2 | 0/2 |" in text


def test_chamfer_and_compare_plots_from_rows(tmp_path):
    from srdp_bench.evaluation.metrics import summarize
    from srdp_bench.evaluation.plots import chamfer_png, write_compare_plots, write_run_plots

    def row(t, seed, widths, fails):
        return {"task": "inner", "policy": "p", "group": 0, "trial": t, "seed": seed, "status": "ok",
                "workflow": ["a", "b"], "success": {"a": True, "b": not fails}, "transition": {"b": True},
                "failures": fails, "chamfer": {"stage": "b", "spec": {"width_band": [0.4, 0.62]},
                                               "width_mm": widths}}
    rows = [row(i, i, [0.45 + 0.01 * ((i * 7 + k) % 9) for k in range(10)],
                [{"kind": "stage", "stage": "b", "category": "CSF", "flags": []}] if i % 3 == 0 else [])
            for i in range(6)]
    s = summarize(rows)
    p = chamfer_png([("p", s, rows)], tmp_path / "chamfer.png")
    assert_png(p)
    paths = write_compare_plots({"inner": {"p": s, "q": s}}, {"inner": {"p": rows, "q": rows}}, ["p", "q"], tmp_path)
    assert {x.name for x in paths} == {"failure_types.png", "success_transition_inner.png", "chamfer_widths_inner.png"}
    for x in paths:
        assert_png(x)
    # monitored process steps add the violation-rate figure, to the run's plots and the comparison's
    for i, r in enumerate(rows):
        r["process"] = {"b": {"steps": 100, "checked": ["force_band", "feed_rate"], "commanded": {}, "achieved": {},
                              "violations": {"force_band": i, "feed_rate": 1, "any": i + 1}}}
    s = summarize(rows)
    assert s["violations"]["all"]["rates"]["force_band"]["k"] == 15
    paths = write_compare_plots({"inner": {"p": s}}, {"inner": {"p": rows}}, ["p"], tmp_path / "v")
    assert "violation_rates_inner.png" in {x.name for x in paths}
    assert "violation_rates.png" in {x.name for x in write_run_plots(s, rows, tmp_path / "run")}
    assert_png(tmp_path / "v" / "violation_rates_inner.png")


def test_a_run_of_a_shipped_default_checkpoint_records_which_file_it_loaded(proto, tmp_path, monkeypatch, capsys):
    from srdp_bench.provenance import sha256_file

    shipped = tmp_path / "test-shipped_coating.pt"
    shipped.write_text("weights v1")
    monkeypatch.setenv("SRDP_TEST_SHIPPED", str(shipped))
    d = tmp_path / "run"
    assert ev(proto, "--policy", "test-shipped", "--task", "coating", "--seeds", "901", "--out", str(d)) == 0
    man = json.loads((d / "run.json").read_text())
    assert man["checkpoint"] is None                      # what was asked: the default
    assert man["checkpoint_sha256"] == sha256_file(shipped) == man["provenance"]["checkpoint"]["sha256"]
    # the default file changed under a run that is not finished: resuming it is refused, naming the hash
    shipped.write_text("weights v2")
    assert ev(proto, "--policy", "test-shipped", "--task", "coating", "--seeds", "901,902", "--out", str(d),
              "--resume") == 2
    assert "checkpoint_sha256" in capsys.readouterr().err
    assert len(R.read_rows(d / "episodes.jsonl")) == 1

