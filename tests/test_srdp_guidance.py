"""Constraint energies and the gradient guidance step (srdp_bench.srdp.constraints)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from srdp_bench.process_model import CalibratedLaw, ProcessModel
from srdp_bench.srdp.constraints import (ActionLayout, ConstraintConfig, GuidancePlan, constraint_energies,
                                         grad_to_normalised, guidance_step, predicted_log_ra)
from srdp_bench.tasks.task_config import load_task_config

LAY = ActionLayout()


class Affine:
    """A min-max normaliser over the 18-dim action (the same map as the diffusion core's)."""

    def __init__(self):
        self.low = torch.zeros(18, dtype=torch.float64)
        self.high = torch.ones(18, dtype=torch.float64)
        self.high[LAY.force], self.high[LAY.feed] = 30.0, 0.07

    def normalize(self, x):
        return 2 * (x - self.low) / (self.high - self.low) - 1

    def unnormalize(self, y):
        return (y + 1) * 0.5 * (self.high - self.low) + self.low


@pytest.fixture(scope="module")
def table():
    cfg = load_task_config("coating")
    law = CalibratedLaw(task="coating", task_version=cfg.version, alpha=-0.16, beta=-0.28, gamma=0.33,
                        log_C={"square_hole_polishing": 0.0, "circular_hole_polishing": 0.06},
                        F_ref=10.0, omega_ref=2000.0, v_ref=0.04, residual_std=0.05)
    return ProcessModel.load("coating", law).table(dtype=torch.float64)


def _sample(seed, B=32, H=16, lo=-0.9, hi=0.9):
    g = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(B, H, 18, generator=g, dtype=torch.float64)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), stage=st.sampled_from([1, 2]))
def test_guidance_lowers_E_R_on_random_samples(table, seed, stage):
    cfg = ConstraintConfig(gamma_R=0.02, gamma_P=0.0)
    norm = Affine()
    x = _sample(seed)
    B = x.shape[0]
    idx = torch.full((B,), stage)
    before = constraint_energies(*_fv(norm, x), idx, table, cfg).E_R
    x2, info = guidance_step(x, norm, idx, table, cfg)
    after = constraint_energies(*_fv(norm, x2), idx, table, cfg).E_R
    torch.testing.assert_close(info.energies.E_R, before)
    assert bool((after < before).all()), (before - after).min()


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_repeated_guidance_drives_E_R_down_with_the_paper_priority(table, seed):
    cfg = ConstraintConfig()          # gamma_R > gamma_P, both on
    norm = Affine()
    x = _sample(seed, lo=-0.6, hi=0.9)
    idx = torch.full((x.shape[0],), 1)
    prev = torch.tensor([[12.0, 0.04]] * x.shape[0], dtype=torch.float64)
    e0 = constraint_energies(*_fv(norm, x), idx, table, cfg, prev).E_R.sum()
    for _ in range(30):
        x, _ = guidance_step(x, norm, idx, table, cfg, prev)
    e1 = constraint_energies(*_fv(norm, x), idx, table, cfg, prev).E_R.sum()
    assert float(e1) < 0.5 * float(e0)


def test_feasibility_guidance_lowers_E_P(table):
    cfg = ConstraintConfig(use_roughness=False, gamma_R=0.2, gamma_P=0.1)
    norm = Affine()
    x = _sample(4, lo=-1.5, hi=1.5)                       # many samples out of the bands, big jumps
    idx = torch.full((x.shape[0],), 2)
    prev = torch.tensor([[10.0, 0.03]] * x.shape[0], dtype=torch.float64)
    before = constraint_energies(*_fv(norm, x), idx, table, cfg, prev).E_P
    x2, _ = guidance_step(x, norm, idx, table, cfg, prev)
    after = constraint_energies(*_fv(norm, x2), idx, table, cfg, prev).E_P
    assert bool((after <= before).all()) and float(after.sum()) < float(before.sum())


def _fv(norm, x):
    phys = norm.unnormalize(x)
    return phys[..., LAY.force], phys[..., LAY.feed]


def test_guidance_touches_only_force_and_feed_of_process_stages(table):
    cfg = ConstraintConfig()
    norm = Affine()
    x = _sample(1, B=3)
    idx = torch.tensor([0, 1, 3])                         # stabilisation, square polishing, vacuum grasping
    x2, _ = guidance_step(x, norm, idx, table, cfg)
    others = [i for i in range(18) if i not in (LAY.force, LAY.feed)]
    assert torch.equal(x2[..., others], x[..., others])
    assert torch.equal(x2[0], x[0]) and torch.equal(x2[2], x[2])
    assert not torch.equal(x2[1], x[1])


