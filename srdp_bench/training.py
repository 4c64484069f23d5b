"""Training of diffusion-based policies: configuration, method registry, loop, checkpoints, resume.

``python -m srdp_bench.train --policy NAME --task T`` (see :mod:`srdp_bench.train`) looks up the
:class:`MethodTrainer` registered under ``NAME`` (``@register_trainer``; the built-in ones register
when :mod:`srdp_bench.baselines` is imported), parses that trainer's config class (a
:class:`TrainConfig` subclass, so a method adds its own fields), and runs :func:`train`:

* data: :class:`~srdp_bench.dataset.DemoDataset` windows, min-max normalisers fitted on the data;
* optimisation: AdamW (weight decay 1e-6, batch 64 as in the paper; peak lr 1e-3 rather than the
  paper's 1e-4, because the CPU budget allows ~6 epochs: docs/training.md), linear warm-up then
  cosine decay to 0 over ``steps``, EMA of the weights (what ships and what is evaluated);
* logging: tensorboard under ``<out>/tb`` (``train/loss``, ``train/lr``, ``train/samples_per_s``,
  ``eval/...``), a tqdm bar, ``<out>/summary.json``;
* checkpoints: ``<out>/last.pt`` every ``checkpoint_every`` steps and at the end (resumable: raw +
  EMA weights, optimizer, scheduler, RNG states, data position), ``<out>/final.pt`` at the end (EMA
  weights only, what ships; also written to ``--export``). Writes are atomic. ``--keep-every N``
  also keeps the export at every N steps as ``<out>/checkpoints/step-NNNNNNN.pt``, to evaluate
  after the fact (``srdp-learning-curves`` plots such evaluations).
* ``--resume`` continues from ``<out>/last.pt`` and reproduces the uninterrupted run exactly (same
  config required; the data order is a function of seed and epoch, the noise generator is restored).
* periodic evaluation (``--eval-every-epochs N``): the EMA policy through the evaluation harness
  (``srdp_bench.evaluation``, imported only then) on ``eval_episodes`` seeds from ``eval_seed``; the
  harness's rows go to ``<out>/eval/step-<N>.jsonl``.

A method implements :meth:`MethodTrainer.build_model` and :meth:`MethodTrainer.loss` (and, if it
is not plain DP, its policy class and extra checkpoint fields); the loop is shared.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import platform
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn

from srdp_bench import MissingExtraError
from srdp_bench.dataset import DemoDataset
from srdp_bench.provenance import sha256_file, shareable_path
from srdp_bench.diffusion.codec import ActionCodec, PlanarFrame
from srdp_bench.atomic_io import atomic_write_bytes, atomic_write_text, check_writable_folder
from srdp_bench.diffusion.checkpoint import (cast_state_dict, checkpoint_or_shipped, load_checkpoint, make_payload,
                                             save_checkpoint)
from srdp_bench.diffusion.ema import EMA
from srdp_bench.diffusion.model import DiffusionConfig, DiffusionModel
from srdp_bench.diffusion.normalizer import MinMaxNormalizer
from srdp_bench.diffusion.policy import DiffusionPolicy, bare_env_id
from srdp_bench.policies import PolicyLoadError
from srdp_bench.tasks.task_spec import ACTION_LAYOUT

# Fields that may differ between a run and its --resume (they do not change the result).
RESUME_FREE_FIELDS = ("resume", "stop_after", "out", "export", "num_threads", "log_every", "checkpoint_every",
                      "keep_every", "progress", "time_budget_min", "eval_every_epochs", "eval_episodes", "eval_seed",
                      "demos", "init_from")
SHIP_DTYPES = {"float16": torch.float16, "float32": torch.float32, "bfloat16": torch.bfloat16}
POSITION_TARGETS = ("tcp", "workpiece", "workpiece-tcp-z", "world")
#: the observation key holding each arm's TCP pose ([p, q]; p is what relative targets refer to)
TCP_KEYS = {"left": "extra/left_tcp_pose", "right": "extra/right_tcp_pose"}
TOOL_MODE_DIMS = ACTION_LAYOUT.tool_modes   # env-action u_spindle, u_grip, u_vacuum (thresholded at 0 by the env)
NORMALIZER_FIT_WINDOWS = 20000   # windows the action normaliser is fitted on (evenly spaced)
#: config fields that shape the codec and normalisers: --init-from takes those from its checkpoint
CODEC_FIELDS = ("position_targets", "compand_mm", "rotvec_starts", "binary_dims", "norm_quantile", "obs_clamp")


def task_env_ids() -> dict[str, str]:
    from srdp_bench.tasks import TASK_ENV_IDS
    return dict(TASK_ENV_IDS)


@dataclass
class TrainConfig:
    """Train a diffusion policy on scripted-expert demonstrations."""

    policy: str = "dp"
    """registered method name"""
    task: str = "coating"
    """task name (coating, ...)"""
    demos: tuple[Path, ...] = ()
    """demo .h5 files (default: demos/<task>/<task>_expert.h5)"""
    out: Path | None = None
    """run folder (default: runs/train/<policy>-<task>)"""
    export: Path | None = None
    """also write the shippable checkpoint (EMA weights only) here at the end"""
    steps: int = 6000
    """optimizer steps (the cosine schedule spans them)"""
    batch_size: int = 64
    lr: float = 1e-3
    """peak learning rate (the paper: 1e-4 for a far longer run; see docs/training.md for why 1e-3 here)"""
    weight_decay: float = 1e-6
    adam_betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 200
    """linear learning-rate warm-up steps before the cosine decay"""
    grad_clip: float = 0.0
    """clip the gradient norm to this (0: off)"""
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    rotvec_starts: tuple[int, ...] = ACTION_LAYOUT.rotvec_starts
    """env-action indices where axis-angle triplets start; the model sees them as 6-D rotations"""
    binary_dims: tuple[int, ...] | None = None
    """two-valued env-action dims; decoded samples snap to the demonstrated values (default: the tool
    modes 15, 16, 17 that take two values in the demos; the inner task's vacuum is constant)"""
    position_targets: str = "tcp"
    """tcp: position targets relative to the arm's current TCP (from the observation); workpiece: in
    the horizontal frame of the workpiece pose the task publishes, rotations and the observation's
    TCP and object positions too; workpiece-tcp-z: as workpiece, but each target's height relative to
    its arm's TCP; world: absolute"""
    compand_mm: float = 0.0
    """encode each arm-relative position offset d (tcp: the whole target; workpiece-tcp-z: its height) as
    s*asinh(d/s) with s this many mm: the offset itself near the tool, logarithmic far away (0: linear)"""
    norm_quantile: float = 0.005
    """normaliser bounds at this quantile and 1 - it (outliers excluded); 0: min and max"""
    obs_clamp: float = 1.5
    """normalised observations are clamped to +- this"""
    max_trajectories: int = 0
    """use only the first N trajectories (0: all)"""
    stages: tuple[str, ...] = ()
    """train on the windows whose current stage is one of these (stage names; default: every stage),
    e.g. a specialist for one polishing stage"""
    seed: int = 0
    num_threads: int = 2
    """torch intra-op threads"""
    device: str = "cpu"
    log_every: int = 25
    """steps between tensorboard scalars"""
    checkpoint_every: int = 500
    """steps between resumable checkpoints (<out>/last.pt)"""
    keep_every: int = 0
    """also keep the exported weights every N steps as <out>/checkpoints/step-NNNNNNN.pt (0: none)"""
    eval_every_epochs: int = 0
    """evaluate the EMA policy with the harness every N epochs (0: never)"""
    eval_episodes: int = 2
    eval_seed: int = 9001
    """first evaluation episode seed (disjoint from demo seeds and the protocol's seeds)"""
    time_budget_min: float = 0.0
    """stop (and checkpoint) after this much wall time (0: no limit)"""
    ship_dtype: str = "float16"
    """dtype of the weights in the exported checkpoint (float16 halves the file)"""
    resume: bool = False
    """continue from <out>/last.pt"""
    init_from: Path | None = None
    """start from this exported checkpoint's weights, action codec and normalisers instead of fitting
    them on --demos (fine-tuning: a DAgger round on the aggregated data); the policy, the model and
    method configs and the codec options must be the checkpoint's"""
    stop_after: int = 0
    """end this session after N more steps (checkpointed; continue with --resume); 0: run to --steps"""
    progress: bool = True
    """show a progress bar"""
    model: DiffusionConfig = field(default_factory=DiffusionConfig)

    def __post_init__(self):
        self.demos = tuple(Path(p) for p in self.demos)
        ids = task_env_ids()
        if self.task not in ids:
            raise ValueError(f"unknown task {self.task!r}; valid: {', '.join(sorted(ids))}")
        positive = ("steps", "batch_size", "num_threads", "log_every", "checkpoint_every", "eval_episodes")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        for name in ("warmup_steps", "max_trajectories", "eval_every_epochs", "stop_after", "keep_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"--lr must be positive, got {self.lr}")
        if self.weight_decay < 0 or self.grad_clip < 0 or self.time_budget_min < 0:
            raise ValueError("--weight-decay, --grad-clip and --time-budget-min must be >= 0")
        if not all(0 <= b < 1 for b in self.adam_betas):
            raise ValueError(f"--adam-betas must lie in [0, 1), got {self.adam_betas}")
        if not 0 <= self.ema_max_decay < 1 or self.ema_power <= 0:
            raise ValueError("need 0 <= --ema-max-decay < 1 and --ema-power > 0")
        if self.stages:
            names = self._task_stage_names()
            bad = [n for n in self.stages if n not in names]
            if bad:
                raise ValueError(f"--stages {' '.join(bad)}: not a stage of task {self.task!r}; valid: {', '.join(names)}")
        if self.ship_dtype not in SHIP_DTYPES:
            raise ValueError(f"--ship-dtype must be one of {', '.join(SHIP_DTYPES)}, got {self.ship_dtype!r}")
        if self.position_targets not in POSITION_TARGETS:
            raise ValueError(f"--position-targets must be one of {', '.join(POSITION_TARGETS)}, "
                             f"got {self.position_targets!r}")
        if not (self.compand_mm >= 0 and math.isfinite(self.compand_mm)):
            raise ValueError(f"--compand-mm must be a length >= 0 in mm, got {self.compand_mm}")
        if self.compand_mm > 0 and self.position_targets not in ("tcp", "workpiece-tcp-z"):
            raise ValueError(f"--compand-mm compands targets relative to the TCP: it needs --position-targets tcp "
                             f"or workpiece-tcp-z, got {self.position_targets!r}")
        if not 0 <= self.norm_quantile < 0.5 or not self.obs_clamp > 0:
            raise ValueError("need 0 <= --norm-quantile < 0.5 and --obs-clamp > 0")
        if self.device != "cpu" and not self.device.startswith("cuda"):
            raise ValueError(f"--device must be cpu or cuda[:N], got {self.device!r}")
        if self.init_from is not None:
            self.init_from = Path(self.init_from)
            if not self.init_from.is_file():
                raise ValueError(f"--init-from {self.init_from}: no such file")

    @property
    def env_id(self) -> str:
        return task_env_ids()[self.task]

    @property
    def demo_paths(self) -> tuple[Path, ...]:
        return self.demos or (Path("demos") / self.task / f"{self.task}_expert.h5",)

    @property
    def out_dir(self) -> Path:
        return self.out or Path("runs") / "train" / f"{self.policy}-{self.task}"

    @classmethod
    def from_dict(cls, d: dict[str, Any], **overrides) -> "TrainConfig":
        """Inverse of :meth:`to_dict` (e.g. a checkpoint's ``meta['train_config']``); ``overrides`` win.
        Fields this class does not know (another method's) are dropped."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        kw: dict[str, Any] = {}
        for k, v in {**d, **overrides}.items():
            if k not in names:
                continue
            if k == "model" and isinstance(v, dict):
                v = DiffusionConfig.from_dict(v)
            elif k in ("out", "export", "init_from") and v is not None:
                v = Path(v)
            elif isinstance(v, list):
                v = tuple(v)
            kw[k] = v
        return cls(**kw)

    def stage_indices(self) -> list[int] | None:
        """The indices of ``stages`` in the task's stage order (None: every stage)."""
        if not self.stages:
            return None
        names = self._task_stage_names()
        return [names.index(n) for n in self.stages]

    def _task_stage_names(self) -> list[str]:
        from srdp_bench.tasks.task_config import load_task_config
        return [st.name for st in load_task_config(self.task).stages]

    def to_dict(self) -> dict[str, Any]:
        d = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, DiffusionConfig):
                v = v.to_dict()
            elif isinstance(v, Path):
                v = str(v)
            elif isinstance(v, tuple):
                v = [str(x) if isinstance(x, Path) else x for x in v]
            d[f.name] = v
        return d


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


def protocol_version(name: str = "paper") -> str | None:
    """Version of the evaluation protocol file (``srdp_bench.evaluation``), ``None`` without the harness."""
    try:
        from srdp_bench.evaluation.protocol import load_protocol
        return str(load_protocol(name).version)
    except Exception:
        return None


def current_task_version(task: str) -> str | None:
    try:
        from srdp_bench.tasks.task_config import load_task_config
        return load_task_config(task).version
    except Exception:
        return None


def _versions() -> dict[str, str | None]:
    from importlib.metadata import PackageNotFoundError, version
    out = {}
    for pkg in ("srdp-bench", "torch", "mani-skill", "sapien", "numpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def _config_diff(a: dict, b: dict, skip=RESUME_FREE_FIELDS, added: dict | None = None) -> list[str]:
    """What differs between saved config ``a`` and ``b``; ``added``: fields newer than a run, whose
    absence from ``a`` means their default (name -> default)."""
    a = {**(added or {}), **a}
    keys = sorted((set(a) | set(b)) - set(skip))
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]


def _scalar_defaults(cfg) -> dict:
    """name -> default of ``cfg``'s scalar dataclass fields (what a run saved before a field existed had)."""
    return {f.name: list(f.default) if isinstance(f.default, tuple) else f.default for f in dataclasses.fields(cfg)
            if isinstance(f.default, (int, float, str, bool, tuple)) or f.default is None}


# ---------------------------------------------------------------------- the run
class Run:
    """State of one training run (model, EMA, optimizer, data, counters); see :func:`train`."""

    def __init__(self, cfg: TrainConfig, trainer: MethodTrainer | None = None, log: Callable[[str], None] = print):
        self.cfg, self.log = cfg, log
        self.trainer = trainer or get_trainer(cfg.policy)
        torch.set_num_threads(cfg.num_threads)
        self.device = torch.device(cfg.device)
        self.ds = self.trainer.dataset(cfg)
        if len(self.ds) < 1:
            raise ValueError("the dataset has no windows")
        self._check_data()
        init = self._init_payload() if cfg.init_from is not None else None
        if init is None:
            self.codec = self.trainer.codec(cfg, self.ds)
            self.normalizers = self.trainer.fit_normalizers(cfg, self.ds, self.codec)
        else:
            self.codec = ActionCodec.from_state_dict(init["action_codec"])
            self.normalizers = {k: MinMaxNormalizer.from_state_dict(v) for k, v in init["normalizer"].items()}
        torch.manual_seed(cfg.seed)
        self.obs_shape = (self.ds.obs_dim,)
        self.model = self.trainer.build_model(cfg, self.obs_shape, self.codec.encoded_dim)
        if init is not None:
            self.model.load_state_dict(cast_state_dict(init["model"], torch.float32))
        self.model = self.model.to(self.device)
        self.ema = EMA(self.model, power=cfg.ema_power, max_decay=cfg.ema_max_decay)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, betas=tuple(cfg.adam_betas),
                                     weight_decay=cfg.weight_decay)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lr_lambda(cfg.warmup_steps, cfg.steps))
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0
        self.train_s = 0.0  # time in optimisation steps only (throughput)
        self.wall_before = 0.0  # wall time of earlier sessions (resume)
        self.steps_per_epoch = max(1, len(self.ds) // cfg.batch_size)
        self.loss_avg: float | None = None
        self.eval_history: list[dict] = []
        self._env = None

    # -------------------------------------------------------------- data checks
    def _check_data(self) -> None:
        """Every demo file must name its env (h5 attribute or JSON sidecar), and it must be --task's."""
        meta = self.ds.meta
        want = self.cfg.env_id
        for f in self.ds.files:
            if f.env_id is None:
                raise ValueError(f"demo file {f.path}: cannot establish its task (no env_id attribute in the h5 and "
                                 f"no {f.path.with_suffix('.json').name} beside it); record it with "
                                 f"python -m srdp_bench.demos, or put its JSON sidecar back")
            if bare_env_id(f.env_id) != want:
                raise ValueError(f"demo file {f.path} was recorded on {f.env_id}, but --task {self.cfg.task} "
                                 f"is {want}")
        now = current_task_version(self.cfg.task)
        if meta["task_version"] and now and meta["task_version"] != now and not meta["task_version"].startswith("synthetic"):
            warnings.warn(f"demos were recorded with task version {meta['task_version']}, the task file is now {now}")

    def _init_payload(self) -> dict[str, Any]:
        """The --init-from checkpoint, refused unless it is this run's policy, task, model and codec."""
        path, cfg = self.cfg.init_from, self.cfg
        try:
            p = load_checkpoint(path, policy=cfg.policy, kind="export")
        except PolicyLoadError as exc:
            raise ValueError(f"--init-from: {exc}") from exc
        saved = p["meta"].get("train_config") or {}
        mine = cfg.to_dict()
        # a field the checkpoint's run did not have (or binary dims left to the data) takes its value
        diff = [f"--{k.replace('_', '-')}: {saved[k]!r} there, {mine[k]!r} here" for k in CODEC_FIELDS
                if k in saved and mine[k] is not None and saved[k] != mine[k]]
        if p["model_config"] != cfg.model.to_dict():
            diff.append("the model config")
        method, method_here = dict(p.get("method_config") or {}), self.trainer.method_config(cfg)
        diff += [f"{k}: {method[k]!r} there, {method_here.get(k)!r} here" for k in method if method[k] != method_here.get(k)]
        if p["meta"].get("task") not in (None, cfg.task):
            diff.append(f"task: {p['meta']['task']!r} there, {cfg.task!r} here")
        if tuple(p["obs_shape"]) != (self.ds.obs_dim,) or int(p["action_dim"]) != self.ds.action_dim:
            diff.append(f"observation/action sizes {tuple(p['obs_shape'])}/{p['action_dim']}, the demos' "
                        f"({self.ds.obs_dim},)/{self.ds.action_dim}")
        if diff:
            raise ValueError(f"--init-from {path}: the checkpoint does not fit this run ({'; '.join(diff)})")
        self.init_record = dict(name=path.name, sha256=sha256_file(path), step=p["meta"].get("step"))
        return p

    # -------------------------------------------------------------- checkpoints
    def _meta(self) -> dict[str, Any]:
        m = self.ds.meta
        config = self.cfg.to_dict()  # a checkpoint is shared: no path of this machine goes into it
        config.update(out=shareable_path(config["out"]), export=shareable_path(config["export"]),
                      init_from=shareable_path(config["init_from"]), demos=[shareable_path(p) for p in config["demos"]])
        data = self.ds.data_record()
        data["files"] = [{**f, "path": shareable_path(f["path"])} for f in data["files"]]
        return dict(env_id=m["env_id"] or self.cfg.env_id, task=self.cfg.task,
                    task_version=m["task_version"] or current_task_version(self.cfg.task),
                    protocol_version=protocol_version(), stage_names=m["stage_names"],
                    data=data, train_config=config, step=self.step,
                    epoch=self.step / self.steps_per_epoch, steps_per_epoch=self.steps_per_epoch,
                    train_s=round(self.train_s, 3), wall_s=round(self.wall_s, 3),
                    samples_per_s=self.samples_per_s, loss_ema=self.loss_avg,
                    num_parameters=sum(p.numel() for p in self.model.parameters()),
                    init_from=getattr(self, "init_record", None),
                    versions=_versions(), python=platform.python_version(),
                    created_utc=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))

    def payload(self, kind: str = "export") -> dict[str, Any]:
        dtype = SHIP_DTYPES[self.cfg.ship_dtype] if kind == "export" else torch.float32
        train_state = None
        if kind == "train":
            train_state = dict(
                model=cast_state_dict(self.model.state_dict(), torch.float32), ema=self.ema.state_dict(),
                optimizer=self.opt.state_dict(), lr_scheduler=self.sched.state_dict(),
                generator=self.gen.get_state(), torch_rng=torch.get_rng_state(), step=self.step,
                epoch=self.epoch, batch_in_epoch=self.batch_in_epoch, train_s=self.train_s, wall_s=self.wall_s,
                loss_avg=self.loss_avg, eval_history=self.eval_history)
        return make_payload(self.cfg.policy, kind=kind, model_config=self.cfg.model.to_dict(),
                            method_config=self.trainer.method_config(self.cfg),
                            extra_cond_dim=self.trainer.extra_cond_dim(self.cfg), obs_shape=self.obs_shape,
                            action_dim=self.ds.action_dim, action_codec=self.codec.state_dict(),
                            normalizers=self.normalizers,
                            model_state=self.ema.averaged.state_dict(), meta=self._meta(), dtype=dtype,
                            train_state=train_state)

    def save_last(self) -> Path:
        return save_checkpoint(self.cfg.out_dir / "last.pt", self.payload("train"))

    def restore(self, path: Path) -> None:
        payload = load_checkpoint(path, policy=self.cfg.policy, kind="train")
        diff = _config_diff(payload["meta"]["train_config"], self.cfg.to_dict(), added=_scalar_defaults(self.cfg))
        if diff:
            raise ValueError(f"cannot resume {path}: the config differs ({'; '.join(diff)})")
        if payload["meta"]["data"]["sha256"] != self.ds.data_record()["sha256"]:
            raise ValueError(f"cannot resume {path}: the demo files differ from the ones it was trained on")
        st = payload["train_state"]
        self.model.load_state_dict(st["model"])
        self.ema.load_state_dict(st["ema"])
        self.opt.load_state_dict(st["optimizer"])
        self.sched.load_state_dict(st["lr_scheduler"])
        self.gen.set_state(st["generator"])
        torch.set_rng_state(st["torch_rng"])
        self.step, self.epoch, self.batch_in_epoch = int(st["step"]), int(st["epoch"]), int(st["batch_in_epoch"])
        self.train_s, self.wall_before = float(st["train_s"]), float(st["wall_s"])
        self.loss_avg, self.eval_history = st["loss_avg"], list(st["eval_history"])

    # -------------------------------------------------------------- metrics
    @property
    def samples_per_s(self) -> float | None:
        done = self.step * self.cfg.batch_size
        return round(done / self.train_s, 2) if self.train_s > 0 else None

    @property
    def wall_s(self) -> float:
        return self.wall_before + (time.perf_counter() - self._t0 if hasattr(self, "_t0") else 0.0)

    # -------------------------------------------------------------- one step
    def next_indices(self) -> torch.Tensor:
        if self.batch_in_epoch >= self.steps_per_epoch:
            self.epoch += 1
            self.batch_in_epoch = 0
        perm = self._perm_for(self.epoch)
        bs = self.cfg.batch_size
        idx = perm[self.batch_in_epoch * bs:(self.batch_in_epoch + 1) * bs]
        self.batch_in_epoch += 1
        return idx

    def _perm_for(self, epoch: int) -> torch.Tensor:
        if getattr(self, "_perm_epoch", None) != epoch:
            self._perm, self._perm_epoch = epoch_permutation(len(self.ds), self.cfg.seed, epoch), epoch
        return self._perm

    def prepare(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = {k: v.to(self.device) for k, v in batch.items()}
        out["action"] = self.normalizers["action"].normalize(self.codec.encode(out["action"], out["obs"][:, -1]))
        out["obs"] = self.normalizers["obs"].normalize(out["obs"])
        if "obs_long" in out:
            out["obs_long"] = self.normalizers["obs"].normalize(out["obs_long"])
        return out

    def train_step(self) -> tuple[float, dict[str, float]]:
        t0 = time.perf_counter()
        self.model.train()
        batch = self.prepare(self.ds.get_batch(self.next_indices()))
        loss, logs = self.trainer.loss(self.model, batch, self.gen)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss {loss.item()} at step {self.step}")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.opt.step()
        self.sched.step()
        self.ema.update(self.model)
        self.step += 1
        self.train_s += time.perf_counter() - t0
        v = float(loss.detach())
        self.loss_avg = v if self.loss_avg is None else 0.98 * self.loss_avg + 0.02 * v
        return v, logs

    # -------------------------------------------------------------- evaluation
    def evaluate(self) -> dict[str, Any]:
        """EMA policy through the harness on ``eval_episodes`` seeds; returns scalars (also logged)."""
        from srdp_bench.evaluation.runner import evaluate_policy  # the harness, imported only here

        if self._env is None:
            from srdp_bench.evaluation.runner import make_task_env
            self._env = make_task_env(self.cfg.task)
        policy = self.trainer.make_policy(self.payload("export"), self._env)
        seeds = list(range(self.cfg.eval_seed, self.cfg.eval_seed + self.cfg.eval_episodes))
        t0 = time.perf_counter()
        rows = evaluate_policy(policy, self.cfg.task, seeds, env=self._env, prompting=True, progress=False,
                               policy_name=self.cfg.policy)
        scalars = eval_scalars(rows)
        scalars["wall_s"] = round(time.perf_counter() - t0, 2)
        # the harness's rows (stages, failure flags, process signals) stay with the run, for the failure types
        atomic_write_text(self.cfg.out_dir / "eval" / f"{step_name(self.step)}.jsonl",
                          "".join(json.dumps(_jsonable(r)) + "\n" for r in rows))
        self.eval_history.append(dict(step=self.step, epoch=self.epoch + 1, seeds=seeds, scalars=scalars))
        return scalars

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None


def _jsonable(x):  # summary.json must not fail on a stray tensor or Path
    try:
        return json.loads(json.dumps(x, default=lambda o: o.item() if hasattr(o, "item") else str(o)))
    except Exception:
        return str(x)


def eval_scalars(rows: list[dict]) -> dict[str, float]:
    """Scalars to log from the harness's rows: per-stage success and transition rates, their averages,
    workflow success, and the count of episodes that ended in an error (``summarize`` does the maths)."""
    from srdp_bench.evaluation.metrics import summarize

    s = summarize(rows)
    out: dict[str, float] = {}
    for key in ("success", "transition"):
        for stage, rate in (s.get(key) or {}).items():
            if rate and rate.get("mean") is not None:
                out[f"{key}/{stage}"] = float(rate["mean"])
        avg = (s.get("average") or {}).get(key) or {}
        if avg.get("mean") is not None:
            out[f"{key}/average"] = float(avg["mean"])
    for key in ("workflow_success", "autonomous_success"):
        if (s.get(key) or {}).get("mean") is not None:
            out[key] = float(s[key]["mean"])
    out["errors"] = float(len(s.get("errors") or []))
    return out


def train(cfg: TrainConfig, trainer: MethodTrainer | None = None, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) training as ``cfg`` says; returns the summary written to ``<out>/summary.json``."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:  # the core install leaves tensorboard to the `train` extra
        raise MissingExtraError("training logs to tensorboard, which is not installed: "
                           "pip install 'srdp-bench[train]'") from exc
    from tqdm import tqdm

    out = cfg.out_dir
    last = out / "last.pt"
    check_writable_folder(out, "--out")
    if not cfg.resume and last.exists():
        raise FileExistsError(f"{last} exists: pass --resume to continue that run, or choose another --out")
    run = Run(cfg, trainer, log)
    if cfg.resume:
        if not last.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {last}")
        run.restore(last)
        log(f"resumed {last} at step {run.step} (epoch {run.epoch})")
    out.mkdir(parents=True, exist_ok=True)
    n_params = sum(p.numel() for p in run.model.parameters())
    log(f"{cfg.policy}/{cfg.task}: {run.ds.num_trajectories} demos, {len(run.ds)} windows, "
        f"{run.steps_per_epoch} steps/epoch, {n_params / 1e6:.2f} M parameters, {cfg.steps} steps")
    writer = SummaryWriter(log_dir=str(out / "tb"), purge_step=run.step if cfg.resume else None)
    run._t0 = time.perf_counter()
    budget_s = cfg.time_budget_min * 60.0
    stop_step = run.step + cfg.stop_after if cfg.stop_after else None
    stopped_early = False
    bar = tqdm(total=cfg.steps, initial=run.step, desc=f"train {cfg.policy}/{cfg.task}", unit="step",
               disable=not cfg.progress, dynamic_ncols=True)
    try:
        if run.step == 0:
            writer.add_text("config", "```\n" + json.dumps(cfg.to_dict(), indent=1) + "\n```", 0)
        while run.step < cfg.steps:
            loss, logs = run.train_step()
            if run.step % cfg.log_every == 0 or run.step == cfg.steps:
                writer.add_scalar("train/loss", loss, run.step)
                writer.add_scalar("train/loss_ema", run.loss_avg, run.step)
                writer.add_scalar("train/lr", run.sched.get_last_lr()[0], run.step)
                writer.add_scalar("train/epoch", run.step / run.steps_per_epoch, run.step)
                if run.samples_per_s:
                    writer.add_scalar("train/samples_per_s", run.samples_per_s, run.step)
                for k, v in logs.items():
                    writer.add_scalar(f"train/{k}", v, run.step)
                bar.set_postfix(loss=f"{run.loss_avg:.4f}", lr=f"{run.sched.get_last_lr()[0]:.2e}",
                                sps=f"{run.samples_per_s or 0:.0f}")
            bar.update(1)
            epochs_done = run.epoch + 1 if run.batch_in_epoch >= run.steps_per_epoch else None
            if cfg.eval_every_epochs and epochs_done and epochs_done % cfg.eval_every_epochs == 0:
                scalars = run.evaluate()
                for k, v in scalars.items():
                    writer.add_scalar(f"eval/{k}", v, run.step)
                log(f"eval at step {run.step} (epoch {epochs_done}): "
                    f"workflow success {scalars.get('workflow_success', float('nan')):.2f}")
            if run.step % cfg.checkpoint_every == 0 and run.step < cfg.steps:
                run.save_last()
            if cfg.keep_every and run.step % cfg.keep_every == 0:
                save_checkpoint(out / "checkpoints" / f"{step_name(run.step)}.pt", run.payload("export"))
            if stop_step is not None and run.step >= stop_step and run.step < cfg.steps:
                log(f"--stop-after {cfg.stop_after}: stopping at step {run.step} (continue with --resume)")
                stopped_early = True
                break
            if budget_s and run.wall_s - run.wall_before >= budget_s and run.step < cfg.steps:
                log(f"time budget of {cfg.time_budget_min} min reached at step {run.step}")
                stopped_early = True
                break
    finally:
        bar.close()
        writer.flush()
    run.save_last()
    final = save_checkpoint(out / "final.pt", run.payload("export"))
    sliced = stopped_early and stop_step is not None and run.step >= stop_step
    if cfg.export is not None and not sliced:
        atomic_write_bytes(cfg.export, final.read_bytes())
    summary = dict(policy=cfg.policy, task=cfg.task, step=run.step, steps=cfg.steps, stopped_early=stopped_early,
                   epochs=run.step / run.steps_per_epoch, windows=len(run.ds), trajectories=run.ds.num_trajectories,
                   num_parameters=n_params, train_s=round(run.train_s, 2), wall_s=round(run.wall_s, 2),
                   samples_per_s=run.samples_per_s, loss_ema=run.loss_avg, data_sha256=run.ds.data_record()["sha256"],
                   final=str(final), final_bytes=final.stat().st_size, last=str(out / "last.pt"),
                   export=str(cfg.export) if cfg.export and not sliced else None, evals=run.eval_history)
    atomic_write_bytes(out / "summary.json", (json.dumps(_jsonable(summary), indent=1) + "\n").encode())
    writer.add_scalar("train/wall_s", run.wall_s, run.step)
    writer.close()
    run.close()
    log(f"done: step {run.step}, {summary['epochs']:.1f} epochs, loss {run.loss_avg:.4f}, "
        f"{run.samples_per_s} samples/s, wall {run.wall_s:.0f} s; wrote {final} ({summary['final_bytes'] / 1e6:.2f} MB)"
        + (f" and {cfg.export}" if cfg.export and not sliced else ""))
    return summary
