"""``acp``: adaptive compliance policy (in the spirit of Hou et al., ICRA 2025) on the shared diffusion core.

Instead of a force command, the policy predicts for the polishing (right, spindle) arm a reference
pose, a virtual target position and a stiffness along the compliant axis, and an admittance law
turns them into the env's force command. Same network as DP (``cfg.model`` unchanged); no stages,
no process constraints.

Model-side raw action (21,), world frame, SI units (the env's layout with slot 14 swapped, plus p_v)::

    [0:14]  the env action: p_left, p_right (= p_ref), r_left, r_right (= r_ref), omega, feed v
    [14]    k     stiffness along the tool axis (N/m)        (the env has F here)
    [15:18] tool modes spindle / gripper / vacuum (unchanged)
    [18:21] p_v   virtual target position (m)

so the codec's rotation triplets (6, 9) and binary dims (15..17) keep their meaning. The tool axis
is the z column of R(r_ref); it points into the surface (the env pushes along +z for force).

Labels (:func:`acp_labels`) come from the demos' *measured* normal force F after each action
(``DemoDataset.signal_after_actions("force")``): k = :func:`stiffness_from_force` (stiff k_max in
free space up to f_low, compliant k_min from f_high, linear between) and
``p_v = p_ref + (F / k) * axis``.

Execution (:func:`admittance_force`): ``F_cmd = clip(k * ((p_v - p_ref) . axis), 0, force_max)``
goes into the env's slot 14 and p_v is dropped (:func:`acp_to_env`); the env's compliant head then
runs its own force control from that command. Non-finite F_cmd becomes 0 and is counted
(``ACPPolicy.nonfinite_forces``). ``force_max`` is the env's action bound (its action space when
the policy gets the env, else the task file's ``[action] force_max`` saved at training, else 40 N).

Checkpoint: ``payload["action_dim"]`` is 21; ``method_config`` holds the stiffness rule,
``env_action_dim`` (18, what :func:`~srdp_bench.diffusion.policy.check_env_compat` checks) and
``force_max``. ``--checkpoint PATH`` or the shipped ``srdp_bench/data/checkpoints/acp_<task>.pt``
(``python -m srdp_bench.train --policy acp --task <task>``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from srdp_bench.dataset import DemoDataset
from srdp_bench.diffusion.codec import axis_angle_to_matrix
from srdp_bench.diffusion.model import DiffusionConfig, DiffusionModel
from srdp_bench.diffusion.policy import DiffusionPolicy
from srdp_bench.policies import PolicyLoadError
from srdp_bench.tasks.task_spec import ACTION_LAYOUT
from srdp_bench.training import MethodTrainer, TrainConfig, register_method

NAME = "acp"
ENV_ACTION_DIM = ACTION_LAYOUT.dim                  # the env's flat action (the task's published layout)
ACP_ACTION_DIM = ENV_ACTION_DIM + 3
SL_P_REF, SL_R_REF = ACTION_LAYOUT.p_right, ACTION_LAYOUT.r_right   # the polishing (right) arm's reference pose
I_FORCE = ACTION_LAYOUT.force                       # env action: F (N)
I_STIFFNESS = I_FORCE                               # ACP action: k (N/m), in F's slot
SL_P_VIRTUAL = slice(ENV_ACTION_DIM, ACP_ACTION_DIM)   # ACP action: p_v (m)
FORCE_SIGNAL = "force"                           # the demos' measured normal force (N)
DEFAULT_FORCE_MAX = 40.0                         # N, tasks/data/*.toml [action] force_max


# ---------------------------------------------------------------------- stiffness rule
def _check_rule(f_low: float, f_high: float, k_min: float, k_max: float, flag=lambda n: n) -> None:
    """Raise ValueError unless all four are finite and > 0, f_low < f_high and k_min <= k_max."""
    for n, v in (("f_low", f_low), ("f_high", f_high), ("k_min", k_min), ("k_max", k_max)):
        try:
            ok = math.isfinite(float(v)) and float(v) > 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"{flag(n)} must be finite and > 0, got {v!r}")
    if not f_low < f_high:
        raise ValueError(f"{flag('f_low')} ({f_low}) must be < {flag('f_high')} ({f_high})")
    if not k_min <= k_max:
        raise ValueError(f"{flag('k_min')} ({k_min}) must be <= {flag('k_max')} ({k_max})")


@dataclass(frozen=True)
class StiffnessRule:
    """Piecewise-linear force -> stiffness map: k_max for |F| <= f_low, k_min for |F| >= f_high (N, N/m)."""

    f_low: float = 1.0
    f_high: float = 10.0
    k_max: float = 2000.0
    k_min: float = 400.0

    def __post_init__(self):
        _check_rule(self.f_low, self.f_high, self.k_min, self.k_max)

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "StiffnessRule":
        return cls(**{k: float(d[k]) for k in ("f_low", "f_high", "k_max", "k_min")})


def stiffness_from_force(force: torch.Tensor, rule: StiffnessRule) -> torch.Tensor:
    """Stiffness k (N/m), same shape as ``force`` (N); monotone non-increasing in |F|."""
    s = ((force.abs() - rule.f_low) / (rule.f_high - rule.f_low)).clamp(0.0, 1.0)
    return rule.k_max + s * (rule.k_min - rule.k_max)


def tool_axis(r: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3) unit tool axis: z column of the rotation (points into the surface)."""
    return axis_angle_to_matrix(r)[..., :, 2]


