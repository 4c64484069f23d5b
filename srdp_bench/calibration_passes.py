"""Calibration passes: episodes of the scripted expert with fixed process commands, one record per
process stage (see :mod:`srdp_bench.calibrate` for the method and the file).

This module runs the env (a tool on the task side of the policy boundary): ``run_passes`` drives
it with ``make_expert(..., process_override=...)`` and reads the stage signals from ``info``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from srdp_bench.law_fit import LawFit, dose, fit_log_linear

if TYPE_CHECKING:
    from srdp_bench.calibrate import CalibrateConfig

CALIBRATION_EPISODE_STEPS = 10_000   # cap of a pass episode; it ends when its process stages are judged, far sooner


def episode_plan(points: Sequence[tuple[float, float, float]], stages: Sequence[str], repeats: int = 1
                 ) -> list[dict[str, tuple[float, float, float]]]:
    """Overrides per episode such that every stage sees every point ``repeats`` times. Points are
    ordered by feed; even-numbered stages walk the order forward, odd ones backward, so a slow pass
    in one stage shares its episode with a fast pass in the next."""
    order = sorted(points, key=lambda p: (p[1], p[0], p[2]))
    plan = []
    for _ in range(repeats):
        for e in range(len(order)):
            plan.append({st: order[e] if j % 2 == 0 else order[len(order) - 1 - e] for j, st in enumerate(stages)})
    return plan


@dataclass
class PassRecord:
    """One process stage of one calibration episode (units N, m/s, rpm, um, s)."""

    episode: int
    seed: int
    stage: str
    F_cmd: float
    v_cmd: float
    omega_cmd: float
    F: float = float("nan")          # achieved mean normal force while engaged (stage signal)
    v: float = float("nan")          # achieved mean feed while polishing (stage signal)
    F_med: float = float("nan")      # median of the per-step force over the stage's polishing steps
    v_med: float = float("nan")      # median of the per-step feed over those steps
    omega: float = float("nan")      # mean spindle speed over the stage's polishing steps
    log_ra: float = float("nan")     # mean over measurement points of log Ra at the stage's end
    log_ra_std: float = float("nan")  # std over the points
    ra_initial: float = float("nan")  # mean Ra at the points at reset (diagnostic)
    n_points: int = 0
    coverage: float = float("nan")
    duration: float = 0.0            # s the stage was current
    done: bool = False
    flags: list[str] = field(default_factory=list)
    included: bool = False
    reason: str = ""                 # why it is out of the fit ("" when included)


def judge(rec: PassRecord, min_dose: float = 0.0) -> None:
    """Set ``rec.included`` and ``rec.reason``: the rules that keep a pass out of the fit."""
    if not rec.done:
        rec.reason = "stage did not end within the episode"
    elif "timeout" in rec.flags:
        rec.reason = "stage ended by timeout"
    elif "under_covered" in rec.flags:
        rec.reason = "stage ended under-covered"
    elif not (rec.F > 0 and rec.v > 0 and rec.omega > 0 and rec.F_med > 0 and rec.v_med > 0
              and math.isfinite(rec.log_ra)):
        rec.reason = "no polishing measured"
    elif dose(rec.F_cmd, rec.v_cmd, rec.omega_cmd) < min_dose:
        rec.reason = f"dose below min_dose {min_dose:g}"
    else:
        rec.reason = ""
    rec.included = rec.reason == ""


def run_passes(cfg: CalibrateConfig, log=print) -> tuple[list[PassRecord], dict]:
    """Run the planned episodes; returns the per-stage records and env facts (version, refs, stages)."""
    import gymnasium as gym
    import torch

    import srdp_bench.tasks  # noqa: F401  (registers the envs)
    from srdp_bench.tasks import TASK_ENV_IDS, make_expert
    from srdp_bench.tasks.task_config import PROCESS_KINDS

    torch.set_num_threads(cfg.threads)
    # no stage of a pass may end on the clock before the expert finishes it, nor the episode on its cap
    env = gym.make(TASK_ENV_IDS[cfg.task], obs_mode="state", sim_backend="physx_cpu", render_backend="none",
                   stage_time_limit=cfg.stage_time_limit, max_episode_steps=CALIBRATION_EPISODE_STEPS)
    u = env.unwrapped
    proc = [st for st in u.cfg.stages if st.kind in PROCESS_KINDS]
    names = [st.name for st in proc]
    plan = episode_plan(cfg.grid(), names, cfg.repeats)[: cfg.num_episodes()]
    raw_names, flag_names = list(u.raw_names), list(u.tracker.flag_names)
    records: list[PassRecord] = []
    try:
        for e, overrides in enumerate(plan):
            seed = cfg.seed + e
            t0 = time.perf_counter()
            obs, info = env.reset(seed=seed)
            expert = make_expert(u, seed=seed, process_override=overrides)
            recs = {st.name: PassRecord(episode=e, seed=seed, stage=st.name, F_cmd=overrides[st.name][0],
                                        v_cmd=overrides[st.name][1], omega_cmd=overrides[st.name][2]) for st in proc}
            ra0 = {st.name: info[f"ra_points_{st['region']}"][0].double() for st in proc}
            rpm_sum = {n: 0.0 for n in names}
            rpm_n = {n: 0 for n in names}
            f_steps = {n: [] for n in names}
            v_steps = {n: [] for n in names}
            steps = 0
            while True:
                obs, _, term, trunc, info = env.step(expert.act(obs, info))
                steps += 1
                cur = int(info["stage"][0])
                for st in proc:
                    rec = recs[st.name]
                    if rec.done:
                        continue
                    if cur == st.index:
                        rec.duration += u.cfg.dt
                        if bool(info["activity"][0, st.index]):
                            rpm_sum[st.name] += float(info["spindle_rpm"][0])
                            rpm_n[st.name] += 1
                            f_steps[st.name].append(float(info["force"][0]))
                            v_steps[st.name].append(float(info["feed"][0]))
                    if bool(info["stage_done"][0, st.index]):
                        rec.done = True
                        sig = dict(zip(raw_names, info["stage_signals"][0, st.index].tolist()))
                        rec.flags = [f for f, on in zip(flag_names, info["stage_flags"][0, st.index].tolist()) if on]
                        ra = info[f"ra_points_{st['region']}"][0].double()
                        rec.F, rec.v = float(sig["mean_force"]), float(sig["mean_feed"])
                        rec.coverage = float(sig["coverage"])
                        rec.omega = rpm_sum[st.name] / rpm_n[st.name] if rpm_n[st.name] else float("nan")
                        if f_steps[st.name]:
                            rec.F_med = float(np.median(f_steps[st.name]))
                            rec.v_med = float(np.median(v_steps[st.name]))
                        lr = torch.log(ra.clamp(min=1e-9))
                        rec.log_ra, rec.log_ra_std = float(lr.mean()), float(lr.std()) if len(lr) > 1 else 0.0
                        rec.ra_initial, rec.n_points = float(ra0[st.name].mean()), int(len(ra))
                if all(r.done for r in recs.values()) or bool(term.any()) or bool(trunc.any()):
                    break
            for rec in recs.values():
                judge(rec, cfg.min_dose)
                records.append(rec)
            if not cfg.quiet:
                parts = [f"{r.stage}: cmd F={r.F_cmd:g} v={r.v_cmd:g} w={r.omega_cmd:g} -> F={r.F:.2f} v={r.v:.4f} "
                         f"w={r.omega:.0f} Ra={math.exp(r.log_ra) if math.isfinite(r.log_ra) else float('nan'):.3f}"
                         + ("" if r.included else f" [out: {r.reason}]") for r in recs.values()]
                log(f"[{e + 1}/{len(plan)}] seed {seed} {steps} steps {time.perf_counter() - t0:.1f} s | "
                    + " | ".join(parts), flush=True)
        facts = dict(env_id=TASK_ENV_IDS[cfg.task], task_version=str(u.cfg.version), stages=names,
                     refs=(float(u.law.F_ref), float(u.law.omega_ref), float(u.law.v_ref)),
                     max_episode_steps=CALIBRATION_EPISODE_STEPS)
    finally:
        env.close()
    return records, facts


def fit_records(records: Sequence[PassRecord], stages: Sequence[str], refs, regressors: str = "achieved") -> LawFit:
    """Fit the included records (``regressors``: achieved means, per-step medians or the commands)."""
    use = [r for r in records if r.included]
    if regressors == "achieved":
        F, w, v = [r.F for r in use], [r.omega for r in use], [r.v for r in use]
    elif regressors == "median":
        F, w, v = [r.F_med for r in use], [r.omega for r in use], [r.v_med for r in use]
    else:
        F, w, v = [r.F_cmd for r in use], [r.omega_cmd for r in use], [r.v_cmd for r in use]
    return fit_log_linear([r.stage for r in use], F, w, v, [r.log_ra for r in use], refs, stages=stages,
                          clusters=[r.episode for r in use])
