"""SRDP constraint library: the quadratic programs of the full projection (rate limits), solved by
DAQP with OSQP behind it, or by qpsolvers (see :mod:`srdp_bench.srdp.constraints`)."""

from __future__ import annotations

import math

import daqp
import numpy as np
import scipy.sparse as sp


from .constraint_config import (ConstraintConfig, DAQP_INFEASIBLE, DAQP_OPTIMAL, HARD_MAX_ITER, OSQP_CHECK_EVERY, OSQP_SOLVED,
                                RATE_MARGIN, SLACK_CURVATURE)
from .closed_form import ChunkParams, _floats, _tangents


class _QP:
    """One QP with a fixed sparsity pattern over y = [a (H) = log F, b (H) = log v] (plus slacks
    when ``soft``), whose numbers are updated per chunk and iteration; minimise |y - y0|^2 (P = 2I,
    q = -2 y0, plus the slacks' weights). The hard problem is solved by DAQP on the dense matrix,
    the slack problem by a persistent OSQP problem (see :meth:`solve`).

    Rows (l <= A z <= u):
      strip  (H):  alpha a_t + gamma b_t [+ sR+_t - sR-_t]      in [b - tol, b + tol]
      box    (2H): a_t, b_t                                     in the log bands
      up     (2H): x_t - phi'(x_{t-1}^) x_{t-1} [- s_t]  <= phi(x_{t-1}^) - phi' x_{t-1}^   (x = a, b)
                   t = 1: x_1 <= log(X_0 + r dt)   (soft only; the hard problem folds the link
                   into step 1's box row, so that no two parallel rows bound one variable)
      down   (2H): x_{t-1} - phi'(x_t^) x_t [- s_t]  <= phi(x_t^) - phi' x_t^
                   t = 1: -x_1 <= -log(X_0 - r dt)  (free when X_0 <= r dt; soft only, as above)
      slack  (6H, soft only): s >= 0
    with phi(x) = log(e^x + r dt). |X_t - X_{t-1}| <= r dt is X_t <= X_{t-1} + r dt and
    X_{t-1} <= X_t + r dt, i.e. x_t <= phi(x_{t-1}) and x_{t-1} <= phi(x_t); phi is convex, so its
    tangent lies below it and the linearised rows are an *inner* approximation: any point that
    meets them meets the exact rate limits. Every rate and link row is tightened by ``margin``
    (``RATE_MARGIN`` x qp_eps) so that the solver's residual stays inside the exact limits.
    """

    def __init__(self, H: int, soft: bool, cfg: "ConstraintConfig"):
        self.H, self.soft, self.cfg = H, soft, cfg
        self.margin = RATE_MARGIN * cfg.qp_eps
        ia, ib = np.arange(H), H + np.arange(H)
        nS = 6 * H if soft else 0
        self.n = 2 * H + nS
        sl = 2 * H + np.arange(nS).reshape(6, H) if soft else None   # sR+, sR-, up a, up b, down a, down b
        rows, cols, kinds = [], [], []

        def add(r, c, k):
            rows.append(r), cols.append(c), kinds.append(k)

        r = 0
        self.r_strip = np.arange(H)
        for t in range(H):
            add(t, ia[t], "alpha"), add(t, ib[t], "gamma")
            if soft:
                add(t, sl[0, t], "+1"), add(t, sl[1, t], "-1")
        r = H
        self.r_box = r + np.arange(2 * H)
        for j in range(2 * H):
            add(r + j, j, "+1")
        r += 2 * H
        self.r_up, self.r_dn = {}, {}
        for v_i, (var, x) in enumerate((("a", ia), ("b", ib))):
            self.r_up[var] = r + np.arange(H)
            for t in range(H):
                add(r + t, x[t], "+1")
                if t > 0:
                    add(r + t, x[t - 1], f"slope_prev_{var}")
                if soft:
                    add(r + t, sl[2 + v_i, t], "-1")
            r += H
            self.r_dn[var] = r + np.arange(H)
            for t in range(H):
                if t > 0:
                    add(r + t, x[t - 1], "+1")
                    add(r + t, x[t], f"slope_cur_{var}")
                else:
                    add(r + t, x[0], "-1")
                if soft:
                    add(r + t, sl[4 + v_i, t], "-1")
            r += H
        if soft:
            self.r_slack = r + np.arange(nS)
            for j in range(nS):
                add(r + j, 2 * H + j, "+1")
            r += nS
        self.m = r
        rows, cols = np.asarray(rows), np.asarray(cols)
        order = np.lexsort((rows, cols))                 # CSC: by column, then row
        self.rows, self.cols = rows[order], cols[order]
        kd = np.asarray(kinds, dtype=object)[order]
        self.indptr = np.searchsorted(self.cols, np.arange(self.n + 1))
        self.vals0 = np.where(kd == "+1", 1.0, np.where(kd == "-1", -1.0, 0.0))
        self.k_alpha, self.k_gamma = np.flatnonzero(kd == "alpha"), np.flatnonzero(kd == "gamma")
        # slope slots: the time index of the linearisation point they use
        self.k_slope = {}
        for var, base in (("a", 0), ("b", H)):
            prev = np.flatnonzero(kd == f"slope_prev_{var}")     # up row t: -phi'(x_{t-1}^) at x_{t-1}
            cur = np.flatnonzero(kd == f"slope_cur_{var}")       # down row t: -phi'(x_t^) at x_t
            self.k_slope[var] = (prev, (self.cols[prev] - base).tolist(), cur, (self.cols[cur] - base).tolist())
        self.r_rows = {v: (self.r_up[v].tolist(), self.r_dn[v].tolist()) for v in ("a", "b")}   # for tangent_gain
        # every rate row's slope slots and right-hand sides, in the order linearise() writes them
        self.k_rate = np.concatenate([np.concatenate([self.k_slope[v][0], self.k_slope[v][2]]) for v in ("a", "b")])
        self.r_rate = np.concatenate([np.concatenate([self.r_up[v][1:], self.r_dn[v][1:]]) for v in ("a", "b")])
        # slacks: L1 weight (exact penalty) plus a small quadratic term, which keeps the problem
        # strongly convex; ADMM then needs far fewer iterations, and a slack is still 0 unless its
        # row's multiplier exceeds the L1 weight
        diag = np.r_[np.full(2 * H, 2.0), np.full(nS, 2.0 * SLACK_CURVATURE)]
        self.P = sp.csc_matrix((diag, np.arange(self.n), np.arange(self.n + 1)), shape=(self.n, self.n))
        self.q = np.zeros(self.n)
        if soft:
            self.q[2 * H:] = cfg.slack_weight
        self.solver = self._setup_osqp() if cfg.backend in ("daqp", "osqp") else None
        self._stage_rows: dict[tuple, tuple] = {}   # per stage: (A data, l, u) before the rate rows
        self.synced = False      # OSQP holds this chunk's q and l (set by base() for a new chunk)
        if not soft:                              # DAQP's dense copies of A and P (hard problem)
            self.dense, self.P_dense = np.zeros((self.m, self.n)), 2.0 * np.eye(self.n)
        self.daqp_solves = 0     # QPs DAQP answered (diagnostics)
        self.last_status = None  # the last solver's exit flag (DAQP) or status_val (OSQP)
        self.iterations = 0      # OSQP's ADMM iterations over the problem's life (diagnostics)

    def _setup_osqp(self):
        """The persistent OSQP problem (set up once, a few ms; chunks then only update its numbers)."""
        import osqp

        cfg = self.cfg
        solver = osqp.OSQP()
        A = sp.csc_matrix((np.ones_like(self.vals0), self.rows, self.indptr), shape=(self.m, self.n))   # the pattern
        # a feasible warm-started QP takes tens of ADMM iterations; proving a hard QP infeasible
        # can take thousands, so the hard problem gives up early and the slack problem answers
        solver.setup(self.P, self.q, A, np.full(self.m, -np.inf), np.full(self.m, np.inf),
                     verbose=False, polishing=True, eps_abs=cfg.qp_eps, eps_rel=cfg.qp_eps,
                     max_iter=20000 if self.soft else HARD_MAX_ITER, warm_starting=True,
                     polish_refine_iter=5, check_termination=OSQP_CHECK_EVERY)
        return solver

    def _rows_of(self, p: "ChunkParams") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A data, l, u) of a stage's strip and band rows (the same for all its chunks)."""
        H, cfg, inf = self.H, self.cfg, np.inf
        vals = self.vals0.copy()
        vals[self.k_alpha], vals[self.k_gamma] = p.alpha, p.gamma
        l, u = np.full(self.m, -inf), np.full(self.m, inf)
        if cfg.use_roughness:
            l[self.r_strip], u[self.r_strip] = p.b - p.tol, p.b + p.tol
        if cfg.use_feasibility:
            l[self.r_box[:H]], u[self.r_box[:H]] = p.log_lo[0], p.log_hi[0]
            l[self.r_box[H:]], u[self.r_box[H:]] = p.log_lo[1], p.log_hi[1]
        if self.soft:
            l[self.r_slack] = 0.0
        return vals, l, u

    def base(self, p: "ChunkParams", y0: np.ndarray):
        """(q, A data, l, u) of chunk ``p`` with the rate rows' numbers still unset."""
        H, cfg = self.H, self.cfg
        self.synced = False
        q = self.q.copy()
        q[: 2 * H] = -2.0 * y0
        key = (p.alpha, p.gamma, p.b, p.tol, p.log_lo, p.log_hi)
        if key not in self._stage_rows:
            self._stage_rows[key] = self._rows_of(p)
        vals, l, u = (arr.copy() for arr in self._stage_rows[key])
        if cfg.use_feasibility and p.linked:
            for var, d, x0, box in (("a", p.dF, p.F_prev, self.r_box[0]), ("b", p.dv, p.v_prev, self.r_box[H])):
                hi = math.log(x0 + d) - self.margin
                lo = math.log(x0 - d) + self.margin if x0 > d else -math.inf
                if self.soft:           # the link rows, with their slacks
                    u[self.r_up[var][0]], u[self.r_dn[var][0]] = hi, -lo
                else:                   # the link is a bound on step 1: tighten its band row (one row, not two parallel ones)
                    l[box], u[box] = max(l[box], lo), min(u[box], hi)
        return q, vals, l, u

    def linearise(self, p: "ChunkParams", a_hat, b_hat, vals: np.ndarray, u: np.ndarray):
        """Set the rate rows' numbers (in place) for the tangents at (a_hat, b_hat) (H each)."""
        if not self.cfg.use_feasibility:
            return
        m, slots, rhs = self.margin, [], []
        for var, hat, d in (("a", a_hat, p.dF), ("b", b_hat, p.dv)):
            _, slope, icpt = _tangents(_floats(hat), d)
            _, tp, _, tc = self.k_slope[var]
            slots += [-slope[t] for t in tp] + [-slope[t] for t in tc]
            rhs += [c - m for c in icpt[:-1]] + [c - m for c in icpt[1:]]
        vals[self.k_rate], u[self.r_rate] = slots, rhs       # one assignment each (a short chunk: overhead dominates)

    def tangent_gain(self, p: "ChunkParams", y_hat: np.ndarray, y: np.ndarray, duals: np.ndarray | None) -> float:
        """First-order estimate of how much the objective can still fall by re-linearising at y, the
        solution of the QP linearised at y_hat: sum_i mu_i delta_i over the rate rows, with delta_i =
        phi(x) - tangent(x) >= 0 the slack the tangent at y_hat gave away at y and mu_i >= 0 the
        row's dual (objective units per log unit). inf without duals (the qpsolvers backend)."""
        if duals is None:
            return math.inf
        H, gain = self.H, 0.0
        yh, yy, du = y_hat.tolist(), y.tolist(), duals.tolist()
        for var, d, off in (("a", p.dF, 0), ("b", p.dv, H)):
            up, dn = self.r_rows[var]
            for t in range(1, H):
                # up row t is linearised at step t - 1, down row t at step t
                for mu, i in ((du[up[t]], off + t - 1), (du[dn[t]], off + t)):
                    if mu > 0.0:
                        e, eh = math.exp(yy[i]), math.exp(yh[i])
                        gain += mu * (math.log(e + d) - math.log(eh + d) - eh / (eh + d) * (yy[i] - yh[i]))
        return gain

    def solve(self, q, vals, l, u, warm, y_hat=None):
        """(z, duals) of the QP, or None when it has no solution. ``warm``: a previous (z, duals) of
        this chunk to start from; ``y_hat``: the linearisation point, which seeds the first QP's
        active set. With the "daqp" backend the hard problem goes to DAQP (dense dual active-set:
        exact on its active rows, with OSQP's sign convention for the duals); an infeasible verdict
        from it is final, any other failure (cycling, iteration limit) falls to OSQP. OSQP,
        warm-started, answers the slack problem (and, with the "osqp" backend, every QP); there only
        the rate rows (``u`` and the matrix) change between the QPs of a chunk once OSQP has seen it
        (``synced``), and only they are sent."""
        if self.cfg.backend == "qpsolvers":
            return self._solve_qpsolvers(q, vals, l, u, warm)
        if not self.soft and self.cfg.backend == "daqp":
            out = self._solve_daqp(q, vals, l, u, warm, y_hat)
            if out is not None or self.last_status == DAQP_INFEASIBLE:
                return out
        return self._solve_osqp(q, vals, l, u, warm)

    def _solve_daqp(self, q, vals, l, u, warm, y_hat=None):
        """DAQP's (z, duals), or None (its exit flag in ``last_status``). Hard problem only."""
        self.dense[self.rows, self.cols] = vals
        start = dict(dual_start=warm[1]) if warm is not None else (
            dict(primal_start=y_hat) if y_hat is not None else {})
        x, _, flag, info = daqp.solve(self.P_dense, q, self.dense, u, l, primal_tol=self.cfg.qp_eps, **start)
        self.last_status = flag
        if flag != DAQP_OPTIMAL:
            return None
        self.daqp_solves += 1
        return x, info["lam"]

    def _solve_osqp(self, q, vals, l, u, warm):
        """The persistent OSQP problem's (z, duals), or None (its status in ``last_status``)."""
        if warm is None or not self.synced:
            self.solver.update(q=q, l=l, u=u, Ax=vals)
        else:
            self.solver.update(u=u, Ax=vals)
        self.synced = True
        if warm is not None:
            self.solver.warm_start(x=warm[0], y=warm[1])
        res = self.solver.solve(raise_error=False)
        self.iterations += int(res.info.iter)
        self.last_status = res.info.status_val
        return (res.x, res.y) if res.info.status_val in OSQP_SOLVED else None

    def _solve_qpsolvers(self, q, vals, l, u, warm):
        import qpsolvers

        A = sp.csc_matrix((vals, self.rows, self.indptr), shape=(self.m, self.n)).tocsr()
        hi, lo = np.flatnonzero(np.isfinite(u)), np.flatnonzero(np.isfinite(l))
        G = sp.vstack([A[hi], -A[lo]], format="csc")
        h = np.concatenate([u[hi], -l[lo]])
        eps = self.cfg.qp_eps
        x = qpsolvers.solve_qp(self.P, q, G, h, solver="osqp", initvals=None if warm is None else warm[0],
                               eps_abs=eps, eps_rel=eps, polishing=True, max_iter=20000, raise_error=False)
        return None if x is None else (x, None)
