"""HIL: hard stage choice with a hold, stage-routed training, checkpoints, registry (tiny synthetic demos, CPU)."""

import h5py
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from _tiny_training import tiny_config, tiny_run
from srdp_bench.dataset import write_synthetic_demos
from srdp_bench.diffusion.checkpoint import load_checkpoint, save_checkpoint
from srdp_bench.diffusion.model import DiffusionConfig
from srdp_bench.policies import PolicyLoadError, available_policies, make_policy
from srdp_bench.train import main as train_main
from srdp_bench.training import available_trainers, get_trainer

from srdp_bench.baselines.hil import HILModel, HILPolicy, HILTrainConfig, StageSwitch, prev_stage_input

S = 5  # the coating task's stages
TINY_ARGS = ["--model.down-dims", "16", "32", "--model.n-groups", "4", "--model.step-embed-dim", "16",
             "--batch-size", "16", "--warmup-steps", "2", "--num-threads", "1", "--no-progress", "--log-every", "2",
             "--stage-history", "6", "--ship-dtype", "float32",
             "--position-targets", "world"]   # synthetic demos carry no TCP poses to be relative to


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = write_synthetic_demos(tmp_path_factory.mktemp("demos") / "coating_expert.h5", lengths=(30, 34),
                                 obs_dim=6, action_dim=18, num_stages=3, pattern="smooth", seed=1)
    with h5py.File(path, "r+") as f:      # the tracker's "workflow done" label (== S) on the final observation
        for key in f:
            st = f[key]["stage"][()]
            st[-1] = S
            f[key]["stage"][...] = st
    return path


def make_cfg(demos, tmp_path, **kw):
    return tiny_config(HILTrainConfig, "hil", demos, tmp_path, **{"stage_history": 6, **kw})


@pytest.fixture(scope="module")
def trained(demos, tmp_path_factory):
    return tiny_run(make_cfg(demos, tmp_path_factory.mktemp("train"), steps=30))


@pytest.fixture
def policy(trained):
    run, _ = trained
    return HILPolicy.from_payload(run.payload("export"), None, task="coating")


# ---------------------------------------------------------------------- config
def test_registered_as_policy_and_trainer():
    assert "hil" in available_policies() and "hil" in available_trainers()
    assert get_trainer("hil").config_cls is HILTrainConfig


@pytest.mark.parametrize("bad, match", [
    (dict(stage_history=2), "stage-history"), (dict(stage_hidden=0), "stage-hidden"),
    (dict(lambda_sel=-1.0), "lambda-sel"), (dict(lambda_sel=float("nan")), "lambda-sel"),
    (dict(prev_stage_noise=1.5), "prev-stage-noise"), (dict(prev_stage_dropout=-0.1), "prev-stage-dropout"),
    (dict(prev_stage_noise=0.7, prev_stage_dropout=0.5), "<= 1"), (dict(min_hold_chunks=0), "min-hold-chunks"),
    (dict(task="nosuch"), "unknown task")])
def test_invalid_config_fails_in_post_init(demos, tmp_path, bad, match):
    with pytest.raises(ValueError, match=match):
        make_cfg(demos, tmp_path, **bad)


def test_defaults():
    cfg = HILTrainConfig()
    assert (cfg.policy, cfg.stage_history, cfg.lambda_sel, cfg.prev_stage_noise, cfg.min_hold_chunks) == \
        ("hil", 8, 1.0, 0.2, 1)
    assert cfg.model == DiffusionConfig()          # exactly DP's network per stage


