"""``bc-mlp``: behaviour cloning with a small MLP, the worked example of ``docs/adding-a-baseline.md``.

The whole baseline is this file: a :class:`~srdp_bench.policies.Policy`, a factory registered with
``@register_policy("bc-mlp")``, a checkpoint format and its own training entry point:

    python -m srdp_bench.baselines.bc_mlp --task coating --demos demos/coating \\
        --out srdp_bench/data/checkpoints/bc-mlp_coating.pt
    python -m srdp_bench.eval --policy bc-mlp --task coating --quick

Model: the last ``obs_horizon`` flat state observations (edge-padded at the episode start), min-max
normalised to [-1, 1], through an MLP to the next action (18-d, normalised the same way), trained
with MSE on every (observation history, action) pair of the demonstrations (``python -m
srdp_bench.demos``: ManiSkill ``.h5`` with ``traj_k/obs`` (T+1, D) and ``traj_k/actions`` (T, A)).
At run time the prediction is clipped to the demonstrated action range and de-normalised. No action
chunking, no stage model: it is a reference point, not a contender.

Checkpoint (``torch.save`` of tensors and plain values; loads with ``weights_only=True``): ``format``,
``format_version``, ``policy``, ``task``, ``env_id``, ``obs_dim``, ``action_dim``, ``obs_horizon``,
``hidden``, ``normalizer`` (``obs_min``/``obs_max``/``action_min``/``action_max``), ``model``
(state dict), ``meta`` (demo files and their SHA-256, training settings and losses, versions, the
command). Default: ``srdp_bench/data/checkpoints/bc-mlp_<task>.pt`` (package data).
"""

from __future__ import annotations

if __name__ == "__main__":  # `python -m srdp_bench.baselines.bc_mlp`: run the CLI of the imported module,
    import sys              # so that the policy registers once (the package import registered it already)

    from srdp_bench.baselines.bc_mlp import main as _main

    sys.exit(_main())

import collections
import io
import math
import sys
import time
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch import nn

from srdp_bench.atomic_io import atomic_write_bytes
from srdp_bench.policies import Policy, PolicyLoadError, register_policy

NAME = "bc-mlp"
FORMAT = "srdp-bench-bc-mlp"
FORMAT_VERSION = 1


def default_checkpoint(task: str) -> Path:
    """The shipped checkpoint the factory loads when the user gives none."""
    return Path(str(resources.files("srdp_bench"))) / "data" / "checkpoints" / f"{NAME}_{task}.pt"


# ----------------------------------------------------------------------------- model
class MinMax:
    """x -> [-1, 1] per dimension; constant dimensions map to 0."""

    def __init__(self, lo: torch.Tensor, hi: torch.Tensor):
        self.lo, self.hi = lo.float(), hi.float()
        span = self.hi - self.lo
        self.span = torch.where(span > 1e-6, span, torch.ones_like(span))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return 2.0 * (x - self.lo) / self.span - 1.0

    def denormalize(self, y: torch.Tensor) -> torch.Tensor:
        return (y + 1.0) * 0.5 * self.span + self.lo


def build_mlp(in_dim: int, out_dim: int, hidden: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.GELU()]
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class BCMLPPolicy(Policy):
    """Batched: ``act(obs (B, D)) -> (B, A)``; keeps the last ``obs_horizon`` observations."""

    def __init__(self, model: nn.Module, obs_norm: MinMax, act_norm: MinMax, obs_horizon: int, *,
                 checkpoint_path: Path | None = None):
        self.model = model.eval()
        self.obs_norm, self.act_norm = obs_norm, act_norm
        self.obs_horizon = int(obs_horizon)
        self.history: collections.deque = collections.deque(maxlen=self.obs_horizon)
        self.checkpoint_path = checkpoint_path     # what was loaded (provenance)

    def reset(self, seed: int | None = None) -> None:
        self.history.clear()

    @torch.no_grad()
    def act(self, obs) -> torch.Tensor:
        if isinstance(obs, dict):
            raise TypeError("bc-mlp needs flat state observations (obs_mode='state'), got a dict")
        obs = torch.as_tensor(obs, dtype=torch.float32)
        if obs.dim() == 1:
            obs = obs.unsqueeze(0)
        if not self.history:
            self.history.extend([obs] * self.obs_horizon)      # edge padding, as in training
        else:
            self.history.append(obs)
        x = torch.cat([self.obs_norm.normalize(o) for o in self.history], dim=-1)
        y = self.model(x).clamp(-1.0, 1.0)
        return self.act_norm.denormalize(y)


