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

Per episode (one env, ``num_envs == 1``; :mod:`.episode` runs it and records its row):
* ``env.reset(seed)``, ``policy.reset(seed)``; then ``policy.act(obs)`` / ``env.step`` until every
  workflow stage has been judged, or the env terminates or truncates.
* Prompting (the paper's protocol for methods that cannot transition): when the env has judged
  the transition into the current stage as failed, the harness calls ``env.prompt_stage()``
  (entry state of that stage), then ``policy.on_prompt(stage)``, once per stage, and records it.
* Simplified workflows: when the env's current stage is not in the workflow, the harness moves
  the env to the next workflow stage and prompts its entry state (:func:`~srdp_bench.evaluation.episode.skip_to_stage`).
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

from typing import Callable, Iterable



from .protocol import Episode

from .episode import lost_episode_row, run_episode, skip_to_stage  # noqa: F401  (re-exported)
from .monitor import ProcessMonitor  # noqa: F401  (re-exported)
from .task_info import (CATEGORY_NAMES, CHAMFER_KEY, RA_PREFIX, ROW_SCHEMA, TRANSITION_REASONS,  # noqa: F401
                        VIOLATIONS, TaskInfo)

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
