"""``python -m srdp_bench.fit --checkpoint CK --demos FILE.h5``: how closely a policy fits demonstrations, open loop.

For demonstration windows (optionally of one stage, optionally only where the expert's spindle is
on), the policy predicts a chunk from the window's recorded observation history, as it would at
deployment (its own stage inference, guidance and projection included), and the chunk's first
``Ta`` actions are compared with what the expert did at those steps:

* each arm's position target, horizontal (world x, y) and vertical distance, in mm: at the first
  step and averaged over the ``Ta`` executed steps (median and 90th percentile over the windows);
* each tool mode (spindle, gripper, vacuum): the fraction of executed steps on which the policy's
  on/off command differs from the expert's.

On the policy's own training demonstrations this is its fit; on held-out demonstrations (other
seeds) its generalisation. It needs no simulator, so it runs in seconds where an evaluation takes
minutes. Each chunk is predicted with the policy freshly reset (no history beyond the window, no
previous chunk). Sampling uses a fixed seed per batch of windows.
"""

from __future__ import annotations

import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

from srdp_bench.evaluation.metrics import quantile
from srdp_bench.tasks.task_spec import ACTION_LAYOUT as LAYOUT

ARMS = {"left": LAYOUT.p_left, "right": LAYOUT.p_right}
TOOL_MODES = {"spindle": LAYOUT.spindle, "gripper": LAYOUT.grip, "vacuum": LAYOUT.vacuum}


@dataclass
class FitConfig:
    """Open-loop fit of a diffusion-policy checkpoint on demonstration windows."""

    checkpoint: Path
    """a checkpoint written by srdp-train (an export, final.pt or last.pt)"""
    demos: tuple[Path, ...]
    """demonstration files (srdp-demos) of the checkpoint's task"""
    stage: str | None = None
    """only windows whose current stage is this one (a stage name; default: every window)"""
    spindle_on: bool = False
    """only windows where the expert's spindle command is on (where it polishes)"""
    windows: int = 400
    """windows drawn at random (seed 0) from those selected"""
    batch: int = 50
    """windows predicted together"""
    seed: int = 0


def load_policy(path: Path):
    """The policy a checkpoint holds, built without an env (its trainer's policy class)."""
    import srdp_bench.baselines  # noqa: F401  (registers the trainers)
    from srdp_bench.diffusion.checkpoint import load_checkpoint
    from srdp_bench.training import get_trainer

    payload = load_checkpoint(path)
    return get_trainer(payload["policy"]).policy_cls.from_payload(payload, source=str(path)), payload


def measure_fit(cfg: FitConfig) -> dict:
    """The figures the module docstring lists, as a dict (mm and fractions)."""
    from srdp_bench.dataset import DemoDataset

    policy, payload = load_policy(cfg.checkpoint)
    mc = policy.cfg
    stages = list(payload["meta"].get("stage_names") or [])
    stage_idx = None
    if cfg.stage is not None:
        if cfg.stage not in stages:
            raise ValueError(f"--stage {cfg.stage}: not a stage of the checkpoint's task; valid: {', '.join(stages)}")
        stage_idx = [stages.index(cfg.stage)]
    ds = DemoDataset(list(cfg.demos), mc.obs_horizon, mc.pred_horizon, stages=stage_idx)
    if ds.obs_dim != int(payload["obs_shape"][0]) or ds.action_dim != int(payload["action_dim"]):
        raise ValueError(f"--demos: windows of {ds.obs_dim} observations and {ds.action_dim}-d actions, the checkpoint "
                         f"{cfg.checkpoint} takes {tuple(payload['obs_shape'])} and {payload['action_dim']}")
    pick = torch.arange(len(ds))
    if cfg.spindle_on:
        pick = pick[ds.get_batch(pick)["action"][:, 0, LAYOUT.spindle] > 0]
    if not len(pick):
        raise ValueError("no demonstration window matches --stage / --spindle-on")
    g = torch.Generator().manual_seed(cfg.seed)
    pick = pick[torch.randperm(len(pick), generator=g)[: cfg.windows]]
    Ta = mc.action_horizon
    per: dict[str, list[float]] = {}
    for start in range(0, len(pick), cfg.batch):
        b = ds.get_batch(pick[start:start + cfg.batch])
        policy.reset(seed=cfg.seed + start)
        with torch.no_grad():
            chunk = policy.predict_chunk(b["obs"].float())[:, :Ta]
        want = b["action"].float()[:, :Ta]
        for arm, sl in ARMS.items():
            d = (chunk[..., sl] - want[..., sl]) * 1e3
            horiz, vert = d[..., :2].norm(dim=-1), d[..., 2].abs()
            per.setdefault(f"{arm}_horizontal_first_mm", []).extend(horiz[:, 0].tolist())
            per.setdefault(f"{arm}_horizontal_mm", []).extend(horiz.mean(1).tolist())
            per.setdefault(f"{arm}_vertical_mm", []).extend(vert.mean(1).tolist())
        for mode, i in TOOL_MODES.items():
            per.setdefault(f"{mode}_disagree", []).extend(((chunk[..., i] > 0) != (want[..., i] > 0)).float().mean(1).tolist())
    out = {"checkpoint": str(cfg.checkpoint), "policy": payload["policy"], "windows": len(pick), "stage": cfg.stage,
           "spindle_on": cfg.spindle_on}
    for key, xs in per.items():
        if key.endswith("_mm"):
            out[key] = {"p50": quantile(xs, 0.5), "p90": quantile(xs, 0.9)}
        else:
            out[key] = statistics.fmean(xs)
    return out


def format_fit(res: dict) -> str:
    lines = [f"{res['policy']} {res['checkpoint']}: {res['windows']} windows"
             f"{' of ' + res['stage'] if res['stage'] else ''}{' (expert spindle on)' if res['spindle_on'] else ''}",
             f"{'target error mm':<28}{'p50':>8}{'p90':>8}"]
    for key, v in res.items():
        if isinstance(v, dict):
            lines.append(f"{key[:-3]:<28}{v['p50']:>8.2f}{v['p90']:>8.2f}")
    lines.append("tool mode disagreement: " + ", ".join(f"{m} {res[m + '_disagree']:.3f}" for m in TOOL_MODES))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(FitConfig, args=argv, prog="python -m srdp_bench.fit")
    torch.set_num_threads(1)
    from srdp_bench.policies import PolicyLoadError

    try:
        if cfg.windows < 1 or cfg.batch < 1:
            raise ValueError("need --windows >= 1 and --batch >= 1")
        print(format_fit(measure_fit(cfg)))
    except (ValueError, FileNotFoundError, PolicyLoadError) as e:
        print(f"srdp_bench.fit: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