# ----------------------------------------------------------------------------- checkpoint
def load_checkpoint(path: Path | str) -> dict:
    """The checkpoint dict; :class:`PolicyLoadError` naming the file if it is missing, unreadable or not ours."""
    path = Path(path)
    if not path.is_file():
        raise PolicyLoadError(f"bc-mlp checkpoint {path} does not exist")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds for a corrupt file
        raise PolicyLoadError(f"bc-mlp checkpoint {path} cannot be read: {type(exc).__name__}: {exc}") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        fmt = ck.get("format") if isinstance(ck, dict) else None
        raise PolicyLoadError(f"{path} is not a bc-mlp checkpoint (format {fmt!r})")
    if ck.get("format_version") != FORMAT_VERSION:
        raise PolicyLoadError(f"bc-mlp checkpoint {path} has format version {ck.get('format_version')}, "
                              f"this code reads {FORMAT_VERSION}")
    missing = [k for k in ("obs_dim", "action_dim", "obs_horizon", "hidden", "normalizer", "model") if k not in ck]
    if missing:
        raise PolicyLoadError(f"bc-mlp checkpoint {path} lacks {', '.join(missing)}")
    return ck


def policy_from_checkpoint(ck: dict, path: Path | None = None) -> BCMLPPolicy:
    n = ck["normalizer"]
    model = build_mlp(ck["obs_dim"] * ck["obs_horizon"], ck["action_dim"], tuple(ck["hidden"]))
    try:
        model.load_state_dict({k: v.float() for k, v in ck["model"].items()})
    except (RuntimeError, AttributeError) as exc:
        raise PolicyLoadError(f"bc-mlp checkpoint {path}: weights do not fit the network it describes ({exc})") from None
    return BCMLPPolicy(model, MinMax(n["obs_min"], n["obs_max"]), MinMax(n["action_min"], n["action_max"]),
                       ck["obs_horizon"], checkpoint_path=path)


def _check_env(ck: dict, env, path: Path) -> None:
    u = getattr(env, "unwrapped", env)
    obs_space = getattr(u, "single_observation_space", None)
    act_space = getattr(u, "single_action_space", None)
    if obs_space is not None and getattr(obs_space, "shape", None) and tuple(obs_space.shape) != (ck["obs_dim"],):
        raise PolicyLoadError(f"bc-mlp checkpoint {path} expects {ck['obs_dim']}-d observations, "
                              f"the env gives {tuple(obs_space.shape)}")
    if act_space is not None and getattr(act_space, "shape", None) and act_space.shape[-1] != ck["action_dim"]:
        raise PolicyLoadError(f"bc-mlp checkpoint {path} predicts {ck['action_dim']}-d actions, "
                              f"the env takes {act_space.shape[-1]}")
    spec = getattr(u, "spec", None)
    want = (ck.get("env_id") or "").split(":")[-1]
    if spec is not None and want and spec.id.split(":")[-1] != want:
        raise PolicyLoadError(f"bc-mlp checkpoint {path} was trained on {want}, not {spec.id}")


@register_policy(NAME)
def make_bc_mlp(env, task: str, checkpoint: Path | None) -> BCMLPPolicy:
    path = Path(checkpoint) if checkpoint is not None else default_checkpoint(task)
    if checkpoint is None and not path.is_file():
        raise PolicyLoadError(f"no shipped bc-mlp checkpoint for task {task!r}: looked for {path}; train one with "
                              f"`python -m srdp_bench.baselines.bc_mlp --task {task} --out {path}` or pass --checkpoint")
    ck = load_checkpoint(path)
    if ck.get("task") not in (None, task):
        raise PolicyLoadError(f"bc-mlp checkpoint {path} is for task {ck.get('task')!r}, not {task!r}")
    _check_env(ck, env, path)
    return policy_from_checkpoint(ck, path)


