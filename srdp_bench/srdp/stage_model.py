"""SRDP's stage model: the stage inference network g_phi, the transition prior T, its loss, the online filter.

The paper's Section "Stage-Conditioned Action Diffusion Policy":

* :class:`StageInference` (g_phi): a GRU over the last ``L`` normalised observation steps
  (``L`` > T_o, default 8; the observation holds robot state, both TCP poses, the measured contact
  force and the tool mode) giving stage logits ``(N, S)``; ``z_t = softmax(logits)``.
* :class:`StageEmbedding` (MLP_s): ``e_t = MLP_s(z_t)``, the extra global conditioning of the shared
  denoiser (``ConditionalUnet1D``'s ``extra_cond``).
* :func:`transition_matrix`: the row-stochastic ``T_ij = p(s_t = j | s_{t-1} = i)`` estimated from
  demo stage sequences by counting consecutive pairs (self-transitions included) with Laplace
  (add-``smoothing``) smoothing: ``T_ij = (n_ij + a) / (sum_j n_ij + S a)``. Unlabelled steps (label
  < 0) break the sequence; a stage never seen as a predecessor gets a uniform row. With
  ``ordered`` (the workflow's stages run in order: the paper's "prior knowledge of the process
  flow") backward transitions get no count and no pseudo-count, so T has no backward mass;
  :func:`ordered_transition` makes a T ordered after the fact (the same matrix).
* :func:`transition_loss`: the paper's soft-label cross-entropy
  ``L_trans = -mean_n (T^T z_{t-1})^T log z_t`` (Eq. transition_loss), with the propagated prior
  ``T^T z_{t-1}`` detached by default (a target, as in soft-label CE; gradients reach ``z_t`` only).
* :class:`StageFilter`: online inference at deployment, no labels. The forward (HMM) recursion
  with the network's posterior as the observation term::

      p_0 = softmax(logits_0)                                   (first step of an episode)
      p_t = normalise( softmax(logits_t) * (T^T p_{t-1}) )       (t >= 1)

  computed in log space (``log_softmax + log(T^T p)``, then ``logsumexp``). With an ordered T a
  posterior that has moved on to a later stage cannot move back: measured on the coating task, a
  smoothed T (backward entries about 1e-4 per 20 Hz step) let g_phi's confident but wrong "still
  stabilising" frames pull the posterior back from the square hole to the pad press several times
  per episode, and the stage-0 conditioned denoiser sent the spindle back to its waiting point each
  time. Forward entries stay smoothed, so the filter never gets stuck on a zero. The deployed
  filter is also ``monotone`` (:class:`StageFilter`): a stage the posterior has been sure of rules
  out the ones before it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import torch
import torch.nn.functional as F
from torch import nn


class StageInference(nn.Module):
    """g_phi: ``(N, L, D)`` normalised observation history -> ``(N, S)`` stage logits.

    A per-step MLP feature, a single-layer GRU over the history, and a linear head on the last
    hidden state. Histories shorter than ``history`` are accepted (the GRU runs over what is given).
    """

    def __init__(self, obs_dim: int, num_stages: int, history: int = 8, hidden: int = 64):
        super().__init__()
        if obs_dim < 1 or num_stages < 2 or history < 1 or hidden < 1:
            raise ValueError(f"need obs_dim >= 1, num_stages >= 2, history >= 1, hidden >= 1; got "
                             f"{obs_dim}, {num_stages}, {history}, {hidden}")
        self.obs_dim, self.num_stages, self.history, self.hidden = int(obs_dim), int(num_stages), int(history), int(hidden)
        self.feat = nn.Sequential(nn.Linear(obs_dim, hidden), nn.Mish())
        self.gru = nn.GRU(hidden, hidden, batch_first=True)
        self.head = nn.Sequential(nn.Mish(), nn.Linear(hidden, num_stages))

    def forward(self, obs_hist: torch.Tensor) -> torch.Tensor:
        if obs_hist.dim() != 3 or obs_hist.shape[-1] != self.obs_dim:
            raise ValueError(f"expected (N, L, {self.obs_dim}) observation history, got {tuple(obs_hist.shape)}")
        out, _ = self.gru(self.feat(obs_hist))
        return self.head(out[:, -1])


class StageEmbedding(nn.Module):
    """MLP_s: ``(N, S)`` posterior -> ``(N, E)`` stage condition vector e_t."""

    def __init__(self, num_stages: int, embed_dim: int = 32, hidden: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(num_stages, hidden), nn.Mish(), nn.Linear(hidden, embed_dim))
        self.num_stages, self.embed_dim = int(num_stages), int(embed_dim)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)


def transition_matrix(labels: Iterable[Sequence[int] | torch.Tensor], num_stages: int,
                      smoothing: float = 1.0, ordered: bool = False) -> torch.Tensor:
    """Row-stochastic ``(S, S)`` T from per-trajectory stage sequences (Laplace smoothing ``smoothing``,
    and no backward transition at all when ``ordered``).

    ``labels``: an iterable of 1-D int sequences (one per trajectory; a single 1-D tensor is one
    trajectory). Labels < 0 (unlabelled) split a sequence; labels >= ``num_stages`` are an error.
    """
    if num_stages < 1:
        raise ValueError(f"num_stages must be >= 1, got {num_stages}")
    if not (math.isfinite(smoothing) and smoothing >= 0):
        raise ValueError(f"smoothing must be finite and >= 0, got {smoothing}")
    if torch.is_tensor(labels) and labels.dim() == 1:
        labels = [labels]
    counts = torch.zeros(num_stages, num_stages, dtype=torch.float64)
    for seq in labels:
        s = torch.as_tensor(seq, dtype=torch.long).reshape(-1)
        if s.numel() and int(s.max()) >= num_stages:
            raise ValueError(f"stage label {int(s.max())} out of range for {num_stages} stages")
        if s.numel() < 2:
            continue
        a, b = s[:-1], s[1:]
        ok = (a >= 0) & (b >= 0)
        counts.index_put_((a[ok], b[ok]), torch.ones(int(ok.sum()), dtype=torch.float64), accumulate=True)
    counts += smoothing
    if ordered:
        counts = counts.triu()
    rows = counts.sum(1, keepdim=True)
    T = torch.where(rows > 0, counts / rows.clamp(min=1e-300), torch.full_like(counts, 1.0 / num_stages))
    return T.float()


def ordered_transition(T: torch.Tensor) -> torch.Tensor:
    """``T`` without backward transitions (``T_ij = 0`` for ``j < i``), rows renormalised: the T that
    :func:`transition_matrix` gives with ``ordered=True`` from the same counts."""
    upper = torch.triu(T)
    return upper / upper.sum(-1, keepdim=True).clamp(min=1e-30)


def transition_loss(posterior_t: torch.Tensor, posterior_tm1: torch.Tensor, T: torch.Tensor,
                    detach_prior: bool = True, log_posterior_t: torch.Tensor | None = None) -> torch.Tensor:
    """``-mean_n sum_j (T^T z_{t-1})_j log z_t^(j)`` (the paper's Eq. transition_loss).

    ``posterior_*``: ``(N, S)`` probabilities; pass ``log_posterior_t`` (e.g. ``log_softmax``) for
    exact logs. The prior ``T^T z_{t-1}`` (row n: ``z_{t-1,n} @ T``) is detached unless
    ``detach_prior=False``.
    """
    prior = posterior_tm1 @ T.to(posterior_tm1)
    if detach_prior:
        prior = prior.detach()
    log_z = log_posterior_t if log_posterior_t is not None else posterior_t.clamp(min=1e-12).log()
    return -(prior * log_z).sum(-1).mean()


def filter_step(logits: torch.Tensor, prev_posterior: torch.Tensor | None, T: torch.Tensor) -> torch.Tensor:
    """One step of the online filter: ``normalise(softmax(logits) * (T^T prev))``, or
    ``softmax(logits)`` when ``prev_posterior`` is None (see the module docstring)."""
    log_lik = F.log_softmax(logits, dim=-1)
    if prev_posterior is None:
        return log_lik.exp()
    prior = prev_posterior.to(logits) @ T.to(logits)
    log_p = log_lik + prior.clamp(min=1e-30).log()
    return (log_p - torch.logsumexp(log_p, dim=-1, keepdim=True)).exp()


class StageFilter:
    """Batched online stage posterior (no labels): call :meth:`update` with each step's logits.

    ``monotone``: the workflow's stages run in order. Once the posterior has put more than half its
    mass on a stage, the stages before it are ruled out for the rest of the episode (their mass is
    set to 0 and the rest renormalised), so a run of confident but wrong "earlier stage" frames
    cannot pull the posterior back. (An ordered T alone does not ensure that: the forward
    recursion keeps a floor of probability on every stage, which a likelihood ratio of e^8 per
    step brings back within a few steps.)
    """

    def __init__(self, T: torch.Tensor, monotone: bool = False):
        if T.dim() != 2 or T.shape[0] != T.shape[1]:
            raise ValueError(f"T must be square, got {tuple(T.shape)}")
        self.T = T
        self.monotone = bool(monotone)
        self.posterior: torch.Tensor | None = None
        self.committed: torch.Tensor | None = None   # (N,) earliest stage still possible (monotone)

    def reset(self) -> None:
        self.posterior = None
        self.committed = None

    def update(self, logits: torch.Tensor) -> torch.Tensor:
        prev = self.posterior
        if prev is not None and prev.shape != logits.shape:
            prev = None  # the batch changed: start over
        post = filter_step(logits, prev, self.T)
        if self.monotone:
            if prev is None or self.committed is None:
                self.committed = torch.zeros(post.shape[0], dtype=torch.long, device=post.device)
            top = post.max(-1)
            self.committed = torch.where(top.values > 0.5, torch.maximum(self.committed, top.indices), self.committed)
            keep = torch.arange(post.shape[-1], device=post.device) >= self.committed.unsqueeze(-1)
            post = post * keep
            post = post / post.sum(-1, keepdim=True).clamp(min=1e-30)
        self.posterior = post
        return self.posterior

    @property
    def stage(self) -> torch.Tensor | None:
        """``(N,)`` argmax stage of the current posterior."""
        return None if self.posterior is None else self.posterior.argmax(-1)
