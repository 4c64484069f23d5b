"""The training CLI end to end on a tiny synthetic demo file: outputs, checkpoint contents, resume, errors."""

import json
import os
import subprocess
import sys

import pytest
import torch

from srdp_bench.dataset import write_synthetic_demos
from srdp_bench.diffusion.checkpoint import load_checkpoint
from srdp_bench.provenance import sha256_file
from srdp_bench.train import main

TINY = ["--model.down-dims", "16", "32", "--model.n-groups", "4", "--model.step-embed-dim", "16",
        "--batch-size", "8", "--warmup-steps", "2", "--num-threads", "1", "--no-progress", "--log-every", "2",
        "--position-targets", "world"]   # synthetic demos carry no TCP poses to be relative to


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return write_synthetic_demos(tmp_path_factory.mktemp("demos") / "coating_expert.h5", lengths=(20, 26),
                                 obs_dim=6, action_dim=18, pattern="smooth")


def args(demos, out, *extra):
    return ["--policy", "dp", "--task", "coating", "--demos", str(demos), "--out", str(out), *TINY, *extra]


def test_cli_runs_end_to_end(demos, tmp_path):
    out, export = tmp_path / "run", tmp_path / "ship" / "dp_coating.pt"
    r = subprocess.run([sys.executable, "-m", "srdp_bench.train", *args(demos, out, "--steps", "6",
                        "--checkpoint-every", "3", "--export", str(export))],
                       capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["step"] == 6 and summary["samples_per_s"] > 0 and summary["windows"] == 46
    assert list((out / "tb").glob("events.out.tfevents.*")), "tensorboard logs"
    ship = load_checkpoint(export, policy="dp", kind="export")
    assert export.read_bytes() == (out / "final.pt").read_bytes()
    assert "train_state" not in ship and all(v.dtype == torch.float16 for v in ship["model"].values()
                                               if v.is_floating_point())
    meta = ship["meta"]
    assert meta["env_id"] == "srdp_bench.tasks:CoatingPolishing-v1" and meta["task_version"] == "synthetic-0"
    assert meta["data"]["files"][0]["sha256"] == sha256_file(demos)
    # a shipped checkpoint names no folder of the machine it was trained on (tmp_path is outside the repo)
    assert str(tmp_path) not in json.dumps(meta, default=str)
    assert meta["data"]["files"][0]["path"] == demos.name and meta["train_config"]["out"] == "run"
    assert meta["train_config"]["steps"] == 6 and meta["train_config"]["model"]["down_dims"] == [16, 32]
    assert "protocol_version" in meta
    assert ship["action_codec"]["rotvec_starts"] == [6, 9] and set(ship["action_codec"]["binary"]) == {"15", "16", "17"}
    assert set(ship["normalizer"]) == {"obs", "action"}
    last = load_checkpoint(out / "last.pt", kind="train")
    assert {"optimizer", "lr_scheduler", "ema", "generator", "step"} <= set(last["train_state"])


def _weights(path):
    p = load_checkpoint(path, kind="train")
    return p["model"], p["train_state"]["model"], p["train_state"]["step"]


def test_resume_reproduces_the_uninterrupted_run(demos, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(args(demos, a, "--steps", "10")) == 0
    assert main(args(demos, b, "--steps", "10", "--stop-after", "4")) == 0
    assert _weights(b / "last.pt")[2] == 4
    assert main(args(demos, b, "--steps", "10", "--resume")) == 0
    ema_a, raw_a, step_a = _weights(a / "last.pt")
    ema_b, raw_b, step_b = _weights(b / "last.pt")
    assert step_a == step_b == 10
    for k in raw_a:
        assert torch.equal(raw_a[k], raw_b[k]), k
        assert torch.equal(ema_a[k], ema_b[k]), k
    # --keep-every keeps the export at those steps; it may be switched on at a resume
    assert main(args(demos, b, "--steps", "12", "--resume", "--keep-every", "6")) == 2   # --steps may not change
    c = tmp_path / "c"
    assert main(args(demos, c, "--steps", "10", "--stop-after", "4", "--keep-every", "3")) == 0
    assert main(args(demos, c, "--steps", "10", "--resume", "--keep-every", "5")) == 0
    kept = sorted(p.name for p in (c / "checkpoints").iterdir())
    assert kept == ["step-0000003.pt", "step-0000005.pt", "step-0000010.pt"]
    kept10 = load_checkpoint(c / "checkpoints" / "step-0000010.pt", policy="dp", kind="export")
    final = load_checkpoint(c / "final.pt", policy="dp", kind="export")
    assert kept10["meta"]["step"] == 10 and kept10["model"].keys() == final["model"].keys()
    assert all(torch.equal(kept10["model"][k], final["model"][k]) for k in final["model"])
    # same run, but the resumed session may not change what the result depends on
    assert main(args(demos, b, "--steps", "10", "--resume", "--lr", "0.01")) == 2
    # an existing run is never overwritten without --resume
    assert main(args(demos, a, "--steps", "10")) == 2


def test_init_from_fine_tunes_the_checkpoint_and_refuses_one_that_does_not_fit(demos, tmp_path, capsys, monkeypatch):
    base = tmp_path / "base"
    assert main(args(demos, base, "--steps", "6", "--seed", "1")) == 0   # another seed: other initial weights
    start = load_checkpoint(base / "final.pt", kind="export")
    tuned = tmp_path / "tuned"
    assert main(args(demos, tuned, "--steps", "1", "--lr", "1e-12", "--init-from", str(base / "final.pt"))) == 0
    ship = load_checkpoint(tuned / "final.pt", kind="export")
    assert ship["action_codec"] == start["action_codec"]
    for key, state in start["normalizer"].items():
        for name, value in state.items():
            same = torch.equal(ship["normalizer"][key][name], value) if torch.is_tensor(value) else \
                ship["normalizer"][key][name] == value
            assert same, (key, name)
    for k, v in start["model"].items():   # one step at a vanishing rate: still the checkpoint's weights
        assert torch.allclose(ship["model"][k].float(), v.float(), atol=2e-3), k
    assert main(args(demos, tmp_path / "plain", "--steps", "1", "--lr", "1e-12")) == 0
    fresh = load_checkpoint(tmp_path / "plain" / "final.pt", kind="export")["model"]
    assert any(not torch.allclose(fresh[k].float(), v.float(), atol=1e-2) for k, v in start["model"].items()
               if v.is_floating_point()), "without --init-from the same step is not the checkpoint"
    init = ship["meta"]["init_from"]
    assert init == {"name": "final.pt", "sha256": sha256_file(base / "final.pt"), "step": 6}
    capsys.readouterr()
    assert main(args(demos, tmp_path / "q", "--steps", "1", "--norm-quantile", "0.01",
                     "--init-from", str(base / "final.pt"))) == 2
    assert "--norm-quantile: 0.005 there, 0.01 here" in capsys.readouterr().err
    assert main(args(demos, tmp_path / "m", "--steps", "1", "--model.down-dims", "16", "16",
                     "--init-from", str(base / "final.pt"))) == 2
    assert "the model config" in capsys.readouterr().err
    monkeypatch.chdir(tmp_path)    # a short name: the message is not wrapped
    assert main(args(demos, tmp_path / "n", "--steps", "1", "--init-from", "none.pt")) == 2
    err = capsys.readouterr().err
    assert "--init-from" in err and "no such file" in err


def test_a_run_saved_before_an_option_existed_resumes_with_its_default(demos, tmp_path):
    """A field added to the config later (here ``compand_mm``) is absent from an older run's saved config;
    that run used the default, so --resume goes on, and a non-default value is still refused."""
    from srdp_bench.training import _config_diff

    run = tmp_path / "old"
    assert main(args(demos, run, "--steps", "6", "--stop-after", "3")) == 0
    payload = torch.load(run / "last.pt", weights_only=True)
    del payload["meta"]["train_config"]["compand_mm"]
    del payload["meta"]["train_config"]["stages"]          # a tuple option: its default is () too
    torch.save(payload, run / "last.pt")
    assert _config_diff({"lr": 1e-3}, {"lr": 1e-3, "compand_mm": 5.0}, added={"compand_mm": 0.0}) == [
        "compand_mm: 0.0 -> 5.0"]
    assert main(args(demos, run, "--steps", "6", "--resume")) == 0
    assert _weights(run / "last.pt")[2] == 6


def test_stages_train_a_specialist_on_those_windows_only(demos, tmp_path, capsys):
    from srdp_bench.training import Run, TrainConfig

    cfg = TrainConfig(policy="dp", task="coating", demos=(demos,), out=tmp_path / "s", num_threads=1,
                      position_targets="world", stages=("square_hole_polishing",))
    assert cfg.stage_indices() == [1]
    run = Run(cfg, log=lambda *_: None)
    full = Run(TrainConfig(policy="dp", task="coating", demos=(demos,), out=tmp_path / "f", num_threads=1,
                           position_targets="world"), log=lambda *_: None)
    stages = run.ds.get_batch(torch.arange(len(run.ds)))["stage"][:, -1]
    assert 0 < len(run.ds) < len(full.ds) and bool((stages == 1).all())
    assert main(args(demos, tmp_path / "x", "--stages", "buffing")) == 2
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert "--stages buffing: not a stage of task 'coating'; valid: auxiliary_stabilisation, square_hole_polishing" in err


@pytest.mark.parametrize("bad", [["--steps", "0"], ["--task", "nosuch"], ["--policy", "nosuch"],
                                 ["--model.pred-horizon", "9"], ["--ship-dtype", "int8"]])
def test_invalid_config_exits_2(demos, tmp_path, bad, capsys):
    assert main(args(demos, tmp_path / "x", *bad)) == 2
    assert "srdp_bench.train" in capsys.readouterr().err


def test_demos_for_another_env_are_refused(tmp_path):
    other = write_synthetic_demos(tmp_path / "o.h5", lengths=(20,), obs_dim=6, action_dim=18,
                                  env_id="srdp_bench.tasks:InnerCavityFinishing-v1")
    assert main(args(other, tmp_path / "run", "--steps", "2")) == 2


def test_periodic_evaluation_goes_through_the_harness(demos, tmp_path, monkeypatch):
    """--eval-every-epochs: the EMA policy is built for the harness's env and its rows are summarised."""
    from types import SimpleNamespace

    import gymnasium as gym
    import numpy as np

    runner = pytest.importorskip("srdp_bench.evaluation.runner")

    class Env:
        single_observation_space = gym.spaces.Box(-np.inf, np.inf, (6,), np.float32)
        single_action_space = gym.spaces.Box(-1, 1, (18,), np.float32)
        spec = SimpleNamespace(id="CoatingPolishing-v1")
        cfg = {"version": "synthetic-0"}
        unwrapped = property(lambda self: self)

        def close(self):
            pass

    calls = []

    def fake_evaluate(policy, task, seeds, *, env=None, prompting=True, progress=False, policy_name=None, **kw):
        policy.reset(seeds[0])
        act = policy.act(torch.zeros(1, 6))
        calls.append((task, list(seeds), policy_name, tuple(act.shape)))
        return [dict(task=task, policy=policy_name, status="ok", group=0, trial=i, seed=s, workflow=["a", "b"],
                     success={"a": True, "b": i == 0}, transition={"b": True}, failures=[], prompt_reason={})
                for i, s in enumerate(seeds)]

    monkeypatch.setattr(runner, "make_task_env", lambda task, **kw: Env())
    monkeypatch.setattr(runner, "evaluate_policy", fake_evaluate)
    out = tmp_path / "run"
    # 46 windows / batch 8 = 5 steps per epoch: evaluations after epochs 1 and 2
    assert main(args(demos, out, "--steps", "10", "--eval-every-epochs", "1", "--eval-episodes", "2")) == 0
    assert calls == [("coating", [9001, 9002], "dp", (1, 18))] * 2
    evals = json.loads((out / "summary.json").read_text())["evals"]
    assert [e["step"] for e in evals] == [5, 10]
    assert evals[0]["scalars"]["success/a"] == 1.0 and evals[0]["scalars"]["workflow_success"] == 0.5
    kept = [json.loads(line) for line in (out / "eval" / "step-0000005.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in kept] == [9001, 9002] and kept[1]["success"] == {"a": True, "b": False}


def test_learning_curves_read_a_runs_evaluations_and_name_a_folder_that_is_not_one(tmp_path, capsys):
    from srdp_bench import learning_curves

    run = tmp_path / "run"
    run.mkdir()
    evals = [{"step": s, "epoch": e, "seeds": [9001, 9002],
              "scalars": {"success/a": v, "success/b": 0.0, "success/average": v / 2, "transition/average": v}}
             for s, e, v in ((100, 1, 0.0), (200, 2, 0.5))]
    (run / "summary.json").write_text(json.dumps({"policy": "dp", "task": "coating", "evals": evals}))
    assert learning_curves.main([str(run), "--out", str(tmp_path / "c.png")]) == 0
    text = capsys.readouterr().out
    assert "| 200 | 2 | 0.25 | 0.50 | 0.50 | 0.00 |" in text and (tmp_path / "c.png").stat().st_size > 1000
    assert "**dp/coating (run)**" in text          # runs of one policy and task tell apart by folder
    assert learning_curves.main([str(tmp_path)]) == 2
    assert "not a training run folder" in capsys.readouterr().err


def test_learning_curves_add_the_mean_coverage_of_each_process_stage_from_the_kept_rows(tmp_path, capsys):
    from srdp_bench import learning_curves

    run = tmp_path / "run"
    (run / "eval").mkdir(parents=True)
    evals = [{"step": 100, "epoch": 1, "seeds": [9001, 9002],
              "scalars": {"success/sq": 0.0, "success/average": 0.0, "transition/average": 0.0}}]
    (run / "summary.json").write_text(json.dumps({"policy": "dp", "task": "coating", "evals": evals}))
    press = {"kind": "stabilise", "signals": {"coverage": 0.0}, "flags": []}              # not a process stage
    rows = [{"stages": {"press": press, "sq": {"kind": "polish", "signals": {"coverage": 0.2}, "flags": ["under_covered"]}}},
            {"stages": {"press": press, "sq": {"kind": "polish", "signals": {"coverage": 0.6}, "flags": []}}},
            {"stages": {"sq": {"kind": "polish", "signals": {"coverage": 0.0}, "flags": ["not_reached"]}}}]   # left out
    (run / "eval" / "step-0000100.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert learning_curves.main([str(run), "--out", str(tmp_path / "c.png")]) == 0
    text = capsys.readouterr().out
    assert "| 100 | 1 | 0.00 | 0.00 | 0.00 | 0.40 |" in text and "coverage press" not in text
    (run / "eval" / "step-0000100.jsonl").write_text('{"stages": \n')       # a damaged rows file is named
    assert learning_curves.main([str(run)]) == 2
    assert "step-0000100.jsonl: line 1 is not a JSON row" in capsys.readouterr().err


def test_learning_curves_read_evaluations_of_saved_checkpoints_one_folder_per_step(tmp_path, capsys):
    from srdp_bench import learning_curves

    def row(seed, a, b):
        return {"task": "coating", "policy": "acp", "group": 0, "trial": seed - 9001, "seed": seed, "status": "ok",
                "workflow": ["a", "b"], "success": {"a": a, "b": b}, "transition": {"b": a}, "failures": [],
                "stages": {"b": {"kind": "polish", "signals": {"coverage": 0.5 if b else 0.1}, "flags": []}}}

    evals = tmp_path / "acp-coating-evals"
    for step, outcomes in ((12000, [(True, True), (True, False)]), (4000, [(False, False), (True, False)])):
        d = evals / f"step-{step:07d}"           # srdp-eval --checkpoint <snapshot> --seeds 9001-9002 --out d
        d.mkdir(parents=True)
        (d / "episodes.jsonl").write_text("".join(json.dumps(row(9001 + i, a, b)) + "\n"
                                                  for i, (a, b) in enumerate(outcomes)))
    assert learning_curves.main([str(evals), "--out", str(tmp_path / "c.png")]) == 0
    text = capsys.readouterr().out
    assert "**acp/coating (acp-coating-evals)** (seeds 9001-9002)" in text
    lines = [ln for ln in text.splitlines() if ln.startswith("| 4000 ") or ln.startswith("| 12000 ")]
    assert lines == ["| 4000 | - | 0.25 | 0.50 | 0.50 | 0.00 | 0.10 |",          # sorted by step, not by name
                     "| 12000 | - | 0.75 | 1.00 | 1.00 | 0.50 | 0.30 |"]
    (evals / "step-late").mkdir()
    (evals / "step-late" / "episodes.jsonl").write_text("")
    assert learning_curves.main([str(evals)]) == 2
    assert "name it step-<optimizer steps>" in capsys.readouterr().err
