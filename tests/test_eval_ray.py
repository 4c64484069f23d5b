"""``python -m srdp_bench.eval --executor ray`` (:mod:`srdp_bench.evaluation.ray_executor`).

The tests that need Ray start one local cluster for the module (``ray.init(num_cpus=2)``, with
``tests/`` on the workers' PYTHONPATH for the ``_eval_fakes`` plugin) and shut it down after it;
they skip where Ray is not installed. The flag checks and the missing-Ray message need no cluster.
"""

import json
import os
import sys
from collections import Counter
from pathlib import Path

import pytest

import _eval_fakes
from srdp_bench.eval import main
from srdp_bench.evaluation import rows as R
from srdp_bench.evaluation.ray_executor import LOST_WHERE, EpisodeActor

TESTS = Path(__file__).resolve().parent
PROTO = """
version = "test-protocol-ray-1"
[protocol.paper]
groups = 1
trials = 3
[protocol.paper.task.coating]
max_episode_steps = 40
seeds = [[931, 932, 933]]

[protocol.kill]
groups = 2
trials = 2
[protocol.kill.task.coating]
max_episode_steps = 10
seeds = [[941, 942], [943, 944]]
"""


@pytest.fixture(scope="module")
def proto(tmp_path_factory):
    p = tmp_path_factory.mktemp("proto") / "protocol.toml"
    p.write_text(PROTO)
    return p


@pytest.fixture(scope="module")
def die_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("die")


@pytest.fixture(scope="module")
def ray_cluster(die_dir):
    ray = pytest.importorskip("ray")
    path = os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH", "")) if p)
    ray.init(num_cpus=2, include_dashboard=False,
             runtime_env={"env_vars": {"PYTHONPATH": path, _eval_fakes.DIE_DIR_VAR: str(die_dir)}})
    try:
        yield ray
    finally:
        ray.shutdown()


def ev(proto, *args):
    return main([*args, "--protocol-file", str(proto), "--plugin", "_eval_fakes", "--no-progress", "--no-plots"])


def strip(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def summary_wo_timing(d):
    s = json.loads((Path(d) / "summary.json").read_text())
    s.pop("timing")
    return s


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    return err


def test_a_cluster_that_cannot_be_joined_exits_2_with_one_line(proto, tmp_path, capsys, monkeypatch):
    ray = pytest.importorskip("ray")

    def refuse(**kw):
        raise ConnectionError("Could not find any running Ray instance.")

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", refuse)
    assert ev(proto, "--policy", "expert", "--out", str(tmp_path / "x"), "--executor", "ray", "--ray-address", "auto") == 2
    assert "--ray-address auto: cannot join the Ray cluster: Could not find" in one_line_error(capsys)
    assert not (tmp_path / "x" / R.ROWS_FILE).exists()


def test_ray_rows_equal_one_local_process(proto, ray_cluster, tmp_path):
    local, dist = tmp_path / "local", tmp_path / "ray"
    assert ev(proto, "--policy", "expert", "--out", str(local)) == 0
    assert ev(proto, "--policy", "expert", "--out", str(dist), "--executor", "ray", "--workers", "2") == 0
    rows = R.read_rows(dist / R.ROWS_FILE)
    assert [r["seed"] for r in rows] == [931, 932, 933] and all(r["status"] == "ok" for r in rows)
    assert strip(rows) == strip(R.read_rows(local / R.ROWS_FILE))
    assert summary_wo_timing(dist) == summary_wo_timing(local)
    assert json.loads((dist / "run.json").read_text())["plan"] == [[0, t, 931 + t] for t in range(3)]
    # the run directory is an ordinary one: a local --resume finds nothing to do and keeps the rows
    before = (dist / R.ROWS_FILE).read_bytes()
    assert ev(proto, "--policy", "expert", "--out", str(dist), "--resume") == 0
    assert (dist / R.ROWS_FILE).read_bytes() == before


def test_a_killed_actor_loses_no_finished_row_and_its_episode_runs_once_more(proto, ray_cluster, die_dir, tmp_path):
    d = tmp_path / "kill"
    assert ev(proto, "--policy", "test-die", "--protocol", "kill", "--out", str(d), "--executor", "ray",
              "--workers", "2") == 0
    rows = {r["seed"]: r for r in R.read_rows(d / R.ROWS_FILE)}
    assert sorted(rows) == [941, 942, 943, 944]
    runs = Counter(int(x) for x in (die_dir / "runs.txt").read_text().split())
    assert runs == {941: 1, 942: 2, 943: 2, 944: 1}          # finished episodes ran once, lost ones twice
    for seed in (941, 944):
        assert rows[seed]["status"] == "ok" and "earlier_errors" not in rows[seed]
    ok = rows[942]
    assert ok["status"] == "ok" and ok["steps"] == 10
    (lost,) = ok["earlier_errors"]
    assert lost["where"] == LOST_WHERE and lost["step"] is None and "died" in lost["message"]
    assert lost["type"] in ("ActorDiedError", "RayActorError") and lost["wall_s"] >= 0
    err = rows[943]
    assert err["status"] == "error" and err["error"]["where"] == LOST_WHERE and len(err["earlier_errors"]) == 1
    assert set(rows[941]) - set(err) <= {"chamfer"} and set(err) - set(rows[941]) == {"earlier_errors"}
    s = json.loads((d / "summary.json").read_text())
    assert s["episodes"] == 4 and s["ok"] == 3 and len(s["errors"]) == 1 and s["retried"] == 2
    assert "Error rows" in (d / "tables.md").read_text()


def test_executor_ray_without_ray_says_how_to_install_it(proto, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)            # `import ray` raises ImportError
    assert ev(proto, "--policy", "expert", "--out", str(tmp_path / "x"), "--executor", "ray") == 2
    assert "pip install 'srdp-bench[distributed]'" in one_line_error(capsys)
    assert not (tmp_path / "x").exists()


def test_bad_executor_flags_exit_2_with_one_line(proto, tmp_path, capsys):
    out = str(tmp_path / "x")
    assert ev(proto, "--policy", "expert", "--out", out, "--executor", "nope") == 2
    assert "unknown executor 'nope'; valid: local, ray" in one_line_error(capsys)
    assert ev(proto, "--policy", "expert", "--out", out, "--ray-address", "auto") == 2
    assert "--ray-address" in one_line_error(capsys)
    assert ev(proto, "--policy", "expert", "--out", out, "--executor", "ray", "--shard", "0/2") == 2
    assert "--shard and --executor ray" in one_line_error(capsys)
    assert ev(proto, "--policy", "expert", "--out", out, "--executor", "ray", "--video", "1") == 2
    assert "--video" in one_line_error(capsys)
    assert not (tmp_path / "x").exists()


def test_an_actor_refuses_a_checkpoint_that_differs_from_the_drivers(tmp_path):
    ckpt = tmp_path / "policy.pt"
    ckpt.write_text("ok")
    actor = EpisodeActor(None, None, str(ckpt), "0" * 64)
    info, why = actor.start()
    assert info is None and "differs from the driver's" in why and str(ckpt) in why
    info, why = EpisodeActor(None, None, str(tmp_path / "gone.pt"), "0" * 64).start()
    assert info is None and "no such file on node" in why
