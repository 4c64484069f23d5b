"""The minimum-change projection onto Omega = Omega_R ∩ Omega_P (srdp_bench.srdp.constraints).

Property tests (hypothesis) on random stage data: the result lies in Omega whenever Omega is
non-empty (built non-empty by construction), its change is minimal against brute-force grid
searches (H = 1 and H = 2), projecting twice changes nothing, and an empty Omega gives the flag and
the nearest point under the documented semantics (least L1 violation in log space, then nearest).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from srdp_bench.process_model import CalibratedLaw, ProcessModel
from srdp_bench.srdp.constraint_config import RATE_MARGIN
from srdp_bench.srdp.constraints import (ActionLayout, ChunkParams, ChunkProjector, ConstraintConfig,
                                         exact_violation, project_actions, project_box_strip, project_chunk)
from srdp_bench.tasks.task_config import load_task_config

FEAS = 1e-4   # ConstraintConfig.feas_tol default
PROPS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def projectors():
    out = {H: ChunkProjector(ConstraintConfig(horizon=H)) for H in (1, 2, 16)}
    out["2-converged"] = ChunkProjector(ConstraintConfig(horizon=2, sqp_tol=1e-12, max_sqp_iters=50))
    return out


@st.composite
def feasible_case(draw, H: int, coarse: bool = False):
    """Stage data, a point known to be in Omega (a constant chunk at an anchor), and an input chunk.
    ``coarse``: narrower bands and looser rates, so a coarse brute-force grid has feasible points."""
    alpha = -draw(st.floats(0.05, 0.3))
    gamma = draw(st.floats(0.15, 0.45))
    F_min = draw(st.floats(2.0, 6.0))
    F_max = F_min * draw(st.floats(2.0, 3.0) if coarse else st.floats(3.0, 8.0))
    v_min = draw(st.floats(0.005, 0.015))
    v_max = v_min * draw(st.floats(2.0, 3.0) if coarse else st.floats(3.0, 8.0))
    dF = draw(st.floats(2.0, 5.0) if coarse else st.floats(0.3, 5.0))
    dv = draw(st.floats(0.004, 0.03) if coarse else st.floats(0.001, 0.03))
    tol = draw(st.floats(0.02, 0.2))
    aF = draw(st.floats(math.log(F_min), math.log(F_max)))
    av = draw(st.floats(math.log(v_min), math.log(v_max)))
    b = alpha * aF + gamma * av + draw(st.floats(-0.9, 0.9)) * tol
    linked = draw(st.booleans())
    F_prev = max(math.exp(aF) + draw(st.floats(-0.9, 0.9)) * dF, 1e-3) if linked else float("nan")
    v_prev = max(math.exp(av) + draw(st.floats(-0.9, 0.9)) * dv, 1e-5) if linked else float("nan")
    p = ChunkParams(alpha=alpha, gamma=gamma, b=b, tol=tol, F_min=F_min, F_max=F_max, v_min=v_min, v_max=v_max,
                    dF=dF, dv=dv, F_prev=F_prev, v_prev=v_prev)
    spread = draw(st.floats(0.0, 1.5))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    F0 = np.exp(aF + spread * rng.standard_normal(H))
    v0 = np.exp(av + spread * rng.standard_normal(H))
    return p, F0, v0, (aF, av)


def _obj(F, v, F0, v0):
    return float(((np.log(F) - np.log(F0)) ** 2).sum() + ((np.log(v) - np.log(v0)) ** 2).sum())


@PROPS
@given(data=st.data())
def test_result_lies_in_omega_when_omega_is_not_empty(projectors, data):
    H = data.draw(st.sampled_from([1, 2, 16]))
    p, F0, v0, (aF, av) = data.draw(feasible_case(H))
    F, v, infeasible, viol, _ = projectors[H].project_one(F0, v0, p)
    assert not infeasible, viol
    assert exact_violation(np.log(F), np.log(v), p, projectors[H].cfg) <= FEAS
    # never worse than the known member of Omega (the constant chunk at the anchor)
    anchor = _obj(np.full(H, math.exp(aF)), np.full(H, math.exp(av)), F0, v0)
    assert _obj(F, v, F0, v0) <= anchor + 1e-7


@PROPS
@given(data=st.data())
def test_projecting_twice_changes_nothing(projectors, data):
    H = data.draw(st.sampled_from([2, 16]))
    p, F0, v0, _ = data.draw(feasible_case(H))
    proj = projectors[H]
    F1, v1, inf1, _, _ = proj.project_one(F0, v0, p)
    F2, v2, inf2, _, _ = proj.project_one(F1, v1, p)
    assert not inf1 and not inf2
    np.testing.assert_allclose(np.log(F2), np.log(F1), atol=1e-6)
    np.testing.assert_allclose(np.log(v2), np.log(v1), atol=1e-6)


# The projector meets the rate and link limits with a margin of RATE_MARGIN x qp_eps log units (so
# that a solver's residual stays inside them; see _QP), so a QP answer is minimal over Omega with its
# rate and link rows tightened by that margin, and a grid point inside the margin's sliver of the
# exact Omega can be closer by ~1e-6. The brute-force searches therefore search that tightened set,
# which contains the closed-form answers too (they are optimal over a relaxation and feasible).
MARGIN = RATE_MARGIN * ConstraintConfig().qp_eps


def _link_window(x_prev: float, d: float) -> tuple[float, float]:
    """The tightened log bounds of the first step against the last executed value x_prev (see _QP.base)."""
    hi = math.log(x_prev + d) - MARGIN
    lo = math.log(x_prev - d) + MARGIN if x_prev > d else -math.inf
    return lo, hi


def _within_rate(x_prev, x, d):
    """|e^x - e^x_prev| <= d, tightened by the margin: x <= log(e^x_prev + d) - m and back (log units)."""
    return (x <= np.log(np.exp(x_prev) + d) - MARGIN) & (x_prev <= np.log(np.exp(x) + d) - MARGIN)


def _grid_feasible(A, Bv, p):
    """Feasibility of grid points (log F, log v) for the first step, in the tightened Omega."""
    ok = np.abs(p.alpha * A + p.gamma * Bv - p.b) <= p.tol
    if p.linked:
        (lo_a, hi_a), (lo_b, hi_b) = _link_window(p.F_prev, p.dF), _link_window(p.v_prev, p.dv)
        ok &= (A >= lo_a) & (A <= hi_a) & (Bv >= lo_b) & (Bv <= hi_b)
    return ok


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_minimal_change_against_brute_force_h1(projectors, data):
    p, F0, v0, _ = data.draw(feasible_case(1))
    _check_minimal_h1(projectors[1], p, F0, v0)


def test_minimal_change_at_a_binding_link(projectors):
    """A draw that once failed against the exact Omega: the link's upper bound binds, and a grid
    point inside the margin's sliver was 8.6e-7 closer. The answer sits the margin inside the bound."""
    p = ChunkParams(alpha=-0.25, gamma=0.25, b=-1.5, tol=0.125, F_min=2.0, F_max=7.263501239689466,
                    v_min=0.0078125, v_max=0.0234375, dF=0.3, dv=0.015625,
                    F_prev=4.486773775562989, v_prev=0.011108996538242306)
    F0, v0 = np.array([5.08212876]), np.array([0.00973425])
    F = _check_minimal_h1(projectors[1], p, F0, v0)
    assert math.log(p.F_prev + p.dF) - math.log(F[0]) == pytest.approx(MARGIN, rel=1e-6)


