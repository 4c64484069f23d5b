"""``srdp``: Stage-aware, Roughness-constrained Diffusion Policy on the shared diffusion core, and its ablations.

Model (:class:`SRDPModel`): the DP core (same :class:`~srdp_bench.diffusion.model.DiffusionConfig`, so
the same U-Net; only its FiLM conditioning input grows by ``stage_embed_dim``), the stage inference
network g_phi over the last ``stage_history`` (L > T_o) normalised observations, MLP_s, and the
transition matrix T (a buffer, estimated from the demo labels with Laplace smoothing, so it ships in
the checkpoint). See :mod:`srdp_bench.srdp.stage_model`.

Training (:class:`SRDPTrainer`, ``python -m srdp_bench.train --policy srdp``)::

    L = L_diff(eps | obs, e) + lambda_s CE(g_phi(O_t), y_t) + lambda_t L_trans
    e = m * MLP_s(z),  z = softmax(g_phi(O_t)) (or the one-hot label with prob. teacher_forcing)
    L_trans = -mean (T^T z_{t-1})^T log z_t, z_{t-1} = softmax(g_phi(O_{t-1})), prior detached

``m`` is 0 with probability ``stage_dropout`` (else 1): the denoiser also learns the zero stage
embedding, which is what ``srdp-no-stage`` feeds it, so that ablation shares the checkpoint. The
dataset is built with ``label_history = L + 1`` so one window holds O_t (last L steps) and O_{t-1}.

Deployment (:class:`SRDPPolicy`): every ``act`` pushes the observation into an L-step history and
updates the online stage filter (``p_t ∝ softmax(g_phi(O_t)) * (T^T p_{t-1})``, no labels). At a new
chunk the stage is ``argmax p_t`` (an index into the task's full stage table); for a process stage
(polish / chamfer) of the *calibrated* :class:`~srdp_bench.process_model.ProcessModel`:

* sampler hooks: ``guide`` = :func:`~srdp_bench.srdp.constraints.guidance_step` for k > k_c and
  ``project`` = :func:`~srdp_bench.srdp.constraints.project_actions` onto that stage's Omega for
  k <= k_c, on the encoded action's F, v columns (``codec.encoded_index``);
* both cover only the chunk's steps in the env's process mode (``process_steps``: spindle on and a
  pressing force, read off each denoising step's clean-sample prediction): a step that approaches,
  lifts or moves between passes commands no force, and the bands would turn it into a 4 N press.
  Each run of covered steps is projected as a chunk of its own;
* the rate limits link to the last executed (F, v) only when that command lies inside the stage's
  force and feed bands (otherwise, e.g. just after entering the stage, the chunk is unlinked);
* the spindle speed omega of every action of the chunk is set to the stage's preset.

Non-process stages get no constraints and keep the sampled omega.

Ablations (same checkpoint, ``components`` says what is on):

* ``srdp-no-stage``: zero stage embedding in the denoiser and no preset spindle speed. The
  constraint library needs a stage to pick Omega_s, so the constraints still use the filtered
  stage (only as the feasible-set selector);
* ``srdp-no-rough``: no E_R guidance and no Omega_R (``ConstraintConfig.use_roughness=False``);
* ``srdp-no-feas``: no E_P guidance, no bounds and no rate limits (``use_feasibility=False``).

Checkpoint: ``--checkpoint PATH`` or the shipped ``srdp_bench/data/checkpoints/srdp_<task>.pt``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from srdp_bench.dataset import DemoDataset
from srdp_bench.diffusion.frozen import FrozenModule
from srdp_bench.diffusion.model import DiffusionConfig, DiffusionModel
from srdp_bench.diffusion.policy import DiffusionPolicy
from srdp_bench.diffusion.queue import ObsHistory
from srdp_bench.policies import PolicyLoadError
from srdp_bench.srdp.constraints import (ActionLayout, ChunkProjector, ConstraintConfig, GuidancePlan,
                                         ProjectionPlan, ProjectionResult, guidance_step, project_actions)
from srdp_bench.srdp.stage_model import (StageEmbedding, StageFilter, StageInference, ordered_transition,
                                         transition_loss, transition_matrix)
from srdp_bench.tasks.task_spec import ACTION_LAYOUT as TASK_ACTION
from srdp_bench.training import MethodTrainer, TrainConfig, register_method

NAME = "srdp"
ENV_LAYOUT = ActionLayout()  # the env action's F, v, omega (the task's published layout)
ABLATIONS: dict[str, dict[str, bool]] = {
    "srdp": dict(stage=True, roughness=True, feasibility=True),
    "srdp-no-stage": dict(stage=False, roughness=True, feasibility=True),
    "srdp-no-rough": dict(stage=True, roughness=False, feasibility=True),
    "srdp-no-feas": dict(stage=True, roughness=True, feasibility=False),
}


def task_num_stages(task: str) -> int:
    from srdp_bench.tasks.task_config import load_task_config
    return len(load_task_config(task).stage_names)


# ---------------------------------------------------------------------- model
class SRDPModel(nn.Module):
    """DP core + g_phi + MLP_s + T (buffer ``transition``)."""

    def __init__(self, cfg: DiffusionConfig, obs_shape: tuple[int, ...], action_dim: int, num_stages: int,
                 stage_history: int = 8, stage_hidden: int = 64, stage_embed_dim: int = 32,
                 transition: torch.Tensor | None = None):
        super().__init__()
        self.core = DiffusionModel(cfg, obs_shape, action_dim, extra_cond_dim=stage_embed_dim)
        self.stage_net = StageInference(int(obs_shape[-1]), num_stages, stage_history, stage_hidden)
        self.stage_embed = StageEmbedding(num_stages, stage_embed_dim, stage_hidden)
        T = transition if transition is not None else torch.full((num_stages, num_stages), 1.0 / num_stages)
        if T.shape != (num_stages, num_stages):
            raise ValueError(f"transition must be ({num_stages}, {num_stages}), got {tuple(T.shape)}")
        self.register_buffer("transition", T.float().clone())
        self.num_stages, self.stage_history = int(num_stages), int(stage_history)
        # MLP_s at deployment: a frozen graph, the same bits as eager. (g_phi stays eager: a frozen
        # GRU differs from eager in the last bits for batches of 2-3 histories.)
        self.frozen_stage_embed = FrozenModule(self.stage_embed)

    @property
    def cfg(self) -> DiffusionConfig:
        return self.core.cfg

    def stage_logits(self, obs_hist: torch.Tensor) -> torch.Tensor:
        return self.stage_net(obs_hist)

    def condition(self, z: torch.Tensor, active: torch.Tensor | bool = True) -> torch.Tensor:
        """e = m * MLP_s(z); ``active`` False (or a 0 entry of a (B,) mask) gives the zero embedding."""
        e = self.frozen_stage_embed(z)
        if isinstance(active, bool):
            return e if active else torch.zeros_like(e)
        return e * active.to(e).unsqueeze(-1)

    def sample(self, obs, extra_cond, **kw) -> torch.Tensor:
        return self.core.sample(obs, extra_cond, **kw)


# ---------------------------------------------------------------------- training
@dataclass
class SRDPTrainConfig(TrainConfig):
    """Train SRDP (DP's core + stage inference + stage conditioning) on scripted-expert demonstrations."""

    policy: str = NAME
    stage_history: int = 8
    """L: observation steps g_phi sees (must exceed model.obs_horizon)"""
    stage_hidden: int = 64
    """width of g_phi's GRU and of MLP_s"""
    stage_embed_dim: int = 32
    """size of e_t = MLP_s(z_t), the denoiser's extra conditioning"""
    lambda_s: float = 1.0
    """weight of the stage cross-entropy L_stage"""
    lambda_t: float = 0.1
    """weight of the transition-consistency loss L_trans"""
    transition_smoothing: float = 1.0
    """Laplace smoothing (pseudo-count per transition) of T estimated from the demo labels"""
    ordered_stages: bool = True
    """the workflow's stages run in order: T (training and the deployed filter) has no backward
    transition, and the deployed filter is monotone (a stage it was sure of rules out earlier ones)"""
    teacher_forcing: float = 0.0
    """probability of conditioning the denoiser on the one-hot label instead of the soft posterior"""
    stage_dropout: float = 0.1
    """probability of the zero stage embedding in training (what srdp-no-stage feeds at deployment)"""
    detach_stage_for_diffusion: bool = False
    """stop L_diff's gradient at z (g_phi then learns from L_stage and L_trans only)"""

    def __post_init__(self):
        super().__post_init__()
        if self.stage_history <= self.model.obs_horizon:
            raise ValueError(f"--stage-history ({self.stage_history}) must exceed --model.obs-horizon "
                             f"({self.model.obs_horizon})")
        for name in ("stage_hidden", "stage_embed_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        for name in ("lambda_s", "lambda_t", "transition_smoothing"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"--{name.replace('_', '-')} must be finite and >= 0, got {v}")
        for name in ("teacher_forcing", "stage_dropout"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} must lie in [0, 1], got {v}")
        if self.stage_dropout >= 1.0:
            raise ValueError("--stage-dropout must be < 1 (1 would never condition on the stage)")


METHOD_FIELDS = ("stage_history", "stage_hidden", "stage_embed_dim", "lambda_s", "lambda_t", "transition_smoothing",
                 "ordered_stages", "teacher_forcing", "stage_dropout", "detach_stage_for_diffusion")


def stage_sequences(ds: DemoDataset) -> list[torch.Tensor]:
    """Per-trajectory stage label sequences (aligned with obs) of a dataset."""
    return list(torch.split(ds.stage, (ds.lengths + 1).tolist()))


class SRDPPolicy(DiffusionPolicy):
    """Receding-horizon SRDP (see the module docstring); ``variant`` picks the ablation."""

    def __init__(self, model: SRDPModel, normalizers, cfg, *, task: str | None = None, variant: str = NAME,
                 constraints: ConstraintConfig | None = None, process_model=None, **kw):
        super().__init__(model, normalizers, cfg, **kw)
        if variant not in ABLATIONS:
            raise ValueError(f"unknown SRDP variant {variant!r}; valid: {', '.join(ABLATIONS)}")
        self.variant, self.name = variant, variant
        self.components = dict(ABLATIONS[variant])
        self.task = task or self.payload_meta.get("task")
        if process_model is None:
            from srdp_bench.process_model import ProcessModel
            if self.task is None:
                raise PolicyLoadError("SRDP needs the task (for the calibrated process model); the checkpoint has none")
            process_model = ProcessModel.load(self.task)
        self.process_model = process_model
        self.table = process_model.table(device=self.device)
        if process_model.num_stages != model.num_stages:
            raise PolicyLoadError(f"checkpoint has {model.num_stages} stages, task {self.task!r} has "
                                  f"{process_model.num_stages}")
        # receding horizon: only the first action_horizon steps of a chunk execute, so those are projected
        base = constraints or ConstraintConfig(horizon=cfg.pred_horizon, projected_steps=cfg.action_horizon)
        self.constraints = dataclasses.replace(base, use_roughness=base.use_roughness and self.components["roughness"],
                                               use_feasibility=base.use_feasibility and self.components["feasibility"])
        self.projector = ChunkProjector(self.constraints)
        c = self.codec
        self.layout = ActionLayout(force=c.encoded_index(ENV_LAYOUT.force), feed=c.encoded_index(ENV_LAYOUT.feed),
                                   omega=c.encoded_index(ENV_LAYOUT.omega))
        # the env's process mode (spindle on and a pressing force), as thresholds on two normalised columns
        off_on = c.binary.get(TASK_ACTION.spindle)     # decoded on at or above the midpoint; else on above 0
        spindle_on = 0.5 * (off_on[0] + off_on[1]) if off_on is not None and off_on[1] > 0 else math.nextafter(0.0, 1.0)
        self._mode_cols = (c.encoded_index(TASK_ACTION.spindle), self.layout.force)
        self._mode_at = tuple(_normalised_threshold(self.normalizers["action"], col, at) for col, at in
                              zip(self._mode_cols, (spindle_on, TASK_ACTION.process_min_force)))
        self.stage_obs = ObsHistory(model.stage_history)
        T = model.transition.to(self.device)
        ordered = bool(self.method_config.get("ordered_stages", True))
        if ordered:
            T = ordered_transition(T)    # checkpoints from before the option: their smoothed T, ordered
        self.filter = StageFilter(T, monotone=ordered)
        self.last_executed: torch.Tensor | None = None   # (B, 2) last executed (F, v)
        self._last_projection_record = None   # of the last chunk's executed (k = 0) projection
        self.last_stage: torch.Tensor | None = None
        self._last_rows: dict[str, torch.Tensor] | None = None   # table rows of last_stage
        self.chunk_timing: dict[str, float] = {}   # wall s in the guide / project hooks of the last chunk

    # -------------------------------------------------------------- construction
    @classmethod
    def build_model(cls, payload: dict) -> SRDPModel:
        from srdp_bench.diffusion.codec import ActionCodec
        cfg = DiffusionConfig.from_dict(payload["model_config"])
        codec = ActionCodec.from_state_dict(payload["action_codec"])
        mc = payload["method_config"]
        if int(payload.get("extra_cond_dim", 0)) != int(mc["stage_embed_dim"]):
            raise ValueError("extra_cond_dim and method_config.stage_embed_dim disagree")
        return SRDPModel(cfg, tuple(payload["obs_shape"]), codec.encoded_dim, int(mc["num_stages"]),
                         int(mc["stage_history"]), int(mc["stage_hidden"]), int(mc["stage_embed_dim"]))

    # -------------------------------------------------------------- runtime
    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.stage_obs.clear()
        self.filter.reset()
        self.last_executed = None
        self.last_stage = None
        self._last_rows = None

    @torch.no_grad()
    def observe_stage(self, obs: torch.Tensor) -> torch.Tensor:
        """Push a raw observation (B, D) into g_phi's history and update the filter; the posterior (B, S)."""
        self.stage_obs.push(obs.to(self.device, torch.float32))
        logits = self.model.stage_logits(self.normalizers["obs"].normalize(self.stage_obs.get()))
        return self.filter.update(logits)

    def act(self, obs) -> torch.Tensor:
        obs = self.obs_batch(obs)
        self.observe_stage(obs)
        a = super().act(obs)
        self.last_executed = torch.stack([a[:, ENV_LAYOUT.force], a[:, ENV_LAYOUT.feed]], -1).detach().clone()
        return a

    def _prev_link(self, rows: dict[str, torch.Tensor], B: int) -> torch.Tensor | None:
        """(B, 2) last executed (F, v) where it lies in the bands of its chunk's stage (``rows``, from
        ``table.gather``), NaN elsewhere (no link)."""
        if self.last_executed is None or self.last_executed.shape[0] != B:
            return None
        p = self.last_executed.to(self.table.F_min)
        inside = (rows["is_process"] & (p[:, 0] >= rows["F_min"]) & (p[:, 0] <= rows["F_max"])
                  & (p[:, 1] >= rows["v_min"]) & (p[:, 1] <= rows["v_max"]))
        return torch.where(inside.unsqueeze(-1), p, torch.full_like(p, float("nan")))

    @property
    def last_projection(self) -> ProjectionResult | None:
        """Diagnostics of the last sampled chunk's executed projection (k = 0); None when it had none
        (no constrained stage, or ``k_c < 0``). Built when read, outside the control loop's timing."""
        record = self._last_projection_record
        return None if record is None else record.result()

    def process_steps(self, x: torch.Tensor) -> np.ndarray:
        """(B, T) bool: the steps of a normalised chunk x (B, T, A) that run in the env's process mode,
        as the task publishes it (spindle on and F >= ``process_min_force``; the steps the harness
        monitors). The constraints cover only these: an approach, a lift or a move between passes
        commands no pressing force, and the bands must not turn it into one."""
        xn = x.numpy(force=True)
        (s, f), (s_at, f_at) = self._mode_cols, self._mode_at
        return (xn[..., s] >= s_at) & (xn[..., f] >= f_at)

    def current_posterior(self, obs_n: torch.Tensor) -> torch.Tensor:
        """The filtered posterior; without one (``predict_chunk`` called directly) g_phi on the given history."""
        post = self.filter.posterior
        if post is None or post.shape[0] != obs_n.shape[0]:
            post = F.softmax(self.model.stage_logits(obs_n), -1)
        return post

    @torch.no_grad()
    def predict_chunk(self, obs_hist: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        chunk = super().predict_chunk(obs_hist, noise)
        rows = self._last_rows                       # the stage rows of the chunk just sampled
        if self.components["stage"] and rows is not None:
            proc = rows["is_process"]
            omega = torch.where(proc.unsqueeze(-1), rows["omega"].to(chunk).unsqueeze(-1), chunk[..., ENV_LAYOUT.omega])
            chunk = chunk.clone()
            chunk[..., ENV_LAYOUT.omega] = omega
        return chunk

    def sample_chunk(self, obs_n: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        B = obs_n.shape[0]
        post = self.current_posterior(obs_n)
        stage = post.argmax(-1)
        self.last_stage = stage
        e = self.model.condition(post, active=self.components["stage"])
        cc, norm, table, layout = self.constraints, self.normalizers["action"], self.table, self.layout
        rows = self._last_rows = table.gather(stage)
        prev = self._prev_link(rows, B)
        constrained = bool(rows["is_process"].any()) and (cc.use_roughness or cc.use_feasibility)
        guide = project = None
        timing = dict(guidance_s=0.0, projection_s=0.0, guidance_calls=0, projection_calls=0)
        if constrained:
            t0 = time.perf_counter()     # each plan's set-up counts towards its own time
            plan = GuidancePlan(stage, table, cc, B, cc.horizon, prev)
            t1 = time.perf_counter()
            projection_plan = ProjectionPlan(self.projector, stage, table, prev)
            timing["guidance_s"] += t1 - t0
            timing["projection_s"] += time.perf_counter() - t1

            def guide(k, x, x0):
                t0 = time.perf_counter()
                out = guidance_step(x, norm, stage, table, cc, prev, layout, with_info=False, plan=plan,
                                    active=self.process_steps(x0))[0]
                timing["guidance_s"] += time.perf_counter() - t0
                timing["guidance_calls"] += 1
                return out

            def project(k, x, x0):
                t0 = time.perf_counter()
                last = k == 0                     # the executed output: keep what its diagnostics need
                out, record = project_actions(x, norm, stage, table, self.projector, prev, layout,
                                              relaxed_only=not cc.full_projection(k), plan=projection_plan,
                                              diagnostics="record" if last else "none",
                                              active=self.process_steps(x0))
                timing["projection_s"] += time.perf_counter() - t0
                timing["projection_calls"] += 1
                if last:
                    self._last_projection_record = record
                return out
        self._last_projection_record = None
        self.chunk_timing = timing
        return self.model.sample(obs_n, e, noise=noise, generator=self.generator, guide=guide, project=project,
                                 k_c=cc.k_c)


def _normalised_threshold(norm, col: int, at: float) -> float:
    """The normalised value at and above which column ``col`` of ``norm`` unnormalises to >= ``at``
    (the min-max map is increasing; a constant column is always or never above it)."""
    lo, hi = float(norm.low[col]), float(norm.high[col])
    if hi - lo < norm.eps:
        return -math.inf if lo >= at else math.inf
    return (at - lo) / (0.5 * (hi - lo)) - 1.0


@register_method(NAME, variants=tuple(v for v in ABLATIONS if v != NAME))
class SRDPTrainer(MethodTrainer):
    """L_diff + lambda_s L_stage + lambda_t L_trans on :class:`SRDPModel`."""

    config_cls = SRDPTrainConfig
    policy_cls = SRDPPolicy

    def dataset(self, cfg: SRDPTrainConfig) -> DemoDataset:
        ds = DemoDataset(cfg.demo_paths, cfg.model.obs_horizon, cfg.model.pred_horizon,
                         label_history=cfg.stage_history + 1, max_trajectories=cfg.max_trajectories,
                         stages=cfg.stage_indices())
        # the tracker reports stage == S ("workflow done") on a demo's final observation only; that
        # observation belongs to the last stage as far as a policy is concerned
        ds.stage.clamp_(max=task_num_stages(cfg.task) - 1)
        self._ds = ds
        return ds

    def num_stages(self, cfg: SRDPTrainConfig) -> int:
        n = task_num_stages(cfg.task)
        ds = getattr(self, "_ds", None)
        if ds is not None and ds.stage.numel() and int(ds.stage.max()) >= n:
            raise ValueError(f"demo stage labels reach {int(ds.stage.max())}, task {cfg.task!r} has {n} stages")
        return n

    def extra_cond_dim(self, cfg: SRDPTrainConfig) -> int:
        return cfg.stage_embed_dim

    def method_config(self, cfg: SRDPTrainConfig) -> dict[str, Any]:
        return dict({k: getattr(cfg, k) for k in METHOD_FIELDS}, num_stages=self.num_stages(cfg))

    def build_model(self, cfg: SRDPTrainConfig, obs_shape, action_dim: int) -> SRDPModel:
        S = self.num_stages(cfg)
        ds = getattr(self, "_ds", None)
        T = (transition_matrix(stage_sequences(ds), S, cfg.transition_smoothing, ordered=cfg.ordered_stages)
             if ds is not None else None)
        self._cfg = cfg
        return SRDPModel(cfg.model, tuple(obs_shape), action_dim, S, cfg.stage_history, cfg.stage_hidden,
                         cfg.stage_embed_dim, T)

    def loss(self, model: SRDPModel, batch: dict[str, torch.Tensor], generator: torch.Generator):
        cfg: SRDPTrainConfig = self._cfg
        hist = batch["obs_long"]                     # (B, L+1, D) normalised
        logits_t = model.stage_logits(hist[:, 1:])
        logits_tm1 = model.stage_logits(hist[:, :-1])
        y = batch["stage"][:, -1]
        valid = y >= 0
        log_z = F.log_softmax(logits_t, -1)
        z = log_z.exp()
        if bool(valid.any()):
            l_stage = F.nll_loss(log_z[valid], y[valid])
        else:
            l_stage = logits_t.sum() * 0.0
        l_trans = transition_loss(z, F.softmax(logits_tm1, -1), model.transition, log_posterior_t=log_z)
        B, S = z.shape
        dev = z.device
        cond_z = z.detach() if cfg.detach_stage_for_diffusion else z
        if cfg.teacher_forcing > 0:
            tf = (torch.rand(B, generator=generator, device=dev) < cfg.teacher_forcing) & valid
            onehot = F.one_hot(y.clamp(min=0), S).to(z)
            cond_z = torch.where(tf.unsqueeze(-1), onehot, cond_z)
        active = (torch.rand(B, generator=generator, device=dev) >= cfg.stage_dropout).float()
        e = model.condition(cond_z, active)
        l_diff = model.core.loss(batch["obs"], batch["action"], extra_cond=e, generator=generator)
        loss = l_diff + cfg.lambda_s * l_stage + cfg.lambda_t * l_trans
        with torch.no_grad():
            acc = (logits_t.argmax(-1)[valid] == y[valid]).float().mean() if bool(valid.any()) else torch.tensor(0.0)
        return loss, dict(l_diff=float(l_diff.detach()), l_stage=float(l_stage.detach()), l_trans=float(l_trans.detach()),
                          stage_acc=float(acc))

    @classmethod
    def policy_kwargs(cls, task: str | None, variant: str) -> dict[str, Any]:
        return {"task": task, "variant": variant}
