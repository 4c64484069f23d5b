"""Receding-horizon runtime of a diffusion policy (the :class:`~srdp_bench.policies.Policy` the harness drives).

``act(obs)``: push ``obs`` into the history; when the action queue is empty, normalise the last
``To`` observations, sample a chunk of ``Tp`` normalised (encoded) actions, unnormalise, decode to
the env's action layout (:mod:`.codec`), queue the first ``Ta``; pop one. ``reset(seed)`` clears
history and queue and reseeds the sampling generator, so an episode's actions are a function of
its observations and the seed.

Methods on the core subclass :class:`DiffusionPolicy` and override :meth:`build_model` (their module)
and :meth:`sample_chunk` (extra conditioning, guidance/projection hooks).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import torch
from torch import nn

from srdp_bench.policies import Policy, PolicyLoadError

from .codec import ActionCodec
from .model import DiffusionConfig, DiffusionModel
from .normalizer import MinMaxNormalizer
from .queue import ActionQueue, ObsHistory


def _env_facts(env) -> dict[str, Any]:
    u = env.unwrapped
    obs_space = getattr(u, "single_observation_space", None)
    act_space = getattr(u, "single_action_space", None)
    spec = getattr(u, "task_spec", None)          # what the task publishes (srdp_bench.tasks.task_spec)
    version = getattr(spec, "version", None)
    return dict(env_id=u.spec.id if getattr(u, "spec", None) is not None else None,
                obs_shape=tuple(obs_space.shape) if obs_space is not None and obs_space.shape is not None else None,
                action_dim=int(act_space.shape[-1]) if act_space is not None else None,
                task_version=version)


def bare_env_id(env_id: str | None) -> str | None:
    """``"srdp_bench.tasks:CoatingPolishing-v1"`` -> ``"CoatingPolishing-v1"``."""
    return env_id.split(":", 1)[-1] if env_id else env_id


def check_env_compat(payload: dict, env, source: str) -> None:
    """Raise :class:`PolicyLoadError` if the checkpoint was trained for another env or other spaces;
    warn if the task file's version differs (the benchmark changed since training)."""
    facts = _env_facts(env)
    meta = payload.get("meta", {})
    want_id = bare_env_id(meta.get("env_id"))
    if want_id and facts["env_id"] and want_id != facts["env_id"]:
        raise PolicyLoadError(f"checkpoint {source} was trained on {want_id}, not {facts['env_id']}")
    if facts["obs_shape"] is not None and tuple(payload["obs_shape"]) != facts["obs_shape"]:
        raise PolicyLoadError(f"checkpoint {source} expects observations of shape {tuple(payload['obs_shape'])}, "
                              f"the env gives {facts['obs_shape']}")
    # a method whose model-side action is not the env's (ACP) records the env's size in method_config
    env_dim = int((payload.get("method_config") or {}).get("env_action_dim", payload["action_dim"]))
    if facts["action_dim"] is not None and env_dim != facts["action_dim"]:
        raise PolicyLoadError(f"checkpoint {source} predicts {env_dim}-d actions, "
                              f"the env takes {facts['action_dim']}")
    have, want = facts["task_version"], meta.get("task_version")
    if have and want and have != want:
        warnings.warn(f"checkpoint {source} was trained on task version {want}, the env is {have}", stacklevel=3)


