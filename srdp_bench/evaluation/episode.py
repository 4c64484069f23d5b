"""One episode: the loop (:class:`EpisodeRun`) and what it records into the row (:class:`EpisodeRecorder`).

:func:`run_episode` is the entry point (:mod:`srdp_bench.evaluation.runner` re-exports it). The
run resets env and policy, jumps over stages outside the workflow and prompts a stage whose
transition failed (``enter``), and steps until every workflow stage is judged, the env ends the
episode, or ``max_steps``. The recorder keeps what the row needs from the steps: the initial and
end-of-stage Ra points and chamfer widths, each stage's end step, each transition's step and the
stages active then, the prompts, and the process monitor; ``to_row`` writes them with the env's
final stage results into the row (format in ``docs/evaluation.md``).
"""

from __future__ import annotations

import time
import traceback
from typing import Iterable

import numpy as np
import torch

from .monitor import ProcessMonitor
from .protocol import Episode
from .task_info import CATEGORY_NAMES, CHAMFER_KEY, RA_PREFIX, ROW_SCHEMA, TRANSITION_REASONS, TaskInfo, _r


def skip_to_stage(env, target: int) -> None:
    """Move the env's workflow to stage ``target`` (jumping over the stages in between, unjudged)
    and put the scene in that stage's entry state, through the env's public
    ``skip_to_stage(target)`` (:class:`~srdp_bench.tasks.polishing_env.PolishingTaskEnv`). ``target``
    may be the number of stages (the rest of the workflow is skipped; nothing is teleported).
    """
    env.unwrapped.skip_to_stage(int(target))


def _bools(t) -> list[bool]:
    return [bool(x) for x in t[0].tolist()]


def _points(info, key: str) -> list[float | None]:
    return [_r(x) for x in info[key][0].tolist()]


def _regions(info) -> list[str]:
    return [k[len(RA_PREFIX):] for k in info if k.startswith(RA_PREFIX)]