def test_closed_form_within_feas_tol_of_the_link_is_the_answer(projectors):
    """A draw whose closed-form projection (no rate rows) lands 9e-6 of dF past the link: within
    feas_tol it is accepted as it is (no QP), feasible and minimal."""
    p = ChunkParams(alpha=-0.06717754667798133, gamma=0.275390625, b=-1.2584611621467912, tol=0.06,
                    F_min=2.0, F_max=12.0, v_min=0.0078125, v_max=0.0234375, dF=4.0, dv=0.015625,
                    F_prev=10.335472397303887, v_prev=0.01831563888873418)
    F0, v0 = np.array([6.26463687]), np.array([0.02116417])
    F = _check_minimal_h1(projectors[1], p, F0, v0)
    _, _, infeasible, viol, n_qp = projectors[1].project_one(F0, v0, p)
    assert n_qp == 0 and not infeasible and 0.0 < viol <= FEAS
    assert p.F_prev - float(F[0]) > p.dF


def _check_minimal_h1(projector, p, F0, v0):
    """The H = 1 projection is feasible and no grid point of the tightened Omega is closer; returns F."""
    F, v, infeasible, _, _ = projector.project_one(F0, v0, p)
    assert not infeasible
    n = 301
    A, Bv = np.meshgrid(np.linspace(math.log(p.F_min), math.log(p.F_max), n),
                        np.linspace(math.log(p.v_min), math.log(p.v_max), n), indexing="ij")
    ok = _grid_feasible(A, Bv, p)
    d = (A - math.log(F0[0])) ** 2 + (Bv - math.log(v0[0])) ** 2
    ours = _obj(F, v, F0, v0)
    assert ok.any(), "the grid is too coarse to test this case"
    if ok.any():
        best = float(d[ok].min())
        assert ours <= best + 1e-7          # no feasible grid point is closer
        # and ours is no closer than Omega allows: it is itself feasible (the strip and bands to
        # round-off; the link to feas_tol, within which the closed form is accepted without a QP).
        # A grid-resolution bound cannot say this: where the strip meets the rate window at a sharp
        # angle, the nearest grid point inside is many grid steps from the corner optimum.
        a, b = math.log(float(F[0])), math.log(float(v[0]))
        assert abs(p.alpha * a + p.gamma * b - p.b) <= p.tol + 1e-9
        if p.linked:
            assert abs(float(F[0]) - p.F_prev) <= p.dF * (1 + FEAS)
            assert abs(float(v[0]) - p.v_prev) <= p.dv * (1 + FEAS)
        assert p.F_min * (1 - 1e-9) <= float(F[0]) <= p.F_max * (1 + 1e-9)
        assert p.v_min * (1 - 1e-9) <= float(v[0]) <= p.v_max * (1 + 1e-9)
    return F


