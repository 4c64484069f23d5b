"""SRDP's stage model, trainer and policy (+ ablations) on a tiny synthetic demo file (fast, CPU)."""

import math

import h5py
import numpy as np
import pytest
import torch

from _tiny_training import tiny_config, tiny_run
from srdp_bench.dataset import write_synthetic_demos
from srdp_bench.diffusion.checkpoint import save_checkpoint
from srdp_bench.diffusion.normalizer import MinMaxNormalizer
from srdp_bench.policies import available_policies, make_policy
from srdp_bench.tasks.task_spec import ACTION_LAYOUT as TASK_ACTION
from srdp_bench.srdp.stage_model import (StageFilter, filter_step, ordered_transition, transition_loss,
                                         transition_matrix)

from srdp_bench.baselines.srdp import ABLATIONS, SRDPPolicy, SRDPTrainConfig



# ---------------------------------------------------------------------- stage model
def test_transition_matrix_rows_sum_to_one_and_follow_the_label_order():
    seqs = [torch.tensor([0, 0, 0, 1, 1, 2, 2, 2]), torch.tensor([0, 1, 1, 1, 2, -1, 2])]
    T = transition_matrix(seqs, 4, smoothing=0.5)
    assert T.shape == (4, 4)
    assert torch.allclose(T.sum(1), torch.ones(4))
    assert (T > 0).all()                                   # smoothed: no zero entry
    # forward (or self) transitions dominate; backward ones only get the pseudo-count
    assert T[0, 1] > T[0, 2] and T[1, 2] > T[1, 0] and T[2, 2] > T[2, 0] and T[2, 2] > T[2, 1]
    assert T[3].allclose(torch.full((4,), 0.25))           # never a predecessor: uniform row
    # exact counts: from 0: 0->0 x2, 0->1 x2 ; (2 + .5) / (4 + 4 * .5)
    assert math.isclose(float(T[0, 0]), 2.5 / 6, rel_tol=1e-6)
    T0 = transition_matrix(seqs, 4, smoothing=0.0)
    assert float(T0[1, 0]) == 0.0 and torch.allclose(T0[:3].sum(1), torch.ones(3))
    with pytest.raises(ValueError):
        transition_matrix([torch.tensor([0, 5])], 4)


def test_transition_loss_is_the_soft_label_cross_entropy():
    T = transition_matrix([torch.tensor([0, 0, 1, 1, 2, 2])], 3)
    zm1 = torch.tensor([[1.0, 0.0, 0.0]])
    good = torch.tensor([[0.6, 0.4, 1e-6]])
    bad = torch.tensor([[1e-6, 1e-6, 1.0]])
    assert transition_loss(good, zm1, T) < transition_loss(bad, zm1, T)
    prior = zm1 @ T
    assert torch.isclose(transition_loss(good, zm1, T), -(prior * good.log()).sum())


def test_online_filter_stays_normalised_and_does_not_jump_backwards():
    labels = [torch.tensor([0] * 40 + [1] * 40 + [2] * 40) for _ in range(5)]
    T = transition_matrix(labels, 3, smoothing=1.0)
    f = StageFilter(T)
    strong = lambda s, c=6.0: torch.nn.functional.one_hot(torch.tensor([s]), 3).float() * c  # noqa: E731
    for _ in range(5):
        p = f.update(strong(2))
    assert int(f.stage) == 2
    # a few ambiguous frames that lean towards stage 0 (softmax ~0.7 vs 0.15): the ordered prior holds
    for _ in range(3):
        p = f.update(torch.tensor([[1.55, 0.0, 0.0]]))
        assert torch.allclose(p.sum(-1), torch.ones(1)) and (p >= 0).all()
        assert int(f.stage) == 2
    # forward progress still happens: from stage 0, a clear stage-1 signal moves it on
    f.reset()
    f.update(strong(0))
    for _ in range(3):
        f.update(strong(1))
    assert int(f.stage) == 1
    # the rule itself: p_t ∝ softmax(l) * (T^T p_{t-1})
    prev, logits = torch.tensor([[0.2, 0.5, 0.3]]), torch.tensor([[0.3, -1.0, 2.0]])
    want = torch.softmax(logits, -1) * (prev @ T)
    assert torch.allclose(filter_step(logits, prev, T), want / want.sum(), atol=1e-6)


