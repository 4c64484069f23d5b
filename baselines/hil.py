"""``hil``: hierarchical imitation learning (in the spirit of Luo et al., T-RO 2024) on the shared diffusion core.

Two levels, trained jointly on the scripted-expert demonstrations:

* high level, :class:`StageSelector`: g_phi (:class:`~srdp_bench.srdp.stage_model.StageInference`, a
  GRU over the last ``stage_history`` = L normalised observations) gives observation logits ``g``
  (N, S); a small MLP head on ``[g, prev]`` gives the selector's logits, where ``prev`` (N, S) is the
  one-hot of the previously selected stage (all zeros: no previous selection). The choice is HARD:
  ``argmax``, no posterior, no filter;
* low level, :class:`HILModel.denoisers`: S separate :class:`~srdp_bench.diffusion.model.DiffusionModel`
  s, each with exactly DP's network (``cfg.model``), no stage conditioning inside, no process
  constraints. Denoiser s is trained only on windows whose stage label at step t is s.

Training (:class:`HILTrainer`, ``python -m srdp_bench.train --policy hil --task coating``)::

    L = sum_s (n_s / n) L_diff^s(eps | obs)  +  lambda_sel CE(selector(O_t, prev), y_t)

i.e. the mean over the labelled samples of the per-sample noise-prediction loss of the sample's own
stage's denoiser (so a denoiser gets gradient from its stage's samples only; unlabelled windows are
skipped). ``prev`` is the TRUE label at step t-1 (the dataset is built with ``label_history = L + 1``),
except: with probability ``prev_stage_noise`` it is replaced by a uniformly random stage, and with
probability ``prev_stage_dropout`` (and always at t = 0 or for an unlabelled t-1) by the zero vector.
Why the noise: the true previous label equals y_t on almost every step, so a selector fed the clean
label learns to copy it; at deployment it is fed its own earlier hard choice, and copying would lock
in the first mistake and never switch (exposure bias at hard switching). The zero vector is what the
policy feeds after ``reset`` (and after a prompt, which resets), so it must be seen in training too.

Labels: the stage tracker reports stage == S ("workflow done") on a demo's final observation only;
as in :class:`~srdp_bench.baselines.srdp.SRDPTrainer` it is clamped to S - 1.

Deployment (:class:`HILPolicy`): every ``act`` pushes the observation into an L-step history. At a
chunk boundary (the action queue is empty) the selector proposes ``argmax`` per env; the proposal
replaces the held stage only once that stage has been used for ``min_hold_chunks`` chunks
(:class:`StageSwitch`; 1 = may change at every boundary). Envs are grouped by their stage and each
group's chunk is sampled by that stage's denoiser. ``last_stage`` (B,) is the stage of the current
chunk. ``reset`` clears the history, the held stages, their hold counters and the previous-stage
input (the first choice of an episode sees the zero vector).

Checkpoint: the normal payload; ``model`` holds ``denoisers.<s>.*`` (S DP-sized cores) and
``selector.*``; ``method_config`` holds ``num_stages``, ``stage_history``, ``stage_hidden``,
``lambda_sel``, ``prev_stage_noise``, ``prev_stage_dropout``, ``min_hold_chunks``. Shipped:
``srdp_bench/data/checkpoints/hil_<task>.pt`` (or ``--checkpoint PATH``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from srdp_bench.dataset import DemoDataset
from srdp_bench.diffusion.model import DiffusionConfig, DiffusionModel
from srdp_bench.diffusion.policy import DiffusionPolicy
from srdp_bench.diffusion.queue import ObsHistory
from srdp_bench.policies import PolicyLoadError
from srdp_bench.srdp.stage_model import StageInference
from srdp_bench.training import MethodTrainer, TrainConfig, register_method

NAME = "hil"


def task_num_stages(task: str) -> int:
    """S: the number of stages in the task's stage table."""
    from srdp_bench.tasks.task_config import load_task_config
    return len(load_task_config(task).stage_names)


