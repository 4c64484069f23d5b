"""InnerCavityFinishing-v1: the scripted expert succeeds, and each deliberate mistake raises its
failure signal (tasks/inner_expert.py ``FAULTS``). Episodes stop once the judged stage has ended."""

import gymnasium as gym
import pytest
import torch

import srdp_bench.tasks  # noqa: F401
from srdp_bench.tasks import make_expert
from srdp_bench.tasks.stage_tracker import CATEGORY_CODES

KW = dict(obs_mode="state", sim_backend="physx_cpu", render_backend="none")
TRANSPORT, STABILISE, CHAMFER, BOSS = 0, 1, 2, 3


@pytest.fixture(scope="module")
def env():
    e = gym.make("InnerCavityFinishing-v1", **KW)
    yield e
    e.close()


def run(env, seed, faults=(), until=lambda info: False, start=0):
    """The expert's episode on ``seed``; ``start``: enter that stage straight away (the skip hook), so a
    test of one stage does not hang on how the earlier ones went."""
    obs, info = env.reset(seed=seed)
    expert = make_expert(env.unwrapped, seed=seed, faults=faults)
    if start:
        env.unwrapped.skip_to_stage(start)
        expert.on_prompt(start)
        obs = env.unwrapped.get_obs(env.unwrapped.get_info())
    for _ in range(env.unwrapped.cfg.max_episode_steps):
        obs, _, term, trunc, info = env.step(expert.act(obs))
        if until(info) or bool(term.any()) or bool(trunc.any()):
            break
    return info


def ended(s):
    return lambda info: bool(info["stage_done"][0, s])


def flags_of(env, info, s):
    return {n for n, on in zip(env.unwrapped.flag_names, info["stage_flags"][0, s].tolist()) if on}


def category(info, s):
    return int(info["stage_category"][0, s])


def test_expert_episode_succeeds_and_repeats_exactly(env):
    first = run(env, seed=11)
    assert bool(first["success"][0]), first["stage_flags"][0]
    assert bool(first["transition_success"][0, 1:].all())
    w = first["chamfer_width_mm"][0]
    lo, hi = env.unwrapped.cfg.stages[CHAMFER]["width_band"]
    assert bool(((w >= lo) & (w <= hi)).all())
    again = run(env, seed=11)
    for key in ("stage_signals", "ra_points_boss", "chamfer_width_mm", "transport_error"):
        assert torch.equal(first[key], again[key]), key


def test_section_put_down_off_the_fixture_is_a_transport_deviation(env):
    info = run(env, seed=13, faults=("misplace",), until=ended(TRANSPORT))
    assert flags_of(env, info, TRANSPORT) == {"transport_deviation"}
    assert category(info, TRANSPORT) == CATEGORY_CODES["OTH"]


def test_raster_into_the_cavity_wall_is_a_wall_collision(env):
    info = run(env, seed=14, faults=("wall_hit",), until=ended(BOSS), start=BOSS)
    assert "wall_collision" in flags_of(env, info, BOSS)
    assert category(info, BOSS) == CATEGORY_CODES["OTH"]
    assert int(info["wall_collision_steps"][0]) >= 2


def test_unrefined_chamfer_edges_keep_their_burrs(env):
    info = run(env, seed=15, faults=("chamfer_skip",), until=ended(CHAMFER))
    assert {"burr_retained", "under_covered"} <= flags_of(env, info, CHAMFER)
    assert category(info, CHAMFER) == CATEGORY_CODES["CSF"]


def test_slow_feed_is_a_process_parameter_failure(env):
    info = run(env, seed=16, faults=("slow_feed",), until=ended(CHAMFER))
    assert "over_polished" in flags_of(env, info, CHAMFER)
    assert category(info, CHAMFER) == CATEGORY_CODES["PPF"]


def test_polishing_the_boss_before_the_chamfer_fails_the_transition(env):
    info = run(env, seed=17, faults=("boss_first",), until=lambda i: bool(i["transition_done"][0, CHAMFER]))
    assert not bool(info["transition_success"][0, CHAMFER])
    assert int(info["transition_reason"][0, CHAMFER]) == 1   # out of order: the boss's activity came first


def test_unsupported_section_vibrates_out_of_bounds(env):
    info = run(env, seed=18, faults=("no_stabilisation",), until=ended(BOSS))
    assert "support_unstable" in flags_of(env, info, STABILISE)
    unstable = ["support_unstable" in flags_of(env, info, s) for s in (CHAMFER, BOSS)]
    assert any(unstable), [env.unwrapped.raw_names.index("vibration_max")]