def test_an_ordered_prior_never_lets_the_posterior_move_back_to_an_earlier_stage():
    """The failure measured on the coating task: many confident "still the earlier stage" frames. A
    smoothed T yields to them and the posterior goes back; the ordered, monotone filter (the workflow's
    order) holds, and still moves forward on a clear later-stage signal."""
    labels = [torch.tensor([0] * 40 + [1] * 40 + [2] * 40) for _ in range(5)]
    smoothed, ordered = transition_matrix(labels, 3, 1.0), transition_matrix(labels, 3, 1.0, ordered=True)
    assert float(ordered[1, 0]) == 0.0 and float(ordered[2, :2].sum()) == 0.0 and float(ordered[0, 2]) > 0
    assert torch.allclose(ordered.sum(1), torch.ones(3)) and torch.allclose(ordered_transition(smoothed), ordered)
    back = torch.tensor([[8.0, 0.0, 0.0]])                 # g_phi sure it is stage 0
    stages = {}
    for name, T in (("smoothed", smoothed), ("ordered", ordered)):
        f = StageFilter(T, monotone=name == "ordered")
        f.update(torch.tensor([[0.0, 8.0, 0.0]]))
        for _ in range(10):
            f.update(back)
        stages[name] = int(f.stage)
        for _ in range(4):
            f.update(torch.tensor([[0.0, 0.0, 8.0]]))
        assert int(f.stage) == 2
    assert stages == {"smoothed": 0, "ordered": 1}


# ---------------------------------------------------------------------- trainer / policy
@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    path = write_synthetic_demos(tmp_path_factory.mktemp("demos") / "coating_expert.h5", lengths=(30, 34),
                                 obs_dim=6, action_dim=18, num_stages=3, pattern="smooth", seed=1)
    with h5py.File(path, "r+") as f:      # plausible feed (13) and force (14) commands
        for key in f:
            a = f[key]["actions"][()]
            ph = np.linspace(0, 3, len(a))
            a[:, 13] = 0.03 + 0.02 * np.sin(ph)
            a[:, 14] = 12 + 8 * np.cos(ph)
            f[key]["actions"][...] = a
    return path


def make_cfg(demos, tmp_path, **kw):
    return tiny_config(SRDPTrainConfig, "srdp", demos, tmp_path, **{"stage_history": 6, **kw})


@pytest.fixture(scope="module")
def trained(demos, tmp_path_factory):
    return tiny_run(make_cfg(demos, tmp_path_factory.mktemp("train"), steps=40))


def test_config_validation(demos, tmp_path):
    with pytest.raises(ValueError, match="stage-history"):
        make_cfg(demos, tmp_path, stage_history=2)
    with pytest.raises(ValueError, match="lambda-s"):
        make_cfg(demos, tmp_path, lambda_s=-1.0)
    with pytest.raises(ValueError, match="stage-dropout"):
        make_cfg(demos, tmp_path, stage_dropout=1.0)


def test_trainer_loss_falls(trained):
    run, losses = trained
    total = [v for v, _ in losses]
    stage = [lg["l_stage"] for _, lg in losses]
    diff = [lg["l_diff"] for _, lg in losses]
    assert np.mean(total[-8:]) < 0.8 * np.mean(total[:8])   # L_trans has an entropy floor (not 0)
    assert np.mean(stage[-8:]) < 0.9 * np.mean(stage[:8])
    assert np.mean(diff[-8:]) < np.mean(diff[:8])
    assert {"l_diff", "l_stage", "l_trans", "stage_acc"} <= set(losses[-1][1])
    T = run.model.transition
    assert torch.allclose(T.sum(1), torch.ones(T.shape[0])) and T.shape == (5, 5)  # coating has 5 stages


