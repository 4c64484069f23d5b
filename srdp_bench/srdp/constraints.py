"""Roughness-consistency and feasibility constraints on the (F, v) part of an action chunk.

The paper's Section "Roughness-Constrained Diffusion Sampling", as a library the SRDP sampler calls
(tensors in, tensors out, batched over chunks, CPU torch; no env access). ``docs/srdp-constraints.md``
has the formulation, the solver choice and measured timings.

Inputs shared by every function:

* ``F``, ``v``: (B, H) physical normal force (N) and feed (m/s) of B chunks of horizon H;
* ``stage_idx``: (B,) long, each chunk's stage as an index into the task's *full* stage table (the
  label the stage model infers); chunks of non-process stages are left alone (zero energy,
  projection skipped);
* ``table``: :class:`srdp_bench.process_model.StageTable` from ``ProcessModel.table()``: the
  calibrated law folded at each stage's preset spindle speed and the stage's bands and rates;
* ``prev``: optional (B, 2) last *executed* (F_0, v_0) per chunk; the rate limits then include
  t = 1 against it. A row with a non-finite entry (or ``prev=None``) has no link.

Energies (:func:`constraint_energies`):

    E_R = sum_t w_t (log Ra_hat(F_t, omega_bar, v_t) - log Ra*)^2
    E_P = E_B + E_D, with each violation divided by its variable's band width (F_max - F_min or
          v_max - v_min) so force and feed terms are commensurate and close to the min-max
          normalised action units the sampler works in:
    E_B = sum_t [F_t - F_max]_+^2 + [F_min - F_t]_+^2 + (same for v)          (scaled)
    E_D = sum_t [|F_t - F_{t-1}| - r_F dt]_+^2 + [|v_t - v_{t-1}| - r_v dt]_+^2  (scaled), t=1 vs prev

Guidance (:func:`guidance_step`) works on the sampler's normalised action tensor x (B, H, A):
x <- x - gamma_R dE_R/dx - gamma_P dE_P/dx, the gradients taken by autograd through the
normaliser's ``unnormalize`` (an affine map: dE/dx = dE/dF * (F_max - F_min)_data / 2 for min-max;
:func:`grad_to_normalised` gives that chain rule explicitly).

Projection (:class:`ChunkProjector`, :func:`project_chunk`): per chunk

    min  ||log F - log F^(0)||^2 + ||log v - log v^(0)||^2
    s.t. |alpha log F_t + gamma log v_t - b| <= tol_R                    (Omega_R, linear)
         log F_min <= log F_t <= log F_max, log v_min <= log v_t <= log v_max   (bounds, linear)
         |F_t - F_{t-1}| <= r_F dt, |v_t - v_{t-1}| <= r_v dt, t = 1..H      (rates, F_0, v_0 = prev)

The rate limits are linear in F, not in log F, and the set they cut out of (log F, log v) space is
not convex (neither is the roughness band in (F, v) space), so no exact convex QP exists in either
space. The projection is solved in (log F, log v), where the band and the bounds are exact linear
rows, in up to three steps:

1. the problem without rate rows separates per step into a 2-D projection onto box ∩ strip,
   solved exactly in closed form (:func:`project_box_strip`); if that point meets the exact rate
   limits it is the answer (it is optimal for a relaxation and feasible for the full problem);
2. otherwise a short convex-concave sequence of QPs: |X_t - X_{t-1}| <= r dt is
   x_t <= phi(x_{t-1}) and x_{t-1} <= phi(x_t) with phi(x) = log(e^x + r dt) convex, and each QP
   replaces phi by its tangent at the last iterate. The tangent lies below phi, so every QP
   solution meets the *exact* rate limits and the objective never increases; the sequence stops
   when re-linearising can gain less than ``sqp_tol`` of the objective (typically 1-2 QPs). Each
   QP is solved by DAQP, a dense dual active-set solver, warm-started from the previous QP's
   multipliers (OSQP answers a QP DAQP cannot settle). The first step's limits against
   (F_0, v_0) are exact constant bounds;
3. if Omega (or its inner approximation) is empty, the same sequence with L1 slacks on the
   roughness and rate rows (weight ``slack_weight``; the bounds stay hard): the result is inside the
   bands with the least weighted violation, nearest to the input among those, and is flagged
   ``infeasible``; OSQP solves these slack QPs.

Every result is checked against the exact constraints in physical units (``violation``).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Literal, NamedTuple, Protocol

import daqp
import numpy as np
import scipy.sparse as sp
import torch

from srdp_bench.process_model import LOG_FLOOR, StageTable
from srdp_bench.tasks.task_spec import ACTION_LAYOUT as ENV_ACTION

LOG_FLOOR_LOG = math.log(LOG_FLOOR)
OSQP_SOLVED = (1, 2)   # OSQP status_val: solved, solved inaccurate
DAQP_OPTIMAL, DAQP_INFEASIBLE = 1, -1   # DAQP exit flags (any other: OSQP answers that QP)
SLACK_CURVATURE = 1.0  # quadratic weight on the slacks (next to the L1 weight, see _QP)
HARD_MAX_ITER = 500   # ADMM iterations before OSQP takes a hard QP as infeasible (the slack QP then runs)
OSQP_CHECK_EVERY = 10  # ADMM iterations between termination checks (OSQP's default 25 overshoots: a
                       # warm-started QP here converges in ~10-30)
CLEAN_TOL = 1e-12     # a QP solution further than this outside bands ∩ strip is re-projected onto them
RATE_MARGIN = 10.0    # the rate rows are tightened by RATE_MARGIN * qp_eps (log units), so that the
                      # solvers' residual (<= qp_eps) stays inside the exact rate limits


class Normaliser(Protocol):
    """What the guidance needs from the sampler's action normaliser (e.g.
    ``srdp_bench.diffusion.normalizer.MinMaxNormalizer``)."""

    def normalize(self, x: torch.Tensor) -> torch.Tensor: ...

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor: ...


@dataclass(frozen=True)
class ActionLayout:
    """Where F, v and omega sit in a flat action: by default the env's, as the tasks publish it
    (:data:`srdp_bench.tasks.task_spec.ACTION_LAYOUT`); a policy whose model-side action is encoded
    passes the encoded indices."""

    force: int = ENV_ACTION.force
    feed: int = ENV_ACTION.feed
    omega: int = ENV_ACTION.omega


@dataclass
class ConstraintConfig:
    """Every coefficient of the constrained sampling (validated on construction).

    Guidance runs at training-scale timesteps ``k > k_c`` and the projection at ``k <= k_c``, as in
    ``srdp_bench.diffusion.sampler.denoise`` (a 16-step DDIM run over 100 training steps visits
    90, 84, ..., 0; ``k_c = -1`` never projects).
    """

    horizon: int = 16
    """Chunk length H."""
    projected_steps: int | None = None
    """Leading steps of each chunk the projection covers (None: all ``horizon``). A receding-horizon
    policy executes only its first H_e steps and then samples a new chunk, so projecting those is
    the minimum change to what executes; the rest of the chunk is left as sampled. SRDP sets its
    action horizon H_e."""
    gamma_R: float = 0.05
    """Step size on grad E_R (normalised action units per unit energy); must exceed gamma_P."""
    gamma_P: float = 0.02
    """Step size on grad E_P."""
    k_c: int = 10
    """Last training-scale timestep that is guided; k <= k_c is projected."""
    weights: tuple[float, ...] | None = None
    """Per-step weights w_t of E_R (length horizon, >= 0, not all 0); None = all 1."""
    tolerance_scale: float = 0.5
    """Omega_R half-width = tolerance_scale * the stage's log_tolerance (the success tolerance),
    leaving the rest of the tolerance for the calibration error (residual std ~0.05)."""
    tol_R: float | None = None
    """Absolute Omega_R half-width in log Ra (overrides tolerance_scale)."""
    use_roughness: bool = True
    """E_R and Omega_R on (False: the srdp-no-rough ablation)."""
    use_feasibility: bool = True
    """E_P and Omega_P on (False: the srdp-no-feas ablation)."""
    max_guidance_step: float | None = 0.25
    """Clamp of each element's guidance change per step (normalised units); None = no clamp."""
    slack_weight: float = 100.0
    """L1 weight of the roughness/rate slacks of the fallback QP. An exact penalty while it exceeds
    the rows' multipliers (about 2 d / |(alpha, gamma)| for a move of d log units: below ~20 for
    d <= 3); larger values make ADMM slower (measured: 1e3 doubles the fallback's iterations)."""
    max_sqp_iters: int = 10
    """Most QPs of the convex-concave sequence per chunk and problem (rate rows re-linearised each time)."""
    sqp_tol: float = 1e-5
    """Stop the sequence when re-linearising can gain less than this fraction of the objective (the
    first-order estimate of :meth:`_QP.tangent_gain`), when the objective fell by less than this
    fraction in a QP, or when no log variable moved more than this. Every iterate already meets the
    exact rate limits; 1e-5 is the order of the rate rows' margin (``RATE_MARGIN`` x qp_eps)."""
    feas_tol: float = 1e-4
    """A projected chunk is infeasible when an exact constraint is violated by more than this
    (log Ra for the band, relative to the band edge for bounds, fraction of r dt for rates)."""
    backend: Literal["daqp", "osqp", "qpsolvers"] = "daqp"
    """"daqp": each QP of the hard problem solved by DAQP (a compiled dense dual active-set solver),
    warm-started from the previous QP's multipliers, with a persistent OSQP problem per projector
    for the slack problem and for any QP DAQP cannot settle (fast); "osqp": the persistent OSQP
    problems for every QP (ADMM, warm-started; slower in the tail); "qpsolvers":
    ``qpsolvers.solve_qp(..., solver="osqp")`` per QP (reference; sets up every time)."""
    qp_eps: float = 1e-6
    """Solver tolerance in log units: OSQP's eps_abs = eps_rel (with solution polishing on) and
    DAQP's primal_tol."""
    rate_projection: Literal["last", "every"] = "last"
    """Where the projection enforces the rate limits: "last" = only at the last projected denoising
    step (k = 0), whose output is what executes; the earlier projected steps (0 < k <= k_c) use the
    closed-form projection onto bands ∩ roughness strip (no QP). "every" = the full projection onto
    Omega at every projected step (about twice the projection time for k_c = 10)."""

    def __post_init__(self):
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.projected_steps is not None and not 1 <= self.projected_steps <= self.horizon:
            raise ValueError(f"projected_steps must be in [1, horizon = {self.horizon}] or None, "
                             f"got {self.projected_steps}")
        for name in ("gamma_R", "gamma_P"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {val}")
        if not self.gamma_R > self.gamma_P:
            raise ValueError(f"gamma_R ({self.gamma_R}) must exceed gamma_P ({self.gamma_P}): roughness first, "
                             "feasibility second (the paper's guidance priority)")
        if self.k_c < -1:
            raise ValueError(f"k_c must be >= -1 (-1: never project), got {self.k_c}")
        if self.weights is not None:
            w = tuple(float(x) for x in self.weights)
            if len(w) != self.horizon:
                raise ValueError(f"weights has {len(w)} entries, horizon is {self.horizon}")
            if any(not (math.isfinite(x) and x >= 0) for x in w) or sum(w) <= 0:
                raise ValueError(f"weights must be finite, >= 0 and not all 0, got {w}")
            self.weights = w
        if not (0 < self.tolerance_scale <= 1):
            raise ValueError(f"tolerance_scale must be in (0, 1], got {self.tolerance_scale}")
        if self.tol_R is not None and not (math.isfinite(self.tol_R) and self.tol_R > 0):
            raise ValueError(f"tol_R must be positive, got {self.tol_R}")
        if self.max_guidance_step is not None and not self.max_guidance_step > 0:
            raise ValueError(f"max_guidance_step must be positive or None, got {self.max_guidance_step}")
        if not (math.isfinite(self.slack_weight) and self.slack_weight > 0):
            raise ValueError(f"slack_weight must be positive, got {self.slack_weight}")
        if self.max_sqp_iters < 1:
            raise ValueError(f"max_sqp_iters must be >= 1, got {self.max_sqp_iters}")
        for name in ("sqp_tol", "feas_tol", "qp_eps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.backend not in ("daqp", "osqp", "qpsolvers"):
            raise ValueError(f"backend must be 'daqp', 'osqp' or 'qpsolvers', got {self.backend!r}")
        if self.rate_projection not in ("last", "every"):
            raise ValueError(f"rate_projection must be 'last' or 'every', got {self.rate_projection!r}")

    @property
    def projection_horizon(self) -> int:
        """Steps the projection covers (``projected_steps``, or the whole chunk)."""
        return self.horizon if self.projected_steps is None else self.projected_steps

    def full_projection(self, k: int) -> bool:
        """Whether the projection at training-scale timestep k (<= k_c) includes the rate rows."""
        return self.rate_projection == "every" or k == 0

    def guided(self, k: int) -> bool:
        """Whether training-scale timestep k gets the gradient guidance."""
        return k > self.k_c

    def projected(self, k: int) -> bool:
        """Whether training-scale timestep k gets the projection."""
        return k <= self.k_c

    def step_weights(self, H: int, like: torch.Tensor) -> torch.Tensor:
        if self.weights is None:
            return torch.ones(H, dtype=like.dtype, device=like.device)
        if len(self.weights) != H:
            raise ValueError(f"chunk horizon {H} does not match the weights' {len(self.weights)}")
        return torch.tensor(self.weights, dtype=like.dtype, device=like.device)


def _tolerance(cfg: ConstraintConfig, rows: dict[str, torch.Tensor]) -> torch.Tensor:
    if cfg.tol_R is not None:
        return torch.full_like(rows["log_tolerance"], cfg.tol_R)
    return cfg.tolerance_scale * rows["log_tolerance"]


def _prev_array(prev, B: int) -> np.ndarray:
    """The last executed (F_0, v_0) per chunk as a float64 (B, 2) array (NaN rows: no link), from a
    tensor, an array-like or None; a clear error for any other shape."""
    if prev is None:
        return np.full((B, 2), np.nan)
    p = prev.numpy(force=True) if isinstance(prev, torch.Tensor) else np.asarray(prev)
    if p.shape != (B, 2):
        raise ValueError(f"prev must be (B, 2) = ({B}, 2) of (F_0, v_0), got {tuple(p.shape)}")
    return p.astype(np.float64, copy=False)


def _prev_tensor(prev, B: int, like: torch.Tensor) -> torch.Tensor:
    """:func:`_prev_array` as a tensor of ``like``'s dtype and device."""
    if isinstance(prev, torch.Tensor) and prev.shape == (B, 2):
        return prev.to(dtype=like.dtype, device=like.device)
    return torch.as_tensor(_prev_array(prev, B), dtype=like.dtype, device=like.device)


# ----------------------------------------------------------------------------- energies
@dataclass
class Energies:
    """Per-chunk energies (B,): E_R, E_P = E_B + E_D."""

    E_R: torch.Tensor
    E_B: torch.Tensor
    E_D: torch.Tensor

    @property
    def E_P(self) -> torch.Tensor:
        return self.E_B + self.E_D


def predicted_log_ra(F: torch.Tensor, v: torch.Tensor, stage_idx: torch.Tensor, table: StageTable) -> torch.Tensor:
    """(B, H) calibrated log Ra_hat at each chunk's stage preset speed (F, v floored before the log)."""
    rows = table.gather(stage_idx)
    return (rows["log_C_bar"].unsqueeze(-1) + table.alpha * torch.log(F.clamp(min=LOG_FLOOR) / table.F_ref)
            + table.gamma * torch.log(v.clamp(min=LOG_FLOOR) / table.v_ref))


def constraint_energies(F: torch.Tensor, v: torch.Tensor, stage_idx: torch.Tensor, table: StageTable,
                        cfg: ConstraintConfig, prev: torch.Tensor | None = None) -> Energies:
    """E_R, E_B, E_D (each (B,)) of physical chunks F, v (B, H); differentiable in F and v.

    Zero for chunks of non-process stages and for a disabled term (``use_roughness``,
    ``use_feasibility``).
    """
    if F.shape != v.shape or F.dim() != 2:
        raise ValueError(f"F and v must be (B, H) of one shape, got {tuple(F.shape)} and {tuple(v.shape)}")
    B, H = F.shape
    rows = table.gather(stage_idx)
    mask = rows["is_process"]
    zero = torch.zeros(B, dtype=F.dtype, device=F.device)
    if cfg.use_roughness:
        err = predicted_log_ra(F, v, stage_idx, table) - rows["log_target"].unsqueeze(-1)
        E_R = torch.where(mask, (cfg.step_weights(H, F) * err**2).sum(-1), zero)
    else:
        E_R = zero
    if not cfg.use_feasibility:
        return Energies(E_R, zero, zero)
    one = torch.ones_like(rows["F_max"])
    sF = torch.where(mask, rows["F_max"] - rows["F_min"], one).unsqueeze(-1)
    sv = torch.where(mask, rows["v_max"] - rows["v_min"], one).unsqueeze(-1)
    relu = torch.relu
    E_B = (((relu(F - rows["F_max"].unsqueeze(-1)) ** 2 + relu(rows["F_min"].unsqueeze(-1) - F) ** 2) / sF**2).sum(-1)
           + ((relu(v - rows["v_max"].unsqueeze(-1)) ** 2 + relu(rows["v_min"].unsqueeze(-1) - v) ** 2) / sv**2).sum(-1))
    p = _prev_tensor(prev, B, F)
    linked = torch.isfinite(p).all(-1)
    F_prev = torch.cat([torch.where(linked, p[:, 0], F[:, 0].detach()).unsqueeze(-1), F[:, :-1]], dim=-1)
    v_prev = torch.cat([torch.where(linked, p[:, 1], v[:, 0].detach()).unsqueeze(-1), v[:, :-1]], dim=-1)
    dF_over = relu((F - F_prev).abs() - rows["dF"].unsqueeze(-1))
    dv_over = relu((v - v_prev).abs() - rows["dv"].unsqueeze(-1))
    first = torch.ones(B, H, dtype=F.dtype, device=F.device)
    first[:, 0] = linked.to(F.dtype)   # an unlinked first step has no rate term
    E_D = ((dF_over**2 / sF**2 + dv_over**2 / sv**2) * first).sum(-1)
    return Energies(E_R, torch.where(mask, E_B, zero), torch.where(mask, E_D, zero))


def grad_to_normalised(grad_phys: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Chain rule through a min-max normaliser x_phys = low + (x + 1) (high - low) / 2:
    dE/dx = dE/dx_phys * (high - low) / 2 (broadcast over the last axis)."""
    return grad_phys * (torch.as_tensor(high) - torch.as_tensor(low)).to(grad_phys) / 2


@dataclass
class GuidanceInfo:
    """Energies before the step and the largest change the step made (normalised units)."""

    energies: Energies
    max_change: float


class AffineColumns(NamedTuple):
    """An affine normaliser's F and v columns, ``phys = lo + (x + 1) half``, in the forms the
    hot paths read: ``lo``, ``half`` (2,) arrays; ``floats`` = (lo_F, half_F, lo_v, half_v);
    ``stacked`` = (half, lo + half), each (1, 2, 1), so that ``phys = x * half + (lo + half)``."""

    lo: np.ndarray
    half: np.ndarray
    floats: tuple[float, float, float, float]
    stacked: tuple[np.ndarray, np.ndarray]


_AFFINE: "weakref.WeakKeyDictionary[Normaliser, dict]" = weakref.WeakKeyDictionary()


def _affine(normaliser: Normaliser, layout: ActionLayout, A: int) -> AffineColumns:
    """The :class:`AffineColumns` of ``normaliser`` (read off by unnormalising -1 and 0; the
    diffusion core's min-max normaliser is affine). Cached per normaliser object, which is taken
    to be immutable."""
    try:
        return _AFFINE[normaliser][(layout, A)]
    except (KeyError, TypeError):      # not cached yet, or the normaliser is not weak-referenceable
        pass
    cols = [layout.force, layout.feed]
    lo = normaliser.unnormalize(torch.full((A,), -1.0, dtype=torch.float64))[cols].numpy()
    half = normaliser.unnormalize(torch.zeros(A, dtype=torch.float64))[cols].numpy() - lo
    out = AffineColumns(lo, half, (float(lo[0]), float(half[0]), float(lo[1]), float(half[1])),
                        (half.reshape(1, 2, 1), (lo + half).reshape(1, 2, 1)))
    try:
        _AFFINE.setdefault(normaliser, {})[(layout, A)] = out
    except TypeError:
        pass
    return out


class GuidancePlan:
    """The guidance objective ``G = gamma_R E_R + gamma_P E_P`` of :func:`constraint_energies`
    (disabled terms dropped) with its closed-form gradient, for one batch of chunks.

    Built once per sampled chunk (stage rows, the link to the last executed step, the weights);
    :meth:`gradients` then runs at every guided denoising step. It works in numpy float64 on the
    force and feed columns only, stacked as X = (F, v) of shape (B, 2, H) so that each operation
    serves both: for 16-step chunks the per-op overhead of torch (and of an autograd graph) costs
    more than the arithmetic. The derivatives equal autograd's through :func:`constraint_energies`
    (tested). Per term and column (F shown; v alike), with ``s_F = F_max - F_min`` (1 outside
    process stages, whose rows get zero gradient):

    * E_R: ``2 w_t e_t alpha / F_t`` (and ``gamma / v_t``), ``e_t`` the log-Ra error, 0 below the log floor;
    * E_B: ``2 (relu(F - F_max) - relu(F_min - F)) / s_F^2``;
    * E_D: ``r_t - r_{t+1}`` with ``r_t = 2 first_t relu(|d_t| - dF) sign(d_t) / s_F^2``,
      ``d_t = F_t - F_{t-1}``: F_t is the current value of step t and the previous value of t + 1.
    """

    _COLUMNS = ("log_C_bar", "log_target", "F_min", "v_min", "F_max", "v_max", "dF", "dv")

    def __init__(self, stage_idx: torch.Tensor, table: StageTable, cfg: ConstraintConfig, B: int, H: int,
                 prev: torch.Tensor | None = None, rows: dict[str, torch.Tensor] | None = None):
        rows = table.gather(stage_idx) if rows is None else rows
        # the stage columns in one conversion: (B, 8, 1), in the order of _COLUMNS
        col = torch.stack([rows[k] for k in self._COLUMNS], 1).detach().cpu().double().numpy().reshape(B, -1, 1)
        mask = rows["is_process"].detach().cpu().numpy().reshape(B, 1, 1)
        self.alpha, self.gamma = float(table.alpha), float(table.gamma)
        self.rough = bool(cfg.use_roughness and cfg.gamma_R)
        self.feas = bool(cfg.use_feasibility and cfg.gamma_P)
        # non-process rows get zero gradient: their coefficients are zeroed here
        if self.rough:
            w = np.ones(H) if cfg.weights is None else np.asarray(cfg.weights, dtype=float)
            self.c_R = 2.0 * cfg.gamma_R * w * mask[:, 0]                   # (B, H)
            self.coef = np.array([self.alpha, self.gamma]).reshape(1, 2, 1)
            self.err0 = col[:, 0] - self.alpha * math.log(table.F_ref) - self.gamma * math.log(table.v_ref) \
                - col[:, 1]                                                  # (B, 1)
        if self.feas:
            p = _prev_array(prev, B)
            linked = np.isfinite(p).all(-1).reshape(B, 1, 1)
            self.prev = np.where(linked, p.reshape(B, 2, 1), 0.0)            # (B, 2, 1); 0 where unlinked
            self.first = np.ones((B, 1, H))                                   # 0: step 1 has no link
            self.first[:, :, :1] = linked
            self.lo, self.hi, self.step = col[:, 2:4], col[:, 4:6], col[:, 6:8]   # (B, 2, 1) each
            span = np.where(mask, self.hi - self.lo, 1.0)
            self.k = 2.0 * cfg.gamma_P / span**2 * mask                       # (B, 2, 1)

    def gradients(self, X: np.ndarray) -> np.ndarray:
        """dG/dX (B, 2, H) at physical X = (F, v) (B, 2, H) (numpy float64)."""
        if self.rough:
            Xc = np.maximum(X, LOG_FLOOR)
            c = self.c_R * (self.err0 + (self.coef * np.log(Xc)).sum(1))      # (B, H)
            g = np.where(X >= LOG_FLOOR, c[:, None, :] * self.coef / Xc, 0.0)
        else:
            g = np.zeros_like(X)
        if self.feas:
            bound = X - np.minimum(np.maximum(X, self.lo), self.hi)            # relu(X - hi) - relu(lo - X)
            d = X - np.concatenate((self.prev, X[..., :-1]), axis=-1)         # X_t - X_{t-1}
            r = self.first * (d - np.minimum(np.maximum(d, -self.step), self.step))   # sign(d) relu(|d| - step)
            r[..., :-1] -= r[..., 1:]
            g += self.k * (bound + r)
        return g


def guidance_step(x: torch.Tensor, normaliser: Normaliser, stage_idx: torch.Tensor, table: StageTable,
                  cfg: ConstraintConfig, prev: torch.Tensor | None = None, layout: ActionLayout = ActionLayout(),
                  scale: float = 1.0, rows: dict[str, torch.Tensor] | None = None, with_info: bool = True,
                  plan: GuidancePlan | None = None) -> tuple[torch.Tensor, GuidanceInfo | None]:
    """One guidance update of the normalised chunk x (B, H, A):
    ``x - scale * (gamma_R dE_R/dx + gamma_P dE_P/dx)`` (each element's change clamped to
    ``max_guidance_step``). Only the F and v columns change; x is not modified in place. Gradients
    are :class:`GuidancePlan`'s closed form (pass ``plan`` to reuse one across the steps of a
    chunk), chained through the (affine) normaliser. ``with_info=False`` skips the energies report
    (the sampler does not read it) and returns None in its place."""
    B, H, A = x.shape
    plan = plan or GuidancePlan(stage_idx, table, cfg, B, H, prev, rows)
    cols = [layout.force, layout.feed]
    half, offset = _affine(normaliser, layout, A).stacked      # phys = x * half + offset, (1, 2, 1) each
    xn = x.numpy(force=True)
    X = xn[..., cols].transpose(0, 2, 1) * half + offset     # (B, 2, H) physical, float64
    d = (-scale) * half * plan.gradients(X)
    m = cfg.max_guidance_step
    if m is not None:
        d = np.minimum(np.maximum(d, -m), m)
    d[~np.isfinite(d)] = 0.0                                 # a NaN (or, unclamped, an inf) does not move
    on = xn.copy()
    on[..., cols] += d.transpose(0, 2, 1).astype(on.dtype)      # the step in the chunk's dtype, then added
    out = torch.from_numpy(on).to(x.device)
    if not with_info:
        return out, None
    phys = normaliser.unnormalize(x)
    en = constraint_energies(phys[..., layout.force], phys[..., layout.feed], stage_idx, table, cfg, prev)
    return out, GuidanceInfo(_detach(en), float(np.abs(d).max()) if x.numel() else 0.0)


def _detach(en: Energies) -> Energies:
    return Energies(en.E_R.detach(), en.E_B.detach(), en.E_D.detach())


# ----------------------------------------------------------------------------- projection
@dataclass
class ProjectionResult:
    """Projected chunks (B, H) and per-chunk diagnostics (B,): ``infeasible`` (Omega empty or the
    solver could not reach it: the nearest point was returned), ``violation`` (largest exact
    constraint violation in the units of ``ConstraintConfig.feas_tol``), ``iterations`` (QPs
    solved; 0 when the closed form answered or the chunk was skipped), ``skipped`` (non-process
    stage: returned unchanged)."""

    F: torch.Tensor
    v: torch.Tensor
    infeasible: torch.Tensor
    violation: torch.Tensor
    iterations: torch.Tensor
    skipped: torch.Tensor


@dataclass(frozen=True)
class ChunkParams:
    """One chunk's constants for the projection (numpy floats; physical units)."""

    alpha: float
    gamma: float
    b: float
    tol: float
    F_min: float
    F_max: float
    v_min: float
    v_max: float
    dF: float
    dv: float
    F_prev: float = float("nan")
    v_prev: float = float("nan")

    def __post_init__(self):
        # derived constants, read several times per chunk: the log bands and whether there is a link
        log = lambda x: math.log(x) if x > 0 else -math.inf  # noqa: E731
        object.__setattr__(self, "log_lo", (log(self.F_min), log(self.v_min)))
        object.__setattr__(self, "log_hi", (log(self.F_max), log(self.v_max)))
        object.__setattr__(self, "linked", math.isfinite(self.F_prev) and math.isfinite(self.v_prev))


def _tangents(x: list[float], d: float) -> tuple[list[float], list[float], list[float]]:
    """phi(x) = log(e^x + d) (convex, increasing), its slope e^x / (e^x + d) and the tangent's
    intercept phi - slope x, at each x."""
    phi, slope, icpt = [], [], []
    for xi in x:
        e = math.exp(xi)
        f, k = math.log(e + d), e / (e + d)
        phi.append(f), slope.append(k), icpt.append(f - k * xi)
    return phi, slope, icpt


# The per-step routines below work on plain lists of floats: a chunk has 8-16 steps, and for
# vectors that short a Python loop costs less than numpy's per-call overhead (measured: the box-strip
# projection of 8 steps takes 12 us as lists against 24 us in numpy, and 31 against 80 us right
# after a denoiser pass, when numpy's code is out of the CPU caches, as it is in a policy's loop).

def _floats(x) -> list[float]:
    """A sequence of floats as a list (an array converted; a list passed through, not copied)."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x if isinstance(x, list) else [float(e) for e in x]


def _logs(x: list[float]) -> list[float]:
    """log of each value floored at LOG_FLOOR (a NaN counts as the floor)."""
    return [math.log(e) if e > LOG_FLOOR else LOG_FLOOR_LOG for e in x]


def _exps(x: list[float]) -> list[float]:
    return [math.exp(e) for e in x]


def _rate_excess(x: list[float], x_prev: float, d: float, linked: bool) -> float:
    """Largest |x_t - x_{t-1}| / d - 1 over the chunk (t = 1 against x_prev when linked)."""
    worst = max((abs(x[t] - x[t - 1]) for t in range(1, len(x))), default=0.0)
    if linked:
        worst = max(worst, abs(x[0] - x_prev))
    return worst / d - 1.0


def _rates(F: list[float], v: list[float], p: ChunkParams) -> float:
    return max(0.0, _rate_excess(F, p.F_prev, p.dF, p.linked), _rate_excess(v, p.v_prev, p.dv, p.linked))


def violations(a, b, p: ChunkParams, cfg: ConstraintConfig) -> tuple[float, float]:
    """Largest violations at log F = a, log v = b (H,) of (bands ∩ roughness strip, rate limits),
    each 0 when met: the strip in log Ra, bounds relative to the band edge, rates as a fraction of
    r dt."""
    a, b = _floats(a), _floats(b)
    in_set = 0.0
    if cfg.use_roughness:
        al, ga, c = p.alpha, p.gamma, p.b
        in_set = max(in_set, max(abs(al * x + ga * y - c) for x, y in zip(a, b)) - p.tol)
    if not cfg.use_feasibility:
        return in_set, 0.0
    F, v = _exps(a), _exps(b)
    in_set = max(in_set, (p.F_min - min(F)) / p.F_min, (max(F) - p.F_max) / p.F_min,
                 (p.v_min - min(v)) / p.v_min, (max(v) - p.v_max) / p.v_min)
    return in_set, _rates(F, v, p)


def rate_violation(a, b, p: ChunkParams, cfg: ConstraintConfig) -> float:
    """The rate-limit part of :func:`violations` alone."""
    if not cfg.use_feasibility:
        return 0.0
    return _rates(_exps(_floats(a)), _exps(_floats(b)), p)


def exact_violation(a, b, p: ChunkParams, cfg: ConstraintConfig) -> float:
    """Largest violation of the exact constraints at log F = a, log v = b (H,) (see
    :func:`violations`; :func:`rate_violation` for the rate limits alone)."""
    return max(violations(a, b, p, cfg))


def _strip_segment(alpha: float, gamma: float, c: float, lo: tuple[float, float], hi: tuple[float, float]):
    """The segment box ∩ {alpha a + gamma b = c} as (foot (pa, pb), direction (ua, ub), t range
    (t_lo, t_hi)), the line being y(t) = foot + t u with unit u; t_lo > t_hi when the line misses
    the box."""
    nn = alpha * alpha + gamma * gamma
    norm = math.sqrt(nn)
    pa, pb, ua, ub = c * alpha / nn, c * gamma / nn, -gamma / norm, alpha / norm
    t_lo, t_hi = -math.inf, math.inf
    for u, p, l, h in ((ua, pa, lo[0], hi[0]), (ub, pb, lo[1], hi[1])):
        if u == 0.0:           # the line runs along this axis: wholly inside its bounds or outside
            if not l <= p <= h:
                t_lo, t_hi = math.inf, -math.inf
            continue
        e1, e2 = (l - p) / u, (h - p) / u
        t_lo, t_hi = max(t_lo, min(e1, e2)), min(t_hi, max(e1, e2))
    return pa, pb, ua, ub, t_lo, t_hi


def project_box_strip(a0, b0, alpha: float, gamma: float, c_lo: float, c_hi: float,
                      lo: tuple[float, float], hi: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Exact Euclidean projection of points (a0, b0) (arrays of one shape) onto
    {lo <= (a, b) <= hi} ∩ {c_lo <= alpha a + gamma b <= c_hi}, elementwise.

    Where the box projection clip(y0) lies in the strip it is the answer. Otherwise the side it
    violates is active at the optimum (were it slack, the optimum would be the box projection), so
    the answer is the projection onto the segment box ∩ {n . y = c}, n = (alpha, gamma): the foot
    of y0 on the line, moved along the line into the segment. When the line misses the box, the
    whole box violates that side and the answer is the box point of least violation: the corner
    nearest the strip (along a zero component of n, y0 clipped). Bounds may be infinite (no box:
    the plain strip projection).
    """
    a0, b0 = np.asarray(a0, dtype=float), np.asarray(b0, dtype=float)
    a, b, _ = _box_strip(a0.ravel().tolist(), b0.ravel().tolist(), float(alpha), float(gamma), float(c_lo),
                         float(c_hi), (float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])))
    return np.array(a).reshape(a0.shape), np.array(b).reshape(b0.shape)


def _box_strip(a0: list[float], b0: list[float], alpha: float, gamma: float, c_lo: float, c_hi: float,
               lo: tuple[float, float], hi: tuple[float, float]) -> tuple[list[float], list[float], bool]:
    """:func:`project_box_strip` on lists of floats, plus whether the strip's line missed the box."""
    (lo_a, lo_b), (hi_a, hi_b) = lo, hi
    a = [lo_a if x < lo_a else hi_a if x > hi_a else x for x in a0]
    b = [lo_b if x < lo_b else hi_b if x > hi_b else x for x in b0]
    missed = False
    if alpha == 0.0 and gamma == 0.0:
        return a, b, missed
    segments = {}
    for t in range(len(a)):
        s = alpha * a[t] + gamma * b[t]
        if s > c_hi:
            side, c = 1.0, c_hi
        elif s < c_lo:
            side, c = -1.0, c_lo
        else:
            continue
        seg = segments.get(side)
        if seg is None:
            seg = segments[side] = _strip_segment(alpha, gamma, c, lo, hi)
        pa, pb, ua, ub, t_lo, t_hi = seg
        if t_lo <= t_hi:
            u = min(max(ua * a0[t] + ub * b0[t], t_lo), t_hi)
            a[t] = min(max(pa + u * ua, lo_a), hi_a)
            b[t] = min(max(pb + u * ub, lo_b), hi_b)
        else:  # least violation: minimise side * n . y over the box
            missed = True
            if alpha != 0.0:
                a[t] = lo_a if side * alpha > 0 else hi_a
            if gamma != 0.0:
                b[t] = lo_b if side * gamma > 0 else hi_b
    return a, b, missed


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


class ChunkProjector:
    """Minimum-change projection of chunks of horizon H onto Omega (see the module docstring).

    Per chunk: (1) the closed-form projection onto the bands and the roughness strip (the problem
    without its rate rows, separable per step: :func:`project_box_strip`); if it meets the exact
    rate limits it is the answer: it is optimal for a relaxation and feasible. (2) Otherwise a
    convex-concave sequence of QPs: the rate rows are linearised from the inside around the last
    iterate (see :class:`_QP`), so every QP solution satisfies the exact rate limits and the
    objective never increases; it stops when re-linearising can gain less than ``sqp_tol`` of the
    objective (:meth:`_QP.tangent_gain`), or after ``max_sqp_iters`` QPs. Each QP is answered by
    DAQP, else (rarely, if ever) by OSQP. (3) If a QP has no solution (Omega, or
    its inner approximation, is empty) the same sequence runs through OSQP with L1 slacks on the
    strip, rate and link rows (bounds stay hard): the result has the least weighted violation and
    is the nearest such point; ``infeasible``.

    Only the first ``cfg.projection_horizon`` steps of a chunk are projected (the executed ones of
    a receding-horizon policy; all of them by default).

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
    def project_arrays(self, F: np.ndarray, v: np.ndarray, plan: "ProjectionPlan", relaxed_only: bool = False):
        """Project B chunks (B, horizon) of physical F, v (numpy) with ``plan``'s constants: returns
        (F, v, infeasible, violation, iterations) as numpy arrays. Skipped rows, and the steps past
        ``projected_steps``, come back as given."""
        B, T, Hp = F.shape[0], self.cfg.horizon, self.H
        if F.shape != v.shape or F.ndim != 2 or F.shape[1] != T or B != len(plan.params):
            raise ValueError(f"F and v must be ({len(plan.params)}, {T}), got {F.shape} and {v.shape}")
        outF, outv = F.copy(), v.copy()
        infeasible, viol, iters = np.zeros(B, dtype=bool), np.zeros(B), np.zeros(B, dtype=np.int64)
        for i, p in enumerate(plan.params):
            if p is not None:
                outF[i, :Hp], outv[i, :Hp], infeasible[i], viol[i], iters[i] = self._project(
                    F[i, :Hp].tolist(), v[i, :Hp].tolist(), p, relaxed_only)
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

    def result(self, F, v, infeasible, viol, iters, like: torch.Tensor) -> ProjectionResult:
        """The numpy outputs of :meth:`ChunkProjector.project_arrays` as a :class:`ProjectionResult`."""
        def t(a):
            return torch.from_numpy(a).to(like.device)

        kw = dict(dtype=like.dtype, device=like.device)
        return ProjectionResult(F=torch.from_numpy(F).to(**kw), v=torch.from_numpy(v).to(**kw),
                                infeasible=t(infeasible), violation=torch.from_numpy(viol).to(**kw),
                                iterations=torch.from_numpy(iters), skipped=t(self.skipped))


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
        for i, F, v, infeasible, viol, n_qp in self.rows:
            outF[i, :H], outv[i, :H], inf_[i], viol_[i], iters[i] = F, v, infeasible, viol, n_qp
        return self.plan.result(outF, outv, inf_, viol_, iters, like=self.like)


def project_actions(x: torch.Tensor, normaliser: Normaliser, stage_idx: torch.Tensor, table: StageTable,
                    projector: ChunkProjector, prev: torch.Tensor | None = None,
                    layout: ActionLayout = ActionLayout(), relaxed_only: bool = False,
                    plan: ProjectionPlan | None = None,
                    diagnostics: Literal["result", "record", "none"] = "result",
                    ) -> tuple[torch.Tensor, ProjectionResult | ProjectionRecord | None]:
    """Project the F, v columns of a normalised chunk x (B, H, A) and write them back normalised
    (other columns and skipped chunks untouched; x is not modified in place; ``relaxed_only``:
    bands ∩ strip only). The normaliser must be affine per column (:class:`AffineColumns`). Pass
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
    rows = []
    for i, p in enumerate(plan.params):
        if p is None:                                      # skipped chunks keep their exact values
            continue
        F, v, infeasible, viol, n_qp = projector._project([lo_F + (e + 1.0) * h_F for e in xn[i, :Hp, f].tolist()],
                                                          [lo_v + (e + 1.0) * h_v for e in xn[i, :Hp, fv].tolist()],
                                                          p, relaxed_only)
        chunk = on[i]
        for t in range(Hp):                                # scalar writes: cheaper than two list-to-array ones
            chunk[t, f] = (F[t] - lo_F) / h_F - 1.0
            chunk[t, fv] = (v[t] - lo_v) / h_v - 1.0
        rows.append((i, F, v, infeasible, viol, n_qp))
    out = torch.from_numpy(on).to(x.device)
    if diagnostics == "none":
        return out, None
    record = ProjectionRecord(on.copy(), x, rows, plan, (lo_F, h_F, lo_v, h_v), layout, Hp)   # a copy: the caller may change out
    return out, record if diagnostics == "record" else record.result()
