"""Result rows on disk (atomic append, torn tails, corruption, merge) and the protocol file."""

import json
import warnings

import pytest

from srdp_bench.evaluation import protocol as P
from srdp_bench.evaluation import rows as R


def _row(group, trial, seed, task="coating", **kw):
    return {"task": task, "group": group, "trial": trial, "seed": seed, "status": "ok", **kw}


def test_append_and_read_round_trip(tmp_path):
    f = tmp_path / "episodes.jsonl"
    rows = [_row(0, i, 100 + i, payload=list(range(i))) for i in range(3)]
    for r in rows:
        R.append_row(f, r)
    assert R.read_rows(f) == rows
    assert f.read_text().count("\n") == 3


def test_interrupted_append_is_cut_off_on_repair_and_the_episode_reruns(tmp_path):
    f = tmp_path / "episodes.jsonl"
    R.append_row(f, _row(0, 0, 1))
    R.append_row(f, _row(0, 1, 2))
    whole = json.dumps(_row(0, 2, 3)) + "\n"
    with open(f, "a") as fh:                      # what a crash in the middle of a write leaves
        fh.write(whole[: len(whole) // 2])
    assert [r["seed"] for r in R.read_rows(f)] == [1, 2]        # fragment ignored on plain reads
    assert [r["seed"] for r in R.read_rows(f, repair=True)] == [1, 2]
    assert f.read_text().endswith("}\n")                          # fragment gone
    R.append_row(f, _row(0, 2, 3))
    assert [r["seed"] for r in R.read_rows(f)] == [1, 2, 3]


def test_complete_last_row_without_newline_is_kept(tmp_path):
    f = tmp_path / "episodes.jsonl"
    f.write_text(json.dumps(_row(0, 0, 1)) + "\n" + json.dumps(_row(0, 1, 2)))
    assert [r["seed"] for r in R.read_rows(f, repair=True)] == [1, 2]
    R.append_row(f, _row(0, 2, 3))
    assert [r["seed"] for r in R.read_rows(f)] == [1, 2, 3]


def test_corrupt_line_names_file_and_line(tmp_path):
    f = tmp_path / "episodes.jsonl"
    f.write_text(json.dumps(_row(0, 0, 1)) + "\n{not json\n" + json.dumps(_row(0, 1, 2)) + "\n")
    with pytest.raises(R.RowsFileError, match=r"episodes\.jsonl:2: corrupt"):
        R.read_rows(f)
    f.write_text(json.dumps({"hello": 1}) + "\n")
    with pytest.raises(R.RowsFileError, match=r"episodes\.jsonl:1: .*lacks"):
        R.read_rows(f)


def test_merge_folds_shards_dedupes_sorts_and_removes_shards(tmp_path):
    R.append_row(tmp_path / "episodes.jsonl", _row(1, 0, 9, v="old"))
    R.append_row(tmp_path / "episodes.jsonl", _row(0, 0, 1, v="main"))
    R.append_row(R.shard_file(tmp_path, 0, 2), _row(0, 1, 2, v="s0"))
    R.append_row(R.shard_file(tmp_path, 1, 2), _row(1, 0, 9, v="s1"))
    R.append_row(R.shard_file(tmp_path, 1, 2), _row(0, 2, 3, v="s1"))
    merged = R.merge_dir(tmp_path)
    assert [(r["group"], r["trial"]) for r in merged] == [(0, 0), (0, 1), (0, 2), (1, 0)]
    assert merged[3]["v"] == "s1"                  # the shard's (newer) row wins over episodes.jsonl
    assert R.shard_files(tmp_path) == []
    assert R.read_rows(tmp_path / "episodes.jsonl") == merged


def test_shipped_protocols():
    from srdp_bench.tasks.task_config import load_task_config

    names = P.available_protocols()
    assert {"paper", "ablation"} <= set(names)
    paper, abl = P.load_protocol("paper"), P.load_protocol("ablation")
    assert (paper.groups, paper.trials, abl.groups, abl.trials) == (3, 8, 3, 6)
    assert {"coating", "inner"} <= set(paper.tasks) and {"coating", "inner"} <= set(abl.tasks)
    seen = []
    for proto in (paper, abl):
        for task, tp in proto.tasks.items():
            seen += [s for g in tp.seeds for s in g]
    assert len(seen) == len(set(seen)), "protocol seeds must be disjoint across tasks and protocols"
    reserved = set(range(0, 2001)) | set(range(5001, 5025))      # tests/demos and the illustration seeds (the README GIFs)
    assert not reserved & set(seen)
    stages = {t: load_task_config(t).stage_names for t in ("coating", "inner")}
    assert abl.tasks["coating"].workflow == ("auxiliary_stabilisation", "circular_hole_polishing")
    for task, tp in abl.tasks.items():
        assert set(tp.workflow) <= set(stages[task]), (task, tp.workflow, stages[task])
        assert list(tp.workflow) == [s for s in stages[task] if s in tp.workflow]
    assert paper.tasks["coating"].workflow is None
    # the ablation study's policies are protocol data (srdp-eval --ablation), not named in the CLI
    assert abl.policies == ("srdp", "srdp-no-stage", "srdp-no-rough", "srdp-no-feas") and paper.policies == ()
    with pytest.raises(P.ProtocolError, match="unknown protocol 'nope'; valid: .*ablation.*paper"):
        P.load_protocol("nope")


def test_shipped_protocols_leave_every_workflow_stage_room_to_be_judged(recwarn):
    for name in ("paper", "ablation"):
        proto = P.load_protocol(name)
        for task, tp in proto.tasks.items():
            worst = P.workflow_worst_case_steps(task, tp.workflow)
            assert worst is not None and (tp.max_episode_steps or worst) >= worst, (name, task)
    assert not [w for w in recwarn.list if issubclass(w.category, P.ProtocolWarning)]


def test_a_step_cap_short_of_the_workflow_warns_and_an_unknown_stage_is_refused(tmp_path):
    f = tmp_path / "p.toml"
    body = ('version = "x"\n[protocol.a]\ngroups = 1\ntrials = 1\n[protocol.a.task.coating]\n'
            'seeds = [[1]]\nworkflow = {wf}\nmax_episode_steps = {cap}\n')
    wf = '["auxiliary_stabilisation", "circular_hole_polishing"]'
    worst = P.workflow_worst_case_steps("coating", ("auxiliary_stabilisation", "circular_hole_polishing"))
    assert worst < P.workflow_worst_case_steps("coating", None)
    f.write_text(body.format(wf=wf, cap=worst))
    with warnings.catch_warnings():
        warnings.simplefilter("error", P.ProtocolWarning)
        assert P.load_protocol("a", f).tasks["coating"].max_episode_steps == worst
    f.write_text(body.format(wf=wf, cap=worst - 1))
    with pytest.warns(P.ProtocolWarning, match=rf"p\.toml: protocol 'a' task 'coating': max_episode_steps = "
                                               rf"{worst - 1} can end an episode .* up to {worst}"):
        P.load_protocol("a", f)
    f.write_text(body.format(wf='["auxiliary_stabilisation", "buffing"]', cap=worst))
    with pytest.raises(P.ProtocolError, match=r"p\.toml: protocol 'a' workflow: task 'coating' has no stage "
                                              r"'buffing'; valid: auxiliary_stabilisation, square_hole_polishing"):
        P.load_protocol("a", f)


def test_episodes_quick_seed_override_and_shards():
    proto = P.load_protocol("paper")
    eps = proto.episodes("coating")
    assert len(eps) == 24 and eps[0].key() == ("coating", 0, 0, 20001) and eps[8].key() == ("coating", 1, 0, 20009)
    assert [e.key() for e in proto.episodes("coating", quick=True)] == [("coating", 0, 0, 20001),
                                                                        ("coating", 0, 1, 20002)]
    over = proto.episodes("coating", seeds=list(range(1, 11)))
    assert [(e.group, e.trial) for e in over][7:] == [(0, 7), (1, 0), (1, 1)]
    shards = [P.select_shard(eps, i, 3) for i in range(3)]
    keys = [e.key() for sh in shards for e in sh]
    assert sorted(keys) == sorted(e.key() for e in eps) and len(set(keys)) == len(keys)
    assert P.parse_shard("1/4") == (1, 4)
    for bad in ("4/4", "x", "1/0", "-1/2"):
        with pytest.raises(ValueError):
            P.parse_shard(bad)
    assert P.parse_seeds("3, 5-7,10") == [3, 5, 6, 7, 10]
    for bad in ("a", "5-3", "1,1", ""):
        with pytest.raises(ValueError):
            P.parse_seeds(bad)


def test_a_protocol_may_carry_its_own_version(tmp_path):
    f = tmp_path / "p.toml"
    body = '[protocol.{n}]\ngroups = 1\ntrials = 1\n{v}[protocol.{n}.task.coating]\nseeds = [[{s}]]\n'
    f.write_text('version = "file-1"\n' + body.format(n="a", v="", s=1) + body.format(n="b", v='version = "b-2"\n', s=2))
    assert (P.load_protocol("a", f).version, P.load_protocol("b", f).version) == ("file-1", "b-2")


def test_malformed_protocol_file_is_named(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text('version = "x"\n[protocol.a]\ngroups = 2\ntrials = 2\n[protocol.a.task.coating]\n'
                 'seeds = [[1, 2]]\n')
    with pytest.raises(P.ProtocolError, match=r"p\.toml.*2 lists of 2"):
        P.load_protocol("a", f)
    f.write_text('version = "x"\n[protocol.a]\ngroups = 1\ntrials = 1\npolicies = "srdp"\n'
                 '[protocol.a.task.coating]\nseeds = [[1]]\n')
    with pytest.raises(P.ProtocolError, match=r"p\.toml: protocol 'a': policies must be a list of policy names"):
        P.load_protocol("a", f)
    f.write_text("not toml [")
    with pytest.raises(P.ProtocolError, match=r"p\.toml: not valid TOML"):
        P.load_protocol("a", f)