def _obs_hist(run, B=3):
    idx = torch.arange(B) * 7
    return run.ds.get_batch(idx)["obs"]


def test_checkpoint_roundtrip_gives_identical_actions(trained, tmp_path):
    run, _ = trained
    path = save_checkpoint(tmp_path / "srdp_coating.pt", run.payload("export"))
    a = SRDPPolicy.from_payload(run.payload("export"), None, task="coating")
    b = make_policy("srdp", None, "coating", path)
    assert isinstance(b, SRDPPolicy) and b.model.transition.allclose(run.model.transition)
    obs = _obs_hist(run)
    noise = torch.randn(3, 16, a.codec.encoded_dim, generator=torch.Generator().manual_seed(3))
    ca, cb = a.predict_chunk(obs, noise=noise), b.predict_chunk(obs, noise=noise)
    assert torch.equal(ca, cb)
    # the receding-horizon loop too (filter + queue + link), with the same seed
    a.reset(seed=5), b.reset(seed=5)
    for t in range(10):
        o = run.ds.obs[t:t + 1]
        assert torch.equal(a.act(o), b.act(o))


def _in_omega(policy, F, v, stage, prev):
    """Largest violation of the stage's Omega (bands, roughness strip, rate limits incl. the link)."""
    tab, cc = policy.table, policy.constraints
    s = int(stage)
    alpha, gamma, b = tab.alpha, tab.gamma, float(tab.b[s])
    tol = cc.tolerance_scale * float(tab.log_tolerance[s])
    viol = [0.0]
    if cc.use_roughness:
        viol.append(float(((alpha * F.log() + gamma * v.log() - b).abs() - tol).max()))
    if cc.use_feasibility:
        Fl, Fh, vl, vh = (float(getattr(tab, n)[s]) for n in ("F_min", "F_max", "v_min", "v_max"))
        viol += [float((Fl - F).max()) / Fl, float((F - Fh).max()) / Fh,
                 float((vl - v).max()) / vl, float((v - vh).max()) / vh]
        Fs, vs = F, v
        if prev is not None and math.isfinite(float(prev[0])):
            Fs, vs = torch.cat([prev[:1].to(F), F]), torch.cat([prev[1:].to(v), v])
        if Fs.numel() > 1:                              # a lone unlinked step has no rate term
            viol.append(float(((Fs.diff().abs() - float(tab.dF[s])) / float(tab.dF[s])).max()))
            viol.append(float(((vs.diff().abs() - float(tab.dv[s])) / float(tab.dv[s])).max()))
    return max(viol)


