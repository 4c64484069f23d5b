"""Policy interface and registry.

Every method the harness runs is a :class:`Policy` made by a factory registered under a name:

    @register_policy("my-method")
    def make_my_method(env, task: str, checkpoint: Path | None) -> Policy: ...

``env`` is the (wrapped) ManiSkill env the policy will act in. Only the scripted expert may look
inside it; learned policies read its action/observation spaces and nothing else. ``task`` is the
short task name (``coating`` or ``inner``); ``checkpoint`` is ``None`` when the user gave none, in
which case a learned policy loads its default shipped checkpoint for the task or raises
:class:`PolicyLoadError` saying where it looked.

Built-in policies are registered by importing ``srdp_bench.baselines``; installed packages add
theirs through the entry-point group ``srdp_bench.policies`` (each entry point names a module or a
callable; loading it must call :func:`register_policy`).
"""

from __future__ import annotations

import abc
import importlib
from importlib.metadata import entry_points
from pathlib import Path
from typing import Callable

import torch

ENTRY_POINT_GROUP = "srdp_bench.policies"

PolicyFactory = Callable[..., "Policy"]
_REGISTRY: dict[str, PolicyFactory] = {}
_loaded = False


class Policy(abc.ABC):
    """A batched policy. ``act`` maps the env's observation to a ``(num_envs, action_dim)`` tensor."""

    #: True only for policies that read privileged env state (the scripted expert).
    privileged: bool = False
    #: the checkpoint file the policy was loaded from (the harness records its SHA-256 with the run), if any
    checkpoint_path: Path | None = None

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (clear observation history and queued actions)."""

    def on_prompt(self, stage: int) -> None:
        """The harness moved the env into ``stage``'s entry state; drop history that no longer holds."""
        self.reset()

    @abc.abstractmethod
    def act(self, obs) -> torch.Tensor:
        """Action for the current step, shape ``(num_envs, action_dim)``."""


class UnknownPolicyError(KeyError):
    """A policy name that is not registered; the message lists the registered names."""

    def __str__(self) -> str:  # KeyError quotes its argument; keep the message readable
        return str(self.args[0])


class PolicyLoadError(RuntimeError):
    """A checkpoint is missing, unreadable or does not fit the policy; the message names the file."""


def register_policy(name: str) -> Callable[[PolicyFactory], PolicyFactory]:
    """Decorator registering ``factory(env, task, checkpoint) -> Policy`` under ``name``."""
    if not name or not isinstance(name, str):
        raise ValueError(f"policy name must be a non-empty string, got {name!r}")

    def wrap(factory: PolicyFactory) -> PolicyFactory:
        if name in _REGISTRY and _REGISTRY[name] is not factory:
            raise ValueError(f"policy {name!r} is already registered (by {_describe(_REGISTRY[name])})")
        _REGISTRY[name] = factory
        return factory

    return wrap


def _describe(obj) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def load_plugins() -> None:
    """Import the built-in baselines and every ``srdp_bench.policies`` entry point (once)."""
    global _loaded
    if _loaded:
        return
    _loaded = True
    importlib.import_module("srdp_bench.baselines")
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            ep.load()
        except Exception as exc:  # a broken plugin must say which one it is
            raise ImportError(f"policy plugin entry point {ep.name!r} ({ep.value}) failed to load: {exc}") from exc


def available_policies() -> list[str]:
    """Sorted names of every registered policy (built-ins and plugins)."""
    load_plugins()
    return sorted(_REGISTRY)


def make_policy(name: str, env, task: str, checkpoint: Path | str | None = None) -> Policy:
    """Build the policy registered as ``name``; unknown names raise :class:`UnknownPolicyError`."""
    load_plugins()
    if name not in _REGISTRY:
        raise UnknownPolicyError(f"unknown policy {name!r}; valid: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](env, task, Path(checkpoint) if checkpoint is not None else None)