# ---------------------------------------------------------------------- labels and admittance
def acp_labels(actions: torch.Tensor, force: torch.Tensor, rule: StiffnessRule | None = None) -> torch.Tensor:
    """ACP actions (N, 21) from env actions (N, 18) and the measured force after each (N,) in N."""
    rule = rule or StiffnessRule()
    if actions.dim() != 2 or actions.shape[1] != ENV_ACTION_DIM or force.shape != actions.shape[:1]:
        raise ValueError(f"need actions (N, {ENV_ACTION_DIM}) and force (N,), got {tuple(actions.shape)} "
                         f"and {tuple(force.shape)}")
    if not bool(torch.isfinite(force).all()):
        raise ValueError(f"{int((~torch.isfinite(force)).sum())} measured forces are not finite")
    a = actions.to(torch.float32)
    f = force.to(a)
    k = stiffness_from_force(f, rule)
    p_v = a[:, SL_P_REF] + (f / k).unsqueeze(-1) * tool_axis(a[:, SL_R_REF])
    out = torch.cat([a, p_v], dim=-1)
    out[:, I_STIFFNESS] = k
    return out


def admittance_force(p_ref: torch.Tensor, r_ref: torch.Tensor, p_v: torch.Tensor, k: torch.Tensor,
                     force_max: float) -> torch.Tensor:
    """F_cmd (...,) in N = clip(k * ((p_v - p_ref) . axis(r_ref)), 0, force_max).

    p_ref, p_v (..., 3) m; r_ref (..., 3) axis-angle; k (...,) N/m (a negative k counts as 0).
    Non-finite results stay non-finite here (:func:`acp_to_env` handles them)."""
    depth = ((p_v - p_ref) * tool_axis(r_ref)).sum(-1)
    f = k.clamp(min=0.0) * depth
    return torch.where(torch.isfinite(f), f.clamp(0.0, float(force_max)), f)