# ----------------------------------------------------------------------------- training
@dataclass
class TrainConfig:
    """Train the bc-mlp baseline on scripted-expert demonstrations."""

    task: str = "coating"
    """task name (coating, inner)"""
    demos: tuple[Path, ...] = ()
    """demo .h5 files or folders holding them (default: demos/<task>)"""
    out: Optional[Path] = None
    """checkpoint file to write (default: runs/train/bc-mlp_<task>.pt; the shipped one is
    srdp_bench/data/checkpoints/bc-mlp_<task>.pt)"""
    steps: int = 4000
    """optimizer steps"""
    batch_size: int = 512
    lr: float = 1e-3
    """peak learning rate (AdamW, cosine decay to 0)"""
    weight_decay: float = 1e-4
    hidden: tuple[int, ...] = (256, 256)
    """hidden layer widths"""
    obs_horizon: int = 2
    """observations the MLP sees (the current one and the ones before it)"""
    val_fraction: float = 0.1
    """share of trajectories held out for the validation loss"""
    max_trajectories: int = 0
    """use the first N trajectories (0: all)"""
    seed: int = 0
    num_threads: int = 1
    """torch threads (one is fastest for this small MLP on a shared 2-core machine: 6 ms/step against 37)"""
    log_every: int = 500


def demo_files(paths: tuple[Path, ...], task: str) -> list[Path]:
    paths = paths or (Path("demos") / task,)
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(p.glob("*.h5"))
        elif p.is_file():
            files.append(p)
        else:
            raise FileNotFoundError(f"demo path {p} does not exist (make demos with `python -m srdp_bench.demos --task {task}`)")
    if not files:
        raise FileNotFoundError(f"no .h5 demo files in {', '.join(map(str, paths))}")
    return files