@settings(max_examples=15, deadline=None)
@given(data=st.data())
def test_minimal_change_against_brute_force_h2(projectors, data):
    """The QP sequence run to convergence beats every grid point; the default stops within its
    documented tolerance of it (re-linearising gains less than sqp_tol of the objective: a draw with
    an objective of 12.2 stopped 4.4e-5 above the converged point, which a grid point undercut)."""
    p, F0, v0, _ = data.draw(feasible_case(2, coarse=True))
    F, v, infeasible, _, _ = projectors["2-converged"].project_one(F0, v0, p)
    assert not infeasible
    F_d, v_d, infeasible_d, _, _ = projectors[2].project_one(F0, v0, p)
    assert not infeasible_d
    ours, default = _obj(F, v, F0, v0), _obj(F_d, v_d, F0, v0)
    assert default <= ours * (1 + 10 * projectors[2].cfg.sqp_tol) + 1e-9
    n = 41
    ga = np.linspace(math.log(p.F_min), math.log(p.F_max), n)
    gb = np.linspace(math.log(p.v_min), math.log(p.v_max), n)
    A1, B1 = np.meshgrid(ga, gb, indexing="ij")
    ok1 = _grid_feasible(A1, B1, p)
    d1 = (A1 - math.log(F0[0])) ** 2 + (B1 - math.log(v0[0])) ** 2
    strip2 = np.abs(p.alpha * A1 + p.gamma * B1 - p.b) <= p.tol
    d2 = (A1 - math.log(F0[1])) ** 2 + (B1 - math.log(v0[1])) ** 2
    i1, i2 = np.flatnonzero(ok1), np.flatnonzero(strip2)
    assert len(i1) and len(i2), "the grid is too coarse to test this case"
    a1, b1, a2, b2 = A1.ravel()[i1], B1.ravel()[i1], A1.ravel()[i2], B1.ravel()[i2]
    rate = _within_rate(a1[:, None], a2[None, :], p.dF) & _within_rate(b1[:, None], b2[None, :], p.dv)
    total = d1.ravel()[i1][:, None] + d2.ravel()[i2][None, :]
    assert rate.any(), "the grid is too coarse to test this case"
    assert ours <= float(total[rate].min()) + 1e-7


def test_default_sequence_stops_within_its_tolerance_on_a_near_tie(projectors):
    """The H = 2 draw where one QP stopped 4.4e-5 (3.6e-6 relative) above the converged sequence,
    and a grid point fell between the two."""
    p = ChunkParams(alpha=-0.25, gamma=0.25, b=-1.1171875, tol=0.125, F_min=2.0, F_max=4.0,
                    v_min=0.013671875, v_max=0.03209686279296875, dF=2.0, dv=0.013671875)
    F0, v0 = np.array([0.2518704, 0.39384392]), np.array([0.32077719, 0.01758645])
    Fd, vd, inf_d, _, n_d = projectors[2].project_one(F0, v0, p)
    Fc, vc, inf_c, _, n_c = projectors["2-converged"].project_one(F0, v0, p)
    default, converged = _obj(Fd, vd, F0, v0), _obj(Fc, vc, F0, v0)
    assert not inf_d and not inf_c and n_d < n_c
    assert converged < default <= converged * (1 + 10 * projectors[2].cfg.sqp_tol)


def _corner_case(H, linked: bool):
    """The roughness strip misses the bands: b above the largest alpha log F + gamma log v."""
    p = ChunkParams(alpha=-0.16, gamma=0.33, b=-0.16 * math.log(4.0) + 0.33 * math.log(0.06) + 0.5, tol=0.1,
                    F_min=4.0, F_max=25.0, v_min=0.008, v_max=0.06, dF=3.0, dv=0.02,
                    F_prev=10.0 if linked else float("nan"), v_prev=0.03 if linked else float("nan"))
    return p


def test_empty_omega_gives_flag_and_the_corner(projectors):
    p = _corner_case(16, linked=False)
    rng = np.random.default_rng(0)
    F0, v0 = rng.uniform(5, 20, 16), rng.uniform(0.01, 0.05, 16)
    F, v, infeasible, viol, _ = projectors[16].project_one(F0, v0, p)
    assert infeasible and viol > 0.1
    np.testing.assert_allclose(F, 4.0, rtol=1e-6)    # least violation of the strip: F_min, v_max
    np.testing.assert_allclose(v, 0.06, rtol=1e-6)


@settings(max_examples=15, deadline=None)
@given(F0=st.floats(2.0, 40.0), v0=st.floats(0.004, 0.09), F_prev=st.floats(0.0, 30.0), v_prev=st.floats(0.0, 0.08),
       shift=st.floats(0.3, 1.5))