def acp_to_env(acp: torch.Tensor, force_max: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 21) ACP actions -> ((..., 18) env actions with slot 14 = F_cmd, (...,) bool non-finite F_cmd).

    A non-finite F_cmd is replaced by 0 N (no contact force)."""
    f = admittance_force(acp[..., SL_P_REF], acp[..., SL_R_REF], acp[..., SL_P_VIRTUAL], acp[..., I_STIFFNESS],
                         force_max)
    bad = ~torch.isfinite(f)
    env = acp[..., :ENV_ACTION_DIM].clone()
    env[..., I_FORCE] = torch.where(bad, torch.zeros_like(f), f)
    return env, bad


# ---------------------------------------------------------------------- training
@dataclass
class ACPTrainConfig(TrainConfig):
    """Train ACP (DP's core predicting reference pose, virtual target and stiffness) on expert demos."""

    policy: str = NAME
    f_low: float = 1.0
    """measured force (N) up to which the stiffness label is k_max (free space)"""
    f_high: float = 10.0
    """measured force (N) from which the stiffness label is k_min (in contact)"""
    k_max: float = 2000.0
    """stiffness (N/m) along the tool axis in free space"""
    k_min: float = 400.0
    """stiffness (N/m) along the tool axis in contact"""

    def __post_init__(self):
        super().__post_init__()
        _check_rule(self.f_low, self.f_high, self.k_min, self.k_max, flag=lambda n: "--" + n.replace("_", "-"))

    @property
    def rule(self) -> StiffnessRule:
        return StiffnessRule(f_low=self.f_low, f_high=self.f_high, k_max=self.k_max, k_min=self.k_min)


def task_force_max(task: str) -> float:
    """The task file's ``[action] force_max`` (N); DEFAULT_FORCE_MAX if it cannot be read."""
    try:
        from srdp_bench.tasks.task_config import load_task_config
        return float(load_task_config(task)["action"]["force_max"])
    except Exception:
        return DEFAULT_FORCE_MAX


def env_force_max(env) -> float | None:
    """Upper bound (N) of the env's force command from its action space, ``None`` where it has none."""
    space = getattr(getattr(env, "unwrapped", env), "single_action_space", None) if env is not None else None
    high = getattr(space, "high", None)
    if high is None or np.shape(high)[-1:] != (ENV_ACTION_DIM,):
        return None
    v = float(np.asarray(high)[..., I_FORCE].reshape(-1)[0])
    return v if math.isfinite(v) and v > 0 else None


# ---------------------------------------------------------------------- policy
class ACPPolicy(DiffusionPolicy):
    """Receding-horizon diffusion policy whose 21-D chunks go through the admittance law to 18-D env actions."""

    def __init__(self, model, normalizers, cfg, *, rule: StiffnessRule | None = None,
                 force_max: float = DEFAULT_FORCE_MAX, **kw):
        super().__init__(model, normalizers, cfg, **kw)
        self.rule = rule or StiffnessRule()
        self.force_max = float(force_max)
        self.nonfinite_forces = 0                      # non-finite F_cmd replaced by 0, all chunks so far
        self.last_acp_chunk: torch.Tensor | None = None   # (B, Tp, 21) decoded, before the admittance law

    @classmethod
    def build_model(cls, payload: dict) -> DiffusionModel:
        """The bare DP core over the encoded 21-D ACP action (27-D with the two 6-D rotations)."""
        from srdp_bench.diffusion.codec import ActionCodec
        codec = ActionCodec.from_state_dict(payload["action_codec"])
        return DiffusionModel(DiffusionConfig.from_dict(payload["model_config"]), tuple(payload["obs_shape"]),
                              codec.encoded_dim, int(payload.get("extra_cond_dim", 0)))

    @classmethod
    def from_payload(cls, payload: dict, env=None, *, source: str = "<in memory>", device="cpu",
                     force_max: float | None = None, **kwargs) -> "ACPPolicy":
        """As :meth:`DiffusionPolicy.from_payload`, after checking the ACP fields of ``method_config``."""
        mc = payload.get("method_config") or {}
        if "env_action_dim" not in mc:
            raise PolicyLoadError(f"checkpoint {source} has no method_config.env_action_dim: not an acp checkpoint "
                                  f"(train one with `python -m srdp_bench.train --policy acp`)")
        if int(mc["env_action_dim"]) != ENV_ACTION_DIM or int(payload.get("action_dim", -1)) != ACP_ACTION_DIM:
            raise PolicyLoadError(f"checkpoint {source}: acp maps {ACP_ACTION_DIM}-d actions to {ENV_ACTION_DIM}-d env "
                                  f"actions, it has action_dim {payload.get('action_dim')} and env_action_dim "
                                  f"{mc['env_action_dim']}")
        try:
            rule = StiffnessRule.from_dict(mc)
        except (KeyError, TypeError, ValueError) as e:
            raise PolicyLoadError(f"checkpoint {source} has no valid stiffness rule: {e}") from None
        if force_max is None:
            force_max = env_force_max(env) or float(mc.get("force_max", DEFAULT_FORCE_MAX))
        return super().from_payload(payload, env, source=source, device=device, rule=rule, force_max=force_max,
                                    **kwargs)

    @torch.no_grad()
    def predict_chunk(self, obs_hist: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Env action chunk ``(B, Tp, 18)`` from a raw observation history ``(B, To, D)``."""
        acp = super().predict_chunk(obs_hist, noise)
        self.last_acp_chunk = acp
        env, bad = acp_to_env(acp, self.force_max)
        self.nonfinite_forces += int(bad.sum())
        return env


@register_method(NAME)
class ACPTrainer(MethodTrainer):
    """The bare core's noise-prediction loss on ACP labels (:func:`acp_labels`)."""

    config_cls = ACPTrainConfig
    policy_cls = ACPPolicy

    def dataset(self, cfg: ACPTrainConfig) -> DemoDataset:
        ds = super().dataset(cfg)
        if ds.action_dim != ENV_ACTION_DIM:
            raise ValueError(f"acp needs {ENV_ACTION_DIM}-d env actions in the demos, got {ds.action_dim}")
        try:
            force = ds.signal_after_actions(FORCE_SIGNAL)
        except KeyError as e:
            raise ValueError(f"acp labels need the measured force: {e.args[0]}") from None
        ds.replace_actions(acp_labels(ds.actions, force, cfg.rule))
        return ds

    def relative_targets(self, cfg: ACPTrainConfig) -> dict[int, str]:
        """As DP's, plus the virtual target p_v (18:21), relative to the spindle TCP like p_ref."""
        return {**super().relative_targets(cfg), 18: "right"}

    def method_config(self, cfg: ACPTrainConfig) -> dict[str, Any]:
        return dict(cfg.rule.to_dict(), env_action_dim=ENV_ACTION_DIM, force_max=task_force_max(cfg.task),
                    force_signal=FORCE_SIGNAL)