@pytest.mark.parametrize("variant", ["srdp", "srdp-no-rough", "srdp-no-feas"])
def test_projected_chunks_lie_in_the_feasible_set(trained, variant):
    run, _ = trained
    pol = SRDPPolicy.from_payload(run.payload("export"), None, task="coating", variant=variant)
    B = 4
    obs = _obs_hist(run, B)
    stage = torch.tensor([1, 2, 1, 2])        # the two process stages of the coating task
    pol.filter.posterior = torch.nn.functional.one_hot(stage, 5).float()
    # linked chunks: last executed command inside the band for rows 0, 1; outside for rows 2, 3
    pol.last_executed = torch.tensor([[10.0, 0.03], [20.0, 0.02], [40.0, 0.03], [10.0, 0.5]])
    prev = pol._prev_link(pol.table.gather(stage), B)
    assert torch.isfinite(prev[:2]).all() and torch.isnan(prev[2:]).all()
    chunk = pol.predict_chunk(obs, noise=torch.randn(B, 16, pol.codec.encoded_dim,
                                                     generator=torch.Generator().manual_seed(0)))
    res = pol.last_projection
    assert res is not None and not res.skipped.any()
    He = pol.constraints.projection_horizon          # the executed steps (receding horizon)
    assert He == pol.cfg.action_horizon < chunk.shape[1]
    F, v = chunk[:, :He, 14], chunk[:, :He, 13]
    # the constraints cover the steps in the env's process mode (spindle on, F >= 0.5 N), each run of them
    covered = (chunk[:, :He, TASK_ACTION.spindle] > 0) & (F >= TASK_ACTION.process_min_force)
    assert covered.any()
    checked = 0
    for i in range(B):
        if bool(res.infeasible[i]):
            continue
        t = 0
        while t < He:
            if not covered[i, t]:
                t += 1
                continue
            end = t
            while end < He and covered[i, end]:
                end += 1
            link = prev[i] if t == 0 else torch.full((2,), float("nan"))
            assert _in_omega(pol, F[i, t:end].double(), v[i, t:end].double(), stage[i], link) <= 2e-3, (variant, i, t)
            checked, t = checked + 1, end
    assert checked > 0
    # the stage preset spindle speed
    assert torch.allclose(chunk[..., 12], torch.full_like(chunk[..., 12], 2000.0))


def test_steps_outside_the_process_mode_are_not_constrained(trained):
    """A sampled step that commands no pressing force (an approach, a lift) or runs with the spindle
    off stays as sampled: the bands must not turn it into a 4 N press."""
    run, _ = trained
    pol = SRDPPolicy.from_payload(run.payload("export"), None, task="coating")
    fitted = pol.normalizers["action"]     # the tiny demos never command F = 0: the same map, unclamped
    norm = pol.normalizers["action"] = MinMaxNormalizer(fitted.low, fitted.high, fitted.eps)
    lay = pol.layout
    spindle = pol.codec.encoded_index(TASK_ACTION.spindle)
    a = torch.zeros(1, 16, pol.codec.encoded_dim)
    a[..., lay.force], a[..., lay.feed], a[..., spindle] = 12.0, 0.03, 1.0
    a[0, 2:4, lay.force] = 0.0                        # no pressing force
    a[0, 4:6, spindle] = -1.0                         # spindle off
    x_fixed = norm.normalize(a)
    assert pol.process_steps(x_fixed).tolist()[0] == [True, True, False, False, False, False] + [True] * 10

    def sample(obs, e, *, noise=None, generator=None, guide=None, project=None, k_c=-1):
        x = x_fixed.clone()                            # the sampler's hooks on a fixed chunk
        for k in (20, 0):
            x = guide(k, x, x) if k > k_c else project(k, x, x)
        return x

    pol.model.sample = sample
    pol.filter.posterior = torch.nn.functional.one_hot(torch.tensor([1]), 5).float()
    out = pol.sample_chunk(pol.normalizers["obs"].normalize(_obs_hist(run, 1)))
    assert torch.equal(out[0, 2:6], x_fixed[0, 2:6])            # exactly as sampled
    assert float(norm.unnormalize(out)[0, 2:4, lay.force].max()) < TASK_ACTION.process_min_force
    assert pol.last_projection is not None and not torch.equal(out[0, :2], x_fixed[0, :2])   # the others were guided


def test_non_process_stage_is_left_alone(trained):
    run, _ = trained
    pol = SRDPPolicy.from_payload(run.payload("export"), None, task="coating")
    pol.filter.posterior = torch.nn.functional.one_hot(torch.tensor([0, 3]), 5).float()  # not process stages
    pol.predict_chunk(_obs_hist(run, 2), noise=torch.randn(2, 16, pol.codec.encoded_dim))
    assert pol.last_projection is None


