"""SRDP constraint library: the energies E_R, E_B, E_D and the closed-form guidance step on them
(see :mod:`srdp_bench.srdp.constraints`)."""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from srdp_bench.process_model import LOG_FLOOR, StageTable

from .constraint_config import ActionLayout, ConstraintConfig, Normaliser, _prev_array, _prev_tensor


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


def step_masks(active, B: int, H: int, linked) -> tuple[np.ndarray, np.ndarray]:
    """The per-step masks of the energies, as float64 (B, H) arrays: ``on`` (the steps the constraints
    cover: ``active``, all when None) and ``pair`` (the rate terms: step t and the step before it are
    both covered; t = 1 pairs with the last executed step, so it needs ``linked`` (B,) too)."""
    on = np.ones((B, H)) if active is None else np.asarray(active, dtype=np.float64).reshape(B, H)
    pair = on.copy()
    pair[:, 1:] *= on[:, :-1]
    pair[:, 0] *= np.asarray(linked, dtype=np.float64).reshape(B)
    return on, pair


def constraint_energies(F: torch.Tensor, v: torch.Tensor, stage_idx: torch.Tensor, table: StageTable,
                        cfg: ConstraintConfig, prev: torch.Tensor | None = None,
                        active: torch.Tensor | None = None) -> Energies:
    """E_R, E_B, E_D (each (B,)) of physical chunks F, v (B, H); differentiable in F and v.

    Zero for chunks of non-process stages and for a disabled term (``use_roughness``,
    ``use_feasibility``). ``active`` (B, H) bool, optional: the steps the constraints cover (SRDP:
    the steps in the env's process mode); the others add nothing, and a rate term needs its step
    and the one before it covered.
    """
    if F.shape != v.shape or F.dim() != 2:
        raise ValueError(f"F and v must be (B, H) of one shape, got {tuple(F.shape)} and {tuple(v.shape)}")
    B, H = F.shape
    if active is not None and tuple(active.shape) != (B, H):
        raise ValueError(f"active must be (B, H) = ({B}, {H}), got {tuple(active.shape)}")
    rows = table.gather(stage_idx)
    mask = rows["is_process"]
    zero = torch.zeros(B, dtype=F.dtype, device=F.device)
    on = torch.ones(B, H, dtype=F.dtype, device=F.device) if active is None else active.to(F)
    if cfg.use_roughness:
        err = predicted_log_ra(F, v, stage_idx, table) - rows["log_target"].unsqueeze(-1)
        E_R = torch.where(mask, (cfg.step_weights(H, F) * on * err**2).sum(-1), zero)
    else:
        E_R = zero
    if not cfg.use_feasibility:
        return Energies(E_R, zero, zero)
    one = torch.ones_like(rows["F_max"])
    sF = torch.where(mask, rows["F_max"] - rows["F_min"], one).unsqueeze(-1)
    sv = torch.where(mask, rows["v_max"] - rows["v_min"], one).unsqueeze(-1)
    relu = torch.relu
    E_B = ((((relu(F - rows["F_max"].unsqueeze(-1)) ** 2 + relu(rows["F_min"].unsqueeze(-1) - F) ** 2) / sF**2)
            + ((relu(v - rows["v_max"].unsqueeze(-1)) ** 2 + relu(rows["v_min"].unsqueeze(-1) - v) ** 2) / sv**2))
           * on).sum(-1)
    p = _prev_tensor(prev, B, F)
    linked = torch.isfinite(p).all(-1)
    F_prev = torch.cat([torch.where(linked, p[:, 0], F[:, 0].detach()).unsqueeze(-1), F[:, :-1]], dim=-1)
    v_prev = torch.cat([torch.where(linked, p[:, 1], v[:, 0].detach()).unsqueeze(-1), v[:, :-1]], dim=-1)
    dF_over = relu((F - F_prev).abs() - rows["dF"].unsqueeze(-1))
    dv_over = relu((v - v_prev).abs() - rows["dv"].unsqueeze(-1))
    pair = on.clone()                   # a rate term needs both of its steps covered
    pair[:, 1:] = pair[:, 1:] * on[:, :-1]
    pair[:, 0] = pair[:, 0] * linked.to(F.dtype)   # an unlinked first step has no rate term
    E_D = ((dF_over**2 / sF**2 + dv_over**2 / sv**2) * pair).sum(-1)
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
    ``stacked`` = (half, lo + half), each (1, 2, 1), so that ``phys = x * half + (lo + half)``;
    ``neg_half`` = -half (1, 2, 1); ``columns``: the index of the (F, v) columns on the last axis
    (a slice where they are adjacent, so that reads and writes are views, else the list)."""

    lo: np.ndarray
    half: np.ndarray
    floats: tuple[float, float, float, float]
    stacked: tuple[np.ndarray, np.ndarray]
    neg_half: np.ndarray
    columns: slice | list[int]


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
    f, v = cols
    columns = slice(f, v + 1) if v == f + 1 else slice(f, v - 1 if v else None, -1) if v == f - 1 else cols
    out = AffineColumns(lo, half, (float(lo[0]), float(half[0]), float(lo[1]), float(half[1])),
                        (half.reshape(1, 2, 1), (lo + half).reshape(1, 2, 1)), -half.reshape(1, 2, 1), columns)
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
    * E_D: ``r_t - r_{t+1}`` with ``r_t = 2 pair_t relu(|d_t| - dF) sign(d_t) / s_F^2``,
      ``d_t = F_t - F_{t-1}``: F_t is the current value of step t and the previous value of t + 1.

    With ``active`` (the steps the constraints cover, :func:`constraint_energies`), E_R and E_B
    terms are multiplied by ``on_t`` and the rate terms by ``pair_t`` (:func:`step_masks`).
    """

    _COLUMNS = ("log_C_bar", "log_target", "F_min", "v_min", "F_max", "v_max", "dF", "dv")

    def __init__(self, stage_idx: torch.Tensor, table: StageTable, cfg: ConstraintConfig, B: int, H: int,
                 prev: torch.Tensor | None = None, rows: dict[str, torch.Tensor] | None = None):
        if rows is None:               # the stage columns from the table's float64 copy: (B, 8, 1), mask (B, 1, 1)
            sidx = np.asarray(stage_idx.numpy(force=True) if isinstance(stage_idx, torch.Tensor) else stage_idx,
                              dtype=np.int64).reshape(B)
            col = table.float64_columns(self._COLUMNS)[sidx].reshape(B, -1, 1)
            mask = table.float64_columns(("is_process",))[sidx].reshape(B, 1, 1) != 0
        else:                          # the same values from gathered rows, in one conversion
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
            self.linked = linked.reshape(B)
            self.first = step_masks(None, B, H, self.linked)[1].reshape(B, 1, H)   # 0: step 1 has no link
            self.all_linked = bool(self.linked.all())    # then ``first`` is all ones: a product by it is exact
            self.lo, self.hi, self.step = col[:, 2:4], col[:, 4:6], col[:, 6:8]   # (B, 2, 1) each
            self.neg_step = -self.step
            span = np.where(mask, self.hi - self.lo, 1.0)
            self.k = 2.0 * cfg.gamma_P / span**2 * mask                       # (B, 2, 1)

    def gradients(self, X: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        """dG/dX (B, 2, H) at physical X = (F, v) (B, 2, H) (numpy float64); ``active`` (B, H) bool,
        optional: the steps the constraints cover (all when None)."""
        B, _, H = X.shape
        if active is not None:
            active = np.asarray(active, dtype=bool)
            if active.all():           # every step covered: the products by 1 below are exact, skip them
                active = None
        on = None if active is None else active.astype(np.float64).reshape(B, 1, H)
        if self.rough:
            Xc = np.maximum(X, LOG_FLOOR)
            c = self.c_R * (self.err0 + (self.coef * np.log(Xc)).sum(1))      # (B, H)
            if on is not None:
                c = c * on[:, 0]
            g = np.where(X >= LOG_FLOOR, c[:, None, :] * self.coef / Xc, 0.0)
        else:
            g = np.zeros_like(X)
        if self.feas:
            bound = X - np.minimum(np.maximum(X, self.lo), self.hi)            # relu(X - hi) - relu(lo - X)
            pair = None if self.all_linked else self.first
            if on is not None:
                bound = bound * on
                pair = step_masks(on[:, 0], B, H, self.linked)[1].reshape(B, 1, H)
            d = X - np.concatenate((self.prev, X[..., :-1]), axis=-1)         # X_t - X_{t-1}
            r = d - np.minimum(np.maximum(d, self.neg_step), self.step)        # sign(d) relu(|d| - step)
            if pair is not None:
                r = pair * r
            r[..., :-1] -= r[..., 1:]
            g += self.k * (bound + r)
        return g


def guidance_step(x: torch.Tensor, normaliser: Normaliser, stage_idx: torch.Tensor, table: StageTable,
                  cfg: ConstraintConfig, prev: torch.Tensor | None = None, layout: ActionLayout = ActionLayout(),
                  scale: float = 1.0, rows: dict[str, torch.Tensor] | None = None, with_info: bool = True,
                  plan: GuidancePlan | None = None,
                  active: torch.Tensor | np.ndarray | None = None) -> tuple[torch.Tensor, GuidanceInfo | None]:
    """One guidance update of the normalised chunk x (B, H, A):
    ``x - scale * (gamma_R dE_R/dx + gamma_P dE_P/dx)`` (each element's change clamped to
    ``max_guidance_step``). Only the F and v columns change; x is not modified in place. Gradients
    are :class:`GuidancePlan`'s closed form (pass ``plan`` to reuse one across the steps of a
    chunk), chained through the (affine) normaliser. ``active`` (B, H) bool, optional: the steps the
    constraints cover (the others keep their values; :func:`constraint_energies`).
    ``with_info=False`` skips the energies report (the sampler does not read it) and returns None in
    its place."""
    B, H, A = x.shape
    plan = plan or GuidancePlan(stage_idx, table, cfg, B, H, prev, rows)
    aff = _affine(normaliser, layout, A)
    half, offset = aff.stacked                                # phys = x * half + offset, (1, 2, 1) each
    xn = x.numpy(force=True)
    X = xn[..., aff.columns].transpose(0, 2, 1) * half + offset     # (B, 2, H) physical, float64
    act = None if active is None else np.asarray(active.numpy(force=True) if isinstance(active, torch.Tensor)
                                                 else active, dtype=bool).reshape(B, H)
    g = plan.gradients(X, act)
    d = aff.neg_half * g if scale == 1.0 else (-scale) * half * g     # (-1.0) * half is -half exactly
    m = cfg.max_guidance_step
    if m is not None:
        np.minimum(np.maximum(d, -m, out=d), m, out=d)
    finite = np.isfinite(d)
    if not finite.all():
        d[~finite] = 0.0                                      # a NaN (or, unclamped, an inf) does not move
    on = xn.copy()
    on[..., aff.columns] += d.transpose(0, 2, 1).astype(on.dtype)      # the step in the chunk's dtype, then added
    out = torch.from_numpy(on).to(x.device)
    if not with_info:
        return out, None
    phys = normaliser.unnormalize(x)
    en = constraint_energies(phys[..., layout.force], phys[..., layout.feed], stage_idx, table, cfg, prev,
                             None if act is None else torch.from_numpy(act))
    return out, GuidanceInfo(_detach(en), float(np.abs(d).max()) if x.numel() else 0.0)


def _detach(en: Energies) -> Energies:
    return Energies(en.E_R.detach(), en.E_B.detach(), en.E_D.detach())