def test_guidance_runs_under_no_grad_and_clamps_its_step(table):
    cfg = ConstraintConfig(gamma_R=100.0, gamma_P=1.0, max_guidance_step=0.05)
    norm = Affine()
    x = _sample(2)
    with torch.no_grad():
        x2, info = guidance_step(x, norm, torch.full((x.shape[0],), 1), table, cfg)
    assert not x2.requires_grad
    assert info.max_change <= 0.05 + 1e-12
    assert float((x2 - x).abs().max()) <= 0.05 + 1e-12


def test_guidance_leaves_a_non_finite_entry_where_it_is(table):
    """A NaN in a sampled chunk gets no step (nor do its neighbours through the rate term get a NaN
    one), and a prev of the wrong shape is refused with the shape it needs."""
    norm = Affine()
    x = _sample(4)
    x[0, 5, LAY.force] = float("nan")
    x2, _ = guidance_step(x, norm, torch.full((x.shape[0],), 1), table, ConstraintConfig())
    assert math.isnan(float(x2[0, 5, LAY.force]))
    x2[0, 5, LAY.force] = 0.0
    assert torch.isfinite(x2).all() and not torch.equal(x2[0, :, LAY.feed], x[0, :, LAY.feed])
    with pytest.raises(ValueError, match=r"prev must be \(B, 2\)"):
        guidance_step(x, norm, torch.full((x.shape[0],), 1), table, ConstraintConfig(), prev=torch.ones(3))


def test_autograd_through_the_normaliser_matches_the_explicit_chain_rule(table):
    cfg = ConstraintConfig(gamma_R=1.0, gamma_P=0.0, max_guidance_step=None)
    norm = Affine()
    x = _sample(3, B=4)
    idx = torch.full((4,), 1)
    x2, _ = guidance_step(x, norm, idx, table, cfg)
    F, v = (t.detach().requires_grad_(True) for t in _fv(norm, x))
    E = constraint_energies(F, v, idx, table, cfg).E_R.sum()
    gF, gv = torch.autograd.grad(E, (F, v))
    expect_F = -grad_to_normalised(gF, norm.low[LAY.force], norm.high[LAY.force])
    expect_v = -grad_to_normalised(gv, norm.low[LAY.feed], norm.high[LAY.feed])
    torch.testing.assert_close(x2[..., LAY.force] - x[..., LAY.force], expect_F)
    torch.testing.assert_close(x2[..., LAY.feed] - x[..., LAY.feed], expect_v)


def test_energies_by_hand(table):
    cfg = ConstraintConfig(horizon=3, weights=(1.0, 2.0, 0.0))
    stage = torch.tensor([1])
    # on target: F = 10 N, v on the calibrated iso-curve at the 2000 rpm preset (C_bar = 1, target 1 um)
    F = torch.tensor([[10.0, 10.0, 10.0]], dtype=torch.float64)
    v = torch.full((1, 3), 0.04, dtype=torch.float64)
    en = constraint_energies(F, v, stage, table, cfg)
    assert float(en.E_R) == pytest.approx(0.0, abs=1e-12)
    assert float(en.E_P) == 0.0
    # feed doubled on step 2: error gamma log 2 weighted 2; step 3 weight 0
    v2 = torch.tensor([[0.04, 0.08, 0.08]], dtype=torch.float64)
    en = constraint_energies(F, v2, stage, table, cfg)
    assert float(en.E_R) == pytest.approx(2 * (0.33 * math.log(2)) ** 2)
    # bounds: v = 0.08 > 0.06 on two steps, scaled by the feed band width 0.052
    assert float(en.E_B) == pytest.approx(2 * (0.02 / 0.052) ** 2)
    # rate: |0.08 - 0.04| = 0.04 > 0.02 on step 2; no previous step given -> step 1 unlinked
    assert float(en.E_D) == pytest.approx((0.02 / 0.052) ** 2)
    prev = torch.tensor([[4.0, 0.04]], dtype=torch.float64)   # 6 N below step 1 (limit 3 N)
    en = constraint_energies(F, v2, stage, table, cfg, prev)
    assert float(en.E_D) == pytest.approx((0.02 / 0.052) ** 2 + (3.0 / 21.0) ** 2)


