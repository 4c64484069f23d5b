"""Time one 16-step chunk of a shipped checkpoint's denoiser under eager, frozen and torch.compile.

A developer's probe behind the note on torch.compile in docs/results.md (SRDP, Latency) (issue 20: a chunk p50 <= 20 ms on
one thread). Each variant runs the checkpoint's denoiser 16 times at batch one (the DDIM timesteps
of the policy, a fixed input), chunk by chunk in turn so that every variant sees the same machine
load; the medians are printed in ms with each variant's largest deviation from eager.

    .venv/bin/python scripts/denoiser_compile_probe.py [--checkpoint PATH] [--chunks 80]
        [--variants eager frozen compile compile-freezing compile-cpp]

``compile`` is ``torch.compile(dynamic=False)`` (inductor, default mode); ``compile-freezing`` adds
``torch._inductor.config.freezing`` (weights folded into the graph); ``compile-cpp`` adds the C++
wrapper as well (no Python between kernels). Each compiled variant is built in its own process, since
inductor's configuration is global. Needs a C++ compiler for the compiled variants.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
COMPILED = {"compile": {}, "compile-freezing": {"freezing": True},
            "compile-cpp": {"freezing": True, "cpp_wrapper": True}}
VARIANTS = ("eager", "frozen", *COMPILED)


def _load(checkpoint: Path):
    from srdp_bench.diffusion.checkpoint import load_checkpoint
    from srdp_bench.diffusion.policy import DiffusionPolicy
    payload = load_checkpoint(checkpoint)
    model = DiffusionPolicy.from_payload(payload, source=str(checkpoint)).model
    obs = torch.zeros(1, model.cfg.obs_horizon, *payload["obs_shape"])
    with torch.no_grad():
        cond = model.encode(obs)
    x = torch.randn(1, model.cfg.pred_horizon, model.action_dim, generator=torch.Generator().manual_seed(0))
    steps = [int(k) for k in model.scheduler.timesteps(model.cfg.num_inference_steps)]
    return model, cond, x, steps


def _runner(name: str, model, cond, x, steps):
    den = model.denoiser
    k0 = torch.full((1,), steps[0], dtype=torch.long)
    if name == "eager":
        return den
    if name == "frozen":
        with torch.no_grad():
            return model.frozen_denoiser.runner(x, k0, cond, None)
    import torch._inductor.config as inductor_config
    for key, value in COMPILED[name].items():
        setattr(inductor_config, key, value)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.compile(den, dynamic=False)


def _chunk(fn, cond, x, steps) -> torch.Tensor:
    y = x
    for k in steps:
        y = x + 0.1 * fn(y, torch.full((1,), k, dtype=torch.long), cond, None)
    return y


def measure(checkpoint: Path, variants: list[str], chunks: int) -> dict[str, dict]:
    """Interleaved chunk timings of ``variants`` in this process: {name: {p50_ms, max_abs_diff, build_s}}."""
    torch.set_num_threads(1)
    model, cond, x, steps = _load(checkpoint)
    out, fns = {}, {}
    with torch.inference_mode():
        ref = _chunk(model.denoiser, cond, x, steps)
        for name in variants:
            t = time.perf_counter()
            fns[name] = _runner(name, model, cond, x, steps)
            diff = (_chunk(fns[name], cond, x, steps) - ref).abs().max().item()   # the first call compiles
            out[name] = {"build_s": round(time.perf_counter() - t, 1), "max_abs_diff": diff, "ms": []}
        for _ in range(5):
            for fn in fns.values():
                _chunk(fn, cond, x, steps)
        for _ in range(chunks):
            for name, fn in fns.items():
                t = time.perf_counter()
                _chunk(fn, cond, x, steps)
                out[name]["ms"].append((time.perf_counter() - t) * 1e3)
    return {n: {"p50_ms": round(statistics.median(r.pop("ms")), 2), **r} for n, r in out.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=REPO / "srdp_bench/data/checkpoints/dp_coating.pt")
    ap.add_argument("--chunks", type=int, default=80)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS))
    ap.add_argument("--one-process", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    bad = [v for v in args.variants if v not in VARIANTS]
    if bad:
        ap.error(f"--variants {' '.join(bad)}: valid are {', '.join(VARIANTS)}")
    if not args.checkpoint.is_file():
        ap.error(f"--checkpoint {args.checkpoint}: no such file")
    if args.one_process:
        print(json.dumps(measure(args.checkpoint, args.variants, args.chunks)))
        return 0
    base = [v for v in args.variants if v not in COMPILED]
    groups = [base + [c] for c in args.variants if c in COMPILED] or [base]
    print(f"{args.checkpoint.name}: one 16-step chunk at batch one, one thread, {args.chunks} chunks per variant")
    for group in groups:
        res = subprocess.run([sys.executable, __file__, "--one-process", "--checkpoint", str(args.checkpoint),
                              "--chunks", str(args.chunks), "--variants", *group],
                             capture_output=True, text=True)
        if res.returncode:
            last = (res.stderr.strip().splitlines() or ["(no message)"])[-1]
            print(f"denoiser_compile_probe: variants {' '.join(group)} failed: {last}", file=sys.stderr)
            return 1
        rows = json.loads(res.stdout.strip().splitlines()[-1])
        ref = rows.get("frozen", {}).get("p50_ms")
        print("  " + "  |  ".join(f"{n} {r['p50_ms']:.1f} ms" + (f" ({r['p50_ms'] / ref:.2f}x frozen)" if ref else "")
                                + (f", built in {r['build_s']} s, max |diff| {r['max_abs_diff']:.1e}"
                                   if n in COMPILED else "") for n, r in rows.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