def test_ablations_register_and_differ(trained):
    run, _ = trained
    assert set(ABLATIONS) <= set(available_policies())
    pols = {n: SRDPPolicy.from_payload(run.payload("export"), None, task="coating", variant=n) for n in ABLATIONS}
    comps = {n: tuple(p.components.values()) for n, p in pols.items()}
    assert len(set(comps.values())) == 4
    assert pols["srdp-no-rough"].constraints.use_roughness is False and pols["srdp-no-rough"].constraints.use_feasibility
    assert pols["srdp-no-feas"].constraints.use_feasibility is False and pols["srdp-no-feas"].constraints.use_roughness
    assert pols["srdp"].constraints.use_roughness and pols["srdp"].constraints.use_feasibility
    assert all(p.name == n for n, p in pols.items())
    # no-stage: zero stage embedding and no preset spindle speed
    obs = _obs_hist(run, 2)
    noise = torch.randn(2, 16, pols["srdp"].codec.encoded_dim, generator=torch.Generator().manual_seed(1))
    out = {}
    for n in ("srdp", "srdp-no-stage"):
        pols[n].filter.posterior = torch.nn.functional.one_hot(torch.tensor([1, 2]), 5).float()
        out[n] = pols[n].predict_chunk(obs, noise=noise)
    assert torch.allclose(out["srdp"][..., 12], torch.full((2, 16), 2000.0))
    assert not torch.allclose(out["srdp-no-stage"][..., 12], torch.full((2, 16), 2000.0))
    assert not torch.allclose(out["srdp"], out["srdp-no-stage"])
    e = pols["srdp-no-stage"].model.condition(torch.ones(1, 5) / 5, active=False)
    assert torch.count_nonzero(e) == 0


def test_chunk_timing_counts_guidance_and_projection_only_in_process_stages(trained):
    run, _ = trained
    pol = SRDPPolicy.from_payload(run.payload("export"), None, task="coating")
    obs = _obs_hist(run, 2)
    pol.filter.posterior = torch.nn.functional.one_hot(torch.tensor([1, 2]), 5).float()
    pol.predict_chunk(obs)
    t = pol.chunk_timing
    k_c, steps = pol.constraints.k_c, pol.model.core.scheduler.timesteps(pol.cfg.num_inference_steps)
    assert t["projection_calls"] == sum(1 for k in steps if k <= k_c) > 0
    assert t["guidance_calls"] == sum(1 for k in steps if k > k_c) > 0
    assert t["projection_s"] > 0 and t["guidance_s"] > 0
    pol.filter.posterior = torch.nn.functional.one_hot(torch.tensor([0, 3]), 5).float()
    pol.predict_chunk(obs)
    assert pol.chunk_timing["projection_calls"] == pol.chunk_timing["guidance_calls"] == 0


def test_stage_accuracy_scores_the_online_filter_against_the_labels(trained, demos):
    from srdp_bench.dataset import DemoDataset
    from srdp_bench.srdp.stage_accuracy import stage_accuracy

    run, _ = trained
    pol = SRDPPolicy.from_payload(run.payload("export"), None, task="coating")
    ds = DemoDataset(demos)
    names = [f"s{i}" for i in range(5)]
    rep = stage_accuracy(pol, ds, 5, names)
    assert rep["steps"] == int((ds.lengths + 1).sum())
    for key in ("filtered", "network"):
        conf = torch.tensor(rep[key]["confusion"])
        assert int(conf.sum()) == rep["steps"]
        assert math.isclose(rep[key]["accuracy"], float(conf.diag().sum()) / rep["steps"], abs_tol=1e-4)
    # an oracle filter that reports the true label is scored 1.0 with no switch delay
    labels = iter(ds.stage.clamp(max=4).tolist())
    pol.observe_stage = lambda o: torch.nn.functional.one_hot(torch.tensor([next(labels)]), 5).float()
    rep = stage_accuracy(pol, ds, 5, names)
    assert rep["filtered"]["accuracy"] == 1.0
    assert rep["switch_delay_steps"]["missed"] == 0 and rep["switch_delay_steps"]["max"] == 0
    assert rep["switch_delay_steps"]["changes"] > 0