# ---------------------------------------------------------------------- model
class StageSelector(nn.Module):
    """High level: ``(N, L, D)`` normalised history + ``(N, S)`` previous-stage one-hot -> ``(N, S)`` logits.

    ``head(cat(g_phi(O_t), prev))`` with g_phi a :class:`StageInference` and ``head`` a 2-layer MLP.
    """

    def __init__(self, obs_dim: int, num_stages: int, history: int = 8, hidden: int = 64):
        super().__init__()
        self.obs_net = StageInference(obs_dim, num_stages, history, hidden)
        self.head = nn.Sequential(nn.Linear(2 * num_stages, hidden), nn.Mish(), nn.Linear(hidden, num_stages))
        self.num_stages = int(num_stages)

    def forward(self, obs_hist: torch.Tensor, prev_onehot: torch.Tensor) -> torch.Tensor:
        g = self.obs_net(obs_hist)
        if prev_onehot.shape != g.shape:
            raise ValueError(f"expected a {tuple(g.shape)} previous-stage one-hot, got {tuple(prev_onehot.shape)}")
        return self.head(torch.cat([g, prev_onehot.to(g)], -1))


class HILModel(nn.Module):
    """S per-stage DP cores (``denoisers``) + the :class:`StageSelector` (``selector``)."""

    def __init__(self, cfg: DiffusionConfig, obs_shape: tuple[int, ...], action_dim: int, num_stages: int,
                 stage_history: int = 8, stage_hidden: int = 64):
        super().__init__()
        if num_stages < 2:
            raise ValueError(f"HIL needs >= 2 stages, got {num_stages}")
        self.denoisers = nn.ModuleList(DiffusionModel(cfg, obs_shape, action_dim) for _ in range(num_stages))
        self.selector = StageSelector(int(obs_shape[-1]), num_stages, stage_history, stage_hidden)
        self.num_stages, self.stage_history = int(num_stages), int(stage_history)

    @property
    def cfg(self) -> DiffusionConfig:
        return self.denoisers[0].cfg


def prev_stage_input(prev: torch.Tensor, t: torch.Tensor, num_stages: int, noise_p: float, drop_p: float,
                     generator: torch.Generator | None = None) -> torch.Tensor:
    """Training-time previous-stage input ``(B, S)`` from the true labels ``prev`` (B,) at step t-1.

    One uniform draw per sample: ``u < noise_p`` -> a uniformly random stage's one-hot;
    ``noise_p <= u < noise_p + drop_p`` -> zeros; else the one-hot of ``prev``. Zeros also where
    ``t == 0`` (no previous step) or ``prev < 0`` (unlabelled).
    """
    B, dev = prev.shape[0], prev.device
    u = torch.rand(B, generator=generator, device=dev)
    rnd = torch.randint(0, num_stages, (B,), generator=generator, device=dev)
    stage = torch.where(u < noise_p, rnd, prev).clamp(min=0)
    none = (t == 0) | (prev < 0) | ((u >= noise_p) & (u < noise_p + drop_p))
    return F.one_hot(stage, num_stages).float() * (~none).unsqueeze(-1).float()


class StageSwitch:
    """Per-env hard stage choice with a minimum hold, updated once per chunk (runtime state, no weights).

    ``stage`` (B,) long: the held stage; ``held`` (B,) long: chunks executed with it (including the one
    being chosen for). A new argmax replaces ``stage`` only where ``held >= min_hold_chunks``.
    """

    def __init__(self, num_stages: int, min_hold_chunks: int = 1):
        if min_hold_chunks < 1:
            raise ValueError(f"min_hold_chunks must be >= 1, got {min_hold_chunks}")
        self.num_stages, self.min_hold_chunks = int(num_stages), int(min_hold_chunks)
        self.stage: torch.Tensor | None = None
        self.held: torch.Tensor | None = None

    def reset(self) -> None:
        self.stage = self.held = None

    def prev_onehot(self, B: int, device=None) -> torch.Tensor:
        """``(B, S)`` one-hot of the held stage; zeros before the first choice (or if the batch changed)."""
        if self.stage is None or self.stage.shape[0] != B:
            return torch.zeros(B, self.num_stages, device=device)
        return F.one_hot(self.stage, self.num_stages).float().to(device)

    def update(self, logits: torch.Tensor) -> torch.Tensor:
        """Choose the stage of the next chunk from the selector's ``(B, S)`` logits; returns ``stage`` (B,)."""
        cand = logits.argmax(-1)
        if self.stage is None or self.stage.shape != cand.shape:
            self.stage, self.held = cand.clone(), torch.zeros_like(cand)
        else:
            switch = (cand != self.stage) & (self.held >= self.min_hold_chunks)
            self.stage = torch.where(switch, cand, self.stage)
            self.held = torch.where(switch, torch.zeros_like(self.held), self.held)
        self.held = self.held + 1
        return self.stage