def test_energies_vanish_for_non_process_stages_and_disabled_terms(table):
    F = torch.full((2, 16), 50.0, dtype=torch.float64)
    v = torch.full((2, 16), 0.2, dtype=torch.float64)
    en = constraint_energies(F, v, torch.tensor([0, 4]), table, ConstraintConfig())
    assert float(en.E_R.abs().sum() + en.E_P.abs().sum()) == 0.0
    en = constraint_energies(F, v, torch.tensor([1, 2]), table, ConstraintConfig(use_roughness=False))
    assert float(en.E_R.abs().sum()) == 0.0 and float(en.E_P.min()) > 0
    en = constraint_energies(F, v, torch.tensor([1, 2]), table, ConstraintConfig(use_feasibility=False))
    assert float(en.E_P.abs().sum()) == 0.0 and float(en.E_R.min()) > 0


def test_predicted_log_ra_uses_the_preset_and_the_calibrated_coefficient(table):
    F = torch.tensor([[10.0, 20.0]], dtype=torch.float64)
    v = torch.tensor([[0.04, 0.02]], dtype=torch.float64)
    got = predicted_log_ra(F, v, torch.tensor([2]), table)
    expect = torch.tensor([[0.06, 0.06 - 0.16 * math.log(2) + 0.33 * math.log(0.5)]], dtype=torch.float64)
    torch.testing.assert_close(got, expect)


def test_guidance_with_the_diffusion_core_normaliser(table):
    normalizer = pytest.importorskip("srdp_bench.diffusion.normalizer")
    norm = normalizer.MinMaxNormalizer(Affine().low.float(), Affine().high.float())
    x = _sample(5).float()
    t32 = ProcessModel.load("coating", CalibratedLaw(
        task="coating", task_version=load_task_config("coating").version, alpha=-0.16, beta=-0.28, gamma=0.33,
        log_C={"square_hole_polishing": 0.0, "circular_hole_polishing": 0.06}, F_ref=10.0, omega_ref=2000.0,
        v_ref=0.04, residual_std=0.05)).table()
    idx = torch.full((x.shape[0],), 1)
    cfg = ConstraintConfig(gamma_P=0.0)
    before = constraint_energies(*_fv(norm, x), idx, t32, cfg).E_R
    x2, _ = guidance_step(x, norm, idx, t32, cfg)
    after = constraint_energies(*_fv(norm, x2), idx, t32, cfg).E_R
    assert x2.dtype == torch.float32 and bool((after < before).all())


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), linked=st.booleans(), terms=st.sampled_from(["both", "rough", "feas"]),
       masked=st.booleans())
def test_closed_form_gradients_equal_autograd_through_the_energies(table, seed, linked, terms, masked):
    cfg = ConstraintConfig(gamma_R=0.3, gamma_P=0.1, use_roughness=terms != "feas", use_feasibility=terms != "rough",
                           weights=tuple(1.0 + 0.1 * i for i in range(16)))
    norm = Affine()
    x = _sample(seed, B=6, lo=-1.4, hi=1.4)              # out of the bands and big jumps included
    idx = torch.tensor([0, 1, 2, 1, 2, 4])               # process and non-process stages mixed
    g = torch.Generator().manual_seed(seed)
    prev = torch.stack([8 + 20 * torch.rand(6, generator=g, dtype=torch.float64),
                        0.01 + 0.05 * torch.rand(6, generator=g, dtype=torch.float64)], -1)
    if not linked:
        prev[::2] = float("nan")                          # some chunks unlinked
    active = (torch.rand(6, 16, generator=g) < 0.7) if masked else None   # the steps the constraints cover
    F, v = (t.detach().requires_grad_(True) for t in _fv(norm, x))
    en = constraint_energies(F, v, idx, table, cfg, prev, active)
    total = cfg.gamma_R * en.E_R.sum() * cfg.use_roughness + cfg.gamma_P * en.E_P.sum() * cfg.use_feasibility
    want_F, want_v = torch.autograd.grad(total, (F, v), allow_unused=True)
    plan = GuidancePlan(idx, table, cfg, *F.shape, prev)
    g = plan.gradients(np.stack([F.detach().numpy(), v.detach().numpy()], 1), None if active is None else active.numpy())
    got_F, got_v = torch.as_tensor(g[:, 0]), torch.as_tensor(g[:, 1])
    torch.testing.assert_close(got_F, want_F if want_F is not None else torch.zeros_like(got_F))
    torch.testing.assert_close(got_v, want_v if want_v is not None else torch.zeros_like(got_v))
    assert float(got_F[0].abs().max()) == 0.0 and float(got_F[5].abs().max()) == 0.0   # non-process rows