class EpisodeRecorder:
    """What one episode's row records beyond the env's final ``info`` (see the module docstring)."""

    def __init__(self, task_info: TaskInfo, workflow: list[int]):
        self.ti, self.wf = task_info, workflow
        self.monitor = ProcessMonitor(task_info)
        S = len(task_info.stage_names)
        self.prompted: dict[int, str] = {}
        self.end_step: dict[int, int] = {}
        self.trans_events: dict[int, dict] = {}
        self.initial_ra: dict[str, list] = {}
        self.snap_ra: dict[str, list] = {}
        self.initial_chamfer: list | None = None
        self.snap_chamfer: list | None = None
        self._done_before = [False] * S

    def on_reset(self, info) -> None:
        for reg in _regions(info):
            self.initial_ra[reg] = _points(info, RA_PREFIX + reg)
        if CHAMFER_KEY in info:
            self.initial_chamfer = _points(info, CHAMFER_KEY)

    def on_prompt(self, stage: int, reason: str) -> None:
        self.prompted[stage] = reason

    def on_step(self, step: int, stage_before: int, action: torch.Tensor, info) -> list[bool]:
        """Record control step ``step`` (1-based) taken in ``stage_before``; the stages judged so far."""
        ti = self.ti
        a = np.asarray(action.detach().cpu().reshape(-1, action.shape[-1])[0], dtype=np.float64)
        a = np.clip(np.where(np.isfinite(a), a, 0.0), ti.act_low, ti.act_high)
        self.monitor.step(stage_before, a, float(info["force"][0]), float(info["feed"][0]), float(info["spindle_rpm"][0]))
        done_now = _bools(info["stage_done"])
        for s, (now, before) in enumerate(zip(done_now, self._done_before)):
            if now and not before:
                self._stage_ended(s, step, info)
        self._done_before = done_now
        for s, t_done in enumerate(_bools(info["transition_done"])):
            if t_done and s not in self.trans_events:
                act = _bools(info["activity"]) if "activity" in info else []
                self.trans_events[s] = {"step": step, "activity": [ti.stage_names[i] for i, b in enumerate(act) if b]}
        return done_now

    def _stage_ended(self, s: int, step: int, info) -> None:
        self.end_step[s] = step
        for reg in _regions(info):
            if self.ti.region_stage(reg) == s:
                self.snap_ra[reg] = _points(info, RA_PREFIX + reg)
        if self.ti.kinds[s] == "chamfer" and CHAMFER_KEY in info:
            self.snap_chamfer = _points(info, CHAMFER_KEY)

    # ------------------------------------------------------------------ the row
    def to_row(self, row: dict, info) -> None:
        """Write prompts, stage and transition results, failures, Ra points, chamfer, process and the
        env's action counters into ``row`` (empty results when the episode never got an ``info``)."""
        names = self.ti.stage_names
        row["prompted"] = [names[s] for s in sorted(self.prompted)]
        row["prompt_reason"] = {names[s]: r for s, r in sorted(self.prompted.items())}
        if info is None or "stage_done" not in info:
            row.update(success={}, transition={}, stages={}, transitions={}, failures=[], ra_points={}, process={},
                       action_nonfinite=0, action_clipped=0)
            return
        stages, transitions, failures = self._results(info)
        row["success"] = {n: v["success"] for n, v in stages.items()}
        row["transition"] = {n: v["success"] for n, v in transitions.items()}
        row["stages"], row["transitions"], row["failures"] = stages, transitions, failures
        row["ra_points"] = self._ra_points(info)
        if CHAMFER_KEY in info:
            row["chamfer"] = self._chamfer(info)
        row["process"] = self.monitor.to_row(self.wf)
        row["action_nonfinite"] = int(info["action_nonfinite"][0]) if "action_nonfinite" in info else 0
        row["action_clipped"] = int(info["action_clipped"][0]) if "action_clipped" in info else 0

    def _results(self, info) -> tuple[dict, dict, list]:
        stages, transitions, failures = {}, {}, []
        for j, s in enumerate(self.wf):
            name = self.ti.stage_names[s]
            if j > 0:
                tr = transitions[name] = self._transition(s, info)
                if tr["category"]:
                    failures.append({"kind": "transition", "stage": name, "category": "STF", "reason": tr["reason"],
                                     "activity": tr["activity"]})
            st = stages[name] = self._stage(s, info)
            if not st["success"]:
                failures.append({"kind": "stage", "stage": name, "category": st["category"], "flags": st["flags"],
                                 "signals": st["signals"]})
        return stages, transitions, failures

    def _transition(self, s: int, info) -> dict:
        t_done, t_ok = _bools(info["transition_done"])[s], _bools(info["transition_success"])[s]
        code = int(info["transition_reason"][0].tolist()[s]) if "transition_reason" in info else 0
        if t_done:
            reason = "ok" if t_ok else TRANSITION_REASONS.get(code, f"code_{code}")
        else:
            reason = "not_reached" if not _bools(info["stage_done"])[s] else "not_judged"
        event = self.trans_events.get(s, {})
        return {"done": t_done, "success": t_done and t_ok, "reason": reason,
                "category": "STF" if t_done and not t_ok else None, "step": event.get("step"),
                "activity": event.get("activity", []), "prompted": self.prompted.get(s) == "failed_transition"}

    def _stage(self, s: int, info) -> dict:
        ti = self.ti
        done, ok = _bools(info["stage_done"])[s], _bools(info["stage_success"])[s]
        flags = [f for f, b in zip(ti.flag_names, info["stage_flags"][0].tolist()[s]) if b]
        signals = {k: _r(v) for k, v in zip(ti.raw_names, info["stage_signals"][0].tolist()[s])} if done else {}
        category = CATEGORY_NAMES[int(info["stage_category"][0].tolist()[s])] if done else "OTH"
        if not done:
            flags = ["not_reached"]
        ok = done and ok
        return {"kind": ti.kinds[s], "done": done, "success": ok, "category": None if ok else category,
                "flags": flags, "signals": signals, "end_step": self.end_step.get(s), "prompted": s in self.prompted}

    def _ra_points(self, info) -> dict:
        ti, names, wf_set = self.ti, self.ti.stage_names, set(self.wf)
        ra = {}
        for reg in _regions(info):
            s = ti.region_stage(reg)
            if s is not None and s not in wf_set:
                continue                       # region of a stage the workflow skips
            st = ti.stages[s] if s is not None else None
            ra[reg] = {"stage": names[s] if s is not None else None,
                       "target": st.params.get("target_ra") if st else None,
                       "log_tolerance": st.params.get("log_tolerance") if st else None,
                       "initial": self.initial_ra.get(reg, []),
                       "final": self.snap_ra.get(reg) or _points(info, RA_PREFIX + reg)}
        return ra

    def _chamfer(self, info) -> dict:
        ti = self.ti
        ch = next((s for s in self.wf if ti.kinds[s] == "chamfer"), None)
        spec = {k: v for k, v in ti.stages[ch].params.items() if "width" in k} if ch is not None else {}
        return {"stage": ti.stage_names[ch] if ch is not None else None, "spec": spec, "initial": self.initial_chamfer,
                "width_mm": self.snap_chamfer or _points(info, CHAMFER_KEY)}


