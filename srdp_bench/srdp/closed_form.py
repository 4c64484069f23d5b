"""SRDP constraint library: the projection's data types, exact violation measures and the closed-form
projection onto the force/feed bands intersected with the roughness strip (see :mod:`srdp_bench.srdp.constraints`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from srdp_bench.process_model import LOG_FLOOR

from .constraint_config import ConstraintConfig, LOG_FLOOR_LOG


# ----------------------------------------------------------------------------- projection
@dataclass
class ProjectionResult:
    """Projected chunks (B, H) and per-chunk diagnostics (B,): ``infeasible`` (Omega empty or the
    solver could not reach it: the nearest point was returned), ``violation`` (largest exact
    constraint violation in the units of ``ConstraintConfig.feas_tol``), ``iterations`` (QPs
    solved; 0 when the closed form answered or the chunk was skipped), ``skipped`` (returned
    unchanged: a non-process stage, or no step covered by the ``active`` mask)."""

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
