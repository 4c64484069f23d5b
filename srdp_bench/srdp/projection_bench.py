"""Timing of the (F, v) projection per chunk: ``python -m srdp_bench.srdp.projection_bench``.

Times ``ChunkProjector`` on one chunk at a time (B = 1, as a policy calls it per env) of horizon
H for a few kinds of input, on the calibrated law of a task, and prints per-chunk wall times
(median, p90, max) and how many QPs each needed. The kinds:

* ``smooth``: a chunk near the demonstrations' commands (slow drift, small noise): the rate limits
  do not bind; the closed-form path answers;
* ``noisy``: white noise of 25 % on F and v around a feasible point: some rate rows bind;
* ``jumps``: F and v uniform over (and beyond) the bands at every step: most rate rows bind;
* ``entry``: a smooth chunk far from the last executed step (6 N, 0.05 m/s): the first steps ramp;
* ``infeasible``: the last executed step at F = 0 (a stage start): the slack problem answers.

:func:`measure` returns the numbers for the bench command to report.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from srdp_bench.process_model import ProcessModel  # noqa: E402
from srdp_bench.srdp.constraints import ChunkProjector, ConstraintConfig  # noqa: E402

KINDS = ("smooth", "noisy", "jumps", "entry", "infeasible")


def _inputs(kind: str, model: ProcessModel, stage: str, H: int, n: int, g: torch.Generator):
    sp = model.spec(stage)
    F_star = 0.5 * (sp.force_band[0] + sp.force_band[1]) * 0.8
    v_star = model.law.feed_for(sp.target_ra, F_star, sp.spindle_rpm, stage)
    lo_F, hi_F = sp.force_band
    lo_v, hi_v = sp.feed_band
    out = []
    for _ in range(n):
        t = torch.arange(H, dtype=torch.float64)
        if kind in ("smooth", "entry", "infeasible"):
            F = F_star * (1 + 0.03 * torch.randn(1, generator=g, dtype=torch.float64) + 0.002 * t
                          + 0.01 * torch.randn(H, generator=g, dtype=torch.float64))
            v = v_star * (1 + 0.03 * torch.randn(1, generator=g, dtype=torch.float64)
                          + 0.01 * torch.randn(H, generator=g, dtype=torch.float64))
        elif kind == "noisy":
            F = F_star * (1 + 0.25 * torch.randn(H, generator=g, dtype=torch.float64))
            v = v_star * (1 + 0.25 * torch.randn(H, generator=g, dtype=torch.float64))
        else:
            F = lo_F * 0.8 + (hi_F * 1.2 - lo_F * 0.8) * torch.rand(H, generator=g, dtype=torch.float64)
            v = lo_v * 0.8 + (hi_v * 1.2 - lo_v * 0.8) * torch.rand(H, generator=g, dtype=torch.float64)
        prev = {"entry": (6.0, 0.05), "infeasible": (0.0, 0.0)}.get(kind, (float(F[0]), float(v[0])))
        out.append((F.clamp(min=0.1).unsqueeze(0), v.clamp(min=1e-3).unsqueeze(0),
                    torch.tensor([prev], dtype=torch.float64)))
    return out


def measure(task: str = "coating", horizon: int = 16, n: int = 200, kinds=KINDS, seed: int = 0,
            cfg: ConstraintConfig | None = None) -> dict[str, dict[str, float]]:
    """Per kind: median / p90 / max wall ms per chunk, mean QPs per chunk, infeasible fraction."""
    model = ProcessModel.load(task)
    table = model.table(dtype=torch.float64)
    cfg = cfg or ConstraintConfig(horizon=horizon)
    proj = ChunkProjector(cfg)
    stage = next(iter(model.stages))
    idx = torch.tensor([model.spec(stage).index])
    g = torch.Generator().manual_seed(seed)
    results = {}
    for kind in kinds:
        chunks = _inputs(kind, model, stage, cfg.horizon, n, g)
        proj(*chunks[0][:2], idx, table, chunks[0][2])           # warm-up: OSQP setup
        times, qps, flags = [], [], []
        for F, v, prev in chunks:
            t0 = time.perf_counter()
            res = proj(F, v, idx, table, prev)
            times.append((time.perf_counter() - t0) * 1e3)
            qps.append(int(res.iterations[0]))
            flags.append(bool(res.infeasible[0]))
        times.sort()
        results[kind] = dict(median_ms=statistics.median(times), p90_ms=times[int(0.9 * (len(times) - 1))],
                             max_ms=times[-1], mean_qps=sum(qps) / len(qps), infeasible=sum(flags) / len(flags))
    return results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m srdp_bench.srdp.projection_bench", description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="coating", choices=("coating", "inner"))
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("-n", type=int, default=200, help="chunks per kind")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    res = measure(args.task, args.horizon, args.n)
    print(f"projection per chunk (H={args.horizon}, B=1, task {args.task}, {args.n} chunks per kind)")
    print(f"  {'input':12s} {'median ms':>10s} {'p90 ms':>8s} {'max ms':>8s} {'QPs':>5s} {'infeasible':>10s}")
    for kind, r in res.items():
        print(f"  {kind:12s} {r['median_ms']:10.3f} {r['p90_ms']:8.3f} {r['max_ms']:8.3f} {r['mean_qps']:5.2f} "
              f"{r['infeasible']:10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