def test_guidance_leaves_uncovered_steps_alone(table):
    """Steps outside the ``active`` mask (SRDP: not in the env's process mode) keep their values and
    add no energy; a rate term needs both of its steps covered."""
    cfg = ConstraintConfig(gamma_R=0.3, gamma_P=0.1)
    norm = Affine()
    x = _sample(7, B=2, lo=-1.2, hi=1.2)
    idx = torch.tensor([1, 2])
    prev = torch.tensor([[10.0, 0.03], [10.0, 0.03]], dtype=torch.float64)
    active = torch.ones(2, 16, dtype=torch.bool)
    active[0, 4:9] = False
    active[1] = False
    out, info = guidance_step(x, norm, idx, table, cfg, prev, active=active)
    assert torch.equal(out[0, 4:9], x[0, 4:9]) and torch.equal(out[1], x[1])
    assert not torch.equal(out[0, :4], x[0, :4])
    assert float(info.energies.E_R[1]) == float(info.energies.E_P[1]) == 0.0
    F, v = _fv(norm, x)
    alone = constraint_energies(F[:1, 9:], v[:1, 9:], idx[:1], table, cfg)   # the run after the gap: no link
    head = constraint_energies(F[:1, :4], v[:1, :4], idx[:1], table, cfg, prev[:1])
    torch.testing.assert_close(info.energies.E_P[:1], alone.E_P + head.E_P)
    torch.testing.assert_close(info.energies.E_R[:1], alone.E_R + head.E_R)



@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), linked=st.booleans(), covered=st.sampled_from(["all", "some", "none"]),
       layout=st.sampled_from([(14, 13), (13, 14), (14, 10)]))
def test_guidance_bits_do_not_depend_on_how_the_plan_and_columns_are_read(table, seed, linked, covered, layout):
    """The plan built from the table's cached columns equals one built from gathered rows, an
    all-covered mask equals no mask, and adjacent F, v columns (read as a view, in either order)
    give the bits that a list index gives."""
    cfg = ConstraintConfig(gamma_R=0.3, gamma_P=0.1)
    lay = ActionLayout(force=layout[0], feed=layout[1], omega=16)
    norm = Affine()
    norm.high[lay.force], norm.high[lay.feed] = 30.0, 0.07
    x = _sample(seed, B=3, lo=-1.4, hi=1.4).float()
    idx = torch.tensor([1, 2, 4])
    g = torch.Generator().manual_seed(seed)
    prev = torch.tensor([[12.0, 0.03], [9.0, 0.02], [10.0, 0.03]], dtype=torch.float64) if linked else None
    active = {"all": torch.ones(3, 16, dtype=torch.bool), "none": None,
              "some": torch.rand(3, 16, generator=g) < 0.6}[covered]
    cached = GuidancePlan(idx, table, cfg, 3, 16, prev)
    gathered = GuidancePlan(idx, table, cfg, 3, 16, prev, table.gather(idx))
    out, _ = guidance_step(x, norm, idx, table, cfg, prev, lay, active=active, plan=cached, with_info=False)
    ref, _ = guidance_step(x, norm, idx, table, cfg, prev, lay, active=active, plan=gathered, with_info=False)
    assert torch.equal(out, ref)
    if covered == "all":
        bare, _ = guidance_step(x, norm, idx, table, cfg, prev, lay, plan=gathered, with_info=False)
        assert torch.equal(out, bare)
    # the list-index reference: the columns read and written by fancy indexing
    cols = [lay.force, lay.feed]
    half = (norm.high - norm.low)[cols].numpy().reshape(1, 2, 1) / 2
    xn = x.numpy()
    X = xn[..., cols].transpose(0, 2, 1) * half + (norm.low[cols].numpy().reshape(1, 2, 1) + half)
    d = np.clip(-half * gathered.gradients(X, None if active is None else active.numpy()), -0.25, 0.25)
    want = xn.copy()
    want[..., cols] += d.transpose(0, 2, 1).astype(np.float32)
    assert np.array_equal(out.numpy(), want)
