"""Unit tests of the process simulation, the stage tracker and the action sanitiser (no physics)."""

import math

import torch

from srdp_bench.tasks.coating_polishing import TASK_FLAGS, TASK_RAW
from srdp_bench.tasks.polishing_env import SHARED_FLAGS, SHARED_RAW
from srdp_bench.tasks.process_controller import ACTION_DIM, action_bounds, sanitize
from srdp_bench.tasks.process_sim import HoleBandGeometry, ProcessRates, RoughnessLaw, SurfaceRegion
from srdp_bench.tasks.stage_tracker import CATEGORY_CODES, StageTracker
from srdp_bench.tasks.task_config import load_task_config

CFG = load_task_config("coating")
LAW = RoughnessLaw(1.0, -0.16, -0.28, 0.33, 10.0, 2000.0, 0.03)


def test_law_is_the_papers_power_law_and_feed_for_inverts_it():
    assert math.isclose(float(LAW.ra_eq(10.0, 2000.0, 0.03)), 1.0, rel_tol=1e-6)
    ra = float(LAW.ra_eq(20.0, 1000.0, 0.06))
    assert math.isclose(ra, 2**-0.16 * 0.5**-0.28 * 2**0.33, rel_tol=1e-5)
    v = LAW.feed_for(0.9, 15.0, 2000.0, stage_factor=1.06)
    assert math.isclose(float(LAW.ra_eq(15.0, 2000.0, v, C=1.06)), 0.9, rel_tol=1e-5)


def test_offset_curves_keep_their_distance_from_the_edge():
    for shape, size in (("square", 0.04), ("circle", 0.02)):
        g = HoleBandGeometry(shape, (0.03, -0.05), size)
        pts = g.offset_point(torch.linspace(0, 1, 400)[:-1], 0.015)
        d = g.edge_distance(pts)
        assert torch.allclose(d, torch.full_like(d, 0.015), atol=1e-5)
        step = torch.linalg.norm(pts.diff(dim=0), dim=-1)
        assert float(step.max()) < 1.5 * g.perimeter(0.015) / 399


def _region(n=1):
    g = HoleBandGeometry("circle", (0.0, 0.0), 0.02)
    r = SurfaceRegion("c", g, (0.004, 0.026), 0.003, 8, n)
    r.reset(torch.arange(n), torch.full((n, r.num_cells), 3.0), torch.ones(n, r.num_cells))
    return r


def test_polishing_relaxes_roughness_toward_equilibrium_and_removes_material():
    r = _region()
    rates = ProcessRates(preston=8.5e-5, relax_depth=0.9, dust_per_um=1.0, pickup_rate=6.0)
    centre = r.geometry.offset_point(torch.tensor([0.0]), 0.015)
    w = r.patch_weights(centre, 0.015)
    assert 0 < int(w.sum()) < r.num_cells
    for _ in range(60):
        r.polish(w, torch.tensor([[1.0]]), torch.tensor([10.0]), torch.tensor([2000.0]), 0.05, rates)
    under = w[0] > 0
    assert torch.allclose(r.ra[0, under], torch.ones(int(under.sum())), atol=0.05)
    assert torch.all(r.ra[0, ~under] == 3.0)
    assert float(r.depth[0, under].min()) > 4.0 and float(r.dust_fraction()[0]) == 1.0
    r.vacuum(w, 1.0, rates)
    assert float(r.dust_fraction()[0]) < 0.01


def test_sanitize_clips_and_counts_nonfinite_and_out_of_range():
    lo, hi = action_bounds(CFG["action"])
    a = torch.zeros(1, ACTION_DIM)
    a[0, 0], a[0, 1], a[0, 13], a[0, 14] = float("nan"), float("inf"), 1e9, -5.0
    clean, nonfinite, clipped = sanitize(a, lo, hi)
    assert torch.isfinite(clean).all() and (clean >= lo).all() and (clean <= hi).all()
    assert int(nonfinite[0]) == 2 and int(clipped[0]) == 2


def _tracker():
    return StageTracker(CFG.stages, CFG.failure_rules, SHARED_FLAGS + TASK_FLAGS, SHARED_RAW + TASK_RAW, 1, CFG.dt)


def _ok(stage, mask):
    return torch.ones_like(mask), {}, {}


def test_tracker_judges_transitions_and_out_of_order_activity():
    tr = _tracker()
    S = tr.num_stages
    act = torch.zeros(1, S, dtype=torch.bool)
    act[0, 0] = True
    tr.step(act, torch.tensor([True]), _ok)          # stabilisation completes
    assert int(tr.stage[0]) == 1 and bool(tr.success[0, 0])
    act = torch.zeros(1, S, dtype=torch.bool)
    act[0, 4] = True                                   # cleaning before polishing
    tr.step(act, torch.tensor([False]), _ok)
    assert bool(tr.trans_done[0, 1]) and not bool(tr.trans_success[0, 1]) and int(tr.trans_reason[0, 1]) == 1
    assert int(tr.transition_failure_category()[0, 1]) == CATEGORY_CODES["STF"]


def test_tracker_times_out_a_never_started_stage_as_stage_switching_failure():
    tr = _tracker()
    none = torch.zeros(1, tr.num_stages, dtype=torch.bool)
    steps = int(CFG.stages[0].time_limit / CFG.dt) + 2
    for _ in range(steps):
        tr.step(none, torch.tensor([False]), lambda s, m: (torch.zeros_like(m), {}, {}))
    assert int(tr.stage[0]) == 1 and not bool(tr.success[0, 0])
    assert int(tr.category[0, 0]) == CATEGORY_CODES["STF"]


def test_vibration_reads_the_oscillation_at_the_excitation_not_a_shift_of_the_sag():
    from srdp_bench.tasks.polishing_env import PolishingTaskEnv

    cfg = load_task_config("inner")
    window, f, dt = cfg["mount"]["vibration_window"], cfg["mount"]["excite_freq"], cfg.dt
    rows = PolishingTaskEnv._lockin_rows(window, f, dt)
    t = torch.arange(window) * dt
    amplitude = lambda z: float(torch.linalg.norm(z.unsqueeze(0) @ rows))
    # a steady 0.4 mm oscillation on a 6 mm sag, any phase: read as 0.4 mm
    for phase in (0.0, 1.0, 2.5):
        z = -0.006 + 0.0004 * torch.sin(2 * math.pi * f * t + phase)
        assert abs(amplitude(z) - 0.0004) < 1e-6
    # the disc touching down: the sag steps by 3 mm somewhere in the window, at most an eighth of
    # it reads as vibration (the step-difference RMS read 0.21 of it wherever it fell)
    for at in range(1, window):
        z = torch.full((window,), -0.006)
        z[at:] -= 0.003
        assert amplitude(z) < 0.125 * 0.003, at
    # the same step on top of the oscillation still reads close to the oscillation
    z = -0.006 + 0.0004 * torch.sin(2 * math.pi * f * t) - 0.003 * (t >= 0.5)
    assert abs(amplitude(z) - 0.0004) < 0.0003
