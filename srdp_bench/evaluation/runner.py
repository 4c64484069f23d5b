"""The episode loop: run a policy in a task env and turn each episode into one result row.

Library API (used by ``python -m srdp_bench.eval`` and by training for periodic evaluation)::

    from srdp_bench.evaluation.runner import evaluate_policy, make_task_env
    from srdp_bench.evaluation.metrics import summarize
    env = make_task_env("coating")
    policy = make_policy("dp", env, "coating", checkpoint)
    rows = evaluate_policy(policy, "coating", [20001, 20002], env=env)
    summary = summarize(rows)        # summary["success"][stage]["mean"], ...

``evaluate_policy(policy, task, seeds, *, env=None, prompting=True, progress=False, ...)`` runs one
episode per seed (group 0, trials 0..n-1) and returns the rows (plain JSON-able dicts, format in
``docs/evaluation.md``). With ``env=None`` it makes the task env itself (state observations, CPU
physics, no rendering) and closes it afterwards; a privileged policy (the expert) must be given
the env it was built on. Keyword extras: ``workflow`` (stage names to run and measure; the others
are jumped over), ``max_episode_steps``, ``policy_name``, ``meta`` (fields added to every row),
``on_row`` (called with each row as soon as it exists).

Per episode (one env, ``num_envs == 1``):
* ``env.reset(seed)``, ``policy.reset(seed)``; then ``policy.act(obs)`` / ``env.step`` until every
  workflow stage has been judged, or the env terminates or truncates.
* Prompting (the paper's protocol for methods that cannot transition): when the env has judged
  the transition into the current stage as failed, the harness calls ``env.prompt_stage()``
  (entry state of that stage), then ``policy.on_prompt(stage)``, once per stage, and records it.
* Simplified workflows: when the env's current stage is not in the workflow, the harness moves
  the env to the next workflow stage and prompts its entry state (``skip_to_stage`` below).
* Constraint monitoring: at every step taken inside a polish/chamfer stage with the spindle
  commanded on, the executed command (the action after the env's own NaN->0 and box clipping)
  is checked against the stage's feasible set: force band, feed band, force and feed rate limits
  (against the previous step's command), and the roughness band of the task's *nominal* law
  ``target_ra * exp(+-log_tolerance)``. Commanded and achieved (``info`` force/feed/spindle_rpm)
  statistics are kept per stage.
* A policy (or env) that raises anything but ``KeyboardInterrupt`` (``sys.exit`` included) ends
  the episode with an ``error`` row (traceback summary); the caller's loop goes on with the next
  episode. Error rows count as failures of every stage they did not finish (``metrics``).
"""

from __future__ import annotations

import math
import time
import traceback
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np
import torch

from srdp_bench.tasks.task_config import PROCESS_KINDS

from .protocol import Episode

ROW_SCHEMA = 1
CATEGORY_NAMES = ("", "STF", "CSF", "PPF", "OTH")
TRANSITION_REASONS = {0: "ok", 1: "out_of_order", 2: "not_started"}
VIOLATIONS = ("force_band", "feed_band", "force_rate", "feed_rate", "roughness_band")
CHAMFER_KEY = "chamfer_width_mm"
RA_PREFIX = "ra_points_"
ENV_KW = dict(obs_mode="state", sim_backend="physx_cpu", render_backend="none")


