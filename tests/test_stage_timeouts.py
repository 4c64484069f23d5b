"""Stage time limits come from the scripted expert's durations (task data ``[stage_timeouts]``), and
the episode cap leaves every stage room to be judged."""

from __future__ import annotations

import re

import gymnasium as gym
import pytest

import srdp_bench.tasks  # noqa: F401  (registers the envs)
from srdp_bench.tasks import TASK_ENV_IDS, make_expert
from srdp_bench.tasks.task_config import DATA_DIR, load_task_config, worst_case_steps

KW = dict(obs_mode="state", sim_backend="physx_cpu", render_backend="none")


def _edited(tmp_path, task: str, *pairs: str):
    """A copy of the shipped task file with each (old, new) pair of ``pairs`` replaced once."""
    text = (DATA_DIR / f"{task}.toml").read_text()
    for old, new in zip(pairs[::2], pairs[1::2]):
        assert old in text
        text = text.replace(old, new, 1)
    path = tmp_path / f"{task}.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("task", ["coating", "inner"])
def test_each_limit_is_the_factor_times_the_expert_s_longest_and_the_cap_covers_them(task):
    cfg = load_task_config(task)
    rule = cfg["stage_timeouts"]
    for st in cfg.stages:
        want = max(rule["min_s"], rule["factor"] * st["expert_longest_s"])
        assert want - 1e-9 <= st.time_limit < want + cfg.dt, st.name
    assert cfg.max_episode_steps >= worst_case_steps(cfg.stages, cfg.control_freq)


def test_a_longer_expert_time_raises_the_limit_and_the_floor_holds(tmp_path):
    cfg = load_task_config(_edited(tmp_path, "coating", "expert_longest_s = 16.2", "expert_longest_s = 20.0",
                                   "max_episode_steps = 2220", "max_episode_steps = 2400"))
    assert cfg.stages[1].time_limit == pytest.approx(30.0)
    cfg = load_task_config(_edited(tmp_path, "coating", "expert_longest_s = 16.2", "expert_longest_s = 1.0"))
    assert cfg.stages[1].time_limit == pytest.approx(8.0)


@pytest.mark.parametrize("old, new, message", [
    ("expert_longest_s = 16.2", "expert_longest_s = 16.2\ntime_limit = 40.0", "sets time_limit"),
    ("expert_longest_s = 16.2", "", "needs expert_longest_s"),
    ("max_episode_steps = 2220", "max_episode_steps = 1500", "would end an episode before its last stage"),
    ("factor = 1.5", "factor = 0.5", "factor >= 1"),
])
def test_a_bad_task_file_is_refused_naming_it(tmp_path, old, new, message):
    path = _edited(tmp_path, "coating", old, new)
    with pytest.raises(ValueError, match=re.escape(message)) as exc:
        load_task_config(path)
    assert str(path) in str(exc.value)


@pytest.mark.parametrize("task, seed", [("coating", 17), ("inner", 17)])
def test_the_expert_s_stage_times_match_the_recorded_ones(task, seed):
    """A stale expert_longest_s (the expert sped up or slowed down) fails here: on a seed outside
    the measured ones the expert's time in each stage stays near the recorded longest."""
    env = gym.make(TASK_ENV_IDS[task], **KW)
    try:
        u = env.unwrapped
        obs, info = env.reset(seed=seed)
        expert = make_expert(u, seed=seed)
        started, times = 0, {}
        for step in range(1, u.cfg.max_episode_steps + 1):
            obs, _, term, trunc, info = env.step(expert.act(obs, info))
            cur = int(info["stage"][0])
            if cur > len(times):
                times[u.cfg.stages[len(times)].name] = (step - started) * u.cfg.dt
                started = step
            if bool(term.any()) or bool(trunc.any()):
                break
        assert bool(info["success"][0])
    finally:
        env.close()
    for st in u.cfg.stages:
        assert 0.6 * st["expert_longest_s"] <= times[st.name] <= 1.25 * st["expert_longest_s"], (st.name, times)
