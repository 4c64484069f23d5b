"""The least-squares fit of the log-linear roughness law (the calibration's model).

    log Ra = log C_s + alpha log(F/F_ref) + beta log(omega/omega_ref) + gamma log(v/v_ref)

with shared exponents and one C_s per process stage (``fit_log_linear``), its standard errors
(classical and clustered by episode), the Preston dose index that decides which passes have
relaxed to equilibrium (``dose``), and a text report (``format_fit``). No env, no torch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def dose(F: float, v: float, omega: float) -> float:
    """Preston dose index F omega / v (N rpm s / m): removal per unit path length, up to a constant."""
    return F * omega / v



@dataclass
class LawFit:
    """Least-squares fit of the log-linear law. ``stderr`` are the classical OLS standard errors;
    ``stderr_cluster`` the cluster-robust (CR1) ones with episodes as clusters (the stages of one
    episode share its perturbed law), present when there are more clusters than parameters."""

    alpha: float
    beta: float
    gamma: float
    log_C: dict[str, float]
    stderr: dict[str, float]
    stderr_cluster: dict[str, float]
    residuals: list[float]
    r2: float
    residual_std: float
    n: int
    dof: int

    def params(self) -> dict[str, float]:
        return dict(alpha=self.alpha, beta=self.beta, gamma=self.gamma, **{f"log_C[{k}]": v for k, v in self.log_C.items()})


def fit_log_linear(stage: Sequence[str], F, omega, v, log_ra, refs: tuple[float, float, float],
                   stages: Sequence[str] | None = None, clusters: Sequence | None = None) -> LawFit:
    """Fit ``log_ra = log C_stage + alpha log(F/F_ref) + beta log(omega/omega_ref) + gamma log(v/v_ref)``.

    ``stage`` names each observation's stage (``stages`` fixes the coefficient order; default: order
    of appearance); F (N), omega (rpm), v (m/s), log_ra (natural log of um) are 1-D of one length.
    Raises ValueError on a rank-deficient design (e.g. one level of a variable) or no residual dof.
    """
    stage = [str(s) for s in stage]
    stages = list(dict.fromkeys(stage)) if stages is None else [str(s) for s in stages]
    unknown = sorted(set(stage) - set(stages))
    if unknown:
        raise ValueError(f"observations of stages {unknown} not in {stages}")
    F, omega, v, y = (np.asarray(a, dtype=float).reshape(-1) for a in (F, omega, v, log_ra))
    n = len(stage)
    if not (len(F) == len(omega) == len(v) == len(y) == n):
        raise ValueError("stage, F, omega, v and log_ra must have one length")
    if not (np.all(F > 0) and np.all(omega > 0) and np.all(v > 0) and np.all(np.isfinite(y))):
        raise ValueError("F, omega, v must be positive and log_ra finite")
    S = len(stages)
    X = np.zeros((n, S + 3))
    idx = np.array([stages.index(s) for s in stage])
    X[np.arange(n), idx] = 1.0
    X[:, S] = np.log(F / refs[0])
    X[:, S + 1] = np.log(omega / refs[1])
    X[:, S + 2] = np.log(v / refs[2])
    p = S + 3
    if np.linalg.matrix_rank(X) < p:
        raise ValueError(f"rank-deficient design ({n} observations, {p} parameters): every stage needs "
                         "observations and F, omega and v need at least two levels that are not collinear")
    if n <= p:
        raise ValueError(f"{n} observations cannot fit {p} parameters with residual degrees of freedom")
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    resid = y - X @ coef
    rss = float(resid @ resid)
    dof = n - p
    s2 = rss / dof
    XtX_inv = np.linalg.inv(X.T @ X)
    se = np.sqrt(np.diag(XtX_inv) * s2)
    names = [f"log_C[{s}]" for s in stages] + ["alpha", "beta", "gamma"]
    se_cl: dict[str, float] = {}
    if clusters is not None:
        groups = list(dict.fromkeys(clusters))
        G = len(groups)
        if G > p:
            meat = np.zeros((p, p))
            cl = np.asarray(list(clusters), dtype=object)
            for g in groups:
                m = cl == g
                sg = X[m].T @ resid[m]
                meat += np.outer(sg, sg)
            corr = G / (G - 1) * (n - 1) / (n - p)
            cov = XtX_inv @ meat @ XtX_inv * corr
            se_cl = dict(zip(names, np.sqrt(np.clip(np.diag(cov), 0, None)).tolist()))
    tss = float(((y - y.mean()) ** 2).sum())
    return LawFit(alpha=float(coef[S]), beta=float(coef[S + 1]), gamma=float(coef[S + 2]),
                  log_C={s: float(coef[i]) for i, s in enumerate(stages)}, stderr=dict(zip(names, se.tolist())),
                  stderr_cluster=se_cl, residuals=resid.tolist(), r2=1.0 - rss / tss if tss > 0 else float("nan"),
                  residual_std=math.sqrt(s2), n=n, dof=dof)


def format_fit(fit: LawFit, wall_s: float | None = None) -> str:
    lines = [f"fit: n={fit.n} dof={fit.dof} R^2={fit.r2:.4f} residual std={fit.residual_std:.4f} (log Ra)"]
    for k, val in fit.params().items():
        se, sc = fit.stderr.get(k, float("nan")), fit.stderr_cluster.get(k, float("nan"))
        extra = f" exp={math.exp(val):.4f}" if k.startswith("log_C") else ""
        lines.append(f"  {k:40s} {val:+.4f}  se {se:.4f}  se(cluster) {sc:.4f}{extra}")
    if wall_s is not None:
        lines.append(f"wall time {wall_s:.1f} s")
    return "\n".join(lines)