# ---------------------------------------------------------------------- hard switching and hold
def test_stage_switch_holds_then_switches_at_the_first_allowed_boundary():
    sw = StageSwitch(3, min_hold_chunks=2)
    oh = lambda *s: F.one_hot(torch.tensor(s), 3).float() * 4.0  # noqa: E731  (logits favouring stages s)
    assert torch.equal(sw.prev_onehot(2), torch.zeros(2, 3))     # no previous choice yet
    assert sw.update(oh(0, 2)).tolist() == [0, 2]                 # first choice: the argmax, at once
    assert sw.update(oh(1, 2)).tolist() == [0, 2]                 # env 0 held for 1 chunk < 2: no switch
    assert sw.update(oh(1, 2)).tolist() == [1, 2]                 # held 2 chunks: switches
    assert torch.equal(sw.prev_onehot(2), F.one_hot(torch.tensor([1, 2]), 3).float())
    assert sw.update(oh(2, 2)).tolist() == [1, 2]                 # the new stage is held again
    sw1 = StageSwitch(3, min_hold_chunks=1)
    sw1.update(oh(0, 0))
    assert sw1.update(oh(1, 2)).tolist() == [1, 2]                # hold 1: may change at every boundary
    sw1.reset()
    assert sw1.stage is None and torch.equal(sw1.prev_onehot(2), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="min_hold_chunks"):
        StageSwitch(3, 0)


class Scripted:
    """Stands in for the selector: per chunk, logits favouring the scripted stages; records its inputs."""

    def __init__(self, script):
        self.script, self.prev, self.hist_len = script, [], []

    def __call__(self, hist, prev):
        self.prev.append(prev.clone())
        self.hist_len.append(hist.shape[1])
        want = torch.tensor(self.script[min(len(self.prev) - 1, len(self.script) - 1)])
        return F.one_hot(want, S).float() * 3.0 + 0.1 * torch.randn(len(want), S)


def _record_denoiser_calls(pol):
    calls = []
    for s, d in enumerate(pol.model.denoisers):
        orig = d.sample

        def wrapped(obs, *a, _s=s, _orig=orig, **kw):
            calls.append((pol.chunks, _s, obs.shape[0]))
            return _orig(obs, *a, **kw)
        d.sample = wrapped
    return calls


@pytest.mark.parametrize("hold", [1, 2])
def test_policy_switches_hard_only_at_chunk_boundaries_and_respects_the_hold(trained, hold):
    run, _ = trained
    pol = HILPolicy.from_payload(run.payload("export"), None, task="coating", min_hold_chunks=hold)
    script = [[0, 3], [1, 3], [1, 4], [1, 4]]       # env 0 wants 0 then 1; env 1 wants 3 then 4
    pol.selector_logits = sel = Scripted(script)
    calls = _record_denoiser_calls(pol)
    pol.reset(seed=1)
    Ta = pol.cfg.action_horizon
    stages = []
    for t in range(4 * Ta):
        a = pol.act(run.ds.obs[t:t + 2])
        assert a.shape == (2, 18) and torch.isfinite(a).all()
        stages.append(pol.last_stage.clone())
    assert len(sel.prev) == 4                      # the selector runs once per chunk, not per step
    per_chunk = [stages[c * Ta] for c in range(4)]
    for c in range(4):                              # constant inside a chunk
        assert all(torch.equal(stages[c * Ta + i], per_chunk[c]) for i in range(Ta))
    got = [p.tolist() for p in per_chunk]
    if hold == 1:
        assert got == [[0, 3], [1, 3], [1, 4], [1, 4]]   # switches at the first boundary that wants it
    else:
        assert got == [[0, 3], [0, 3], [1, 4], [1, 4]]   # the new argmax only after 2 chunks
    # the previous-stage input: zeros first, then exactly the one-hot (hard) of the chunk before
    assert torch.equal(sel.prev[0], torch.zeros(2, S))
    for c in range(1, 4):
        assert torch.equal(sel.prev[c], F.one_hot(per_chunk[c - 1], S).float())
    assert sel.hist_len == [pol.model.stage_history] * 4
    # each env's chunk came from its stage's denoiser (envs grouped by stage)
    for c in range(4):
        used = sorted((s, n) for k, s, n in calls if k == c)
        want = sorted((s, per_chunk[c].tolist().count(s)) for s in set(per_chunk[c].tolist()))
        assert used == want
    # reset forgets the held stage, its hold counter and the previous-stage input
    pol.reset(seed=1)
    assert pol.last_stage is None and pol.switch.stage is None
    pol.selector_logits = sel2 = Scripted([[2, 2]])
    pol.act(run.ds.obs[:2])
    assert pol.last_stage.tolist() == [2, 2] and torch.equal(sel2.prev[0], torch.zeros(2, S))