class EpisodeRun:
    """One episode of ``policy`` in ``env`` (see the module docstring); :meth:`run` returns its row."""

    def __init__(self, env, policy, episode: Episode, task_info: TaskInfo, workflow: Iterable[str] | None,
                 prompting: bool, meta: dict | None, max_steps: int | None):
        self.env, self.policy, self.episode, self.ti = env, policy, episode, task_info
        self.wf = task_info.workflow_indices(workflow)
        self.prompting, self.max_steps = prompting, max_steps
        self.rec = EpisodeRecorder(task_info, self.wf)
        self.row = _row_head(episode, task_info, self.wf, meta)
        self.obs = self.info = None
        self.steps, self.where = 0, "env.reset"
        self.term = self.trunc = False

    def enter(self) -> None:
        """Skip a stage outside the workflow, or prompt a stage whose transition failed (once), as the
        protocol says; then read the moved scene's info and observation afresh."""
        S, u, info = len(self.ti.stage_names), self.env.unwrapped, self.info
        cur = int(info["stage"][0])
        if cur < S and cur not in self.wf:
            target = next((i for i in self.wf if i > cur), S)
            skip_to_stage(self.env, target)
            if target < S:
                self.rec.on_prompt(target, "skip")
                self.policy.on_prompt(target)
        elif (self.prompting and cur < S and cur not in self.rec.prompted and bool(info["transition_done"][0, cur])
              and not bool(info["transition_success"][0, cur])):
            u.prompt_stage()
            self.rec.on_prompt(cur, "failed_transition")
            self.policy.on_prompt(cur)
        else:
            return
        self.info = u.get_info()
        self.obs = u.get_obs(self.info)

    def _loop(self) -> None:
        self.obs, self.info = self.env.reset(seed=self.episode.seed)
        self.rec.on_reset(self.info)
        self.where = "policy.reset"
        self.policy.reset(self.episode.seed)
        self.where = "harness.prompt"
        self.enter()
        limit = self.max_steps or 10**7   # the env's own time limit truncates first; this is a backstop
        while True:
            stage_before = int(self.info["stage"][0])
            self.where = "policy.act"
            action = self.policy.act(self.obs)
            if not isinstance(action, torch.Tensor):
                action = torch.as_tensor(np.asarray(action), dtype=torch.float32)
            self.where = "env.step"
            self.obs, _, term_t, trunc_t, self.info = self.env.step(action)
            self.steps += 1
            self.where = "harness.record"
            done_now = self.rec.on_step(self.steps, stage_before, action, self.info)
            self.term, self.trunc = bool(term_t.any()), bool(trunc_t.any())
            if all(done_now[i] for i in self.wf) or self.term or self.trunc or self.steps >= limit:
                return
            self.where = "harness.prompt"
            self.enter()

    def run(self) -> dict:
        t0 = time.perf_counter()
        try:
            self._loop()
        except KeyboardInterrupt:
            raise                        # Ctrl-C stops the run; the rows written so far stay
        except BaseException as exc:  # noqa: BLE001 - a failing policy (even one calling sys.exit) must not stop the run
            lines = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)).rstrip().splitlines()
            self.row["status"] = "error"
            self.row["error"] = {"where": self.where, "step": self.steps, "type": type(exc).__name__,
                                 "message": str(exc)[:2000], "traceback": lines[-24:]}
        row = self.row
        row["wall_s"] = round(time.perf_counter() - t0, 3)
        row["steps"] = self.steps
        row["sim_time_s"] = _r(self.steps * self.ti.dt)
        row["terminated"], row["truncated"] = self.term, self.trunc
        self.rec.to_row(row, self.info)
        return row


def run_episode(env, policy, episode: Episode, *, task_info: TaskInfo | None = None,
                workflow: Iterable[str] | None = None, prompting: bool = True, meta: dict | None = None,
                max_steps: int | None = None) -> dict:
    """Run one episode and return its row (status ``ok`` or ``error``)."""
    ti = task_info or TaskInfo.from_env(episode.task, env)
    return EpisodeRun(env, policy, episode, ti, workflow, prompting, meta, max_steps).run()


def _row_head(episode: Episode, ti: TaskInfo, wf: list[int], meta: dict | None) -> dict:
    """The row's identity, provenance and workflow fields, status ``ok``."""
    names, wf_set = ti.stage_names, set(wf)
    return {"schema": ROW_SCHEMA, "task": episode.task, "group": episode.group, "trial": episode.trial,
            "seed": episode.seed, **(meta or {}), "env_id": ti.env_id, "task_version": ti.version,
            "workflow": [names[i] for i in wf], "skipped": [names[i] for i in range(len(names)) if i not in wf_set],
            "status": "ok", "error": None}


def lost_episode_row(episode: Episode, task_info: TaskInfo, *, workflow: Iterable[str] | None = None,
                     meta: dict | None = None, where: str, error: BaseException, wall_s: float) -> dict:
    """The error row of an episode that returned no row because the process running it died (the
    Ray executor's lost actor): the keys of :func:`run_episode`'s error row at ``env.reset``, with
    ``error.step`` null (unknown) and ``steps`` 0; ``wall_s`` in seconds."""
    wf = task_info.workflow_indices(workflow)
    row = _row_head(episode, task_info, wf, meta)
    row["status"] = "error"
    row["error"] = {"where": where, "step": None, "type": type(error).__name__,
                    "message": " ".join(str(error).split())[:2000], "traceback": []}
    row.update(wall_s=round(float(wall_s), 3), steps=0, sim_time_s=0.0, terminated=False, truncated=False)
    EpisodeRecorder(task_info, wf).to_row(row, None)
    return row
