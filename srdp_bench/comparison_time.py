"""The full comparison's wall time on one task: projected from the bench's timings, or measured.

Projection: every planned episode of the protocol costs its control steps times (the env's control
step + the policy's mean time per ``act`` call), spread over the workers. How many steps a learned
policy's episode takes depends on how it fails (a stuck stage runs to its time limit), so the
projection is a range: from the scripted expert's mean episode length, as measured by the bench,
up to the protocol's episode cap. Measured: the wall-clock that ``srdp-eval`` logged for a run
directory (:mod:`srdp_bench.evaluation.wall_clock`).
"""

from __future__ import annotations

from pathlib import Path


def project_comparison(env_ms_per_step: float, policy_ms_per_step: dict[str, float], *, episodes: int,
                       steps_low: float | None, steps_cap: int, workers: int) -> dict:
    """Projected wall seconds of ``episodes`` episodes per policy on ``workers`` workers, at
    ``steps_low`` (None: not measured) and at ``steps_cap`` control steps per episode."""
    if workers < 1 or episodes < 0 or steps_cap < 1:
        raise ValueError(f"need workers >= 1, episodes >= 0, steps_cap >= 1 (got {workers}, {episodes}, {steps_cap})")
    rows, low_total, cap_total = {}, 0.0, 0.0
    for name, pol_ms in policy_ms_per_step.items():
        per_step_s = (env_ms_per_step + pol_ms) / 1e3
        low = None if steps_low is None else episodes * steps_low * per_step_s / workers
        cap = episodes * steps_cap * per_step_s / workers
        rows[name] = {"ms_per_step": env_ms_per_step + pol_ms, "low_s": low, "cap_s": cap}
        low_total += low or 0.0
        cap_total += cap
    return {"episodes": episodes, "workers": workers, "steps_low": steps_low, "steps_cap": steps_cap,
            "env_ms_per_step": env_ms_per_step, "policies": rows,
            "total_low_s": None if steps_low is None else low_total, "total_cap_s": cap_total}


def render_projection(proj: dict, task: str, protocol: str) -> str:
    """The projection as printed lines (minutes)."""
    low = proj["steps_low"]
    head = (f"full comparison on {task} ({protocol} protocol: {proj['episodes']} episodes per policy, "
            f"{proj['workers']} workers), projected from this run's env step "
            f"({proj['env_ms_per_step']:.2f} ms) and each policy's ms per act call:")
    lo_col = f"at {low:.0f} steps (expert)" if low is not None else "at the expert's length"
    lines = [head, f"{'policy':<20}{'ms/step':>9}{lo_col:>28}{'at ' + str(proj['steps_cap']) + ' steps (cap)':>24}"]
    fmt = lambda s: "not measured" if s is None else f"{s / 60:.1f} min"
    for name, r in proj["policies"].items():
        lines.append(f"{name:<20}{r['ms_per_step']:>9.2f}{fmt(r['low_s']):>28}{fmt(r['cap_s']):>24}")
    lines.append(f"{'all of them':<20}{'':>9}{fmt(proj['total_low_s']):>28}{fmt(proj['total_cap_s']):>24}")
    return "\n".join(lines)


def render_measured(root: Path) -> str:
    """The wall-clock ``srdp-eval`` logged under ``root``, as one line."""
    from srdp_bench.evaluation.wall_clock import measured_total

    m = measured_total(root)
    if m is None:
        return f"{root}: no wall-clock logged (a run of an srdp-eval older than this log, or none yet)"
    workers = "/".join(str(w) for w in m["workers"])
    return (f"measured: {root} ran {m['episodes']} episodes in {m['elapsed_s'] / 60:.1f} min of wall-clock "
            f"over {m['invocations']} invocation(s) on {workers} worker(s)")
