"""SRDP constraint library: the chunk projector (the convex-concave sequence over the QPs, caches) and
the projection of a normalised chunk (see :mod:`srdp_bench.srdp.constraints`)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from srdp_bench.process_model import StageTable

from .constraint_config import ActionLayout, CLEAN_TOL, ConstraintConfig, Normaliser, _prev_array, _tolerance
from .guidance import _affine
from .closed_form import (ChunkParams, ProjectionResult, _box_strip, _exps, _floats, _logs, exact_violation, rate_violation,
                          violations)
from .qp_backends import _QP


class ChunkProjector:
    """Minimum-change projection of chunks of horizon H onto Omega (see the module docstring).

    Per chunk: (1) the closed-form projection onto the bands and the roughness strip (the problem
    without its rate rows, separable per step: :func:`project_box_strip`); if it meets the exact
    rate limits (to ``feas_tol``) it is the answer: it is optimal for a relaxation and feasible. (2) Otherwise a
    convex-concave sequence of QPs: the rate rows are linearised from the inside around the last
    iterate (see :class:`_QP`), so every QP solution satisfies the exact rate limits and the
    objective never increases; it stops when re-linearising can gain less than ``sqp_tol`` of the
    objective (:meth:`_QP.tangent_gain`), or after ``max_sqp_iters`` QPs. Each QP is answered by
    DAQP, else (rarely, if ever) by OSQP. (3) If a QP has no solution (Omega, or
    its inner approximation, is empty) the same sequence runs through OSQP with L1 slacks on the
    strip, rate and link rows (bounds stay hard): the result has the least weighted violation and
    is the nearest such point; ``infeasible``.

    Only the first ``cfg.projection_horizon`` steps of a chunk are projected (the executed ones of
    a receding-horizon policy; all of them by default). Where only some of them are covered (an
    ``active`` mask: SRDP's steps in the env's process mode), each run of consecutive covered steps
    is projected as a chunk of its own, by a projector of the run's length; only a run that starts
    at the first step keeps the link to the last executed step, and the uncovered steps come back
    as given (:meth:`project_steps`).

    One instance owns two persistent OSQP problems (hard, as DAQP's fallback, and slack), set up
    on construction, whose sparsity patterns are fixed by the projected horizon; chunks and
    iterations only update their numbers (``OSQP.update``) and warm-start.
    Not thread-safe: give each worker its own projector.
    """

    def __init__(self, cfg: "ConstraintConfig"):
        self.cfg = cfg
        self.H = cfg.projection_horizon   # the projected steps; a chunk may be longer (cfg.horizon)
        self._hard = _QP(self.H, soft=False, cfg=cfg)
        self._soft = _QP(self.H, soft=True, cfg=cfg)
        self._table_ref, self._table_consts = None, []
        self._runs: dict[int, ChunkProjector] = {}    # projectors of shorter runs of covered steps

    def _stage_constants(self, table: StageTable) -> list[tuple | None]:
        """Per stage of the table, the :class:`ChunkParams` fields before the link (alpha ... dv),
        None for a non-process stage; cached per table."""
        if self._table_ref is not table:
            g = table.gather(torch.arange(table.b.numel()))
            cols = {k: t.detach().cpu().double().tolist() for k, t in g.items()}
            tol = _tolerance(self.cfg, g).detach().cpu().double().tolist()
            self._table_consts = [
                (float(table.alpha), float(table.gamma), cols["b"][s], tol[s], cols["F_min"][s], cols["F_max"][s],
                 cols["v_min"][s], cols["v_max"][s], cols["dF"][s], cols["dv"][s]) if cols["is_process"][s] else None
                for s in range(len(tol))]
            self._table_ref = table
        return self._table_consts

    @property
    def osqp_iterations(self) -> int:
        return self._hard.iterations + self._soft.iterations

    def relaxed(self, a0, b0, p: "ChunkParams") -> tuple[list[float], list[float], bool]:
        """The projection of log F = a0, log v = b0 (H each) without the rate rows, in closed form
        (see :func:`project_box_strip`), and whether the strip missed the bands for some step (then
        that step is off the strip)."""
        cfg, inf = self.cfg, math.inf
        lo, hi = (p.log_lo, p.log_hi) if cfg.use_feasibility else ((-inf, -inf), (inf, inf))
        c_lo, c_hi = (p.b - p.tol, p.b + p.tol) if cfg.use_roughness else (-inf, inf)
        return _box_strip(_floats(a0), _floats(b0), p.alpha, p.gamma, c_lo, c_hi, lo, hi)

    def _may_be_feasible(self, in_set: float, p: "ChunkParams") -> bool:
        """Cheap necessary conditions for a non-empty Omega (the hard QPs are skipped when one fails;
        OSQP, as DAQP's fallback or the "osqp" backend, needs many iterations to prove
        infeasibility): the relaxed projection meets the
        strip (``in_set``, its violation of bands ∩ strip, is 0; otherwise the strip misses the
        bands), and the first step's rate window around the last executed (F_0, v_0), cut by the
        bands, meets the strip."""
        cfg = self.cfg
        if in_set > cfg.feas_tol:
            return False
        if p.linked:
            # the first step's window: bands ∩ rate window around (F_0, v_0), then the strip over it
            F_lo, F_hi = max(p.F_min, p.F_prev - p.dF), min(p.F_max, p.F_prev + p.dF)
            v_lo, v_hi = max(p.v_min, p.v_prev - p.dv), min(p.v_max, p.v_prev + p.dv)
            if F_lo > F_hi or v_lo > v_hi:
                return False
            if cfg.use_roughness:
                corners = [p.alpha * math.log(F) + p.gamma * math.log(v) for F in (F_lo, F_hi) for v in (v_lo, v_hi)]
                if min(corners) > p.b + p.tol + cfg.feas_tol or max(corners) < p.b - p.tol - cfg.feas_tol:
                    return False
        return True

    def _sequence(self, qp: _QP, y0: np.ndarray, y_hat: np.ndarray, p: "ChunkParams"):
        """Run the inner-linearised QP sequence from y_hat; returns (y or None, QPs solved)."""
        H, cfg = self.H, self.cfg
        warm, y_best, it, obj_last = None, None, 0, math.inf
        q, vals, l, u = qp.base(p, y0)
        for it in range(1, cfg.max_sqp_iters + 1):
            qp.linearise(p, y_hat[:H], y_hat[H:], vals, u)
            out = qp.solve(q, vals, l, u, warm, y_hat)
            if out is None:
                return y_best, it
            z, duals = out
            y = z[: 2 * H]
            yl = y.tolist()
            step = max(abs(e - f) for e, f in zip(yl, y_hat.tolist()))
            obj = sum((e - f) ** 2 for e, f in zip(yl, y0.tolist())) + (float(qp.q[2 * H:] @ z[2 * H:]) if qp.soft else 0.0)
            scale = cfg.sqp_tol * max(obj, 1e-12)
            if step < cfg.sqp_tol or obj_last - obj <= scale or qp.tangent_gain(p, y_hat, y, duals) <= scale:
                return y.copy(), it
            y_hat = y_best = y.copy()
            warm = (z, duals) if duals is not None else None
            obj_last = obj
        return y_best, it

    def project_one(self, F0: np.ndarray, v0: np.ndarray, p: "ChunkParams",
                    relaxed_only: bool = False) -> tuple[np.ndarray, np.ndarray, bool, float, int]:
        """Project one chunk (H,) of physical F0, v0: returns (F, v, infeasible, violation, QPs solved).
        ``relaxed_only``: onto bands ∩ strip only (step 1 of the class docstring; the rate rows are
        not part of the set, nor of the reported violation)."""
        F0, v0 = np.asarray(F0, dtype=float), np.asarray(v0, dtype=float)
        if F0.shape != (self.H,) or v0.shape != (self.H,):
            raise ValueError(f"chunk must have horizon {self.H}, got {F0.shape}")
        F, v, infeasible, viol, n_qp = self._project(F0.tolist(), v0.tolist(), p, relaxed_only)
        return np.array(F), np.array(v), infeasible, viol, n_qp

    def _project(self, F0: list[float], v0: list[float], p: "ChunkParams",
                 relaxed_only: bool = False) -> tuple[list[float], list[float], bool, float, int]:
        """:meth:`project_one` on lists of floats (H each), returning lists."""
        cfg = self.cfg
        a0, b0 = _logs(F0), _logs(v0)
        a_r, b_r, missed = self.relaxed(a0, b0, p)
        in_set = violations(a_r, b_r, p, cfg)[0] if missed else 0.0   # else in bands ∩ strip by construction
        if relaxed_only:
            return _exps(a_r), _exps(b_r), bool(in_set > cfg.feas_tol), in_set, 0
        rates = rate_violation(a_r, b_r, p, cfg)
        if rates <= cfg.feas_tol:
            viol = max(in_set, rates)
            return _exps(a_r), _exps(b_r), bool(viol > cfg.feas_tol), viol, 0
        y0, y_r = np.array(a0 + b0), np.array(a_r + b_r)
        a = b = None
        n_qp, viol = 0, math.inf
        if self._may_be_feasible(in_set, p):
            y, n_qp = self._sequence(self._hard, y0, y_r, p)
            if y is not None:
                a, b, viol = self._clean(y, p)
        if viol > cfg.feas_tol:    # Omega (or its inner approximation) is empty, or the QP failed
            y, n2 = self._sequence(self._soft, y0, y_r if a is None else np.array(a + b), p)
            n_qp += n2
            if y is not None:
                a, b, viol = self._clean(y, p)
        if a is None:    # no QP solved at all: hand back the relaxed projection, flagged
            return _exps(a_r), _exps(b_r), True, max(in_set, rates), n_qp
        return _exps(a), _exps(b), bool(viol > cfg.feas_tol), viol, n_qp

    def _run_projector(self, n: int) -> "ChunkProjector":
        """A projector of horizon n <= H with this one's settings (cached; this one for n = H)."""
        if n == self.H:
            return self
        sub = self._runs.get(n)
        if sub is None:
            sub = self._runs[n] = ChunkProjector(dataclasses.replace(self.cfg, projected_steps=n))
        return sub

    def project_steps(self, F0: list[float], v0: list[float], p: "ChunkParams", active: list[bool] | None,
                      relaxed_only: bool = False) -> tuple[list[float], list[float], bool, float, int]:
        """:meth:`_project` of the covered steps only (``active``, H bools; None: all): each run of
        consecutive covered steps is projected on its own, with the link to the last executed step
        only if it starts at the first step; uncovered steps come back as given. Returns lists and
        the runs' combined flags: (F, v, any infeasible, largest violation, QPs solved)."""
        H = self.H
        if active is None or all(active):
            return self._project(F0, v0, p, relaxed_only)
        F, v = list(F0), list(v0)
        infeasible, viol, n_qp, t = False, 0.0, 0, 0
        while t < H:
            if not active[t]:
                t += 1
                continue
            end = t
            while end < H and active[end]:
                end += 1
            q = p if t == 0 else dataclasses.replace(p, F_prev=math.nan, v_prev=math.nan)
            F[t:end], v[t:end], inf_run, viol_run, n_run = self._run_projector(end - t)._project(
                F0[t:end], v0[t:end], q, relaxed_only)
            infeasible, viol, n_qp, t = infeasible or inf_run, max(viol, viol_run), n_qp + n_run, end
        return F, v, infeasible, viol, n_qp

    def _clean(self, y: np.ndarray, p: "ChunkParams") -> tuple[list[float], list[float], float]:
        """A QP solution y (2H,) clipped to the bands and, if it is still outside the strip by more
        than round-off (an unpolished solution, ~eps), re-projected onto bands ∩ strip where that
        keeps it in Omega (a move of ~eps, well inside the rate rows' margin). So the result is in
        bands ∩ strip and projecting it again returns it unchanged. Returns (log F, log v, exact
        violation)."""
        H, cfg = self.H, self.cfg
        (lo_a, lo_b), (hi_a, hi_b) = p.log_lo, p.log_hi
        yl = y.tolist()
        a = [min(max(x, lo_a), hi_a) for x in yl[:H]]
        b = [min(max(x, lo_b), hi_b) for x in yl[H:]]
        in_set, rates = violations(a, b, p, cfg)
        if in_set > CLEAN_TOL:       # a polished QP solution meets its active rows to ~1e-13 and needs none
            a_c, b_c, _ = self.relaxed(a, b, p)
            viol_c = exact_violation(a_c, b_c, p, cfg)
            if viol_c <= cfg.feas_tol:
                return a_c, b_c, viol_c
        return a, b, max(in_set, rates)

    # -- a batch
    def project_arrays(self, F: np.ndarray, v: np.ndarray, plan: "ProjectionPlan", relaxed_only: bool = False,
                       active: np.ndarray | None = None):
        """Project B chunks (B, horizon) of physical F, v (numpy) with ``plan``'s constants: returns
        (F, v, infeasible, violation, iterations) as numpy arrays. Skipped rows, the steps past
        ``projected_steps`` and the steps ``active`` (B, horizon) bool leaves out come back as given."""
        B, T, Hp = F.shape[0], self.cfg.horizon, self.H
        if F.shape != v.shape or F.ndim != 2 or F.shape[1] != T or B != len(plan.params):
            raise ValueError(f"F and v must be ({len(plan.params)}, {T}), got {F.shape} and {v.shape}")
        outF, outv = F.copy(), v.copy()
        infeasible, viol, iters = np.zeros(B, dtype=bool), np.zeros(B), np.zeros(B, dtype=np.int64)
        for i, p in enumerate(plan.params):
            if p is not None:
                outF[i, :Hp], outv[i, :Hp], infeasible[i], viol[i], iters[i] = self.project_steps(
                    F[i, :Hp].tolist(), v[i, :Hp].tolist(), p, _covered(active, i, Hp), relaxed_only)
        return outF, outv, infeasible, viol, iters

    def __call__(self, F: torch.Tensor, v: torch.Tensor, stage_idx: torch.Tensor, table: StageTable,
                 prev: torch.Tensor | None = None, relaxed_only: bool = False) -> ProjectionResult:
        """Project B chunks (B, H) of physical F, v; chunks of non-process stages come back unchanged
        (``relaxed_only``: see :meth:`project_one`)."""
        T = self.cfg.horizon
        if F.shape != v.shape or F.dim() != 2 or F.shape[1] != T:
            raise ValueError(f"F and v must be (B, {T}), got {tuple(F.shape)} and {tuple(v.shape)}")
        plan = ProjectionPlan(self, stage_idx, table, prev)
        out = self.project_arrays(F.detach().cpu().double().numpy(), v.detach().cpu().double().numpy(), plan,
                                  relaxed_only)
        return plan.result(*out, like=F)


class ProjectionPlan:
    """One batch's projection constants: a :class:`ChunkParams` per chunk (None for a chunk of a
    non-process stage, which is skipped), from the stage rows and the link to the last executed
    step. Built once per sampled chunk, like :class:`GuidancePlan`, and reused at every projected
    denoising step of it."""

    def __init__(self, projector: ChunkProjector, stage_idx: torch.Tensor, table: StageTable,
                 prev: torch.Tensor | None = None):
        consts = projector._stage_constants(table)
        sidx = stage_idx.tolist() if isinstance(stage_idx, torch.Tensor) else np.ravel(stage_idx).tolist()
        if not isinstance(sidx, list) or (sidx and isinstance(sidx[0], list)):    # a scalar, or not (B,)
            sidx = np.ravel(sidx).tolist()
        sidx = [int(e) for e in sidx]
        B = len(sidx)
        links = [(math.nan, math.nan)] * B if prev is None else _prev_array(prev, B).tolist()
        self.params = [None if consts[s] is None else ChunkParams(*consts[s], *link) for s, link in zip(sidx, links)]

    @property
    def skipped(self) -> np.ndarray:
        """(B,) bool: the chunks of a non-process stage (not projected)."""
        return np.array([p is None for p in self.params], dtype=bool)

    def result(self, F, v, infeasible, viol, iters, like: torch.Tensor,
               skipped: np.ndarray | None = None) -> ProjectionResult:
        """The numpy outputs of :meth:`ChunkProjector.project_arrays` as a :class:`ProjectionResult`
        (``skipped`` (B,): the chunks left as given; default :attr:`skipped`)."""
        def t(a):
            return torch.from_numpy(a).to(like.device)

        kw = dict(dtype=like.dtype, device=like.device)
        return ProjectionResult(F=torch.from_numpy(F).to(**kw), v=torch.from_numpy(v).to(**kw),
                                infeasible=t(infeasible), violation=torch.from_numpy(viol).to(**kw),
                                iterations=torch.from_numpy(iters),
                                skipped=t(self.skipped if skipped is None else skipped))


def _covered(active, i: int, H: int) -> list[bool] | None:
    """Chunk i's first H entries of an ``active`` mask (B, T) as bools, or None (all covered)."""
    if active is None:
        return None
    row = active[i]
    row = row.tolist() if hasattr(row, "tolist") else list(row)
    return [bool(e) for e in row[:H]]


_PROJECTORS: dict[tuple, ChunkProjector] = {}


def project_chunk(F: torch.Tensor, v: torch.Tensor, stage_idx: torch.Tensor, table: StageTable,
                  cfg: ConstraintConfig, prev: torch.Tensor | None = None) -> ProjectionResult:
    """Functional form of :class:`ChunkProjector` (one cached projector per configuration)."""
    key = tuple(sorted(cfg.__dict__.items()))
    proj = _PROJECTORS.get(key)
    if proj is None:
        proj = _PROJECTORS[key] = ChunkProjector(ConstraintConfig(**cfg.__dict__))
    return proj(F, v, stage_idx, table, prev)


@dataclass
class ProjectionRecord:
    """What one :func:`project_actions` call projected, kept so that its :class:`ProjectionResult`
    can be built when it is read rather than inside a policy's control loop. ``x`` (B, T, A): a
    copy of the normalised output chunk; ``like``: the input chunk (its dtype and device only);
    ``rows``: per projected chunk (index, F, v, infeasible, violation, QPs), F and v lists over the
    first ``H`` steps, exact (not rounded through the chunk's dtype)."""

    x: np.ndarray
    like: torch.Tensor
    rows: list[tuple]
    plan: "ProjectionPlan"
    affine: tuple[float, float, float, float]
    layout: ActionLayout
    H: int

    def result(self) -> ProjectionResult:
        """The diagnostics of :class:`ProjectionResult`: the projected F, v of every chunk (B, T)
        (skipped chunks and the unprojected tail as given), then per chunk (B,)."""
        lo_F, h_F, lo_v, h_v = self.affine
        xn = self.x.astype(np.float64)
        B, H, f, fv = xn.shape[0], self.H, self.layout.force, self.layout.feed
        outF, outv = lo_F + (xn[..., f] + 1.0) * h_F, lo_v + (xn[..., fv] + 1.0) * h_v   # (B, T) physical
        inf_, viol_, iters = np.zeros(B, dtype=bool), np.zeros(B), np.zeros(B, dtype=np.int64)
        skipped = np.ones(B, dtype=bool)          # a non-process chunk, or one with no step covered
        for i, F, v, infeasible, viol, n_qp in self.rows:
            outF[i, :H], outv[i, :H], inf_[i], viol_[i], iters[i] = F, v, infeasible, viol, n_qp
            skipped[i] = False
        return self.plan.result(outF, outv, inf_, viol_, iters, like=self.like, skipped=skipped)


def project_actions(x: torch.Tensor, normaliser: Normaliser, stage_idx: torch.Tensor, table: StageTable,
                    projector: ChunkProjector, prev: torch.Tensor | None = None,
                    layout: ActionLayout = ActionLayout(), relaxed_only: bool = False,
                    plan: ProjectionPlan | None = None,
                    diagnostics: Literal["result", "record", "none"] = "result",
                    active: torch.Tensor | np.ndarray | None = None,
                    ) -> tuple[torch.Tensor, ProjectionResult | ProjectionRecord | None]:
    """Project the F, v columns of a normalised chunk x (B, H, A) and write them back normalised
    (other columns and skipped chunks untouched; x is not modified in place; ``relaxed_only``:
    bands ∩ strip only). ``active`` (B, H) bool, optional: the steps the constraints cover (the
    others untouched; :meth:`ChunkProjector.project_steps`; a chunk with none is not projected).
    The normaliser must be affine per column (:class:`AffineColumns`). Pass
    ``plan`` to reuse one across the projected steps of a chunk. ``diagnostics``: "result" returns
    the :class:`ProjectionResult`, "record" a :class:`ProjectionRecord` that builds it when asked
    (a policy's loop then pays only for the projection), "none" returns None."""
    if diagnostics not in ("result", "record", "none"):
        raise ValueError(f"diagnostics must be 'result', 'record' or 'none', got {diagnostics!r}")
    _, _, A = x.shape
    plan = plan or ProjectionPlan(projector, stage_idx, table, prev)
    f, fv, Hp = layout.force, layout.feed, projector.H
    lo_F, h_F, lo_v, h_v = _affine(normaliser, layout, A).floats
    xn = x.numpy(force=True)                               # (B, T, A); numpy indexing costs less than torch's
    on = xn.copy()
    if isinstance(active, torch.Tensor):
        active = active.numpy(force=True)
    rows = []
    for i, p in enumerate(plan.params):
        covered = _covered(active, i, Hp)
        if p is None or (covered is not None and not any(covered)):   # skipped chunks keep their exact values
            continue
        F, v, infeasible, viol, n_qp = projector.project_steps([lo_F + (e + 1.0) * h_F for e in xn[i, :Hp, f].tolist()],
                                                               [lo_v + (e + 1.0) * h_v for e in xn[i, :Hp, fv].tolist()],
                                                               p, covered, relaxed_only)
        chunk = on[i]
        for t in range(Hp):                                # scalar writes: cheaper than two list-to-array ones
            if covered is not None and not covered[t]:     # uncovered steps keep their exact values
                continue
            chunk[t, f] = (F[t] - lo_F) / h_F - 1.0
            chunk[t, fv] = (v[t] - lo_v) / h_v - 1.0
        rows.append((i, F, v, infeasible, viol, n_qp))
    out = torch.from_numpy(on).to(x.device)
    if diagnostics == "none":
        return out, None
    record = ProjectionRecord(on.copy(), x, rows, plan, (lo_F, h_F, lo_v, h_v), layout, Hp)   # a copy: the caller may change out
    return out, record if diagnostics == "record" else record.result()