# ---------------------------------------------------------------------- training
def test_training_labels_are_clamped_and_losses_fall(trained):
    run, logs = trained
    assert int(run.ds.stage.max()) == S - 1 and int(run.ds.stage.min()) == 0   # "done" (== S) clamped
    assert isinstance(run.model, HILModel) and len(run.model.denoisers) == S
    diff = [lg["l_diff"] for _, lg in logs]
    sel = [lg["l_sel"] for _, lg in logs]
    assert np.mean(sel[-6:]) < 0.8 * np.mean(sel[:6])
    assert np.mean(diff[-6:]) < np.mean(diff[:6])
    assert {"l_diff", "l_sel", "sel_acc", "stages_in_batch"} <= set(logs[-1][1])


def _batch(run, stages):
    idx = torch.arange(len(stages)) * 3
    b = run.prepare(run.ds.get_batch(idx))
    b["stage"][:, -1] = torch.tensor(stages)
    return b


def _grads(run, batch, seed=0):
    model = run.model
    model.zero_grad(set_to_none=True)
    loss, _ = run.trainer.loss(model, batch, torch.Generator().manual_seed(seed))
    loss.backward()
    return [[None if p.grad is None else p.grad.clone() for p in d.parameters()] for d in model.denoisers]


def test_each_denoiser_learns_only_from_its_stage(trained):
    run, _ = trained
    g = _grads(run, _batch(run, [0] * 8))
    assert all(x is not None for x in g[0]) and sum(float(x.abs().sum()) for x in g[0]) > 0
    for s in range(1, S):
        assert all(x is None for x in g[s]), s
    assert all(p.grad is not None for p in run.model.selector.parameters())
    # a mixed batch: denoiser 1's gradient does not depend on the stage-0 samples' actions
    b = _batch(run, [0, 0, 0, 0, 1, 1, 1, 1])
    g1 = _grads(run, b)
    b2 = {k: v.clone() for k, v in b.items()}
    b2["action"][:4] = b2["action"][:4].flip(1) * 0.5
    g2 = _grads(run, b2)
    assert all(torch.equal(x, y) for x, y in zip(g1[1], g2[1]))
    assert not all(torch.equal(x, y) for x, y in zip(g1[0], g2[0]))
    assert all(x is None for s in (2, 3, 4) for x in g1[s])
    run.model.zero_grad(set_to_none=True)


def test_diffusion_loss_is_the_count_weighted_mean_over_stages(trained):
    run, _ = trained
    b = _batch(run, [0, 0, 0, 1, 1, 1, 1, 1])
    cfg = run.trainer._cfg
    _, logs = run.trainer.loss(run.model, b, torch.Generator().manual_seed(4))
    # replay the same generator draws: the prev-stage input, then denoiser 0 on its 3, denoiser 1 on its 5
    gen = torch.Generator().manual_seed(4)
    prev_stage_input(b["stage"][:, -2], b["t"], S, cfg.prev_stage_noise, cfg.prev_stage_dropout, gen)
    with torch.no_grad():
        l0 = run.model.denoisers[0].loss(b["obs"][:3], b["action"][:3], generator=gen)
        l1 = run.model.denoisers[1].loss(b["obs"][3:], b["action"][3:], generator=gen)
    assert logs["l_diff"] == pytest.approx(float(3 / 8 * l0 + 5 / 8 * l1), rel=1e-5)
    assert logs["stages_in_batch"] == 2


def test_prev_stage_input_noise_and_dropout():
    B = 20000
    prev = torch.full((B,), 2)
    t = torch.ones(B, dtype=torch.long)
    t[:10] = 0
    x = prev_stage_input(prev, t, S, 0.2, 0.1, torch.Generator().manual_seed(0))
    assert x.shape == (B, S) and set(x.sum(-1).tolist()) <= {0.0, 1.0}
    assert (x[:10] == 0).all()                                     # t = 0: no previous step
    zero = float((x.sum(-1) == 0).float().mean())
    true = float(x[:, 2].mean())
    assert abs(zero - 0.1) < 0.015                                 # dropout
    assert abs(true - (0.7 + 0.2 / S)) < 0.015                     # kept, or drawn as the true stage at random
    assert abs(float(x[:, 0].mean()) - 0.2 / S) < 0.01             # uniform noise elsewhere
    clean = prev_stage_input(prev, t, S, 0.0, 0.0)
    assert torch.equal(clean[10:], F.one_hot(prev[10:], S).float())
    assert (prev_stage_input(torch.full((4,), -1), torch.ones(4), S, 0.0, 0.0) == 0).all()  # unlabelled