class DiffusionPolicy(Policy):
    """Batched receding-horizon diffusion policy over flat state observations."""

    def __init__(self, model: nn.Module, normalizers: dict[str, MinMaxNormalizer], cfg: DiffusionConfig, *,
                 codec: ActionCodec | None = None, name: str = "dp", seed: int = 0,
                 device: str | torch.device = "cpu", payload: dict | None = None):
        self.model = model.to(device).eval()
        self.normalizers = normalizers
        self.codec = codec or ActionCodec(normalizers["action"].dim)
        self.cfg, self.name, self.device = cfg, name, torch.device(device)
        self.payload_meta = (payload or {}).get("meta", {})
        self.method_config = dict((payload or {}).get("method_config") or {})   # the method's saved settings
        self.history = ObsHistory(cfg.obs_horizon)
        self.queue = ActionQueue()
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)
        self.chunks = 0

    # ------------------------------------------------------------------ construction
    @classmethod
    def build_model(cls, payload: dict) -> nn.Module:
        """The method's module, uninitialised, from a checkpoint payload (DP: the bare core)."""
        cfg = DiffusionConfig.from_dict(payload["model_config"])
        codec = ActionCodec.from_state_dict(payload["action_codec"])
        return DiffusionModel(cfg, tuple(payload["obs_shape"]), codec.encoded_dim, int(payload.get("extra_cond_dim", 0)))

    @classmethod
    def from_payload(cls, payload: dict, env=None, *, source: str = "<in memory>", device="cpu", **kwargs):
        """Policy from a loaded checkpoint; problems raise :class:`PolicyLoadError` naming ``source``."""
        if env is not None:
            check_env_compat(payload, env, source)
        try:
            cfg = DiffusionConfig.from_dict(payload["model_config"])
            model = cls.build_model(payload)
            state = {k: (v.float() if v.is_floating_point() else v) for k, v in payload["model"].items()}
            model.load_state_dict(state, strict=True)
            norm = {k: MinMaxNormalizer.from_state_dict(v) for k, v in payload["normalizer"].items()}
            codec = ActionCodec.from_state_dict(payload["action_codec"])
        except PolicyLoadError:
            raise
        except Exception as exc:
            raise PolicyLoadError(f"checkpoint {source} does not fit this policy: {type(exc).__name__}: "
                                  f"{str(exc).splitlines()[0] if str(exc) else ''}") from exc
        for key in ("obs", "action"):
            if key not in norm:
                raise PolicyLoadError(f"checkpoint {source} has no {key!r} normaliser")
        if codec.raw_dim != int(payload["action_dim"]) or norm["action"].dim != codec.encoded_dim:
            raise PolicyLoadError(f"checkpoint {source}: action normaliser ({norm['action'].dim} dims), codec "
                                  f"({codec.raw_dim} -> {codec.encoded_dim}) and action_dim ({payload['action_dim']}) "
                                  f"disagree")
        policy = cls(model, norm, cfg, codec=codec, name=payload["policy"], device=device, payload=payload, **kwargs)
        if Path(source).is_file():
            policy.checkpoint_path = Path(source)
        return policy

    # ------------------------------------------------------------------ Policy interface
    def reset(self, seed: int | None = None) -> None:
        self.history.clear()
        self.queue.clear()
        if seed is not None:
            self.generator.manual_seed(int(seed))

    def obs_batch(self, obs) -> torch.Tensor:
        """The env's flat state observation as a (N, D) float tensor on the policy's device."""
        if not torch.is_tensor(obs):
            if isinstance(obs, dict):
                raise TypeError(f"{self.name} needs flat state observations (obs_mode='state'), got a dict")
            obs = torch.as_tensor(obs)
        obs = obs.to(self.device, torch.float32)
        return obs.unsqueeze(0) if obs.dim() == 1 else obs

    def act(self, obs) -> torch.Tensor:
        obs = self.obs_batch(obs)
        self.history.push(obs)
        if self.queue.empty:
            chunk = self.predict_chunk(self.history.get())
            self.queue.push(chunk[:, : self.cfg.action_horizon])
        return self.queue.pop()

    # ------------------------------------------------------------------ sampling
    @torch.no_grad()
    def predict_chunk(self, obs_hist: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Physical action chunk ``(B, Tp, A)`` from a raw observation history ``(B, To, D)``."""
        obs_n = self.normalizers["obs"].normalize(obs_hist.to(self.device, torch.float32))
        x = self.sample_chunk(obs_n, noise=noise)
        self.chunks += 1
        return self.codec.decode(self.normalizers["action"].unnormalize(x), obs_hist[:, -1].to(self.device, torch.float32))

    def sample_chunk(self, obs_n: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised, encoded chunk ``(B, Tp, codec.encoded_dim)`` from the normalised history; subclasses
        add conditioning and hooks here."""
        return self.model.sample(obs_n, noise=noise, generator=self.generator)
