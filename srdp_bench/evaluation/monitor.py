"""Constraint monitoring of the executed (F, v, omega) on process-stage steps, per stage (see
:mod:`srdp_bench.evaluation.runner`)."""

from __future__ import annotations

import math

import numpy as np

from srdp_bench.tasks.task_config import PROCESS_KINDS

from .task_info import VIOLATIONS, TaskInfo, _r


class _Stat:
    __slots__ = ("n", "s", "ss", "lo", "hi")

    def __init__(self):
        self.n, self.s, self.ss, self.lo, self.hi = 0, 0.0, 0.0, math.inf, -math.inf

    def add(self, x: float) -> None:
        if not math.isfinite(x):
            return
        self.n += 1
        self.s += x
        self.ss += x * x
        self.lo = min(self.lo, x)
        self.hi = max(self.hi, x)

    def to_dict(self) -> dict:
        if self.n == 0:
            return {"n": 0, "mean": None, "std": None, "min": None, "max": None}
        m = self.s / self.n
        var = max(self.ss / self.n - m * m, 0.0)
        return {"n": self.n, "mean": _r(m), "std": _r(math.sqrt(var)), "min": _r(self.lo), "max": _r(self.hi)}


class ProcessMonitor:
    """Executed-command statistics and feasible-set violations per polish/chamfer stage."""

    def __init__(self, info: TaskInfo):
        self.info = info
        self.layout = info.spec.action
        self.prev: tuple[float, float] | None = None   # (F, v) commanded at the previous step
        self.stats: dict[int, dict] = {}

    def _stage(self, s: int) -> dict:
        if s not in self.stats:
            self.stats[s] = {"steps": 0, "cmd": {k: _Stat() for k in ("force", "feed", "omega")},
                             "ach": {k: _Stat() for k in ("force", "feed", "spindle_rpm")},
                             "ra_logerr": _Stat(), "viol": dict.fromkeys(VIOLATIONS + ("any",), 0)}
        return self.stats[s]

    def step(self, stage: int, a: np.ndarray, force: float, feed: float, rpm: float) -> None:
        lay = self.layout
        F, v, w = float(a[lay.force]), float(a[lay.feed]), float(a[lay.omega])
        prev, self.prev = self.prev, (F, v)
        if not 0 <= stage < len(self.info.stages):
            return
        st = self.info.stages[stage]
        # monitored: the env's process mode (spindle on and a pressing force commanded)
        if st.kind not in PROCESS_KINDS or a[lay.spindle] <= 0 or F < lay.process_min_force:
            return
        rec = self._stage(stage)
        rec["steps"] += 1
        rec["cmd"]["force"].add(F)
        rec["cmd"]["feed"].add(v)
        rec["cmd"]["omega"].add(w)
        rec["ach"]["force"].add(force)
        rec["ach"]["feed"].add(feed)
        rec["ach"]["spindle_rpm"].add(rpm)
        p, dt, eps = st.params, self.info.dt, 1e-9
        bad = {}
        if "force_band" in p:
            bad["force_band"] = not (p["force_band"][0] - eps <= F <= p["force_band"][1] + eps)
        if "feed_band" in p:
            bad["feed_band"] = not (p["feed_band"][0] - eps <= v <= p["feed_band"][1] + eps)
        if prev is not None and "force_rate" in p:
            bad["force_rate"] = abs(F - prev[0]) > p["force_rate"] * dt + eps
        if prev is not None and "feed_rate" in p:
            bad["feed_rate"] = abs(v - prev[1]) > p["feed_rate"] * dt + eps
        if "target_ra" in p and "log_tolerance" in p:
            err = self.nominal_logerr(st, F, w, v)
            rec["ra_logerr"].add(err)
            bad["roughness_band"] = not abs(err) <= p["log_tolerance"] + eps
        for k, b in bad.items():
            rec["viol"][k] += int(b)
        rec["viol"]["any"] += int(any(bad.values()))
        rec.setdefault("checked", set()).update(bad)

    def nominal_logerr(self, st, F: float, omega: float, v: float) -> float:
        """log(Ra_eq / target) of the task's nominal law (``TaskSpec.law``, in double precision) for command (F, omega, v)."""
        law = self.info.law
        ra = law.ra_eq(float(F), float(omega), float(v), C=law.C * st.params.get("stage_factor", 1.0))
        return math.log(ra / st["target_ra"])

    def to_row(self, workflow: list[int]) -> dict:
        out = {}
        for s in workflow:
            st = self.info.stages[s]
            if st.kind not in PROCESS_KINDS:
                continue
            rec = self._stage(s)
            out[st.name] = {
                "steps": rec["steps"],
                "commanded": {k: v.to_dict() for k, v in rec["cmd"].items()},
                "achieved": {k: v.to_dict() for k, v in rec["ach"].items()},
                "ra_logerr_nominal": rec["ra_logerr"].to_dict(),
                "violations": dict(rec["viol"]),
                "checked": sorted(rec.get("checked", ())),
            }
        return out


