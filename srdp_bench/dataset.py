"""Demonstration dataset: (observation history, action chunk) windows from ManiSkill trajectory files.

Reads the files ``python -m srdp_bench.demos`` writes (``<task>_expert.h5`` + ``.json``): per
trajectory group ``traj_k`` the flat state observations ``obs`` (T+1, D) (entry 0 = the reset
observation), ``actions`` (T, A) and, when present, the labels aligned with ``obs``: ``stage``
(T+1,), ``activity`` (T+1, S), ``process`` (T+1, K). Everything is held in memory (a few MB).
A noise-injected or on-policy relabelled trajectory (``demos --noise-mm`` or ``--policy``) also has
``expert_actions`` (T, A), the expert's own commands; they replace ``actions`` as the training targets.

A window is one control step ``t`` in ``0..T-1`` of one trajectory (the paper's A_t starts at t):

* ``obs``: (To, D) = obs[t-To+1 .. t]; indices before 0 repeat obs[0] (edge padding);
* ``action``: (Tp, A) = actions[t .. t+Tp-1]; indices past T-1 repeat actions[T-1];
  ``action_pad`` (Tp,) marks those;
* ``stage`` (L,), ``activity`` (L, S), ``process`` (L, K): labels at obs[t-L+1 .. t] (edge padded),
  ``L = label_history`` (default To), the last entry is step t; ``obs_long`` (L, D) as well when
  L > To (a longer history, e.g. for a stage-inference network);
* ``action_stage`` (Tp,): the true stage while each action of the chunk is taken (stage[t+i]);
  ``action_process`` (Tp, K): the process signals measured after it (process[t+i+1]); both clamped
  to the trajectory's end.

``get_batch(indices)`` gathers a batch with one indexing op per field (no per-sample Python), which
on two CPU cores is what keeps the data side off the training profile. Trajectories without labels
get stage -1 and zero activity/process; ``has_labels`` says which.

Each file names its env: the ``.h5`` root attribute ``env_id`` (written by the demos CLI), else
``env_info.env_id`` of the ``.json`` beside it (:attr:`DemoFile.env_id`; a file whose two disagree
is refused). A missing file, a directory, a file that is not readable HDF5 (empty, truncated) or
lacks ``obs``/``actions`` raises ``FileNotFoundError``/``ValueError`` naming the file.

:func:`write_synthetic_demos` writes small files in the same format (tests, benchmarks).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch


def _traj_keys(f: h5py.File) -> list[str]:
    keys = [k for k in f.keys() if k.startswith("traj_")]
    return sorted(keys, key=lambda k: int(k.split("_", 1)[1]) if k.split("_", 1)[1].isdigit() else k)


def _bare(env_id: str) -> str:
    return env_id.split(":", 1)[-1]


@dataclass
class DemoFile:
    path: Path
    sha256: str
    trajectories: list[str]
    meta: dict[str, Any]
    h5_env_id: str | None = None

    @property
    def env_id(self) -> str | None:
        """The env the file was recorded on: its h5 attribute, else its JSON sidecar's (None: unknown)."""
        return self.h5_env_id or self.meta.get("env_info", {}).get("env_id")


def _attr(f: h5py.File, name: str) -> str | None:
    v = f.attrs.get(name)
    return v.decode() if isinstance(v, bytes) else (str(v) if v is not None else None)


def _sidecar(p: Path) -> dict[str, Any]:
    meta_path = p.with_suffix(".json")
    if not meta_path.is_file():
        return {}
    try:
        return json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"demo sidecar {meta_path}: not valid JSON ({exc})") from None