def load_pairs(files: list[Path], obs_horizon: int, max_trajectories: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per trajectory: (inputs (T, H*D) of stacked raw observations, actions (T, A))."""
    import h5py

    trajs = []
    for f in files:
        with h5py.File(f, "r") as h:
            keys = sorted((k for k in h if k.startswith("traj_")), key=lambda k: int(k.split("_")[1]))
            for k in keys:
                if max_trajectories and len(trajs) >= max_trajectories:
                    break
                obs = np.asarray(h[k]["obs"], dtype=np.float32)
                act = np.asarray(h[k]["actions"], dtype=np.float32)
                if obs.ndim != 2 or act.ndim != 2 or len(obs) != len(act) + 1:
                    raise ValueError(f"{f}:{k}: expected obs (T+1, D) and actions (T, A), got {obs.shape}, {act.shape}")
                T = len(act)
                idx = np.arange(T)[:, None] + np.arange(-obs_horizon + 1, 1)[None]     # (T, H)
                hist = obs[np.clip(idx, 0, None)]                                         # (T, H, D)
                trajs.append((hist, act))
    if not trajs:
        raise ValueError(f"no trajectories in {', '.join(map(str, files))}")
    return trajs


def train(cfg: TrainConfig, log=print) -> dict:
    """Fit the MLP, write ``cfg.out``; returns the training summary."""
    from srdp_bench import provenance

    out = Path(cfg.out) if cfg.out is not None else Path("runs/train") / f"{NAME}_{cfg.task}.pt"
    if cfg.steps < 1 or cfg.batch_size < 1 or cfg.obs_horizon < 1 or not 0 <= cfg.val_fraction < 1:
        raise ValueError("need steps >= 1, batch_size >= 1, obs_horizon >= 1 and 0 <= val_fraction < 1")
    torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    t0 = time.perf_counter()
    files = demo_files(cfg.demos, cfg.task)
    trajs = load_pairs(files, cfg.obs_horizon, cfg.max_trajectories)
    n_val = int(round(len(trajs) * cfg.val_fraction)) if len(trajs) > 1 else 0
    train_t, val_t = trajs[: len(trajs) - n_val], trajs[len(trajs) - n_val:]
    hist = torch.from_numpy(np.concatenate([h for h, _ in train_t]))      # (N, H, D)
    act = torch.from_numpy(np.concatenate([a for _, a in train_t]))       # (N, A)
    D, A = hist.shape[-1], act.shape[-1]
    obs_norm = MinMax(hist.reshape(-1, D).min(0).values, hist.reshape(-1, D).max(0).values)
    act_norm = MinMax(act.min(0).values, act.max(0).values)

    def inputs(h):
        return obs_norm.normalize(h).reshape(len(h), -1)

    x, y = inputs(hist), act_norm.normalize(act)
    if val_t:
        xv = inputs(torch.from_numpy(np.concatenate([h for h, _ in val_t])))
        yv = act_norm.normalize(torch.from_numpy(np.concatenate([a for _, a in val_t])))
    load_s = time.perf_counter() - t0
    log(f"bc-mlp: {len(train_t)} train / {len(val_t)} val trajectories, {len(x)} pairs, obs {D} x {cfg.obs_horizon}, "
        f"action {A}; data loaded in {load_s:.1f} s")

    model = build_mlp(D * cfg.obs_horizon, A, tuple(cfg.hidden))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s / cfg.steps, 1.0))))
    g = torch.Generator().manual_seed(cfg.seed)
    loss_fn = nn.MSELoss()

    def val_loss() -> float | None:
        if not val_t:
            return None
        model.eval()
        with torch.no_grad():
            v = float(loss_fn(model(xv).clamp(-1, 1), yv))
        model.train()
        return v

    t1 = time.perf_counter()
    running = None
    for step in range(1, cfg.steps + 1):
        idx = torch.randint(0, len(x), (cfg.batch_size,), generator=g)
        loss = loss_fn(model(x[idx]), y[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        lv = float(loss.detach())
        running = lv if running is None else 0.98 * running + 0.02 * lv
        if step % cfg.log_every == 0 or step == cfg.steps:
            v = val_loss()
            log(f"  step {step}/{cfg.steps}  train {running:.5f}" + (f"  val {v:.5f}" if v is not None else "") +
                f"  ({time.perf_counter() - t1:.1f} s)")
    train_s = time.perf_counter() - t1
    model.eval()
    final_val = val_loss()
    with torch.no_grad():
        final_train = float(loss_fn(model(x).clamp(-1, 1), y))

    summary = {"trajectories": {"train": len(train_t), "val": len(val_t)}, "pairs": len(x),
               "train_loss": final_train, "val_loss": final_val, "load_s": round(load_s, 2),
               "train_s": round(train_s, 2), "wall_s": round(time.perf_counter() - t0, 2)}
    meta = {"data": [{"path": provenance.shareable_path(f), "sha256": provenance.sha256_file(f)} for f in files],
            "train_config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
            "summary": summary, "versions": provenance.versions(), "git": provenance.git_state(),
            "command": provenance.command(module="srdp_bench.baselines.bc_mlp")}
    meta["train_config"]["demos"] = [provenance.shareable_path(p) for p in cfg.demos]
    meta["train_config"]["out"] = provenance.shareable_path(out)
    ck = {"format": FORMAT, "format_version": FORMAT_VERSION, "policy": NAME, "task": cfg.task,
          "env_id": _env_id(cfg.task, files), "obs_dim": int(D), "action_dim": int(A), "obs_horizon": cfg.obs_horizon,
          "hidden": list(cfg.hidden),
          "normalizer": {"obs_min": obs_norm.lo, "obs_max": obs_norm.hi, "action_min": act_norm.lo, "action_max": act_norm.hi},
          "model": {k: v.detach().clone() for k, v in model.state_dict().items()}, "meta": meta}
    _save(out, ck)
    log(f"bc-mlp: wrote {out} ({out.stat().st_size / 1024:.0f} KiB); train loss {final_train:.5f}"
        + (f", val loss {final_val:.5f}" if final_val is not None else "") + f"; {summary['wall_s']:.1f} s in all")
    return summary


def _env_id(task: str, files: list[Path]) -> str | None:
    import json

    meta = files[0].with_suffix(".json")
    if meta.is_file():
        try:
            return json.loads(meta.read_text())["env_info"]["env_id"]
        except (KeyError, ValueError, TypeError):
            pass
    try:
        from srdp_bench.tasks import TASK_ENV_IDS

        return TASK_ENV_IDS.get(task)
    except ImportError:
        return None


def _save(path: Path, ck: dict) -> None:
    """torch.save, written atomically (a crash never leaves half a checkpoint)."""
    buf = io.BytesIO()
    torch.save(ck, buf)
    atomic_write_bytes(path, buf.getvalue())


def main(argv: list[str] | None = None) -> int:
    import tyro

    cfg = tyro.cli(TrainConfig, args=sys.argv[1:] if argv is None else argv,
                   prog="python -m srdp_bench.baselines.bc_mlp")
    try:
        train(cfg)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0
