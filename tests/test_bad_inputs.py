"""Bad input and faults across env, eval, train, demos and leaderboard (issue 21).

Each case asserts a one-line message naming the flag or file and the cause, the exit status, and
that no existing row or record was lost or changed. Eval runs use the real coating env with
10-step episodes (a test protocol) and the policies of ``_eval_fakes`` plus a few defined here.
"""

from __future__ import annotations

import gzip
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
import torch

import _eval_fakes  # noqa: F401  (registers the test policies)
from _eval_fakes import HoldPolicy
from srdp_bench import leaderboard as LB
from srdp_bench.dataset import write_synthetic_demos
from srdp_bench.eval import main as eval_main
from srdp_bench.evaluation import rows as R
from srdp_bench.policies import register_policy
from srdp_bench.train import main as train_main
from test_eval_cli import PROTO   # the tests' protocol file: paper = 2 x 2 coating episodes of 10 steps
from test_leaderboard import make_run

ATTEMPTS: dict[int, int] = {}


class _Flaky(HoldPolicy):
    """Raises on the first attempt at seed 901 only (a transient fault that a retry clears)."""

    def reset(self, seed=None):
        super().reset(seed)
        ATTEMPTS[seed] = ATTEMPTS.get(seed, 0) + 1

    def act(self, obs):
        if self.seed == 901 and ATTEMPTS[901] == 1:
            raise RuntimeError("transient fault")
        return super().act(obs)


class _Exits(HoldPolicy):
    def act(self, obs):
        sys.exit("plugin gave up")


class _CtrlC(HoldPolicy):
    def act(self, obs):
        if self.seed == 902:
            raise KeyboardInterrupt
        return super().act(obs)


register_policy("bad-flaky")(lambda env, task, ckpt: _Flaky(env))
register_policy("bad-exit")(lambda env, task, ckpt: _Exits(env))
register_policy("bad-ctrl-c")(lambda env, task, ckpt: _CtrlC(env))


# ----------------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def proto(tmp_path_factory):
    p = tmp_path_factory.mktemp("proto") / "protocol.toml"
    p.write_text(PROTO)
    return p


def ev(proto, *args):
    return eval_main([*args, "--protocol-file", str(proto), "--no-progress", "--no-plots"])


@pytest.fixture(scope="module")
def quick_run(proto, tmp_path_factory):
    """A finished --quick run (2 rows) to copy from."""
    d = tmp_path_factory.mktemp("quick") / "run"
    assert ev(proto, "--policy", "test-hold", "--quick", "--out", str(d)) == 0
    return d


def snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` and its bytes (what "nothing lost or changed" compares)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(Path(root).rglob("*")) if p.is_file()}


def one_line_error(capsys, *needles) -> str:
    err = capsys.readouterr().err.strip()
    lines = [x for x in err.splitlines() if x.startswith("error:") or x.startswith("srdp_bench.train:")]
    assert len(lines) == 1, err
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture
def read_only_dir(tmp_path):
    """A folder nobody can write in, root included (chattr +i), or a chmod 555 one for other users."""
    d = tmp_path / "ro"
    d.mkdir()
    if os.geteuid() == 0:
        if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", str(d)]).returncode:
            pytest.skip("running as root without chattr: cannot make a read-only folder")
    else:
        d.chmod(0o555)
    yield d
    if os.geteuid() == 0:
        subprocess.run(["chattr", "-i", str(d)])
    d.chmod(0o755)


# ----------------------------------------------------------------------------- env
def test_env_refuses_an_action_batch_of_the_wrong_size():
    """Issue 21 (7): a (2, 18) action on a one-env env was an unclear broadcast RuntimeError."""
    from srdp_bench.evaluation.runner import make_task_env

    env = make_task_env("coating", max_episode_steps=5)
    try:
        env.reset(seed=1)
        with pytest.raises(ValueError, match=r"\(1, 18\).*got \(2, 18\)"):
            env.step(torch.zeros(2, 18))
        env.step(torch.zeros(18))                     # the one-env forms still work
        env.step(torch.zeros(1, 18))
    finally:
        env.close()


# ----------------------------------------------------------------------------- eval: flags and --out
@pytest.mark.parametrize("seeds", ["", "  ", " , "])
def test_empty_or_blank_seeds_are_an_error(proto, tmp_path, capsys, seeds):
    """Issue 21 (3): --seeds "" was ignored and the whole protocol ran."""
    assert ev(proto, "--policy", "test-hold", "--seeds", seeds, "--out", str(tmp_path / "o")) == 2
    one_line_error(capsys, "--seeds", "empty")
    assert not (tmp_path / "o").exists()


def test_out_that_is_a_file_or_lies_under_one(proto, tmp_path, capsys):
    f = tmp_path / "results.txt"
    f.write_text("keep me\n")
    assert ev(proto, "--policy", "test-hold", "--out", str(f)) == 2
    one_line_error(capsys, f"--out {f}", "is a file")
    assert ev(proto, "--policy", "test-hold", "--out", str(f / "sub")) == 2
    one_line_error(capsys, "--out", f"lies under {f}", "a file")
    assert f.read_text() == "keep me\n"


def test_read_only_out(proto, read_only_dir, capsys):
    for out in (read_only_dir, read_only_dir / "sub"):
        assert ev(proto, "--policy", "test-hold", "--out", str(out)) == 2
        one_line_error(capsys, "--out", "cannot write in", str(read_only_dir))
    assert list(read_only_dir.iterdir()) == []


def test_checkpoint_that_is_a_directory_or_missing(proto, tmp_path, capsys):
    """Issue 21 (7): a directory given to --checkpoint was reported as "does not exist"."""
    (tmp_path / "ckpts").mkdir()
    assert ev(proto, "--policy", "test-ckpt", "--checkpoint", str(tmp_path / "ckpts"), "--out", str(tmp_path / "o")) == 2
    one_line_error(capsys, f"--checkpoint {tmp_path / 'ckpts'}", "is a directory")
    assert ev(proto, "--policy", "test-ckpt", "--checkpoint", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "o")) == 2
    one_line_error(capsys, f"--checkpoint {tmp_path / 'nope.pt'}", "no such file")


@pytest.mark.parametrize("flags,needle", [(["--overwrite", "--resume"], "--overwrite and --resume"),
                                          (["--overwrite", "--shard", "0/2"], "--overwrite"),
                                          (["--retry-errors", "-1"], "--retry-errors")])
def test_contradictory_or_bad_flags(proto, quick_run, tmp_path, capsys, flags, needle):
    d = tmp_path / "run"
    shutil.copytree(quick_run, d)
    before = snapshot(d)
    assert ev(proto, "--policy", "test-hold", "--quick", "--out", str(d), *flags) == 2
    one_line_error(capsys, needle)
    assert snapshot(d) == before


def test_plugin_that_calls_sys_exit_at_import(proto, tmp_path, capsys, monkeypatch):
    (tmp_path / "quitter.py").write_text("import sys\nsys.exit('no thanks')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert ev(proto, "--plugin", "quitter", "--policy", "test-hold", "--out", str(tmp_path / "o")) == 2
    one_line_error(capsys, "--plugin 'quitter'", "SystemExit", "no thanks")


# ----------------------------------------------------------------------------- eval: runs that would lose or mix rows
def test_second_fresh_run_refuses_and_overwrite_keeps_every_earlier_run(proto, quick_run, tmp_path, capsys):
    """Issue 21 (2): a second fresh run into the same --out deleted the first run's rows."""
    d = tmp_path / "run"
    shutil.copytree(quick_run, d)
    first = snapshot(d)
    assert ev(proto, "--policy", "test-hold", "--quick", "--out", str(d)) == 2
    one_line_error(capsys, f"--out {d}", "earlier run", "--resume", "--overwrite")
    assert snapshot(d) == first
    assert ev(proto, "--policy", "test-hold", "--quick", "--out", str(d), "--overwrite") == 0
    second = {k: v for k, v in snapshot(d).items() if not k.startswith("previous/")}
    assert ev(proto, "--policy", "test-hold", "--quick", "--out", str(d), "--overwrite") == 0
    gens = sorted((d / "previous").iterdir())
    assert len(gens) == 2
    assert snapshot(gens[0]) == first and snapshot(gens[1]) == second       # both generations, byte for byte
    assert len(R.read_rows(d / "episodes.jsonl")) == 2


def test_resume_refuses_another_seed_plan_and_lists_what_differs(proto, tmp_path, capsys):
    """Issue 21 (4): --seeds 5001-5004, then --quick --resume, mixed both plans in one summary."""
    d = tmp_path / "run"
    assert ev(proto, "--policy", "test-hold", "--seeds", "5001-5004", "--out", str(d)) == 0
    before = snapshot(d)
    assert ev(proto, "--policy", "test-hold", "--quick", "--resume", "--out", str(d)) == 2
    one_line_error(capsys, f"refusing to resume {d}", "seed plan", "5001", "901")
    assert ev(proto, "--policy", "test-hold", "--seeds", "5001-5004", "--resume", "--no-prompting",
              "--out", str(d)) == 2
    one_line_error(capsys, "prompting: True there, False now")
    assert snapshot(d) == before
    # a plan that only grows is a continuation: the earlier rows stay, the new seeds run
    assert ev(proto, "--policy", "test-hold", "--seeds", "5001-5006", "--resume", "--out", str(d)) == 0
    rows = R.read_rows(d / "episodes.jsonl")
    assert [r["seed"] for r in rows] == list(range(5001, 5007))
    assert json.loads((d / "run.json").read_text())["plan"][-1] == [2, 1, 5006]


def test_resume_refuses_rows_of_another_plan_in_an_old_run_dir(proto, quick_run, tmp_path, capsys):
    """A run.json written before the plan was recorded: the rows themselves are checked."""
    d = tmp_path / "run"
    shutil.copytree(quick_run, d)
    man = json.loads((d / "run.json").read_text())
    for k in ("plan", "task_version", "checkpoint_sha256"):
        man.pop(k)
    (d / "run.json").write_text(json.dumps(man))
    before = snapshot(d)
    assert ev(proto, "--policy", "test-hold", "--seeds", "7001,7002", "--resume", "--out", str(d)) == 2
    one_line_error(capsys, "seed plan", "901, 902")
    assert snapshot(d) == before


def test_corrupt_rows_file_on_resume(proto, quick_run, tmp_path, capsys):
    d = tmp_path / "run"
    shutil.copytree(quick_run, d)
    f = d / "episodes.jsonl"
    f.write_bytes(b"{not json}\n" + f.read_bytes())
    before = snapshot(d)
    assert ev(proto, "--policy", "test-hold", "--quick", "--resume", "--out", str(d)) == 2
    one_line_error(capsys, f"{f}:1", "corrupt")
    assert snapshot(d) == before


def test_resume_retries_error_rows_and_keeps_the_earlier_error(proto, tmp_path, capsys):
    """Issue 21 (1): --resume never retried an error row."""
    ATTEMPTS.clear()
    d = tmp_path / "run"
    assert ev(proto, "--policy", "bad-flaky", "--quick", "--out", str(d)) == 0
    assert [r["status"] for r in R.read_rows(d / "episodes.jsonl")] == ["error", "ok"]
    s = json.loads((d / "summary.json").read_text())
    assert s["success"]["auxiliary_stabilisation"]["errors"] == 1 and s["success"]["auxiliary_stabilisation"]["n"] == 2
    assert ev(proto, "--policy", "bad-flaky", "--quick", "--resume", "--retry-errors", "0", "--out", str(d)) == 0
    assert len(R.read_rows(d / "episodes.jsonl")) == 2 and ATTEMPTS[901] == 1
    assert ev(proto, "--policy", "bad-flaky", "--quick", "--resume", "--out", str(d)) == 0
    rows = R.read_rows(d / "episodes.jsonl")
    assert [r["status"] for r in rows] == ["ok", "ok"] and ATTEMPTS == {901: 2, 902: 1}
    assert rows[0]["earlier_errors"][0]["message"] == "transient fault"      # the error is not lost
    s = json.loads((d / "summary.json").read_text())
    assert s["errors"] == [] and s["retried"] == 1


def test_sys_exit_in_a_policy_becomes_an_error_row(proto, tmp_path):
    """Issue 21 (7): a plugin's sys.exit ended the eval with no row and no message."""
    d = tmp_path / "run"
    assert ev(proto, "--policy", "bad-exit", "--quick", "--out", str(d)) == 0
    rows = R.read_rows(d / "episodes.jsonl")
    assert [r["status"] for r in rows] == ["error", "error"]
    assert rows[0]["error"]["type"] == "SystemExit" and "plugin gave up" in rows[0]["error"]["message"]
    assert "SystemExit: plugin gave up" in (d / "tables.md").read_text()


def test_ctrl_c_stops_cleanly_with_the_rows_written_so_far(proto, tmp_path, capsys):
    d = tmp_path / "run"
    assert ev(proto, "--policy", "bad-ctrl-c", "--quick", "--out", str(d)) == 130
    assert "interrupted" in capsys.readouterr().err
    assert [r["seed"] for r in R.read_rows(d / "episodes.jsonl")] == [901]
    assert ev(proto, "--policy", "test-hold", "--quick", "--resume", "--out", str(d)) == 2   # another policy
    assert ev(proto, "--policy", "bad-ctrl-c", "--quick", "--resume", "--out", str(d)) == 130
    assert [r["seed"] for r in R.read_rows(d / "episodes.jsonl")] == [901]


# ----------------------------------------------------------------------------- train and demos
TINY = ["--model.down-dims", "16", "32", "--model.n-groups", "4", "--model.step-embed-dim", "16", "--batch-size", "8",
        "--warmup-steps", "2", "--num-threads", "1", "--no-progress", "--steps", "2", "--position-targets", "world"]


def train(demos, out, task="coating"):
    return train_main(["--policy", "dp", "--task", task, "--demos", *map(str, demos), "--out", str(out), *TINY])


@pytest.fixture
def good_demos(tmp_path):
    return write_synthetic_demos(tmp_path / "demos" / "coating_expert.h5", lengths=(20,), obs_dim=6, action_dim=18)


def _broken_files(tmp_path, good: Path) -> dict[str, Path]:
    d = tmp_path / "broken"
    d.mkdir()
    data = good.read_bytes()
    (d / "empty.h5").write_bytes(b"")
    (d / "truncated.h5").write_bytes(data[: len(data) // 3])
    (d / "text.h5").write_text("obs,actions\n1,2\n")
    return {p.stem: p for p in d.iterdir()}


@pytest.mark.parametrize("kind", ["empty", "truncated", "text"])
def test_train_refuses_demo_files_that_are_not_hdf5(tmp_path, good_demos, capsys, kind):
    """Issue 21 (7): a truncated, empty or non-HDF5 demo file was an h5py OSError traceback."""
    bad = _broken_files(tmp_path, good_demos)[kind]
    before = bad.read_bytes()
    assert train([bad], tmp_path / "out") == 2
    one_line_error(capsys, str(bad), "not a readable HDF5 file")
    assert bad.read_bytes() == before and not (tmp_path / "out").exists()


def test_train_refuses_a_directory_or_a_missing_demo_file(tmp_path, capsys):
    """Issue 21 (7): a directory given to --demos was reported as "does not exist"."""
    assert train([tmp_path], tmp_path / "out") == 2
    one_line_error(capsys, str(tmp_path), "is a directory")
    assert train([tmp_path / "nope.h5"], tmp_path / "out") == 2
    one_line_error(capsys, str(tmp_path / "nope.h5"), "does not exist")


def test_train_refuses_demos_of_another_task_without_their_sidecar(tmp_path, capsys):
    """Issue 21 (5): inner demos without their JSON became a checkpoint stamped for the coating task."""
    inner = write_synthetic_demos(tmp_path / "inner_expert.h5", lengths=(20,), obs_dim=6, action_dim=18,
                                  env_id="srdp_bench.tasks:InnerCavityFinishing-v1")
    inner.with_suffix(".json").unlink()
    assert train([inner], tmp_path / "out") == 2
    one_line_error(capsys, str(inner), "InnerCavityFinishing-v1", "--task coating")
    assert not (tmp_path / "out" / "final.pt").exists()


def test_train_refuses_a_demo_file_whose_task_it_cannot_establish(tmp_path, good_demos, capsys):
    with h5py.File(good_demos, "a") as f:
        del f.attrs["env_id"]
    good_demos.with_suffix(".json").unlink()
    assert train([good_demos], tmp_path / "out") == 2
    one_line_error(capsys, str(good_demos), "cannot establish its task")


def test_train_refuses_an_h5_and_sidecar_that_disagree(tmp_path, good_demos, capsys):
    meta = json.loads(good_demos.with_suffix(".json").read_text())
    meta["env_info"]["env_id"] = "srdp_bench.tasks:InnerCavityFinishing-v1"
    good_demos.with_suffix(".json").write_text(json.dumps(meta))
    assert train([good_demos], tmp_path / "out") == 2
    one_line_error(capsys, str(good_demos), "CoatingPolishing-v1", "InnerCavityFinishing-v1")


def test_train_refuses_a_second_file_of_another_task(tmp_path, good_demos, capsys):
    inner = write_synthetic_demos(tmp_path / "i.h5", lengths=(20,), obs_dim=6, action_dim=18,
                                  env_id="srdp_bench.tasks:InnerCavityFinishing-v1")
    assert train([good_demos, inner], tmp_path / "out") == 2
    one_line_error(capsys, str(inner), "InnerCavityFinishing-v1")


def test_train_out_that_is_a_file(tmp_path, good_demos, capsys):
    f = tmp_path / "out.txt"
    f.write_text("keep\n")
    assert train([good_demos], f) == 2
    one_line_error(capsys, f"--out {f}", "is a file")
    assert f.read_text() == "keep\n"


def test_train_and_demos_into_a_read_only_folder(good_demos, read_only_dir, capsys):
    from srdp_bench.demos import DemoConfig
    from srdp_bench.demos import main as demos_main

    assert train([good_demos], read_only_dir / "run") == 2
    one_line_error(capsys, f"--out {read_only_dir / 'run'}", f"cannot write in {read_only_dir}")
    assert demos_main(DemoConfig(task="coating", n=1, out=read_only_dir)) == 2
    one_line_error(capsys, f"--out {read_only_dir}", "cannot write in")
    assert list(read_only_dir.iterdir()) == []


def test_demos_name_their_env_inside_the_h5(tmp_path):
    """The demos CLI writes env_id and task_version as root attributes of the .h5."""
    import numpy as np

    from srdp_bench.demos import _add_labels

    h5, js = tmp_path / "d.h5", tmp_path / "d.json"
    with h5py.File(h5, "w") as f:
        f.create_group("traj_0").create_dataset("actions", data=np.zeros((2, 18), np.float32))
    js.write_text(json.dumps({"env_info": {"env_id": "CoatingPolishing-v1"}, "episodes": [{"episode_id": 0}]}))
    saved = [dict(stage=np.zeros(3, np.int64), activity=np.zeros((3, 5), bool), process=np.zeros((3, 5), np.float32),
                  stage_success={}, success=True)]
    _add_labels(h5, js, saved, ["a"], "coating-9")
    with h5py.File(h5) as f:
        assert f.attrs["env_id"] == "srdp_bench.tasks:CoatingPolishing-v1" and f.attrs["task_version"] == "coating-9"


def test_demos_cli_out_that_is_a_file(tmp_path):
    f = tmp_path / "demos.txt"
    f.write_text("keep\n")
    r = subprocess.run([sys.executable, "-m", "srdp_bench.demos", "--task", "coating", "--n", "1", "--out", str(f)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert r.stderr.strip().splitlines()[-1] == f"error: --out {f}: is a file, not a folder"
    assert f.read_text() == "keep\n"


# ----------------------------------------------------------------------------- leaderboard
def _rows(run: Path) -> list[dict]:
    return R.read_rows(run / "episodes.jsonl")


def _write_rows(run: Path, rows: list[dict]) -> None:
    (run / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def _lb_error(capsys, *needles):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    for n in needles:
        assert str(n) in err[0], (n, err[0])


def test_error_rows_are_marked_and_rank_below_a_complete_run(tmp_path):
    """Issue 21 (1): an error row plus one success read 1.00 and ranked first, above the full expert run."""
    lb = tmp_path / "lb"
    LB.add(make_run(tmp_path / "full", policy="expert", fails=1), lb, run_id="full")
    crashy = make_run(tmp_path / "crashy", policy="crashy", groups=1, seed0=100)
    rows = _rows(crashy)
    rows[1].update(status="error", success={}, transition={}, failures=[],
                   error={"where": "policy.act", "type": "RuntimeError", "message": "boom"})
    _write_rows(crashy, rows)
    rec = json.loads(LB.add(crashy, lb, run_id="crashy", allow_incomplete=True).read_text())
    s = rec["results"]["alpha"]["summary"]
    assert s["errors"] == 1 and s["average"]["success"]["mean"] == pytest.approx(0.5)
    assert s["average"]["success"]["errors"] == 1
    text = LB.render_markdown(LB.load_records(lb))
    comp = text.split("### Comparison")[1]
    assert comp.index("| 1 | expert |") < comp.index("| 2 | crashy |")
    assert "(1 errors §)" in comp and "(1 err)" in comp and "§ Some episodes ended in an error" in text
    assert LB.validate([lb])[0] == []


def test_a_re_measurement_is_refused_unless_it_supersedes(tmp_path, capsys):
    """Issue 21 (6): a re-measurement differing only in wall time was a second record, ranked twice."""
    lb = tmp_path / "lb"
    LB.add(make_run(tmp_path / "a"), lb, run_id="first")
    before = snapshot(lb)
    again = make_run(tmp_path / "b")
    _write_rows(again, [dict(r, wall_s=r["wall_s"] + 7.0) for r in _rows(again)])
    assert LB.main(["add", str(again), "--root", str(lb), "--run-id", "second"]) == 2
    _lb_error(capsys, str(again), "run 'first'", "same policy, checkpoint", "--supersedes first")
    assert snapshot(lb) == before
    assert LB.main(["add", str(again), "--root", str(lb), "--run-id", "second", "--supersedes", "nope"]) == 2
    _lb_error(capsys, "--supersedes nope", "no record")
    assert snapshot(lb) == before
    assert LB.main(["add", str(again), "--root", str(lb), "--run-id", "second", "--supersedes", "first"]) == 0
    assert {k: v for k, v in snapshot(lb).items() if k in before} == before            # the first record stays
    assert LB.validate([lb])[0] == []
    text = LB.render_markdown(LB.load_records(lb))
    tables = text.split("## Runs")[0]
    assert "[second](runs/second.json)" in tables and "runs/first.json" not in tables
    assert "first (superseded by second)" in text


def test_validate_reports_two_records_of_one_identity(tmp_path):
    lb = tmp_path / "lb"
    LB.add(make_run(tmp_path / "a"), lb, run_id="first")
    again = make_run(tmp_path / "b")
    _write_rows(again, [dict(r, wall_s=9.0) for r in _rows(again)])
    rec, text = LB.build_record(again, run_id="second")               # written by hand, bypassing add
    (lb / "runs" / "second.rows.jsonl.gz").write_bytes(gzip.compress(text))
    (lb / "runs" / "second.json").write_text(LB.record_json(rec))
    probs = [str(p) for p in LB.validate([lb])[0]]
    assert len(probs) == 1 and "second.json: -: duplicated run: the same policy, checkpoint" in probs[0]
    assert LB.main(["validate", str(lb)]) == 1


@pytest.mark.parametrize("fault", ["corrupt_rows", "bad_run_json", "not_a_run", "unmerged_shard"])
def test_add_refuses_a_broken_run_dir(tmp_path, capsys, fault):
    lb = tmp_path / "lb"
    LB.add(make_run(tmp_path / "kept", seed0=500), lb, run_id="kept")
    before = snapshot(lb)
    run = make_run(tmp_path / "r")
    needle = {"corrupt_rows": f"{run / 'episodes.jsonl'}:2", "bad_run_json": f"{run / 'run.json'}: not valid JSON",
              "not_a_run": "not a run directory", "unmerged_shard": "unmerged shard files"}[fault]
    if fault == "corrupt_rows":
        lines = (run / "episodes.jsonl").read_text().splitlines(keepends=True)
        (run / "episodes.jsonl").write_text(lines[0] + lines[1][:20] + "\n" + "".join(lines[2:]))
    elif fault == "bad_run_json":
        (run / "run.json").write_text("{")
    elif fault == "not_a_run":
        run = tmp_path / "empty"
        run.mkdir()
    else:
        (run / "episodes.shard-0-of-2.jsonl").write_text("")
    assert LB.main(["add", str(run), "--root", str(lb)]) == 2
    _lb_error(capsys, needle)
    assert snapshot(lb) == before