# ---------------------------------------------------------------------- training config
@dataclass
class HILTrainConfig(TrainConfig):
    """Train HIL (a hard stage selector + one DP-sized diffusion policy per stage) on scripted-expert demos."""

    policy: str = NAME
    stage_history: int = 8
    """L: observation steps the selector's GRU sees (must exceed model.obs_horizon)"""
    stage_hidden: int = 64
    """width of the selector's GRU and MLP head"""
    lambda_sel: float = 1.0
    """weight of the selector's cross-entropy"""
    prev_stage_noise: float = 0.2
    """probability of feeding a uniformly random previous stage instead of the true one (exposure bias)"""
    prev_stage_dropout: float = 0.1
    """probability of feeding no previous stage (zeros), what the policy feeds after a reset"""
    min_hold_chunks: int = 1
    """deployment: chunks a selected stage is held before it may change (1: may change at every chunk)"""

    def __post_init__(self):
        super().__post_init__()
        if self.stage_history <= self.model.obs_horizon:
            raise ValueError(f"--stage-history ({self.stage_history}) must exceed --model.obs-horizon "
                             f"({self.model.obs_horizon})")
        for name in ("stage_hidden", "min_hold_chunks"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not (math.isfinite(self.lambda_sel) and self.lambda_sel >= 0):
            raise ValueError(f"--lambda-sel must be finite and >= 0, got {self.lambda_sel}")
        for name in ("prev_stage_noise", "prev_stage_dropout"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} must lie in [0, 1], got {v}")
        if self.prev_stage_noise + self.prev_stage_dropout > 1.0:
            raise ValueError(f"--prev-stage-noise + --prev-stage-dropout must be <= 1, got "
                             f"{self.prev_stage_noise} + {self.prev_stage_dropout}")


METHOD_FIELDS = ("stage_history", "stage_hidden", "lambda_sel", "prev_stage_noise", "prev_stage_dropout",
                 "min_hold_chunks")


# ---------------------------------------------------------------------- policy
class HILPolicy(DiffusionPolicy):
    """Receding-horizon HIL: hard stage choice at chunk boundaries, that stage's denoiser samples the chunk."""

    def __init__(self, model: HILModel, normalizers, cfg, *, task: str | None = None,
                 min_hold_chunks: int | None = None, **kw):
        super().__init__(model, normalizers, cfg, **kw)
        mc = self.method_config
        self.task = task or self.payload_meta.get("task")
        if self.task is not None:
            try:
                n = task_num_stages(self.task)
            except Exception as exc:
                raise PolicyLoadError(f"unknown task {self.task!r} for HIL: {exc}") from exc
            if n != model.num_stages:
                raise PolicyLoadError(f"checkpoint has {model.num_stages} stages, task {self.task!r} has {n}")
        hold = int(min_hold_chunks if min_hold_chunks is not None else mc.get("min_hold_chunks", 1))
        self.switch = StageSwitch(model.num_stages, hold)
        self.stage_obs = ObsHistory(model.stage_history)
        self.last_stage: torch.Tensor | None = None

    @classmethod
    def build_model(cls, payload: dict) -> HILModel:
        from srdp_bench.diffusion.codec import ActionCodec
        cfg = DiffusionConfig.from_dict(payload["model_config"])
        codec = ActionCodec.from_state_dict(payload["action_codec"])
        mc = payload["method_config"]
        if int(payload.get("extra_cond_dim", 0)) != 0:
            raise ValueError("HIL's denoisers take no extra conditioning, the checkpoint says extra_cond_dim "
                             f"{payload['extra_cond_dim']}")
        return HILModel(cfg, tuple(payload["obs_shape"]), codec.encoded_dim, int(mc["num_stages"]),
                        int(mc["stage_history"]), int(mc["stage_hidden"]))

    @property
    def min_hold_chunks(self) -> int:
        return self.switch.min_hold_chunks

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.stage_obs.clear()
        self.switch.reset()
        self.last_stage = None

    def act(self, obs) -> torch.Tensor:
        obs = self.obs_batch(obs)
        self.stage_obs.push(obs)
        return super().act(obs)

    def selector_logits(self, obs_hist_n: torch.Tensor, prev_onehot: torch.Tensor) -> torch.Tensor:
        """``(B, S)`` selector logits from the normalised ``(B, L, D)`` history and ``(B, S)`` previous choice."""
        return self.model.selector(obs_hist_n, prev_onehot)

    def _selector_history(self, obs_n: torch.Tensor) -> torch.Tensor:
        """The normalised L-step history; without one (``predict_chunk`` called directly) the To-step ``obs_n``."""
        if not len(self.stage_obs) or self.stage_obs.get().shape[0] != obs_n.shape[0]:
            return obs_n
        return self.normalizers["obs"].normalize(self.stage_obs.get())

    def sample_chunk(self, obs_n: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        B = obs_n.shape[0]
        logits = self.selector_logits(self._selector_history(obs_n), self.switch.prev_onehot(B, self.device))
        stage = self.switch.update(logits)
        self.last_stage = stage
        m = self.model
        shape = (B, m.cfg.pred_horizon, m.denoisers[0].action_dim)
        if noise is None:  # one draw for the batch, so an env's noise does not depend on the grouping
            noise = torch.randn(shape, generator=self.generator, device=self.device)
        out = torch.empty(shape, device=self.device)
        for s in torch.unique(stage).tolist():
            idx = (stage == s).nonzero(as_tuple=True)[0]
            out[idx] = m.denoisers[s].sample(obs_n[idx], noise=noise[idx], generator=self.generator)
        return out


# ---------------------------------------------------------------------- trainer
@register_method(NAME)
class HILTrainer(MethodTrainer):
    """Stage-routed noise-prediction loss of the S denoisers + lambda_sel CE of the selector."""

    config_cls = HILTrainConfig
    policy_cls = HILPolicy

    def dataset(self, cfg: HILTrainConfig) -> DemoDataset:
        ds = DemoDataset(cfg.demo_paths, cfg.model.obs_horizon, cfg.model.pred_horizon,
                         label_history=cfg.stage_history + 1, max_trajectories=cfg.max_trajectories,
                         stages=cfg.stage_indices())
        S = task_num_stages(cfg.task)
        if not bool((ds.stage >= 0).any()):
            raise ValueError("HIL needs stage labels; the demo files have none")
        if int(ds.stage.max()) > S:
            raise ValueError(f"demo stage labels reach {int(ds.stage.max())}, task {cfg.task!r} has {S} stages")
        # the tracker reports stage == S ("workflow done") on a demo's final observation only; that
        # observation belongs to the last stage as far as a policy is concerned
        ds.stage.clamp_(max=S - 1)
        self._ds = ds
        return ds

    def num_stages(self, cfg: HILTrainConfig) -> int:
        return task_num_stages(cfg.task)

    def method_config(self, cfg: HILTrainConfig) -> dict[str, Any]:
        return dict({k: getattr(cfg, k) for k in METHOD_FIELDS}, num_stages=self.num_stages(cfg))

    def build_model(self, cfg: HILTrainConfig, obs_shape, action_dim: int) -> HILModel:
        self._cfg = cfg
        return HILModel(cfg.model, tuple(obs_shape), action_dim, self.num_stages(cfg), cfg.stage_history,
                        cfg.stage_hidden)

    def loss(self, model: HILModel, batch: dict[str, torch.Tensor], generator: torch.Generator):
        cfg: HILTrainConfig = self._cfg
        labels = batch["stage"]                      # (B, L+1), last entry = step t
        y, prev = labels[:, -1], labels[:, -2]
        prev_in = prev_stage_input(prev, batch["t"], model.num_stages, cfg.prev_stage_noise,
                                   cfg.prev_stage_dropout, generator)
        logits = model.selector(batch["obs_long"][:, 1:], prev_in)
        valid = y >= 0
        n = int(valid.sum())
        if n == 0:
            zero = logits.sum() * 0.0
            return zero, dict(l_diff=0.0, l_sel=0.0, sel_acc=0.0, stages_in_batch=0.0)
        l_sel = F.cross_entropy(logits[valid], y[valid])
        l_diff = logits.new_zeros(())
        present = torch.unique(y[valid]).tolist()    # sorted: a fixed order of generator draws
        for s in present:
            idx = (y == s).nonzero(as_tuple=True)[0]
            per = model.denoisers[s].loss(batch["obs"][idx], batch["action"][idx], generator=generator,
                                          reduction="none")
            l_diff = l_diff + per.sum()
        l_diff = l_diff / n                          # = sum_s (n_s / n) * mean loss of denoiser s
        loss = l_diff + cfg.lambda_sel * l_sel
        with torch.no_grad():
            acc = (logits[valid].argmax(-1) == y[valid]).float().mean()
        return loss, dict(l_diff=float(l_diff.detach()), l_sel=float(l_sel.detach()), sel_acc=float(acc),
                          stages_in_batch=float(len(present)))

    @classmethod
    def policy_kwargs(cls, task: str | None, variant: str) -> dict[str, Any]:
        return {"task": task}
