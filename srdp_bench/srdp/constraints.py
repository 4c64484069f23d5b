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
2. otherwise a short convex-concave sequence of QPs (OSQP): |X_t - X_{t-1}| <= r dt is
   x_t <= phi(x_{t-1}) and x_{t-1} <= phi(x_t) with phi(x) = log(e^x + r dt) convex, and each QP
   replaces phi by its tangent at the last iterate. The tangent lies below phi, so every QP
   solution meets the *exact* rate limits and the objective never increases; the sequence stops
   when it no longer improves (typically 3 QPs). The first step's limits against (F_0, v_0) are
   exact constant bounds;
3. if Omega (or its inner approximation) is empty, the same sequence with L1 slacks on the
   roughness and rate rows (weight ``slack_weight``; the bounds stay hard): the result is inside the
   bands with the least weighted violation, nearest to the input among those, and is flagged
   ``infeasible``.

Every result is checked against the exact constraints in physical units (``violation``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
import scipy.sparse as sp
import torch

from srdp_bench.process_model import LOG_FLOOR, StageTable

OSQP_SOLVED = (1, 2)   # OSQP status_val: solved, solved inaccurate
SLACK_CURVATURE = 1.0  # quadratic weight on the slacks (next to the L1 weight, see _QP)
HARD_MAX_ITER = 500   # ADMM iterations before the hard QP is taken as infeasible (the slack QP then runs)


class Normaliser(Protocol):
    """What the guidance needs from the sampler's action normaliser (e.g.
    ``srdp_bench.diffusion.normalizer.MinMaxNormalizer``)."""

    def normalize(self, x: torch.Tensor) -> torch.Tensor: ...

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor: ...


@dataclass(frozen=True)
class ActionLayout:
    """Where F, v and omega sit in the flat action (the env's ``[p(6), r(6), omega, v, F, u(3)]``;
    ``tasks/process_controller.py``: I_OMEGA=12, I_FEED=13, I_FORCE=14)."""

    force: int = 14
    feed: int = 13
    omega: int = 12


@dataclass
class ConstraintConfig:
    """Every coefficient of the constrained sampling (validated on construction).

    Guidance runs at training-scale timesteps ``k > k_c`` and the projection at ``k <= k_c``, as in
    ``srdp_bench.diffusion.sampler.denoise`` (a 16-step DDIM run over 100 training steps visits
    90, 84, ..., 0; ``k_c = -1`` never projects).
    """

    horizon: int = 16
    """Chunk length H the projector is built for."""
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
    sqp_tol: float = 1e-6
    """Stop the sequence when the objective fell by less than this fraction in a QP, or no log
    variable moved more than this (every iterate already meets the exact rate limits)."""
    feas_tol: float = 1e-4
    """A projected chunk is infeasible when an exact constraint is violated by more than this
    (log Ra for the band, relative to the band edge for bounds, fraction of r dt for rates)."""
    backend: Literal["osqp", "qpsolvers"] = "osqp"
    """"osqp": persistent OSQP problems per projector, updated in place and warm-started (fast);
    "qpsolvers": ``qpsolvers.solve_qp(..., solver="osqp")`` per QP (reference; sets up every time)."""
    osqp_eps: float = 1e-6
    """OSQP eps_abs = eps_rel (with solution polishing on)."""
    rate_projection: Literal["last", "every"] = "last"
    """Where the projection enforces the rate limits: "last" = only at the last projected denoising
    step (k = 0), whose output is what executes; the earlier projected steps (0 < k <= k_c) use the
    closed-form projection onto bands ∩ roughness strip (no QP). "every" = the full projection onto
    Omega at every projected step (about twice the projection time for k_c = 10)."""

    def __post_init__(self):
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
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
        for name in ("sqp_tol", "feas_tol", "osqp_eps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.backend not in ("osqp", "qpsolvers"):
            raise ValueError(f"backend must be 'osqp' or 'qpsolvers', got {self.backend!r}")
        if self.rate_projection not in ("last", "every"):
            raise ValueError(f"rate_projection must be 'last' or 'every', got {self.rate_projection!r}")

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


def _prev_tensor(prev, B: int, like: torch.Tensor) -> torch.Tensor:
    if prev is None:
        return torch.full((B, 2), float("nan"), dtype=like.dtype, device=like.device)
    p = torch.as_tensor(prev, dtype=like.dtype, device=like.device)
    if p.shape != (B, 2):
        raise ValueError(f"prev must be (B, 2) = ({B}, 2) of (F_0, v_0), got {tuple(p.shape)}")
    return p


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


class GuidancePlan:
    """The guidance objective ``G = gamma_R E_R + gamma_P E_P`` of :func:`constraint_energies`
    (disabled terms dropped) with its closed-form gradient, for one batch of chunks.

    Built once per sampled chunk (stage rows, the link to the last executed step, the weights);
    :meth:`gradients` then runs at every guided denoising step. It works in numpy float64 on the
    (B, H) force and feed columns only: for 16-step chunks the per-op overhead of torch (and of an
    autograd graph) costs more than the arithmetic. The derivatives equal autograd's through
    :func:`constraint_energies` (tested). Per term, with ``s_F = F_max - F_min`` (1 outside process
    stages, whose rows get zero gradient):

    * E_R: ``2 w_t e_t alpha / F_t`` (and ``gamma / v_t``), ``e_t`` the log-Ra error, 0 below the log floor;
    * E_B: ``2 (relu(F - F_max) - relu(F_min - F)) / s_F^2``;
    * E_D: ``r_t - r_{t+1}`` with ``r_t = 2 first_t relu(|d_t| - dF) sign(d_t) / s_F^2``,
      ``d_t = F_t - F_{t-1}``: F_t is the current value of step t and the previous value of t + 1.
    """

    def __init__(self, stage_idx: torch.Tensor, table: StageTable, cfg: ConstraintConfig, B: int, H: int,
                 prev: torch.Tensor | None = None, rows: dict[str, torch.Tensor] | None = None):
        rows = table.gather(stage_idx) if rows is None else rows
        col = {k: t.detach().cpu().double().numpy().reshape(B, 1) for k, t in rows.items() if k != "is_process"}
        self.mask = rows["is_process"].detach().cpu().numpy().reshape(B, 1)
        self.alpha, self.gamma = float(table.alpha), float(table.gamma)
        self.rough = bool(cfg.use_roughness and cfg.gamma_R)
        self.feas = bool(cfg.use_feasibility and cfg.gamma_P)
        if self.rough:
            w = np.ones(H) if cfg.weights is None else np.asarray(cfg.weights, dtype=float)
            self.c_R = 2.0 * cfg.gamma_R * w                            # (H,)
            self.err0 = col["log_C_bar"] - self.alpha * math.log(table.F_ref) - self.gamma * math.log(table.v_ref) \
                - col["log_target"]                                      # (B, 1)
        if self.feas:
            p = _prev_tensor(prev, B, torch.zeros(1, dtype=torch.float64)).detach().cpu().double().numpy()
            self.linked = np.isfinite(p).all(-1, keepdims=True)         # (B, 1)
            self.prev = np.where(self.linked, p, 0.0)                   # (B, 2)
            self.first = np.ones((B, H))
            self.first[:, :1] = self.linked
            sF = np.where(self.mask, col["F_max"] - col["F_min"], 1.0)
            sv = np.where(self.mask, col["v_max"] - col["v_min"], 1.0)
            self.k_F, self.k_v = 2.0 * cfg.gamma_P / sF**2, 2.0 * cfg.gamma_P / sv**2
            self.F_lo, self.F_hi, self.dF = col["F_min"], col["F_max"], col["dF"]
            self.v_lo, self.v_hi, self.dv = col["v_min"], col["v_max"], col["dv"]

    def affine(self, normaliser: Normaliser, layout: ActionLayout, A: int) -> tuple[np.ndarray, np.ndarray]:
        """(lo, half) of the normaliser's F and v columns, ``phys = lo + (x + 1) half`` (cached per normaliser)."""
        key = (id(normaliser), layout, A)
        if getattr(self, "_affine_key", None) != key:
            cols = [layout.force, layout.feed]
            lo = normaliser.unnormalize(torch.full((A,), -1.0, dtype=torch.float64))[cols].numpy()
            half = normaliser.unnormalize(torch.zeros(A, dtype=torch.float64))[cols].numpy() - lo
            self._affine_key, self._affine = key, (lo, half)
        return self._affine

    def _feasibility(self, x, x_prev0, lo, hi, step, k):
        bound = np.maximum(x - hi, 0.0) - np.maximum(lo - x, 0.0)
        prev_seq = np.concatenate([np.where(self.linked, x_prev0, x[:, :1]), x[:, :-1]], axis=1)
        d = x - prev_seq
        r = self.first * np.maximum(np.abs(d) - step, 0.0) * np.sign(d)
        r[:, :-1] -= r[:, 1:]
        return k * (bound + r)

    def gradients(self, F: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dG/dF, dG/dv), each (B, H), at physical F, v (B, H) (numpy float64)."""
        gF, gv = np.zeros_like(F), np.zeros_like(v)
        if self.rough:
            Fc, vc = np.maximum(F, LOG_FLOOR), np.maximum(v, LOG_FLOOR)
            c = self.c_R * (self.err0 + self.alpha * np.log(Fc) + self.gamma * np.log(vc))
            gF += np.where(F >= LOG_FLOOR, c * self.alpha / Fc, 0.0)
            gv += np.where(v >= LOG_FLOOR, c * self.gamma / vc, 0.0)
        if self.feas:
            gF += self._feasibility(F, self.prev[:, :1], self.F_lo, self.F_hi, self.dF, self.k_F)
            gv += self._feasibility(v, self.prev[:, 1:], self.v_lo, self.v_hi, self.dv, self.k_v)
        return np.where(self.mask, gF, 0.0), np.where(self.mask, gv, 0.0)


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
    f, fv = layout.force, layout.feed
    lo, half = plan.affine(normaliser, layout, A)           # phys = lo + (x + 1) * half, per column
    xs = x.detach().cpu()
    F = lo[0] + (xs[..., f].double().numpy() + 1.0) * half[0]
    v = lo[1] + (xs[..., fv].double().numpy() + 1.0) * half[1]
    gF, gv = plan.gradients(F, v)
    steps = []
    for g, h in ((gF, half[0]), (gv, half[1])):
        d = -scale * h * g
        if cfg.max_guidance_step is not None:
            d = np.clip(d, -cfg.max_guidance_step, cfg.max_guidance_step)
        steps.append(np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0))
    out = x.clone()
    out[..., f] += torch.from_numpy(steps[0]).to(x)
    out[..., fv] += torch.from_numpy(steps[1]).to(x)
    if not with_info:
        return out, None
    phys = normaliser.unnormalize(x)
    en = constraint_energies(phys[..., f], phys[..., fv], stage_idx, table, cfg, prev)
    return out, GuidanceInfo(_detach(en), max(float(np.abs(d).max()) for d in steps) if x.numel() else 0.0)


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

    @property
    def linked(self) -> bool:
        return math.isfinite(self.F_prev) and math.isfinite(self.v_prev)


def exact_violation(a: np.ndarray, b: np.ndarray, p: ChunkParams, cfg: ConstraintConfig,
                    rates_only: bool = False) -> float:
    """Largest violation of the exact constraints at log F = a, log v = b (H,): roughness band in
    log Ra, bounds relative to the band edge, rates as a fraction of r dt (0 when feasible)."""
    viol = [0.0]
    if rates_only:
        if cfg.use_feasibility:
            F, v = np.exp(a), np.exp(b)
            Fp = np.concatenate([[p.F_prev if p.linked else F[0]], F[:-1]])
            vp = np.concatenate([[p.v_prev if p.linked else v[0]], v[:-1]])
            viol += [float(np.max(np.abs(F - Fp) / p.dF - 1.0)), float(np.max(np.abs(v - vp) / p.dv - 1.0))]
        return max(viol)
    if cfg.use_roughness:
        viol.append(float(np.max(np.abs(p.alpha * a + p.gamma * b - p.b) - p.tol)))
    if cfg.use_feasibility:
        F, v = np.exp(a), np.exp(b)
        viol.append(float(np.max(np.maximum(p.F_min - F, F - p.F_max) / p.F_min)))
        viol.append(float(np.max(np.maximum(p.v_min - v, v - p.v_max) / p.v_min)))
        Fp = np.concatenate([[p.F_prev if p.linked else F[0]], F[:-1]])
        vp = np.concatenate([[p.v_prev if p.linked else v[0]], v[:-1]])
        viol.append(float(np.max(np.abs(F - Fp) / p.dF - 1.0)))
        viol.append(float(np.max(np.abs(v - vp) / p.dv - 1.0)))
    return max(viol)


def project_box_strip(a0, b0, alpha: float, gamma: float, c_lo: float, c_hi: float,
                      lo: tuple[float, float], hi: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Exact Euclidean projection of points (a0, b0) (arrays of one shape) onto
    {lo <= (a, b) <= hi} ∩ {c_lo <= alpha a + gamma b <= c_hi}, elementwise.

    KKT: the solution is y(lam) = clip(y0 - lam n, lo, hi) with n = (alpha, gamma) and lam the
    strip's multiplier; s(lam) = n . y(lam) is piecewise linear and non-increasing, so lam is found
    exactly from its breakpoints (where a coordinate reaches a bound). When the strip misses the
    box, lam -> +-inf: the box corner nearest the strip (least violation; the nearest such point).
    Bounds may be infinite (no box: the plain strip projection).
    """
    a0, b0 = np.asarray(a0, dtype=float), np.asarray(b0, dtype=float)
    y0 = np.stack([a0, b0], axis=-1)                           # (..., 2)
    n = np.array([alpha, gamma], dtype=float)
    lo_, hi_ = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    nn = float(n @ n)
    if nn == 0.0:
        y = np.clip(y0, lo_, hi_)
        return y[..., 0], y[..., 1]

    if not (np.all(np.isfinite(lo_)) and np.all(np.isfinite(hi_))):
        if np.any(np.isfinite(lo_)) or np.any(np.isfinite(hi_)):
            raise ValueError("bounds must be all finite or all infinite")
        s0 = y0 @ n                                         # no box: the plain strip projection
        lam = np.where(s0 > c_hi, (s0 - c_hi) / nn, np.where(s0 < c_lo, (s0 - c_lo) / nn, 0.0))
        out = y0 - lam[..., None] * n
        return out[..., 0], out[..., 1]

    def at(lam):                                              # lam (..., k) -> y (..., k, 2)
        return np.clip(y0[..., None, :] - lam[..., None] * n, lo_, hi_)

    y = np.clip(y0, lo_, hi_)
    s0 = y @ n
    if np.all((s0 >= c_lo) & (s0 <= c_hi)):                  # the strip is inactive: the box projection
        return y[..., 0], y[..., 1]
    # the plain strip projection, where it lands inside the box, is the answer there
    s_raw = y0 @ n
    lam_raw = np.where(s_raw > c_hi, (s_raw - c_hi) / nn, np.where(s_raw < c_lo, (s_raw - c_lo) / nn, 0.0))
    y_raw = y0 - lam_raw[..., None] * n
    in_box = np.all((y_raw >= lo_) & (y_raw <= hi_), axis=-1)
    done = ((s0 >= c_lo) & (s0 <= c_hi)) | in_box
    out = np.where(((s0 >= c_lo) & (s0 <= c_hi))[..., None], y, y_raw)
    if np.all(done):
        return out[..., 0], out[..., 1]
    for side, target in ((1.0, c_hi), (-1.0, c_lo)):
        need = ((s0 > target) if side > 0 else (s0 < target)) & ~done
        if not np.isfinite(target) or not need.any():
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            bp = np.concatenate([(y0 - lo_) / n, (y0 - hi_) / n], axis=-1)       # (..., 4)
        bp = np.where(np.isfinite(bp) & (side * bp > 0), bp, 0.0)
        lams = np.sort(np.concatenate([np.zeros(bp.shape[:-1] + (1,)), bp], axis=-1), axis=-1)
        if side < 0:
            lams = lams[..., ::-1]
        ys = at(lams)                                              # (..., 5, 2); the last is the corner
        ss = ys @ n                                                # monotone along the walk
        crossed = (ss <= target) if side > 0 else (ss >= target)
        ok = crossed.any(axis=-1)
        j = np.maximum(np.argmax(crossed, axis=-1), 1)             # first point past the target
        take = lambda arr, k: np.take_along_axis(arr, k[..., None], -1)[..., 0]  # noqa: E731
        l0, l1, s_0, s_1 = take(lams, j - 1), take(lams, j), take(ss, j - 1), take(ss, j)
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(s_1 != s_0, (target - s_0) / (s_1 - s_0), 0.0)
        lam = l0 + np.clip(frac, 0.0, 1.0) * (l1 - l0)
        y_sol = at(lam[..., None])[..., 0, :]
        y_side = np.where(ok[..., None], y_sol, ys[..., -1, :])    # strip out of reach: the corner
        out = np.where(need[..., None], y_side, out)
    return out[..., 0], out[..., 1]


def _phi(x: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
    """phi(x) = log(e^x + d) (convex, increasing) and its slope e^x / (e^x + d)."""
    e = np.exp(x)
    return np.log(e + d), e / (e + d)


class _QP:
    """One OSQP problem with a fixed sparsity pattern over y = [a (H) = log F, b (H) = log v]
    (plus slacks when ``soft``), whose numbers are updated per chunk and iteration.

    Rows (l <= A z <= u):
      strip  (H):  alpha a_t + gamma b_t [+ sR+_t - sR-_t]      in [b - tol, b + tol]
      box    (2H): a_t, b_t                                     in the log bands
      up     (2H): x_t - phi'(x_{t-1}^) x_{t-1} [- s_t]  <= phi(x_{t-1}^) - phi' x_{t-1}^   (x = a, b)
                   t = 1: x_1 <= log(X_0 + r dt)
      down   (2H): x_{t-1} - phi'(x_t^) x_t [- s_t]  <= phi(x_t^) - phi' x_t^
                   t = 1: -x_1 <= -log(X_0 - r dt)  (free when X_0 <= r dt)
      slack  (6H, soft only): s >= 0
    with phi(x) = log(e^x + r dt). |X_t - X_{t-1}| <= r dt is X_t <= X_{t-1} + r dt and
    X_{t-1} <= X_t + r dt, i.e. x_t <= phi(x_{t-1}) and x_{t-1} <= phi(x_t); phi is convex, so its
    tangent lies below it and the linearised rows are an *inner* approximation: any point that
    meets them meets the exact rate limits.
    """

    def __init__(self, H: int, soft: bool, cfg: "ConstraintConfig"):
        self.H, self.soft, self.cfg = H, soft, cfg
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
            self.k_slope[var] = (prev, self.cols[prev] - base, cur, self.cols[cur] - base)
        # slacks: L1 weight (exact penalty) plus a small quadratic term, which keeps the problem
        # strongly convex; ADMM then needs far fewer iterations, and a slack is still 0 unless its
        # row's multiplier exceeds the L1 weight
        diag = np.r_[np.full(2 * H, 2.0), np.full(nS, 2.0 * SLACK_CURVATURE)]
        self.P = sp.csc_matrix((diag, np.arange(self.n), np.arange(self.n + 1)), shape=(self.n, self.n))
        self.q = np.zeros(self.n)
        if soft:
            self.q[2 * H:] = cfg.slack_weight
        self.solver = None
        self.iterations = 0      # ADMM iterations over the problem's life (diagnostics)

    def base(self, p: "ChunkParams", y0: np.ndarray):
        """(q, A data, l, u) of chunk ``p`` with the rate rows' numbers still unset."""
        H, cfg, inf = self.H, self.cfg, np.inf
        q = self.q.copy()
        q[: 2 * H] = -2.0 * y0
        vals = self.vals0.copy()
        vals[self.k_alpha], vals[self.k_gamma] = p.alpha, p.gamma
        l, u = np.full(self.m, -inf), np.full(self.m, inf)
        if cfg.use_roughness:
            l[self.r_strip], u[self.r_strip] = p.b - p.tol, p.b + p.tol
        if cfg.use_feasibility:
            l[self.r_box[:H]], u[self.r_box[:H]] = math.log(p.F_min), math.log(p.F_max)
            l[self.r_box[H:]], u[self.r_box[H:]] = math.log(p.v_min), math.log(p.v_max)
            for var, d, x0 in (("a", p.dF, p.F_prev), ("b", p.dv, p.v_prev)):
                if p.linked:
                    u[self.r_up[var][0]] = math.log(x0 + d)
                    if x0 > d:
                        u[self.r_dn[var][0]] = -math.log(x0 - d)
        if self.soft:
            l[self.r_slack] = 0.0
        return q, vals, l, u

    def linearise(self, p: "ChunkParams", a_hat: np.ndarray, b_hat: np.ndarray, vals: np.ndarray, u: np.ndarray):
        """Set the rate rows' numbers (in place) for the tangents at (a_hat, b_hat)."""
        if not self.cfg.use_feasibility:
            return
        for var, hat, d in (("a", a_hat, p.dF), ("b", b_hat, p.dv)):
            ph, dph = _phi(hat, d)
            kp, tp, kc, tc = self.k_slope[var]
            vals[kp], vals[kc] = -dph[tp], -dph[tc]
            c = ph - dph * hat
            u[self.r_up[var][1:]] = c[:-1]
            u[self.r_dn[var][1:]] = c[1:]

    def solve(self, q, vals, l, u, warm):
        """z or None. ``warm``: a previous z (and duals) to start from."""
        cfg = self.cfg
        if cfg.backend == "qpsolvers":
            return self._solve_qpsolvers(q, vals, l, u, warm)
        import osqp

        if self.solver is None:
            self.solver = osqp.OSQP()
            # a feasible warm-started QP takes tens of ADMM iterations; proving a hard QP infeasible
            # can take thousands, so the hard problem gives up early and the slack problem answers
            self.solver.setup(self.P, q, sp.csc_matrix((vals, self.rows, self.indptr), shape=(self.m, self.n)), l, u,
                              verbose=False, polishing=True, eps_abs=cfg.osqp_eps, eps_rel=cfg.osqp_eps,
                              max_iter=20000 if self.soft else HARD_MAX_ITER, warm_starting=True,
                              polish_refine_iter=5)
        else:
            self.solver.update(q=q, l=l, u=u, Ax=vals)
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
        eps = self.cfg.osqp_eps
        x = qpsolvers.solve_qp(self.P, q, G, h, solver="osqp", initvals=None if warm is None else warm[0],
                               eps_abs=eps, eps_rel=eps, polishing=True, max_iter=20000, raise_error=False)
        return None if x is None else (x, None)


class ChunkProjector:
    """Minimum-change projection of chunks of horizon H onto Omega (see the module docstring).

    Per chunk: (1) the closed-form projection onto the bands and the roughness strip (the problem
    without its rate rows, separable per step: :func:`project_box_strip`); if it meets the exact
    rate limits it is the answer: it is optimal for a relaxation and feasible. (2) Otherwise a
    convex-concave sequence of QPs (OSQP): the rate rows are linearised from the inside around the
    last iterate (see :class:`_QP`), so every QP solution satisfies the exact rate limits and the
    objective never increases; it stops when no log variable moves more than ``sqp_tol`` or after
    ``max_sqp_iters`` QPs. (3) If a QP has no solution (Omega, or its inner approximation, is
    empty) the same sequence runs with L1 slacks on the strip and rate rows (bounds stay hard):
    the result has the least weighted violation and is the nearest such point; ``infeasible``.

    One instance owns two persistent OSQP problems (hard and slack) whose sparsity patterns are
    fixed by H; chunks and iterations only update their numbers (``OSQP.update``) and warm-start.
    Not thread-safe: give each worker its own projector.
    """

    def __init__(self, cfg: "ConstraintConfig"):
        self.cfg = cfg
        self.H = cfg.horizon
        self._hard = _QP(self.H, soft=False, cfg=cfg)
        self._soft = _QP(self.H, soft=True, cfg=cfg)
        self._table_key, self._table_cols, self._table_ref = None, None, None

    def _columns(self, table: StageTable) -> dict[str, np.ndarray]:
        """The table's per-stage columns as numpy (S,), with the strip half-width; cached per table."""
        key = id(table)
        if self._table_key != key:
            g = table.gather(torch.arange(table.b.numel()))
            cols = {k: t.detach().cpu().double().numpy() for k, t in g.items()}
            cols["tol"] = _tolerance(self.cfg, g).detach().cpu().double().numpy()
            self._table_key, self._table_cols, self._table_ref = key, cols, table
        return self._table_cols

    @property
    def osqp_iterations(self) -> int:
        return self._hard.iterations + self._soft.iterations

    def relaxed(self, a0: np.ndarray, b0: np.ndarray, p: "ChunkParams") -> tuple[np.ndarray, np.ndarray]:
        """The projection without the rate rows, in closed form (see :func:`project_box_strip`)."""
        cfg, inf = self.cfg, np.inf
        lo = (math.log(p.F_min), math.log(p.v_min)) if cfg.use_feasibility else (-inf, -inf)
        hi = (math.log(p.F_max), math.log(p.v_max)) if cfg.use_feasibility else (inf, inf)
        c = (p.b - p.tol, p.b + p.tol) if cfg.use_roughness else (-inf, inf)
        return project_box_strip(a0, b0, p.alpha, p.gamma, c[0], c[1], lo, hi)

    def _may_be_feasible(self, a_r: np.ndarray, b_r: np.ndarray, p: "ChunkParams") -> bool:
        """Cheap necessary conditions for a non-empty Omega (the hard QP is skipped when one fails,
        since OSQP needs many iterations to prove infeasibility): the relaxed projection meets the
        strip (otherwise the strip misses the bands), and the first step's rate window around the
        last executed (F_0, v_0), cut by the bands, meets the strip."""
        cfg = self.cfg
        if cfg.use_roughness and np.max(np.abs(p.alpha * a_r + p.gamma * b_r - p.b) - p.tol) > cfg.feas_tol:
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
            out = qp.solve(q, vals, l, u, warm)
            if out is None:
                return y_best, it
            z, duals = out
            y = z[: 2 * H]
            step = float(np.max(np.abs(y - y_hat)))
            obj = float(((y - y0) ** 2).sum()) + (float(qp.q[2 * H:] @ z[2 * H:]) if qp.soft else 0.0)
            y_hat = y_best = y.copy()
            warm = (z, duals) if duals is not None else None
            if step < cfg.sqp_tol or obj_last - obj <= cfg.sqp_tol * max(obj, 1e-12):
                break
            obj_last = obj
        return y_best, it

    def project_one(self, F0: np.ndarray, v0: np.ndarray, p: "ChunkParams",
                    relaxed_only: bool = False) -> tuple[np.ndarray, np.ndarray, bool, float, int]:
        """Project one chunk (H,) of physical F0, v0: returns (F, v, infeasible, violation, QPs solved).
        ``relaxed_only``: onto bands ∩ strip only (step 1 of the class docstring; the rate rows are
        not part of the set, nor of the reported violation)."""
        cfg, H = self.cfg, self.H
        a0 = np.log(np.maximum(np.asarray(F0, dtype=float), LOG_FLOOR))
        b0 = np.log(np.maximum(np.asarray(v0, dtype=float), LOG_FLOOR))
        if a0.shape != (H,) or b0.shape != (H,):
            raise ValueError(f"chunk must have horizon {H}, got {a0.shape}")
        a_r, b_r = self.relaxed(a0, b0, p)
        if relaxed_only:
            no_rates = dataclasses.replace(p, dF=math.inf, dv=math.inf)
            viol = exact_violation(a_r, b_r, no_rates, cfg)
            return np.exp(a_r), np.exp(b_r), bool(viol > cfg.feas_tol), viol, 0
        if not cfg.use_feasibility or exact_violation(a_r, b_r, p, cfg, rates_only=True) <= cfg.feas_tol:
            viol = exact_violation(a_r, b_r, p, cfg)
            return np.exp(a_r), np.exp(b_r), bool(viol > cfg.feas_tol), viol, 0
        y0, y_r = np.concatenate([a0, b0]), np.concatenate([a_r, b_r])
        y, n_qp = None, 0
        if self._may_be_feasible(a_r, b_r, p):
            y, n_qp = self._sequence(self._hard, y0, y_r, p)
        if y is None or exact_violation(y[:H], y[H:], p, cfg) > cfg.feas_tol:
            y_soft, n2 = self._sequence(self._soft, y0, y_r if y is None else y, p)
            n_qp += n2
            y = y_soft if y_soft is not None else y
        if y is None:    # no QP solved at all: hand back the relaxed projection, flagged
            return np.exp(a_r), np.exp(b_r), True, exact_violation(a_r, b_r, p, cfg), n_qp
        a = np.clip(y[:H], math.log(p.F_min), math.log(p.F_max))   # solver round-off stays in the bands
        b = np.clip(y[H:], math.log(p.v_min), math.log(p.v_max))
        # remove the solver's round-off from the band and strip rows (a move of ~eps): then the
        # result is exactly in bands ∩ strip and a second projection returns it unchanged
        a_c, b_c = self.relaxed(a, b, p)
        if exact_violation(a_c, b_c, p, cfg) <= cfg.feas_tol:
            a, b = a_c, b_c
        viol = exact_violation(a, b, p, cfg)
        return np.exp(a), np.exp(b), bool(viol > cfg.feas_tol), viol, n_qp

    # -- a batch
    def __call__(self, F: torch.Tensor, v: torch.Tensor, stage_idx: torch.Tensor, table: StageTable,
                 prev: torch.Tensor | None = None, relaxed_only: bool = False) -> ProjectionResult:
        """Project B chunks (B, H) of physical F, v; chunks of non-process stages come back unchanged
        (``relaxed_only``: see :meth:`project_one`)."""
        if F.shape != v.shape or F.dim() != 2 or F.shape[1] != self.H:
            raise ValueError(f"F and v must be (B, {self.H}), got {tuple(F.shape)} and {tuple(v.shape)}")
        B = F.shape[0]
        cols = self._columns(table)
        sidx = torch.as_tensor(stage_idx).detach().cpu().long().numpy().reshape(-1)
        rows = {k: col[sidx] for k, col in cols.items()}
        tol = rows["tol"]
        pv = _prev_tensor(prev, B, F).detach().cpu().double().numpy()
        Fn, vn = F.detach().cpu().double().numpy(), v.detach().cpu().double().numpy()
        outF, outv = Fn.copy(), vn.copy()
        infeasible = np.zeros(B, dtype=bool)
        viol = np.zeros(B)
        iters = np.zeros(B, dtype=np.int64)
        skipped = ~rows["is_process"].astype(bool)
        for i in range(B):
            if skipped[i]:
                continue
            p = ChunkParams(alpha=table.alpha, gamma=table.gamma, b=float(rows["b"][i]), tol=float(tol[i]),
                            F_min=float(rows["F_min"][i]), F_max=float(rows["F_max"][i]),
                            v_min=float(rows["v_min"][i]), v_max=float(rows["v_max"][i]),
                            dF=float(rows["dF"][i]), dv=float(rows["dv"][i]),
                            F_prev=float(pv[i, 0]), v_prev=float(pv[i, 1]))
            outF[i], outv[i], infeasible[i], viol[i], iters[i] = self.project_one(Fn[i], vn[i], p, relaxed_only)
        like = dict(dtype=F.dtype, device=F.device)
        return ProjectionResult(F=torch.as_tensor(outF, **like), v=torch.as_tensor(outv, **like),
                                infeasible=torch.as_tensor(infeasible, device=F.device),
                                violation=torch.as_tensor(viol, **like), iterations=torch.as_tensor(iters),
                                skipped=torch.as_tensor(skipped, device=F.device))


_PROJECTORS: dict[tuple, ChunkProjector] = {}


def project_chunk(F: torch.Tensor, v: torch.Tensor, stage_idx: torch.Tensor, table: StageTable,
                  cfg: ConstraintConfig, prev: torch.Tensor | None = None) -> ProjectionResult:
    """Functional form of :class:`ChunkProjector` (one cached projector per configuration)."""
    key = tuple(sorted(cfg.__dict__.items()))
    proj = _PROJECTORS.get(key)
    if proj is None:
        proj = _PROJECTORS[key] = ChunkProjector(ConstraintConfig(**cfg.__dict__))
    return proj(F, v, stage_idx, table, prev)


def project_actions(x: torch.Tensor, normaliser: Normaliser, stage_idx: torch.Tensor, table: StageTable,
                    projector: ChunkProjector, prev: torch.Tensor | None = None,
                    layout: ActionLayout = ActionLayout(), relaxed_only: bool = False) -> tuple[torch.Tensor, ProjectionResult]:
    """Project the F, v columns of a normalised chunk x (B, H, A) and write them back normalised
    (other columns untouched; x is not modified in place; ``relaxed_only``: bands ∩ strip only)."""
    phys = normaliser.unnormalize(x)
    res = projector(phys[..., layout.force], phys[..., layout.feed], stage_idx, table, prev, relaxed_only)
    phys = phys.clone()
    phys[..., layout.force], phys[..., layout.feed] = res.F.to(phys), res.v.to(phys)
    out = x.clone()
    y = normaliser.normalize(phys)
    out[..., layout.force], out[..., layout.feed] = y[..., layout.force], y[..., layout.feed]
    return out, res