def test_empty_omega_nearest_point_h1_brute_force(projectors, F0, v0, F_prev, v_prev, shift):
    """H = 1, linked: the slack problem's optimum (weighted L1 violation in log space + change),
    against a brute-force grid over the bands."""
    proj = projectors[1]
    w = proj.cfg.slack_weight
    p = ChunkParams(alpha=-0.16, gamma=0.33, b=-0.16 * math.log(4.0) + 0.33 * math.log(0.06) + shift, tol=0.1,
                    F_min=4.0, F_max=25.0, v_min=0.008, v_max=0.06, dF=3.0, dv=0.02, F_prev=F_prev, v_prev=v_prev)
    F, v, infeasible, _, _ = proj.project_one(np.array([F0]), np.array([v0]), p)
    assert infeasible
    assert p.F_min - 1e-9 <= F[0] <= p.F_max + 1e-9 and p.v_min - 1e-9 <= v[0] <= p.v_max + 1e-9

    def penalised(a, b):     # the link rows as the projector states them: tightened by the margin
        s = np.maximum(np.abs(p.alpha * a + p.gamma * b - p.b) - p.tol, 0.0)
        for x, x0, d in ((a, F_prev, p.dF), (b, v_prev, p.dv)):
            lo, hi = _link_window(x0, d)
            s = s + np.maximum(x - hi, 0.0) + np.maximum(lo - x, 0.0)
        return w * s + (a - math.log(F0)) ** 2 + (b - math.log(v0)) ** 2

    n = 401
    A, Bv = np.meshgrid(np.linspace(math.log(4.0), math.log(25.0), n), np.linspace(math.log(0.008), math.log(0.06), n),
                        indexing="ij")
    best = float(penalised(A, Bv).min())
    ours = float(penalised(np.log(F[0]), np.log(v[0])))
    assert ours <= best + 1e-6 * max(1.0, best)


def test_empty_omega_nearest_point_where_a_band_edge_meets_the_link(projectors):
    """A draw where v_max = v_prev + dv: the answer sits the margin inside v_max (0.0599994), which
    the exact link's objective scored 3.3e-4 above the grid's v_max."""
    test_empty_omega_nearest_point_h1_brute_force.hypothesis.inner_test(
        projectors, F0=2.0, v0=0.0625, F_prev=0.0, v_prev=0.04, shift=1.0)


def test_stage_entry_from_zero_force_is_flagged_and_ramps(projectors):
    """prev = (0, 0) (the stage starts from no contact): the first step cannot reach the force band
    within one rate step; the bands hold, the rate is exceeded as little as possible."""
    p = ChunkParams(alpha=-0.16, gamma=0.33, b=-1.43, tol=0.11, F_min=4.0, F_max=25.0, v_min=0.008, v_max=0.06,
                    dF=3.0, dv=0.02, F_prev=0.0, v_prev=0.0)
    F0, v0 = np.full(16, 12.0), np.full(16, 0.04)
    F, v, infeasible, viol, _ = projectors[16].project_one(F0, v0, p)
    assert infeasible
    assert F[0] == pytest.approx(4.0, rel=1e-6)
    assert viol == pytest.approx(4.0 / 3.0 - 1.0, rel=1e-3)
    assert np.all(np.abs(np.diff(F)) <= 3.0 + 1e-6) and np.all(np.abs(np.diff(v)) <= 0.02 + 1e-8)
    assert np.all(F >= 4.0 - 1e-9) and np.all(v >= 0.008 - 1e-12)


def test_box_strip_closed_form_against_brute_force():
    rng = np.random.default_rng(1)
    lo, hi = (math.log(4.0), math.log(0.008)), (math.log(25.0), math.log(0.06))
    A, Bv = np.meshgrid(np.linspace(lo[0], hi[0], 501), np.linspace(lo[1], hi[1], 501), indexing="ij")
    for _ in range(60):
        al, ga = -rng.uniform(0.05, 0.3), rng.uniform(0.1, 0.5)
        c, tol = rng.uniform(-3.0, 0.5), rng.uniform(0.02, 0.3)
        y0 = rng.uniform([-1.0, -7.0], [5.0, -1.5])
        a, b = project_box_strip(np.array([y0[0]]), np.array([y0[1]]), al, ga, c - tol, c + tol, lo, hi)
        viol = np.maximum(np.abs(al * A + ga * Bv - c) - tol, 0.0)
        d = (A - y0[0]) ** 2 + (Bv - y0[1]) ** 2
        ours = float((a[0] - y0[0]) ** 2 + (b[0] - y0[1]) ** 2)
        ours_v = max(abs(al * a[0] + ga * b[0] - c) - tol, 0.0)
        if (viol == 0).any():
            assert ours_v <= 1e-12 and ours <= float(d[viol == 0].min()) + 1e-12
        else:
            assert ours_v <= float(viol.min()) + 1e-12


def test_box_strip_without_box_is_the_strip_projection():
    a, b = project_box_strip(np.array([0.0]), np.array([0.0]), -0.2, 0.3, 0.5, 0.7, (-np.inf, -np.inf), (np.inf, np.inf))
    s = -0.2 * a[0] + 0.3 * b[0]
    assert s == pytest.approx(0.5)
    assert a[0] / b[0] == pytest.approx(-0.2 / 0.3)   # moved along the normal