# ---------------------------------------------------------------------- checkpoints, registry
def test_checkpoint_roundtrip_gives_identical_actions(trained, tmp_path):
    run, _ = trained
    path = save_checkpoint(tmp_path / "hil_coating.pt", run.payload("export"))
    payload = load_checkpoint(path, policy="hil")
    mc = payload["method_config"]
    assert mc["num_stages"] == S and mc["stage_history"] == 6 and mc["min_hold_chunks"] == 1
    assert {k.split(".")[0] for k in payload["model"]} == {"denoisers", "selector"}
    assert {int(k.split(".")[1]) for k in payload["model"] if k.startswith("denoisers.")} == set(range(S))
    a = HILPolicy.from_payload(run.payload("export"), None, task="coating")
    b = make_policy("hil", None, "coating", path)
    assert isinstance(b, HILPolicy) and b.name == "hil" and b.task == "coating"
    a.reset(seed=5), b.reset(seed=5)
    for t in range(12):
        o = run.ds.obs[t:t + 3]
        oa, ob = a.act(o), b.act(o)
        assert oa.shape == (3, 18) and torch.equal(oa, ob)
        assert a.last_stage.dtype == torch.long and a.last_stage.shape == (3,)
        assert torch.equal(a.last_stage, b.last_stage)
    # predict_chunk without a pushed history falls back to the To-step history for the selector
    fresh = make_policy("hil", None, "coating", path)
    chunk = fresh.predict_chunk(run.ds.get_batch(torch.arange(2))["obs"])
    assert chunk.shape == (2, 16, 18) and fresh.last_stage.shape == (2,)


def test_cli_trains_exports_and_the_export_loads(demos, tmp_path):
    out, export = tmp_path / "run", tmp_path / "ship" / "hil_coating.pt"
    rc = train_main(["--policy", "hil", "--task", "coating", "--demos", str(demos), "--out", str(out),
                     *TINY_ARGS, "--steps", "3", "--min-hold-chunks", "2", "--export", str(export)])
    assert rc == 0 and export.is_file()
    pol = make_policy("hil", None, "coating", export)
    assert pol.min_hold_chunks == 2 and pol.model.num_stages == S
    assert pol.act(torch.zeros(2, 6)).shape == (2, 18)
    assert train_main(["--policy", "hil", "--task", "coating", "--demos", str(demos), "--out", str(tmp_path / "x"),
                       *TINY_ARGS, "--prev-stage-noise", "1.5"]) == 2


def test_bad_checkpoints_raise_policy_load_error(trained, tmp_path):
    run, _ = trained
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(PolicyLoadError, match="junk.pt"):
        make_policy("hil", None, "coating", junk)
    p = run.payload("export")
    with pytest.raises(PolicyLoadError, match="5 stages, task 'inner' has 4"):   # another task's stage count
        HILPolicy.from_payload(p, None, task="inner")
    bad = dict(p, method_config=dict(p["method_config"], num_stages=4))           # weights of 5 denoisers
    with pytest.raises(PolicyLoadError, match="does not fit"):
        HILPolicy.from_payload(bad, None, task="coating")
    bad = dict(p, method_config={k: v for k, v in p["method_config"].items() if k != "stage_history"})
    with pytest.raises(PolicyLoadError, match="does not fit"):
        HILPolicy.from_payload(bad, None, task="coating")
    dp_like = dict(p, policy="dp")
    dp_path = save_checkpoint(tmp_path / "dp.pt", dp_like)
    with pytest.raises(PolicyLoadError, match="not 'hil'"):
        make_policy("hil", None, "coating", dp_path)