class DemoDataset:
    """Windows over one or more demo files (see module docstring for the fields)."""

    def __init__(self, paths: Path | str | Sequence[Path | str], obs_horizon: int = 2, pred_horizon: int = 16,
                 label_history: int | None = None, max_trajectories: int = 0, stages: Sequence[int] | None = None):
        from srdp_bench.provenance import sha256_file

        if isinstance(paths, (str, Path)):
            paths = [paths]
        if obs_horizon < 1 or pred_horizon < 1:
            raise ValueError("obs_horizon and pred_horizon must be >= 1")
        self.obs_horizon, self.pred_horizon = int(obs_horizon), int(pred_horizon)
        self.label_history = int(label_history) if label_history else self.obs_horizon
        if self.label_history < 1:
            raise ValueError("label_history must be >= 1")
        obs, act, stage, activity, process, lengths, has_labels = [], [], [], [], [], [], []
        self.files: list[DemoFile] = []
        self.traj_names: list[str] = []
        for p in paths:
            p = Path(p)
            if p.is_dir():
                raise ValueError(f"demo file {p} is a directory, not a .h5 demo file")
            if not p.is_file():
                raise FileNotFoundError(f"demo file {p} does not exist")
            meta = _sidecar(p)
            used = []
            try:
                f = h5py.File(p, "r")
            except OSError as exc:
                raise ValueError(f"demo file {p} is not a readable HDF5 file (empty, truncated or another "
                                 f"format: {exc})") from None
            with f:
                h5_env = _attr(f, "env_id")
                side_env = meta.get("env_info", {}).get("env_id")
                if h5_env and side_env and _bare(h5_env) != _bare(side_env):
                    raise ValueError(f"demo file {p} names env {h5_env}, its sidecar {p.with_suffix('.json')} "
                                     f"names {side_env}")
                for key in _traj_keys(f):
                    if max_trajectories and len(lengths) >= max_trajectories:
                        break
                    g = f[key]
                    if not isinstance(g.get("obs"), h5py.Dataset):
                        raise ValueError(f"{p}:{key}: obs must be one flat array (record with obs_mode='state')")
                    if not isinstance(g.get("actions"), h5py.Dataset):
                        raise ValueError(f"{p}:{key}: no actions dataset")
                    # noise-injected demonstrations: the labels are the expert's own commands
                    a_key = "expert_actions" if isinstance(g.get("expert_actions"), h5py.Dataset) else "actions"
                    try:
                        o = np.asarray(g["obs"][()], dtype=np.float32)
                        a = np.asarray(g[a_key][()], dtype=np.float32)
                    except OSError as exc:
                        raise ValueError(f"{p}:{key}: cannot read the data (truncated file? {exc})") from None
                    if o.ndim != 2 or a.ndim != 2 or len(o) != len(a) + 1 or len(a) < 1:
                        raise ValueError(f"{p}:{key}: need obs (T+1, D) and actions (T, A) with T >= 1, got "
                                         f"{o.shape} and {a.shape}")
                    n = len(o)
                    labelled = "stage" in g
                    s = np.asarray(g["stage"][()], dtype=np.int64) if labelled else np.full(n, -1, np.int64)
                    act_l = (np.asarray(g["activity"][()], dtype=np.float32) if "activity" in g
                             else np.zeros((n, 0), np.float32))
                    proc = (np.asarray(g["process"][()], dtype=np.float32) if "process" in g
                            else np.zeros((n, 0), np.float32))
                    for name, arr in (("stage", s), ("activity", act_l), ("process", proc)):
                        if len(arr) != n:
                            raise ValueError(f"{p}:{key}: {name} has {len(arr)} rows, obs has {n}")
                    obs.append(o), act.append(a), stage.append(s), activity.append(act_l), process.append(proc)
                    lengths.append(len(a)), has_labels.append(labelled)
                    used.append(key)
                    self.traj_names.append(f"{p.name}:{key}")
            self.files.append(DemoFile(p, sha256_file(p), used, meta, h5_env))
        if not lengths:
            raise ValueError(f"no trajectories in {', '.join(str(p) for p in paths)}")
        for name, arrs in (("obs", obs), ("actions", act), ("activity", activity), ("process", process)):
            widths = {x.shape[1] for x in arrs}
            if len(widths) > 1:
                raise ValueError(f"trajectories disagree on the width of {name}: {sorted(widths)}")
        self.obs = torch.from_numpy(np.concatenate(obs))
        self.actions = torch.from_numpy(np.concatenate(act))
        self.stage = torch.from_numpy(np.concatenate(stage))
        self.activity = torch.from_numpy(np.concatenate(activity))
        self.process = torch.from_numpy(np.concatenate(process))
        self.lengths = torch.tensor(lengths, dtype=torch.long)
        self.has_labels = has_labels
        act_start = torch.cat([torch.zeros(1, dtype=torch.long), self.lengths.cumsum(0)[:-1]])
        obs_start = act_start + torch.arange(len(lengths))  # each trajectory has one more obs than actions
        traj = torch.repeat_interleave(torch.arange(len(lengths)), self.lengths)
        t = torch.arange(int(self.lengths.sum())) - act_start[traj]
        keep = torch.ones_like(t, dtype=torch.bool)
        if stages is not None:
            allowed = torch.tensor(sorted(set(int(s) for s in stages)), dtype=torch.long)
            keep = torch.isin(self.stage[obs_start[traj] + t], allowed)
        self._traj, self._t = traj[keep], t[keep]
        self._obs_start, self._act_start = obs_start, act_start
        self._o_off = torch.arange(self.obs_horizon) - (self.obs_horizon - 1)
        self._l_off = torch.arange(self.label_history) - (self.label_history - 1)
        self._a_off = torch.arange(self.pred_horizon)

    # ------------------------------------------------------------------ facts
    def __len__(self) -> int:
        return int(self._t.numel())

    @property
    def num_trajectories(self) -> int:
        return int(self.lengths.numel())

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def meta(self) -> dict[str, Any]:
        """env id (:attr:`DemoFile.env_id`), task version and stage names of the first file (``None`` where absent)."""
        m = self.files[0].meta
        return dict(env_id=self.files[0].env_id, task_version=m.get("task_version"),
                    stage_names=m.get("stage_names"), process_signals=m.get("process_signals"))

    def data_record(self) -> dict[str, Any]:
        """Provenance of the training data, for checkpoints: files, hashes, trajectories, windows."""
        import hashlib
        combined = hashlib.sha256("".join(f.sha256 for f in self.files).encode()).hexdigest()
        return dict(sha256=combined, windows=len(self), trajectories=self.num_trajectories,
                    steps=int(self.lengths.sum()),
                    files=[dict(path=str(f.path), name=f.path.name, sha256=f.sha256, trajectories=f.trajectories)
                           for f in self.files])

    def signal_after_actions(self, name: str) -> torch.Tensor:
        """(sum T,) the process signal ``name`` (e.g. ``"force"``, N) measured after each action row of
        ``actions``, i.e. at obs[t+1] of its trajectory; names come from the demo file's ``process_signals``."""
        names = list((self.meta.get("process_signals") or {}).keys())
        if name not in names or self.process.shape[1] != len(names):
            raise KeyError(f"demo files have no process signal {name!r}; they record: {', '.join(names) or 'none'}")
        traj = torch.repeat_interleave(torch.arange(self.num_trajectories), self.lengths)
        t = torch.arange(int(self.lengths.sum())) - self._act_start[traj]
        return self.process[self._obs_start[traj] + t + 1, names.index(name)]

    def replace_actions(self, actions: torch.Tensor) -> None:
        """Swap the action rows (sum T, A') for a method's own action representation (same rows, any width)."""
        if actions.dim() != 2 or actions.shape[0] != self.actions.shape[0]:
            raise ValueError(f"need ({self.actions.shape[0]}, A') actions, got {tuple(actions.shape)}")
        self.actions = actions.to(torch.float32).contiguous()

    # ------------------------------------------------------------------ windows
    def get_batch(self, indices: torch.Tensor | Sequence[int]) -> dict[str, torch.Tensor]:
        idx = torch.as_tensor(indices, dtype=torch.long)
        traj, t = self._traj[idx], self._t[idx]
        T = self.lengths[traj][:, None]
        o0, a0 = self._obs_start[traj][:, None], self._act_start[traj][:, None]
        tt = t[:, None]
        obs_i = o0 + (tt + self._o_off).clamp(min=0)
        lab_i = o0 + (tt + self._l_off).clamp(min=0)
        a_steps = tt + self._a_off
        act_i = a0 + a_steps.clamp(max=T - 1)
        out = dict(obs=self.obs[obs_i], action=self.actions[act_i], action_pad=a_steps > T - 1,
                   stage=self.stage[lab_i], activity=self.activity[lab_i], process=self.process[lab_i],
                   action_stage=self.stage[o0 + a_steps.clamp(max=T)],
                   action_process=self.process[o0 + (a_steps + 1).clamp(max=T)],
                   traj=traj, t=t)
        if self.label_history > self.obs_horizon:
            out["obs_long"] = self.obs[lab_i]
        return out

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        return {k: v[0] for k, v in self.get_batch([i % len(self)]).items()}


