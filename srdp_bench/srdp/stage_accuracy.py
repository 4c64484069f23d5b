"""Stage-inference accuracy of a trained SRDP checkpoint on held-out demonstrations.

    python -m srdp_bench.srdp.stage_accuracy --task coating --demos demos/coating-heldout/coating_expert.h5

Replays every trajectory's recorded observations through the policy's online stage inference exactly
as deployment runs it (``SRDPPolicy.observe_stage``: g_phi over the last L observations, then the
filter ``p_t ∝ softmax(g_phi) * T^T p_{t-1}``), step by step and without labels, and compares with the
demo's stage labels (the final "workflow done" label counts as the last stage). Nothing is simulated.

Reported (printed and written as JSON to ``--out``):

* ``filtered``: accuracy of ``argmax p_t`` (what SRDP conditions and constrains on), overall and per
  true stage (recall), with the confusion matrix ``[true][predicted]`` in steps;
* ``network``: accuracy of ``argmax g_phi`` alone (no filter);
* ``switch_delay_steps``: per true stage change, the steps until the filtered stage first equals the
  new stage (median and max; ``None`` entries where it never does before the next change).

Use demos recorded with seeds outside the training set (``python -m srdp_bench.demos --seed 1000``).
"""

from __future__ import annotations

import json
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch
import tyro

from srdp_bench.dataset import DemoDataset
from srdp_bench.diffusion.queue import ObsHistory


@dataclass
class StageAccuracyConfig:
    """Stage-inference accuracy of SRDP on held-out demonstrations (no simulation)."""

    task: str = "coating"
    """task name (its shipped srdp checkpoint is the default)"""
    demos: tuple[Path, ...] = ()
    """held-out demo files (default: demos/<task>-heldout/<task>_expert.h5)"""
    checkpoint: Optional[Path] = None
    """SRDP checkpoint (default: the shipped srdp_<task>.pt)"""
    out: Optional[Path] = None
    """JSON report (default: runs/stage_accuracy/srdp_<task>.json)"""


def _accuracy(pred: torch.Tensor, true: torch.Tensor, num_stages: int) -> dict:
    conf = torch.zeros(num_stages, num_stages, dtype=torch.long)
    conf.index_put_((true, pred), torch.ones_like(true), accumulate=True)
    per = {}
    for s in range(num_stages):
        n = int(conf[s].sum())
        per[s] = None if n == 0 else round(float(conf[s, s]) / n, 4)
    return dict(accuracy=round(float((pred == true).float().mean()), 4), per_stage=per, confusion=conf.tolist())


def _switch_delays(pred: torch.Tensor, true: torch.Tensor) -> list[int | None]:
    changes = (true[1:] != true[:-1]).nonzero().flatten() + 1
    ends = torch.cat([changes[1:], torch.tensor([len(true)])])
    out = []
    for c, e in zip(changes.tolist(), ends.tolist()):
        hit = (pred[c:e] == true[c]).nonzero()
        out.append(int(hit[0]) if hit.numel() else None)
    return out


@torch.no_grad()
def stage_accuracy(policy, ds: DemoDataset, num_stages: int, stage_names: list[str]) -> dict:
    """Run ``policy.observe_stage`` over every trajectory of ``ds`` (B = 1) and score it (see module doc)."""
    filt, net, true, delays = [], [], [], []
    starts = torch.cat([torch.zeros(1, dtype=torch.long), (ds.lengths + 1).cumsum(0)[:-1]])
    for start, T in zip(starts.tolist(), ds.lengths.tolist()):
        policy.reset(0)
        obs = ds.obs[start:start + T + 1]
        labels = ds.stage[start:start + T + 1].clamp(max=num_stages - 1)
        f_pred, n_pred = [], []
        hist = ObsHistory(policy.model.stage_history)     # g_phi's own window, for the unfiltered score
        for t in range(T + 1):
            post = policy.observe_stage(obs[t:t + 1])
            hist.push(obs[t:t + 1])
            f_pred.append(int(post.argmax(-1)))
            n_pred.append(int(policy.model.stage_logits(policy.normalizers["obs"].normalize(hist.get())).argmax(-1)))
        f_pred, n_pred = torch.tensor(f_pred), torch.tensor(n_pred)
        filt.append(f_pred), net.append(n_pred), true.append(labels)
        delays += _switch_delays(f_pred, labels)
    filt, net, true = torch.cat(filt), torch.cat(net), torch.cat(true)
    found = [d for d in delays if d is not None]
    report = dict(stage_names=stage_names, trajectories=ds.num_trajectories, steps=int(true.numel()),
                  filtered=_accuracy(filt, true, num_stages), network=_accuracy(net, true, num_stages),
                  switch_delay_steps=dict(changes=len(delays), missed=len(delays) - len(found),
                                          median=statistics.median(found) if found else None,
                                          max=max(found) if found else None))
    for key in ("filtered", "network"):
        report[key]["per_stage"] = {stage_names[s]: v for s, v in report[key]["per_stage"].items()}
    return report


def main(argv: list[str] | None = None) -> int:
    from srdp_bench.diffusion.checkpoint import default_checkpoint_path
    from srdp_bench.evaluation.rows import write_text_atomic
    from srdp_bench.policies import PolicyLoadError, make_policy
    from srdp_bench.tasks.task_config import load_task_config

    cfg = tyro.cli(StageAccuracyConfig, args=argv)
    try:
        stage_names = list(load_task_config(cfg.task).stage_names)
    except (KeyError, FileNotFoundError, ValueError) as exc:
        print(f"stage_accuracy: {exc}", file=sys.stderr)
        return 2
    demos = cfg.demos or (Path(f"demos/{cfg.task}-heldout/{cfg.task}_expert.h5"),)
    try:
        ds = DemoDataset(list(demos))
    except (FileNotFoundError, ValueError, OSError) as exc:
        print(f"stage_accuracy: {exc} (record held-out demos with `python -m srdp_bench.demos --task "
              f"{cfg.task} --n 8 --seed 1000 --out demos/{cfg.task}-heldout`)", file=sys.stderr)
        return 2
    try:
        policy = make_policy("srdp", None, cfg.task, cfg.checkpoint)
    except PolicyLoadError as exc:
        print(f"stage_accuracy: {exc}", file=sys.stderr)
        return 2
    report = stage_accuracy(policy, ds, len(stage_names), stage_names)
    report.update(task=cfg.task, demos=[dict(name=f.path.name, sha256=f.sha256) for f in ds.files],
                  checkpoint=str(cfg.checkpoint or default_checkpoint_path("srdp", cfg.task).name))
    out = cfg.out or Path(f"runs/stage_accuracy/srdp_{cfg.task}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out, json.dumps(report, indent=1) + "\n")
    f, n = report["filtered"], report["network"]
    print(f"{cfg.task}: {report['trajectories']} held-out trajectories, {report['steps']} steps")
    print(f"  filtered stage accuracy {f['accuracy']:.3f}; g_phi alone {n['accuracy']:.3f}")
    for name in stage_names:
        print(f"  {name:32s} filtered {f['per_stage'][name]}  g_phi {n['per_stage'][name]}")
    d = report["switch_delay_steps"]
    print(f"  stage changes {d['changes']}: switch delay median {d['median']} steps, max {d['max']}, "
          f"missed {d['missed']}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
