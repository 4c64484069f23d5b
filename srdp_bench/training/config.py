"""Training configuration: :class:`TrainConfig` (tyro) and the constants the codec and resume use."""


from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from srdp_bench.diffusion.model import DiffusionConfig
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