def write_synthetic_demos(path: Path | str, lengths: Sequence[int] = (5, 7), obs_dim: int = 4, action_dim: int = 3,
                          num_stages: int = 2, env_id: str | None = "srdp_bench.tasks:CoatingPolishing-v1",
                          task_version: str = "synthetic-0", seed: int = 0, pattern: str = "index",
                          process_signals: Sequence[str] = ("a", "b", "c")) -> Path:
    """Write ``path`` (.h5) + its .json in the demos CLI's format, with values one can predict
    (``env_id=None``: a file that names no env).

    ``pattern="index"``: obs[t] = 1000 j + t in every column (+ 0.1 * column), actions[t] = 1000 j + t + 0.5
    (+ 0.1 * column), stage = t * num_stages // (T+1), process = [t, -t, j] repeated over the
    ``process_signals`` columns; ``"smooth"``: a noisy learnable map (actions a smooth function of the
    observation) for loss-falls tests.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    episodes = []
    with h5py.File(path, "w") as f:
        if env_id is not None:
            f.attrs["env_id"] = env_id
            f.attrs["task_version"] = task_version
        for j, T in enumerate(lengths):
            g = f.create_group(f"traj_{j}")
            cols_o, cols_a = 0.1 * np.arange(obs_dim), 0.1 * np.arange(action_dim)
            if pattern == "index":
                obs = (1000 * j + np.arange(T + 1))[:, None] + cols_o[None]
                act = (1000 * j + np.arange(T) + 0.5)[:, None] + cols_a[None]
            elif pattern == "smooth":
                phase = np.linspace(0, 2 * np.pi, T + 1) + rng.uniform(0, 2 * np.pi)
                obs = np.stack([np.sin(phase + c) for c in range(obs_dim)], 1)
                act = np.stack([np.cos(phase[:-1] + 0.3 * c) for c in range(action_dim)], 1)
                act = act + 0.01 * rng.standard_normal(act.shape)
            else:
                raise ValueError(f"unknown pattern {pattern!r}")
            g.create_dataset("obs", data=obs.astype(np.float32))
            g.create_dataset("actions", data=act.astype(np.float32))
            g.create_dataset("success", data=np.zeros(T, bool))
            g.create_dataset("fail", data=np.zeros(T, bool))
            stage = (np.arange(T + 1) * num_stages) // (T + 1)
            g.create_dataset("stage", data=stage.astype(np.int64))
            g.create_dataset("activity", data=np.eye(num_stages, dtype=bool)[stage])
            cols = (np.arange(T + 1), -np.arange(T + 1), np.full(T + 1, j))
            proc = np.stack([cols[c % 3] for c in range(len(process_signals))], 1).astype(np.float32)
            g.create_dataset("process", data=proc)
            episodes.append(dict(episode_id=j, episode_seed=seed + j, elapsed_steps=T))
    meta = dict(env_info=dict(env_id=env_id, env_kwargs={}), episodes=episodes, task_version=task_version,
                stage_names=[f"stage_{i}" for i in range(num_stages)], labels_aligned_with="obs",
                process_signals={name: "1" for name in process_signals})
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    return path
