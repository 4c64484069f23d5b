"""SRDP constraint library: the configuration (:class:`ConstraintConfig`), the action layout the
constraints read, and the solver constants (see :mod:`srdp_bench.srdp.constraints`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
import torch

from srdp_bench.process_model import LOG_FLOOR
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