def test_backends_agree():
    """DAQP (default), the persistent OSQP problems alone, and qpsolvers/OSQP give the same projection."""
    rng = np.random.default_rng(3)
    projectors = {b: ChunkProjector(ConstraintConfig(backend=b)) for b in ("daqp", "osqp", "qpsolvers")}
    p = ChunkParams(alpha=-0.16, gamma=0.33, b=-1.43, tol=0.11, F_min=4.0, F_max=25.0, v_min=0.008, v_max=0.06,
                    dF=3.0, dv=0.02, F_prev=10.0, v_prev=0.03)
    for _ in range(3):
        F0, v0 = rng.uniform(4, 29, 16), rng.uniform(0.005, 0.065, 16)
        out = {b: proj.project_one(F0, v0, p) for b, proj in projectors.items()}
        Fd, vd = out["daqp"][:2]
        for b, (F, v, infeasible, _, n_qp) in out.items():
            assert n_qp > 0 and not infeasible, b                # the rate rows bind: the QP path ran
            np.testing.assert_allclose(np.log(F), np.log(Fd), atol=1e-3, err_msg=b)
            np.testing.assert_allclose(np.log(v), np.log(vd), atol=1e-3, err_msg=b)
    assert projectors["daqp"]._hard.daqp_solves > 0 and projectors["osqp"]._hard.daqp_solves == 0
    assert projectors["osqp"]._hard.iterations > 0


@pytest.fixture(scope="module")
def coating_table():
    cfg = load_task_config("coating")
    law = CalibratedLaw(task="coating", task_version=cfg.version, alpha=-0.16, beta=-0.28, gamma=0.33,
                        log_C={"square_hole_polishing": 0.0, "circular_hole_polishing": 0.06},
                        F_ref=10.0, omega_ref=2000.0, v_ref=0.04, residual_std=0.05)
    return ProcessModel.load("coating", law).table(dtype=torch.float64)


def test_batch_projection_skips_non_process_stages_and_uses_the_stage_tolerance(coating_table):
    cfg = ConstraintConfig()
    g = torch.Generator().manual_seed(0)
    F = 4 + 25 * torch.rand(3, 16, generator=g, dtype=torch.float64)
    v = 0.005 + 0.06 * torch.rand(3, 16, generator=g, dtype=torch.float64)
    stage = torch.tensor([0, 1, 2])           # stabilisation (not a process stage), square, circle
    prev = torch.tensor([[10.0, 0.03], [10.0, 0.03], [float("nan"), float("nan")]], dtype=torch.float64)
    res = project_chunk(F, v, stage, coating_table, cfg, prev)
    assert res.skipped.tolist() == [True, False, False]
    assert torch.equal(res.F[0], F[0]) and torch.equal(res.v[0], v[0])
    assert not res.infeasible.any()
    tol = cfg.tolerance_scale * 0.22
    log_ra = coating_table.log_C_bar[stage[1:], None] + coating_table.alpha * torch.log(res.F[1:] / 10.0) \
        + coating_table.gamma * torch.log(res.v[1:] / 0.04)
    assert float((log_ra - math.log(1.0)).abs().max()) <= tol + 1e-6
    assert float((res.F[1].diff().abs()).max()) <= 3.0 + 1e-6 and float((res.F[1, 0] - 10.0).abs()) <= 3.0 + 1e-6


