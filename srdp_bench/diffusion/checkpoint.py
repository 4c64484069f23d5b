"""Checkpoint files of diffusion-based policies: layout, atomic writes, checked loads, default paths.

A checkpoint is a ``torch.save``'d dict of tensors and plain Python values only, so it loads with
``torch.load(weights_only=True)`` (no code runs on load):

* ``format`` = ``"srdp-bench-policy"``, ``format_version``, ``policy`` (registered name), ``kind``
  (``"export"``: what ships, EMA weights only; ``"train"``: also the training state for ``--resume``);
* ``model_config`` (:class:`~srdp_bench.diffusion.model.DiffusionConfig` as a dict), ``method_config``
  (the method's own settings), ``obs_shape``, ``action_dim`` (the env's), ``action_codec`` (which
  axis-angle triplets the model sees as 6-D rotations, :mod:`srdp_bench.diffusion.codec`),
  ``extra_cond_dim``;
* ``normalizer``: ``{"obs": {...}, "action": {...}}`` min-max bounds (the action one in the encoded
  layout);
* ``model``: the method's module ``state_dict`` (EMA weights; ``float16`` in a shipped export when
  ``ship_dtype`` says so, loaded back as ``float32``);
* ``meta``: ``env_id``, ``task``, ``task_version``, ``protocol_version``, ``data`` (demo files with
  their SHA-256 and the trajectories used), ``train_config``, ``step``, ``epoch``, timings, versions;
* ``train_state`` (``kind="train"`` only): raw weights, EMA state, optimizer, LR scheduler, RNG
  states and the position in the data order.

Shipped checkpoints live in ``srdp_bench/data/checkpoints/<policy>_<task>.pt`` (package data).
"""

from __future__ import annotations

import io
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from srdp_bench.atomic_io import atomic_write_bytes
from srdp_bench.policies import PolicyLoadError

from .codec import ActionCodec

FORMAT = "srdp-bench-policy"
FORMAT_VERSION = 1
REQUIRED_KEYS = ("format", "format_version", "policy", "kind", "model_config", "obs_shape", "action_dim",
                 "normalizer", "model", "meta")


def checkpoint_dir() -> Path:
    """Folder of the shipped checkpoints (package data)."""
    return Path(str(resources.files("srdp_bench"))) / "data" / "checkpoints"


def default_checkpoint_path(policy: str, task: str) -> Path:
    return checkpoint_dir() / f"{policy}_{task}.pt"


def checkpoint_or_shipped(policy: str, task: str, checkpoint: Path | None, used_by: str | None = None) -> Path:
    """``checkpoint`` if given, else the shipped ``<policy>_<task>.pt``; a missing shipped file raises
    :class:`PolicyLoadError` naming it and the command that trains it (``used_by``: the registered
    name asking, when it is not ``policy``, e.g. an ablation sharing the checkpoint)."""
    if checkpoint is not None:
        return Path(checkpoint)
    path = default_checkpoint_path(policy, task)
    if not path.is_file():
        who = f" (used by {used_by})" if used_by and used_by != policy else ""
        raise PolicyLoadError(f"no shipped {policy} checkpoint for task {task!r}{who}: looked for {path}; train one "
                              f"with `python -m srdp_bench.train --policy {policy} --task {task} --export {path}` "
                              f"or pass --checkpoint")
    return path


def save_checkpoint(path: Path | str, payload: dict[str, Any]) -> Path:
    """Atomically ``torch.save`` a checkpoint dict (a reader sees the old file or the new one, whole)."""
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise ValueError(f"checkpoint payload lacks {', '.join(missing)}")
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def load_checkpoint(path: Path | str, policy: str | None = None, kind: str | None = None) -> dict[str, Any]:
    """Load and check a checkpoint; any problem raises :class:`PolicyLoadError` naming the file.

    ``policy`` / ``kind``: the registered policy name / checkpoint kind it must have (``None``: any).
    """
    path = Path(path)
    if not path.is_file():
        raise PolicyLoadError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, random bytes, pickled code, ...
        raise PolicyLoadError(f"checkpoint {path} is unreadable (corrupt or truncated?): "
                              f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise PolicyLoadError(f"checkpoint {path} is not an srdp-bench policy checkpoint (no format={FORMAT!r})")
    if payload.get("format_version") != FORMAT_VERSION:
        raise PolicyLoadError(f"checkpoint {path} has format version {payload.get('format_version')!r}; "
                              f"this srdp-bench reads version {FORMAT_VERSION}")
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise PolicyLoadError(f"checkpoint {path} lacks {', '.join(missing)}")
    if policy is not None and payload["policy"] != policy:
        raise PolicyLoadError(f"checkpoint {path} was trained for policy {payload['policy']!r}, not {policy!r}")
    if kind is not None and payload["kind"] != kind:
        raise PolicyLoadError(f"checkpoint {path} is a {payload['kind']!r} checkpoint, expected {kind!r}")
    return payload


def make_payload(policy: str, *, model_config: dict, obs_shape, action_dim: int, normalizers: dict,
                 model_state: dict[str, torch.Tensor], meta: dict | None = None, kind: str = "export",
                 action_codec: dict | None = None,
                 method_config: dict | None = None, extra_cond_dim: int = 0, dtype: torch.dtype = torch.float32,
                 train_state: dict | None = None) -> dict[str, Any]:
    """A checkpoint dict in the layout above (``normalizers``: name -> object with ``state_dict()``)."""
    p = dict(format=FORMAT, format_version=FORMAT_VERSION, policy=policy, kind=kind, model_config=dict(model_config),
             method_config=dict(method_config or {}), extra_cond_dim=int(extra_cond_dim),
             obs_shape=[int(d) for d in obs_shape], action_dim=int(action_dim),
             action_codec=dict(action_codec or ActionCodec(int(action_dim)).state_dict()),
             normalizer={k: v.state_dict() for k, v in normalizers.items()},
             model=cast_state_dict(model_state, dtype), meta=dict(meta or {}))
    if train_state is not None:
        p["train_state"] = train_state
    return p


def cast_state_dict(state: dict[str, torch.Tensor], dtype: torch.dtype) -> dict[str, torch.Tensor]:
    """Floating-point tensors cast to ``dtype`` (integer buffers kept), detached and cloned."""
    return {k: (v.detach().to(dtype) if v.is_floating_point() else v.detach()).clone() for k, v in state.items()}
