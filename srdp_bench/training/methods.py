"""The method registry: :class:`MethodTrainer` (what the shared loop needs from a method),
``register_method`` / ``register_trainer``, and the task facts a codec is fitted with."""


from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn

from srdp_bench.dataset import DemoDataset
from srdp_bench.diffusion.codec import ActionCodec, PlanarFrame
from srdp_bench.diffusion.checkpoint import (checkpoint_or_shipped, load_checkpoint)
from srdp_bench.diffusion.model import DiffusionModel
from srdp_bench.diffusion.normalizer import MinMaxNormalizer
from srdp_bench.diffusion.policy import DiffusionPolicy

# Fields that may differ between a run and its --resume (they do not change the result).
from .config import (NORMALIZER_FIT_WINDOWS, TCP_KEYS, TOOL_MODE_DIMS, TrainConfig)


# ---------------------------------------------------------------------- method registry
class MethodTrainer:
    """What the shared loop needs from a method. DP's is the plain case (``baselines/dp.py``)."""

    name = "?"
    config_cls: type[TrainConfig] = TrainConfig
    policy_cls: type[DiffusionPolicy] = DiffusionPolicy

    def dataset(self, cfg: TrainConfig) -> DemoDataset:
        return DemoDataset(cfg.demo_paths, cfg.model.obs_horizon, cfg.model.pred_horizon,
                           max_trajectories=cfg.max_trajectories, stages=cfg.stage_indices())

    def relative_targets(self, cfg: TrainConfig) -> dict[int, str]:
        """Model-side action index where each position-target triplet starts -> the arm whose TCP it
        is relative to (``position_targets="tcp"``)."""
        return {0: "left", 3: "right"}

    def codec(self, cfg: TrainConfig, ds: DemoDataset) -> ActionCodec:
        relative, frame, framed, height_relative = {}, None, (), {}
        if cfg.position_targets != "world":
            layout, workpiece = task_state_facts(cfg.task)
            state_dim = max(stop for _, stop in layout.values())
            if ds.obs_dim != state_dim:
                raise ValueError(f"the demos' observations have {ds.obs_dim} values, the {cfg.task} task's state "
                                 f"{state_dim}: regenerate the demos")
            tcp_at = {start: layout[TCP_KEYS[arm]][0] for start, arm in self.relative_targets(cfg).items()}
            if cfg.position_targets == "tcp":
                relative = tcp_at
            else:
                frame = workpiece_frame(layout, workpiece)
                framed = tuple(tcp_at)
                if cfg.position_targets == "workpiece-tcp-z":
                    height_relative = tcp_at
        binary = cfg.binary_dims
        if binary is None:
            binary = tuple(i for i in TOOL_MODE_DIMS if torch.unique(ds.actions[:, i]).numel() >= 2)
        compand = {}
        if cfg.compand_mm > 0:
            compand = {start: cfg.compand_mm / 1000.0 for start in (relative or height_relative)}
        return ActionCodec.fit(ds.actions, cfg.rotvec_starts, binary, relative, frame, framed, height_relative, compand)

    def fit_normalizers(self, cfg: TrainConfig, ds: DemoDataset, codec: ActionCodec) -> dict[str, MinMaxNormalizer]:
        """Observation and (encoded) action bounds at ``norm_quantile``; binary commands keep their two
        values. Relative actions are fitted on evenly spaced windows (each needs its reference obs). With
        a workpiece frame the observation normaliser localises the positions in it."""
        idx = torch.linspace(0, len(ds) - 1, min(len(ds), NORMALIZER_FIT_WINDOWS)).long()
        batch = ds.get_batch(idx)
        enc = codec.encode(batch["action"], batch["obs"][:, -1])
        exact = tuple(codec.encoded_index(i) for i in codec.binary)
        return {"obs": MinMaxNormalizer.fit(ds.obs, quantile=cfg.norm_quantile, clamp=cfg.obs_clamp, frame=codec.frame),
                "action": MinMaxNormalizer.fit(enc, quantile=cfg.norm_quantile, clamp=1.0, exact_dims=exact)}

    def extra_cond_dim(self, cfg: TrainConfig) -> int:
        return 0

    def method_config(self, cfg: TrainConfig) -> dict[str, Any]:
        """Method-specific settings saved in the checkpoint (``payload['method_config']``)."""
        return {}

    def build_model(self, cfg: TrainConfig, obs_shape: tuple[int, ...], action_dim: int) -> nn.Module:
        """``action_dim`` is the encoded (model-side) action size."""
        return DiffusionModel(cfg.model, obs_shape, action_dim, self.extra_cond_dim(cfg))

    def loss(self, model: nn.Module, batch: dict[str, torch.Tensor],
             generator: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        """``batch['obs']`` and ``batch['action']`` are normalised (the action encoded by the codec first);
        the other fields are raw labels."""
        loss = model.loss(batch["obs"], batch["action"], generator=generator)
        return loss, {}

    @classmethod
    def policy_kwargs(cls, task: str | None, variant: str) -> dict[str, Any]:
        """Keyword arguments of ``policy_cls.from_payload`` besides the payload, env and source, for
        registered name ``variant`` on ``task`` (DP and ACP: none)."""
        return {}

    def make_policy(self, payload: dict, env) -> DiffusionPolicy:
        """The policy of an in-training payload (the periodic evaluation)."""
        return self.policy_cls.from_payload(payload, env, **self.policy_kwargs(payload["meta"].get("task"), self.name))

    @classmethod
    def load_policy(cls, env, path: Path, task: str | None, variant: str | None = None) -> DiffusionPolicy:
        """The policy of checkpoint ``path`` (its ``policy`` must be this method's name)."""
        payload = load_checkpoint(path, policy=cls.name)
        return cls.policy_cls.from_payload(payload, env, source=str(path), **cls.policy_kwargs(task, variant or cls.name))


_TRAINERS: dict[str, type[MethodTrainer]] = {}


def register_method(name: str, variants: tuple[str, ...] = ()) -> Callable[[type[MethodTrainer]], type[MethodTrainer]]:
    """Class decorator for a diffusion method's :class:`MethodTrainer`: registers its trainer under
    ``name`` and, under ``name`` and each of ``variants`` (ablations that share its checkpoint), a
    policy factory that loads ``--checkpoint`` or the shipped ``<name>_<task>.pt``."""
    from srdp_bench.policies import register_policy

    def wrap(cls: type[MethodTrainer]) -> type[MethodTrainer]:
        register_trainer(name)(cls)
        for variant in (name, *variants):
            register_policy(variant)(_policy_factory(cls, variant))
        return cls
    return wrap


def _policy_factory(cls: type[MethodTrainer], variant: str):
    def make(env, task: str, checkpoint: Path | None) -> DiffusionPolicy:
        path = checkpoint_or_shipped(cls.name, task, checkpoint, used_by=variant)
        return cls.load_policy(env, path, task, variant)
    make.__name__ = make.__qualname__ = f"make_{variant.replace('-', '_')}_policy"
    make.__module__ = cls.__module__
    return make


def register_trainer(name: str) -> Callable[[type[MethodTrainer]], type[MethodTrainer]]:
    def wrap(cls: type[MethodTrainer]) -> type[MethodTrainer]:
        if name in _TRAINERS and _TRAINERS[name] is not cls:
            raise ValueError(f"trainer {name!r} is already registered")
        cls.name = name
        _TRAINERS[name] = cls
        return cls
    return wrap


def available_trainers() -> list[str]:
    from srdp_bench.policies import load_plugins
    load_plugins()
    return sorted(_TRAINERS)


def get_trainer(name: str) -> MethodTrainer:
    names = available_trainers()
    if name not in _TRAINERS:
        raise ValueError(f"no trainer for policy {name!r}; trainable: {', '.join(names) or 'none'}")
    return _TRAINERS[name]()


# ---------------------------------------------------------------------- helpers
STEP_PREFIX = "step-"


def step_name(step: int) -> str:
    """``step-NNNNNNN``: how a file or folder of the run at optimizer step ``step`` is named
    (evaluation rows ``eval/<name>.jsonl``, kept checkpoints ``checkpoints/<name>.pt``)."""
    return f"{STEP_PREFIX}{step:07d}"


def lr_lambda(warmup: int, total: int) -> Callable[[int], float]:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 0 at ``total``."""
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))
    return f


def epoch_permutation(n: int, seed: int, epoch: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(epoch))
    return torch.randperm(n, generator=g)


def task_state_layout(task: str) -> dict[str, tuple[int, int]]:
    """The task's flat state layout (``PolishingTaskEnv.state_layout``), from a freshly reset env."""
    return task_state_facts(task)[0]


def task_state_facts(task: str) -> tuple[dict[str, tuple[int, int]], str]:
    """The task's flat state layout and the layout key of its workpiece pose (what the task publishes:
    ``state_layout``, ``workpiece_pose_key``), from a freshly reset env."""
    from srdp_bench.evaluation.runner import make_task_env

    env = make_task_env(task)
    try:
        env.reset(seed=0)
        return env.unwrapped.state_layout(), env.unwrapped.workpiece_pose_key()
    finally:
        env.close()


def workpiece_frame(layout: dict[str, tuple[int, int]], workpiece: str) -> PlanarFrame:
    """The frame of the pose at layout key ``workpiece``, localising the position of every other pose
    in the state (the ``extra/*_pose`` keys: both TCPs and the task's objects)."""
    if workpiece not in layout:
        raise ValueError(f"the task publishes workpiece pose {workpiece!r}, not in its state layout")
    points = [start for key, (start, stop) in layout.items()
              if key.startswith("extra/") and key.endswith("_pose") and key != workpiece and stop - start == 7]
    return PlanarFrame(layout[workpiece][0], points)