class UnknownTaskError(KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


def task_env_ids() -> dict[str, str]:
    import srdp_bench.tasks as tasks  # registers the envs

    return dict(tasks.TASK_ENV_IDS)


def make_task_env(task: str, *, max_episode_steps: int | None = None):
    """``gym.make`` of the task's env with the harness settings (state obs, physx_cpu, no render)."""
    import gymnasium as gym

    ids = task_env_ids()
    if task not in ids:
        raise UnknownTaskError(f"unknown task {task!r}; valid: {', '.join(ids)}")
    kw = dict(ENV_KW)
    if max_episode_steps:
        kw["max_episode_steps"] = int(max_episode_steps)
    return gym.make(ids[task], **kw)


def _r(x: float, digits: int = 6) -> float | None:
    """Round to ``digits`` significant digits; None for non-finite values (JSON has no NaN)."""
    x = float(x)
    if not math.isfinite(x):
        return None
    return float(f"{x:.{digits}g}")


# ---------------------------------------------------------------------------- task description
@dataclass
class TaskInfo:
    """What the harness needs to know about a task env (read once per env)."""

    task: str
    env_id: str
    version: str
    stage_names: tuple[str, ...]
    kinds: tuple[str, ...]
    stages: tuple          # the env config's StageSpec rows
    flag_names: tuple[str, ...]
    raw_names: tuple[str, ...]
    dt: float
    process: dict
    act_low: np.ndarray
    act_high: np.ndarray

    @classmethod
    def from_env(cls, task: str, env) -> "TaskInfo":
        """From what the env publishes: its ``task_spec`` (:mod:`srdp_bench.tasks.task_spec`), flag and
        raw signal names, action space and gymnasium spec."""
        u = env.unwrapped
        spec = u.task_spec
        space = u.single_action_space
        return cls(task=task, env_id=u.spec.id if u.spec is not None else type(u).__name__,
                   version=str(spec.version), stage_names=tuple(spec.stage_names), kinds=tuple(spec.stage_kinds),
                   stages=tuple(spec.stages), flag_names=tuple(u.flag_names), raw_names=tuple(getattr(u, "raw_names", ())),
                   dt=float(spec.dt), process=dict(spec.process),
                   act_low=np.asarray(space.low, dtype=np.float64), act_high=np.asarray(space.high, dtype=np.float64))

    def workflow_indices(self, workflow: Iterable[str] | None) -> list[int]:
        if workflow is None:
            return list(range(len(self.stage_names)))
        idx = []
        for name in workflow:
            if name not in self.stage_names:
                raise ValueError(f"workflow stage {name!r} is not a stage of {self.env_id}; "
                                 f"stages: {', '.join(self.stage_names)}")
            idx.append(self.stage_names.index(name))
        if idx != sorted(set(idx)):
            raise ValueError(f"workflow {list(workflow)} must list distinct stages in workflow order")
        return idx

    def region_stage(self, region: str) -> int | None:
        for st in self.stages:
            if st.params.get("region") == region:
                return st.index
        return None


# ---------------------------------------------------------------------------- process monitor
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

    def __init__(self, info: TaskInfo, action_idx: dict[str, int]):
        self.info = info
        self.ix = action_idx
        self.prev: tuple[float, float] | None = None   # (F, v) commanded at the previous step
        self.stats: dict[int, dict] = {}

    def _stage(self, s: int) -> dict:
        if s not in self.stats:
            self.stats[s] = {"steps": 0, "cmd": {k: _Stat() for k in ("force", "feed", "omega")},
                             "ach": {k: _Stat() for k in ("force", "feed", "spindle_rpm")},
                             "ra_logerr": _Stat(), "viol": dict.fromkeys(VIOLATIONS + ("any",), 0)}
        return self.stats[s]

    def step(self, stage: int, a: np.ndarray, force: float, feed: float, rpm: float) -> None:
        F, v, w = float(a[self.ix["force"]]), float(a[self.ix["feed"]]), float(a[self.ix["omega"]])
        prev, self.prev = self.prev, (F, v)
        if not 0 <= stage < len(self.info.stages):
            return
        st = self.info.stages[stage]
        # monitored: the env's process mode (spindle on and a pressing force commanded)
        if st.kind not in PROCESS_KINDS or a[self.ix["spindle"]] <= 0 or F < self.ix["process_min_force"]:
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
        """log(Ra_eq / target) of the task's nominal law for command (F, omega, v)."""
        pr, tiny = self.info.process, 1e-6
        ra = (pr.get("ra_unit", 1.0) * pr["C"] * st.params.get("stage_factor", 1.0)
              * max(F / pr["F_ref"], tiny) ** pr["alpha"] * max(omega / pr["omega_ref"], tiny) ** pr["beta"]
              * max(v / pr["v_ref"], tiny) ** pr["gamma"])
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


def _action_indices() -> dict[str, int]:
    from srdp_bench.tasks.task_spec import ACTION_LAYOUT as a

    return {"omega": a.omega, "feed": a.feed, "force": a.force, "spindle": a.spindle,
            "process_min_force": a.process_min_force}


# ---------------------------------------------------------------------------- env hooks
def skip_to_stage(env, target: int) -> None:
    """Move the env's workflow to stage ``target`` (jumping over the stages in between, unjudged)
    and put the scene in that stage's entry state, through the env's public
    ``skip_to_stage(target)`` (:class:`~srdp_bench.tasks.polishing_env.PolishingTaskEnv`). ``target``
    may be the number of stages (the rest of the workflow is skipped; nothing is teleported).
    """
    env.unwrapped.skip_to_stage(int(target))


def _bools(t) -> list[bool]:
    return [bool(x) for x in t[0].tolist()]


# ---------------------------------------------------------------------------- one episode
def run_episode(env, policy, episode: Episode, *, task_info: TaskInfo | None = None,
                workflow: Iterable[str] | None = None, prompting: bool = True, meta: dict | None = None,
                max_steps: int | None = None) -> dict:
    """Run one episode and return its row (status ``ok`` or ``error``)."""
    info_t = task_info or TaskInfo.from_env(episode.task, env)
    u = env.unwrapped
    names, S = info_t.stage_names, len(info_t.stage_names)
    wf = info_t.workflow_indices(workflow)
    wf_set = set(wf)
    monitor = ProcessMonitor(info_t, _action_indices())
    row = _row_head(episode, info_t, wf, meta)
    prompted: dict[int, str] = {}
    end_step: dict[int, int] = {}
    snap_ra: dict[str, list[float]] = {}
    snap_chamfer: list[float] | None = None
    trans_events: dict[int, dict] = {}
    initial_ra: dict[str, list[float]] = {}
    initial_chamfer = None
    steps, where, info = 0, "env.reset", None
    term = trunc = False
    t0 = time.perf_counter()

    def regions_of(inf) -> list[str]:
        return [k[len(RA_PREFIX):] for k in inf if k.startswith(RA_PREFIX)]

    def enter() -> None:
        """Skip non-workflow stages / prompt after a failed transition, as the protocol says."""
        nonlocal obs, info
        cur = int(info["stage"][0])
        if cur < S and cur not in wf_set:
            target = next((i for i in wf if i > cur), S)
            skip_to_stage(env, target)
            if target < S:
                prompted[target] = "skip"
                policy.on_prompt(target)
        elif (prompting and cur < S and cur not in prompted and bool(info["transition_done"][0, cur])
              and not bool(info["transition_success"][0, cur])):
            u.prompt_stage()
            prompted[cur] = "failed_transition"
            policy.on_prompt(cur)
        else:
            return
        info = u.get_info()          # the scene and the workflow moved: fresh info and observation
        obs = u.get_obs(info)

    try:
        obs, info = env.reset(seed=episode.seed)
        for reg in regions_of(info):
            initial_ra[reg] = [_r(x) for x in info[RA_PREFIX + reg][0].tolist()]
        if CHAMFER_KEY in info:
            initial_chamfer = [_r(x) for x in info[CHAMFER_KEY][0].tolist()]
        where = "policy.reset"
        policy.reset(episode.seed)
        where = "harness.prompt"
        enter()
        limit = max_steps or 10**7   # the env's own time limit truncates first; this is a backstop
        done_before = [False] * S
        while True:
            stage_before = int(info["stage"][0])
            where = "policy.act"
            action = policy.act(obs)
            if not isinstance(action, torch.Tensor):
                action = torch.as_tensor(np.asarray(action), dtype=torch.float32)
            where = "env.step"
            obs, _, term_t, trunc_t, info = env.step(action)
            steps += 1
            where = "harness.record"
            a = np.asarray(action.detach().cpu().reshape(-1, action.shape[-1])[0], dtype=np.float64)
            a = np.clip(np.where(np.isfinite(a), a, 0.0), info_t.act_low, info_t.act_high)
            monitor.step(stage_before, a, float(info["force"][0]), float(info["feed"][0]),
                         float(info["spindle_rpm"][0]))
            done_now = _bools(info["stage_done"])
            for s in range(S):
                if done_now[s] and not done_before[s]:
                    end_step[s] = steps
                    for reg in regions_of(info):
                        if info_t.region_stage(reg) == s:
                            snap_ra[reg] = [_r(x) for x in info[RA_PREFIX + reg][0].tolist()]
                    if info_t.kinds[s] == "chamfer" and CHAMFER_KEY in info:
                        snap_chamfer = [_r(x) for x in info[CHAMFER_KEY][0].tolist()]
            done_before = done_now
            tdone = _bools(info["transition_done"])
            for s in range(S):
                if tdone[s] and s not in trans_events:
                    act = _bools(info["activity"]) if "activity" in info else []
                    trans_events[s] = {"step": steps, "activity": [names[i] for i, b in enumerate(act) if b]}
            term, trunc = bool(term_t.any()), bool(trunc_t.any())
            if all(done_now[i] for i in wf) or term or trunc or steps >= limit:
                break
            where = "harness.prompt"
            enter()
    except KeyboardInterrupt:
        raise                        # Ctrl-C stops the run; the rows written so far stay
    except BaseException as exc:  # noqa: BLE001 - a failing policy (even one calling sys.exit) must not stop the run
        tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
        lines = "".join(tb).rstrip().splitlines()
        row["status"] = "error"
        row["error"] = {"where": where, "step": steps, "type": type(exc).__name__, "message": str(exc)[:2000],
                        "traceback": lines[-24:]}
    row["wall_s"] = round(time.perf_counter() - t0, 3)
    row["steps"] = steps
    row["sim_time_s"] = _r(steps * info_t.dt)
    row["terminated"], row["truncated"] = term, trunc
    _finish_row(row, info, info_t, wf, prompted, end_step, trans_events, monitor, initial_ra, snap_ra,
                initial_chamfer, snap_chamfer)
    return row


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
    _finish_row(row, None, task_info, wf, {}, {}, {}, None, {}, {}, None, None)
    return row


def _finish_row(row, info, ti: TaskInfo, wf, prompted, end_step, trans_events, monitor, initial_ra, snap_ra,
                initial_chamfer, snap_chamfer) -> None:
    names = ti.stage_names
    row["prompted"] = [names[s] for s in sorted(prompted)]
    row["prompt_reason"] = {names[s]: r for s, r in sorted(prompted.items())}
    stages, transitions, failures = {}, {}, []
    if info is None or "stage_done" not in info:
        row.update(success={}, transition={}, stages={}, transitions={}, failures=[], ra_points={}, process={},
                   action_nonfinite=0, action_clipped=0)
        return
    done, succ = _bools(info["stage_done"]), _bools(info["stage_success"])
    cat = info["stage_category"][0].tolist()
    flags = info["stage_flags"][0].tolist()
    sig = info["stage_signals"][0].tolist()
    tdone, tsucc = _bools(info["transition_done"]), _bools(info["transition_success"])
    treason = info["transition_reason"][0].tolist() if "transition_reason" in info else [0] * len(names)
    for j, s in enumerate(wf):
        name = names[s]
        if j > 0:
            if tdone[s]:
                reason = "ok" if tsucc[s] else TRANSITION_REASONS.get(int(treason[s]), f"code_{int(treason[s])}")
            else:
                reason = "not_reached" if not done[s] else "not_judged"
            tr = {"done": tdone[s], "success": tdone[s] and tsucc[s], "reason": reason,
                  "category": "STF" if tdone[s] and not tsucc[s] else None,
                  "step": trans_events.get(s, {}).get("step"),
                  "activity": trans_events.get(s, {}).get("activity", []),
                  "prompted": prompted.get(s) == "failed_transition"}
            transitions[name] = tr
            if tr["category"]:
                failures.append({"kind": "transition", "stage": name, "category": "STF", "reason": reason,
                                 "activity": tr["activity"]})
        fl = [f for f, b in zip(ti.flag_names, flags[s]) if b]
        signals = {k: _r(v) for k, v in zip(ti.raw_names, sig[s])} if done[s] else {}
        category = CATEGORY_NAMES[int(cat[s])] if done[s] else "OTH"
        if not done[s]:
            fl = ["not_reached"]
        ok = done[s] and succ[s]
        stages[name] = {"kind": ti.kinds[s], "done": done[s], "success": ok, "category": None if ok else category,
                        "flags": fl, "signals": signals, "end_step": end_step.get(s), "prompted": s in prompted}
        if not ok:
            failures.append({"kind": "stage", "stage": name, "category": category, "flags": fl, "signals": signals})
    row["success"] = {n: v["success"] for n, v in stages.items()}
    row["transition"] = {n: v["success"] for n, v in transitions.items()}
    row["stages"], row["transitions"], row["failures"] = stages, transitions, failures
    wf_set = set(wf)
    ra = {}
    for key in info:
        if not key.startswith(RA_PREFIX):
            continue
        reg = key[len(RA_PREFIX):]
        s = ti.region_stage(reg)
        if s is not None and s not in wf_set:
            continue                       # region of a stage the workflow skips
        st = ti.stages[s] if s is not None else None
        ra[reg] = {"stage": names[s] if s is not None else None,
                   "target": st.params.get("target_ra") if st else None,
                   "log_tolerance": st.params.get("log_tolerance") if st else None,
                   "initial": initial_ra.get(reg, []),
                   "final": snap_ra.get(reg) or [_r(x) for x in info[key][0].tolist()]}
    row["ra_points"] = ra
    if CHAMFER_KEY in info:
        ch = next((s for s in wf if ti.kinds[s] == "chamfer"), None)
        spec = {k: v for k, v in ti.stages[ch].params.items() if "width" in k} if ch is not None else {}
        row["chamfer"] = {"stage": names[ch] if ch is not None else None, "spec": spec, "initial": initial_chamfer,
                          "width_mm": snap_chamfer or [_r(x) for x in info[CHAMFER_KEY][0].tolist()]}
    row["process"] = monitor.to_row(wf)
    row["action_nonfinite"] = int(info["action_nonfinite"][0]) if "action_nonfinite" in info else 0
    row["action_clipped"] = int(info["action_clipped"][0]) if "action_clipped" in info else 0


# ---------------------------------------------------------------------------- many episodes
def run_episodes(env, policy, episodes: list[Episode], *, workflow: Iterable[str] | None = None,
                 prompting: bool = True, meta: dict | None = None, progress: bool = False,
                 on_row: Callable[[dict], None] | None = None, desc: str = "", max_steps: int | None = None,
                 bar=None) -> list[dict]:
    """Run ``episodes`` in order in ``env``; ``on_row`` sees each row as soon as it is made."""
    ti = TaskInfo.from_env(episodes[0].task, env) if episodes else None
    rows: list[dict] = []
    own_bar = None
    if progress and bar is None:
        from tqdm import tqdm

        own_bar = bar = tqdm(total=len(episodes), desc=desc or "eval", unit="ep", dynamic_ncols=True)
    try:
        for ep in episodes:
            row = run_episode(env, policy, ep, task_info=ti, workflow=workflow, prompting=prompting, meta=meta,
                              max_steps=max_steps)
            rows.append(row)
            if on_row is not None:
                on_row(row)
            advance_bar(bar, rows)
    finally:
        if own_bar is not None:
            own_bar.close()
    return rows


def advance_bar(bar, rows: list[dict]) -> None:
    """One more episode on the progress ``bar`` (None: no bar), with the running figures of ``rows``."""
    if bar is not None:
        bar.update(1)
        bar.set_postfix(running_postfix(rows), refresh=False)


def running_postfix(rows: list[dict]) -> dict:
    """Running success figures for a progress bar: mean stage success, workflow k/n, errors (error
    rows count as failures of the stages they did not finish)."""
    per = [[bool(r.get("success", {}).get(s, False)) for s in r.get("workflow") or ()] for r in rows]
    vals = [v for p in per for v in p]
    wf = sum(bool(p) and all(p) for p in per)
    out = {"stage_succ": f"{(sum(vals) / len(vals)) if vals else 0:.2f}", "workflow": f"{wf}/{len(rows)}"}
    err = sum(r.get("status") != "ok" for r in rows)
    if err:
        out["errors"] = err
    return out


def evaluate_policy(policy, task: str, seeds: list[int], *, env=None, prompting: bool = True,
                    progress: bool = False, workflow: Iterable[str] | None = None,
                    max_episode_steps: int | None = None, policy_name: str | None = None,
                    meta: dict | None = None, on_row: Callable[[dict], None] | None = None) -> list[dict]:
    """Evaluate ``policy`` on ``task`` for ``seeds`` (group 0, trial i) and return the rows."""
    if env is None and getattr(policy, "privileged", False):
        raise ValueError("a privileged policy reads its own env: pass the env it was built on as env=")
    own = env is None
    if own:
        env = make_task_env(task, max_episode_steps=max_episode_steps)
    try:
        m = {"policy": policy_name or type(policy).__name__, **(meta or {})}
        eps = [Episode(task, 0, i, int(s)) for i, s in enumerate(seeds)]
        return run_episodes(env, policy, eps, workflow=workflow, prompting=prompting, meta=m, progress=progress,
                            on_row=on_row, desc=f"{task}/{m['policy']}", max_steps=max_episode_steps)
    finally:
        if own:
            env.close()