def test_project_actions_writes_back_only_force_and_feed(coating_table):
    class Affine:
        low = torch.zeros(18, dtype=torch.float64)
        high = torch.ones(18, dtype=torch.float64)
        high[14], high[13] = 40.0, 0.08

        def normalize(self, x):
            return 2 * (x - self.low) / (self.high - self.low) - 1

        def unnormalize(self, y):
            return (y + 1) * 0.5 * (self.high - self.low) + self.low

    norm = Affine()
    x = torch.rand(2, 16, 18, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 2 - 1
    proj = ChunkProjector(ConstraintConfig())
    out, res = project_actions(x, norm, torch.tensor([1, 2]), coating_table, proj)
    lay = ActionLayout()
    others = [i for i in range(18) if i not in (lay.force, lay.feed)]
    assert torch.equal(out[..., others], x[..., others])
    phys = norm.unnormalize(out)
    torch.testing.assert_close(phys[..., lay.force], res.F)
    torch.testing.assert_close(phys[..., lay.feed], res.v)
    # a record builds the same diagnostics later, whatever the caller does to x meanwhile
    out_r, record = project_actions(x, norm, torch.tensor([1, 2]), coating_table, proj, diagnostics="record")
    assert torch.equal(out_r, out)
    x.zero_()
    later = record.result()
    for name in ("F", "v", "infeasible", "violation", "iterations", "skipped"):
        assert torch.equal(getattr(later, name), getattr(res, name)), name
    assert project_actions(x, norm, torch.tensor([1, 2]), coating_table, proj, diagnostics="none")[1] is None
    with pytest.raises(ValueError, match="'result', 'record' or 'none'"):
        project_actions(x, norm, torch.tensor([1, 2]), coating_table, proj, diagnostics="all")


def test_ablation_switches():
    p = ChunkParams(alpha=-0.16, gamma=0.33, b=-1.43, tol=0.11, F_min=4.0, F_max=25.0, v_min=0.008, v_max=0.06,
                    dF=3.0, dv=0.02, F_prev=10.0, v_prev=0.03)
    F0, v0 = np.full(4, 30.0), np.full(4, 0.07)       # above both bands, off the strip
    no_rough = ChunkProjector(ConstraintConfig(horizon=4, use_roughness=False))
    F, v, inf, _, _ = no_rough.project_one(F0, v0, p)
    assert not inf and F.max() <= 25.0 + 1e-9 and abs(F[0] - 10.0) <= 3.0 + 1e-6   # bands and rates only
    no_feas = ChunkProjector(ConstraintConfig(horizon=4, use_feasibility=False))
    F, v, inf, _, _ = no_feas.project_one(F0, v0, p)
    assert not inf and np.all(np.abs(-0.16 * np.log(F) + 0.33 * np.log(v) - p.b) <= p.tol + 1e-9)
    assert F.max() > 25.0                                                          # bands ignored


@pytest.mark.parametrize("kwargs, msg", [
    (dict(gamma_R=0.01, gamma_P=0.02), "must exceed gamma_P"),
    (dict(gamma_R=0.02, gamma_P=0.02), "must exceed gamma_P"),
    (dict(k_c=-2), "k_c"),
    (dict(horizon=4, weights=(1.0, 1.0)), "weights has 2"),
    (dict(horizon=2, weights=(0.0, 0.0)), "not all 0"),
    (dict(tolerance_scale=0.0), "tolerance_scale"),
    (dict(tol_R=-0.1), "tol_R"),
    (dict(slack_weight=0.0), "slack_weight"),
    (dict(max_sqp_iters=0), "max_sqp_iters"),
    (dict(backend="cvxopt"), "backend"),
    (dict(horizon=8, projected_steps=9), "projected_steps"),
    (dict(projected_steps=0), "projected_steps"),
])
def test_config_validation(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        ConstraintConfig(**kwargs)


def test_config_phases():
    cfg = ConstraintConfig(k_c=10)
    assert [k for k in (90, 84, 12, 10, 6, 0) if cfg.guided(k)] == [90, 84, 12]
    assert [k for k in (90, 84, 12, 10, 6, 0) if cfg.projected(k)] == [10, 6, 0]
    assert [k for k in (10, 6, 0) if cfg.full_projection(k)] == [0]
    assert all(ConstraintConfig(rate_projection="every").full_projection(k) for k in (10, 6, 0))
    with pytest.raises(ValueError, match="rate_projection"):
        ConstraintConfig(rate_projection="sometimes")


def test_relaxed_projection_meets_bands_and_strip_without_a_qp(coating_table):
    cfg = ConstraintConfig()
    g = torch.Generator().manual_seed(5)
    F = 4 + 25 * torch.rand(2, 16, generator=g, dtype=torch.float64)          # jumps far above the rate limit
    v = 0.005 + 0.06 * torch.rand(2, 16, generator=g, dtype=torch.float64)
    prev = torch.tensor([[10.0, 0.03], [10.0, 0.03]], dtype=torch.float64)
    stage = torch.tensor([1, 2])
    proj = ChunkProjector(cfg)
    relaxed = proj(F, v, stage, coating_table, prev, relaxed_only=True)
    full = proj(F, v, stage, coating_table, prev)
    assert int(relaxed.iterations.sum()) == 0 and int(full.iterations.sum()) > 0
    assert not relaxed.infeasible.any() and not full.infeasible.any()
    for res in (relaxed, full):
        log_ra = coating_table.log_C_bar[stage, None] + coating_table.alpha * torch.log(res.F / 10.0) \
            + coating_table.gamma * torch.log(res.v / 0.04)
        assert float(log_ra.abs().max()) <= cfg.tolerance_scale * 0.22 + 1e-6
    dF = coating_table.dF[stage, None]
    assert bool((relaxed.F.diff(dim=1).abs() > dF + 1e-6).any())              # rates are not part of it
    assert bool((full.F.diff(dim=1).abs() <= dF + 1e-6).all())


def test_action_layout_matches_the_env():
    from srdp_bench.tasks.process_controller import I_FEED, I_FORCE, I_OMEGA

    lay = ActionLayout()
    assert (lay.force, lay.feed, lay.omega) == (I_FORCE, I_FEED, I_OMEGA)


def test_chunk_projector_checks_shapes(coating_table):
    proj = ChunkProjector(ConstraintConfig(horizon=8))
    with pytest.raises(ValueError, match=r"\(B, 8\)"):
        proj(torch.ones(2, 16), torch.ones(2, 16), torch.tensor([1, 1]), coating_table)
    # a list of all (H, shape) pairs it accepts
    for B in (1, 3):
        res = proj(torch.full((B, 8), 10.0), torch.full((B, 8), 0.04), torch.ones(B, dtype=torch.long), coating_table)
        assert res.F.shape == (B, 8) and res.infeasible.shape == (B,)


def test_projected_steps_cover_the_leading_steps_only(coating_table):
    """projected_steps = 8 on 16-step chunks: the first 8 steps are projected as a chunk of 8 would
    be (the link to the last executed step included); the other 8 come back as sampled."""
    g = torch.Generator().manual_seed(3)
    F = 4 + 25 * torch.rand(2, 16, generator=g, dtype=torch.float64)
    v = 0.005 + 0.06 * torch.rand(2, 16, generator=g, dtype=torch.float64)
    stage, prev = torch.tensor([1, 2]), torch.tensor([[10.0, 0.03], [20.0, 0.02]], dtype=torch.float64)
    head = ChunkProjector(ConstraintConfig(horizon=16, projected_steps=8))(F, v, stage, coating_table, prev)
    alone = ChunkProjector(ConstraintConfig(horizon=8))(F[:, :8], v[:, :8], stage, coating_table, prev)
    assert torch.equal(head.F[:, 8:], F[:, 8:]) and torch.equal(head.v[:, 8:], v[:, 8:])
    assert torch.allclose(head.F[:, :8], alone.F, rtol=1e-9) and torch.allclose(head.v[:, :8], alone.v, rtol=1e-9)
    assert int(head.iterations.sum()) > 0 and not head.infeasible.any()


def test_only_covered_steps_are_projected_each_run_as_a_chunk_of_its_own(coating_table):
    """An ``active`` mask (SRDP: the steps in the env's process mode): uncovered steps come back
    exactly as given, each run of covered steps is projected as a chunk of the run's length would
    be, and only the run that starts at the first step keeps the link to the last executed step."""
    class Affine:
        low = torch.zeros(18, dtype=torch.float64)
        high = torch.ones(18, dtype=torch.float64)
        high[14], high[13] = 40.0, 0.08

        def unnormalize(self, y):
            return (y + 1) * 0.5 * (self.high - self.low) + self.low

    norm, lay = Affine(), ActionLayout()
    g = torch.Generator().manual_seed(4)
    x = torch.rand(3, 16, 18, generator=g, dtype=torch.float64) * 2 - 1
    x[0, 3:5, lay.force] = -1.0                       # two steps that command no force (an approach, a lift)
    stage = torch.tensor([1, 2, 1])
    prev = torch.tensor([[10.0, 0.03], [10.0, 0.03], [12.0, 0.03]], dtype=torch.float64)
    active = torch.ones(3, 16, dtype=torch.bool)
    active[0, 3:5] = False                            # runs 0-2 (linked) and 5-7 (unlinked) of the 8 projected
    active[1, :8] = False                             # nothing covered: left as sampled
    proj = ChunkProjector(ConstraintConfig(horizon=16, projected_steps=8))
    out, res = project_actions(x, norm, stage, coating_table, proj, prev, active=active)
    assert torch.equal(out[0, 3:5], x[0, 3:5]) and torch.equal(out[1], x[1]) and torch.equal(out[:, 8:], x[:, 8:])
    assert res.skipped.tolist() == [False, True, False]   # chunk 1 had no covered step
    phys = norm.unnormalize(x)
    F, v = phys[..., lay.force], phys[..., lay.feed]
    nan = torch.full((1, 2), float("nan"), dtype=torch.float64)
    for (lo, hi), link in (((0, 3), prev[:1]), ((5, 8), nan)):
        alone = ChunkProjector(ConstraintConfig(horizon=hi - lo))(F[:1, lo:hi], v[:1, lo:hi], stage[:1], coating_table, link)
        torch.testing.assert_close(res.F[0, lo:hi], alone.F[0], rtol=1e-9, atol=0)
        torch.testing.assert_close(res.v[0, lo:hi], alone.v[0], rtol=1e-9, atol=0)
        assert not torch.equal(alone.F[0], F[0, lo:hi])     # the runs did need projecting
    # every step covered: the same as no mask
    full, _ = project_actions(x, norm, stage, coating_table, proj, prev, active=torch.ones(3, 16, dtype=torch.bool))
    assert torch.equal(full, project_actions(x, norm, stage, coating_table, proj, prev)[0])
    assert torch.equal(full[2], out[2])


def test_sequence_stops_within_tolerance_of_a_converged_run():
    """The sequence stops once the first-order gain of re-linearising is below sqp_tol x objective;
    the result stays within a few sqp_tol of a run iterated to convergence (sqp_tol 1e-12, 50 QPs)."""
    p = ChunkParams(alpha=-0.16, gamma=0.33, b=-1.43, tol=0.11, F_min=4.0, F_max=25.0, v_min=0.008, v_max=0.06,
                    dF=3.0, dv=0.02, F_prev=10.0, v_prev=0.03)
    fast, slow = ChunkProjector(ConstraintConfig()), ChunkProjector(ConstraintConfig(sqp_tol=1e-12, max_sqp_iters=50))
    rng = np.random.default_rng(11)
    qps_fast, qps_slow = 0, 0
    for _ in range(20):
        F0, v0 = rng.uniform(4, 29, 16), rng.uniform(0.005, 0.065, 16)
        y0 = np.r_[np.log(F0), np.log(v0)]
        Ff, vf, inf_f, _, nf = fast.project_one(F0, v0, p)
        Fs, vs, inf_s, _, ns = slow.project_one(F0, v0, p)
        assert inf_f == inf_s
        if inf_f:
            continue
        obj_f = float(((np.r_[np.log(Ff), np.log(vf)] - y0) ** 2).sum())
        obj_s = float(((np.r_[np.log(Fs), np.log(vs)] - y0) ** 2).sum())
        assert obj_f <= obj_s * (1 + 10 * fast.cfg.sqp_tol)   # one QP alone is off by up to 5e-2 here
        qps_fast, qps_slow = qps_fast + nf, qps_slow + ns
    assert qps_fast < qps_slow


def test_daqp_matches_osqp_on_the_same_qps():
    """DAQP, which answers the hard QPs, returns OSQP's solution and duals (OSQP's sign convention)
    on the QPs the sequence builds, and calls an empty QP infeasible."""
    cfg = ConstraintConfig()
    proj = ChunkProjector(cfg)
    qp = proj._hard
    p = ChunkParams(alpha=-0.16, gamma=0.33, b=-1.43, tol=0.11, F_min=4.0, F_max=25.0, v_min=0.008, v_max=0.06,
                    dF=3.0, dv=0.02, F_prev=10.0, v_prev=0.03)
    rng = np.random.default_rng(2)
    compared = 0
    for _ in range(30):
        F0 = np.clip(10.0 + np.cumsum(rng.normal(0, 2.5, 16)), 1.0, 40.0)     # a random walk: rate rows bind
        v0 = np.clip(0.03 + np.cumsum(rng.normal(0, 0.012, 16)), 0.002, 0.09)
        y0 = np.r_[np.log(F0), np.log(v0)]
        a_r, b_r, _ = proj.relaxed(y0[:16], y0[16:], p)
        q, vals, l, u = qp.base(p, y0)
        qp.linearise(p, a_r, b_r, vals, u)
        daqp_out = qp._solve_daqp(q, vals, l, u, None, np.r_[a_r, b_r])
        osqp_out = qp._solve_osqp(q, vals, l, u, None)        # stops at 500 ADMM iterations
        if daqp_out is None:
            assert qp.last_status != 1 and osqp_out is None
            continue
        z_ref = (osqp_out or qp._solve_qpsolvers(q, vals, l, u, None))[0]
        np.testing.assert_allclose(daqp_out[0], z_ref, atol=1e-6)
        if osqp_out is not None:
            np.testing.assert_allclose(daqp_out[1], osqp_out[1], atol=1e-4)
            compared += 1
    assert compared >= 15
    # the link window around (F_0, v_0) misses the roughness strip: no QP of the hard problem is feasible
    far = dataclasses.replace(p, F_prev=24.0, v_prev=0.009)
    q, vals, l, u = qp.base(far, np.zeros(32))
    qp.linearise(far, np.zeros(16), np.zeros(16), vals, u)
    assert qp._solve_daqp(q, vals, l, u, None) is None and qp.last_status == -1


def test_osqp_answers_a_qp_daqp_cannot_settle(monkeypatch):
    """When DAQP reports anything but optimal or infeasible (cycling, its iteration limit), the
    persistent OSQP problem answers that QP and the projection is unchanged."""

    p = ChunkParams(alpha=-0.16, gamma=0.33, b=-1.43, tol=0.11, F_min=4.0, F_max=25.0, v_min=0.008, v_max=0.06,
                    dF=3.0, dv=0.02, F_prev=10.0, v_prev=0.03)
    rng = np.random.default_rng(7)
    F0, v0 = rng.uniform(4, 29, 16), rng.uniform(0.005, 0.065, 16)
    F_ref, v_ref, *_ = ChunkProjector(ConstraintConfig()).project_one(F0, v0, p)
    import daqp

    real = daqp.solve
    monkeypatch.setattr(daqp, "solve", lambda *a, **k: (*real(*a, **k)[:2], -2, {}))   # "cycling"
    proj = ChunkProjector(ConstraintConfig())
    F, v, infeasible, _, n_qp = proj.project_one(F0, v0, p)
    assert n_qp > 0 and not infeasible and proj._hard.daqp_solves == 0 and proj._hard.iterations > 0
    np.testing.assert_allclose(np.log(F), np.log(F_ref), atol=1e-3)
    np.testing.assert_allclose(np.log(v), np.log(v_ref), atol=1e-3)


def test_inner_linearisation_keeps_rate_rows_exact():
    """Every QP iterate of the convex-concave sequence meets the exact rate limits (inner approximation)."""
    cfg = ConstraintConfig()
    proj = ChunkProjector(cfg)
    p = ChunkParams(alpha=-0.16, gamma=0.33, b=-1.43, tol=0.11, F_min=4.0, F_max=25.0, v_min=0.008, v_max=0.06,
                    dF=3.0, dv=0.02, F_prev=10.0, v_prev=0.03)
    seen = []

    def spy(solve):
        def wrapped(*a):
            out = solve(*a)
            if out is not None:
                seen.append(out[0][:32].copy())
            return out
        return wrapped

    proj._hard.solve = spy(proj._hard.solve)                            # DAQP (OSQP as its fallback)
    rng = np.random.default_rng(5)
    F0, v0 = rng.uniform(4, 29, 16), rng.uniform(0.005, 0.065, 16)
    proj.project_one(F0, v0, p)
    assert len(seen) >= 2
    y0 = np.r_[np.log(F0), np.log(v0)]
    objs = []
    for y in seen:
        F, v = np.exp(y[:16]), np.exp(y[16:])
        assert np.all(np.abs(np.diff(np.r_[10.0, F])) <= 3.0 * (1 + 1e-5))
        assert np.all(np.abs(np.diff(np.r_[0.03, v])) <= 0.02 * (1 + 1e-5))
        objs.append(float(((y - y0) ** 2).sum()))
    assert all(b <= a + 1e-6 for a, b in zip(objs, objs[1:]))   # the objective never increases
