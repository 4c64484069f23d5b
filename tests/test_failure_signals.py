"""Deliberately bad scripted runs raise the matching failure signal, and good runs succeed.

Each test drives the scripted expert with one ``faults`` entry (tasks/coating_expert.py) on the
CPU backend and stops as soon as the stage or transition it is about has been judged.
"""

import gymnasium as gym
import pytest
import torch

import srdp_bench.tasks  # noqa: F401
from srdp_bench.tasks.coating_expert import CoatingExpert
from srdp_bench.tasks.stage_tracker import CATEGORY_CODES

KW = dict(obs_mode="state", sim_backend="physx_cpu", render_backend="none")
SQUARE, CIRCLE = 1, 2


@pytest.fixture(scope="module")
def env():
    e = gym.make("CoatingPolishing-v1", **KW)
    yield e
    e.close()


def run(env, seed, faults=(), until=lambda info: False, max_steps=None):
    """Expert episode (with ``faults``) until ``until(info)`` or the episode ends; returns the last info."""
    obs, info = env.reset(seed=seed)
    expert = CoatingExpert(env.unwrapped, seed=seed, faults=faults)
    for _ in range(max_steps or env.unwrapped.cfg.max_episode_steps):
        obs, _, term, trunc, info = env.step(expert.act(obs, info))
        if until(info) or bool(term.any()) or bool(trunc.any()):
            break
    return info


def stage_ended(s):
    return lambda info: bool(info["stage_done"][0, s])


def flags_of(env, info, s):
    names = env.unwrapped.flag_names
    return {n for n, on in zip(names, info["stage_flags"][0, s].tolist()) if on}


def test_expert_episode_succeeds_and_repeats_exactly(env):
    first = run(env, seed=11)
    assert bool(first["success"][0]), first["stage_flags"][0]
    assert bool(first["transition_success"][0, 1:].all())
    again = run(env, seed=11)
    for key in ("stage_signals", "ra_points_square", "ra_points_circle", "dust_fraction"):
        assert torch.equal(first[key], again[key]), key


def test_feed_far_below_iso_roughness_curve_is_a_process_parameter_failure(env):
    info = run(env, seed=12, faults=("slow_feed",), until=stage_ended(SQUARE))
    assert not bool(info["stage_success"][0, SQUARE])
    assert "over_polished" in flags_of(env, info, SQUARE)
    assert int(info["stage_category"][0, SQUARE]) == CATEGORY_CODES["PPF"]


def test_polishing_without_stabilisation_shows_contact_instability(env):
    info = run(env, seed=13, faults=("no_stabilisation",), until=stage_ended(SQUARE))
    assert int(info["stage_category"][0, 0]) != 0
    assert "support_unstable" in flags_of(env, info, SQUARE)
    assert int(info["stage_category"][0, SQUARE]) == CATEGORY_CODES["CSF"]


def test_chattering_force_shows_contact_instability(env):
    info = run(env, seed=14, faults=("chatter",), until=stage_ended(SQUARE))
    assert "contact_unstable" in flags_of(env, info, SQUARE)
    assert int(info["stage_category"][0, SQUARE]) == CATEGORY_CODES["CSF"]


def test_edge_cutting_is_detected(env):
    info = run(env, seed=15, faults=("edge_cut",), until=stage_ended(SQUARE))
    assert "edge_cut" in flags_of(env, info, SQUARE)
    assert int(info["stage_category"][0, SQUARE]) == CATEGORY_CODES["CSF"]


def test_cleaning_before_polishing_is_a_stage_order_violation(env):
    info = run(env, seed=16, faults=("clean_first",), until=lambda i: bool(i["transition_done"][0, SQUARE]))
    assert bool(info["transition_done"][0, SQUARE]) and not bool(info["transition_success"][0, SQUARE])
    assert int(info["transition_reason"][0, SQUARE]) == 1   # out of order


def test_random_actions_succeed_on_no_polishing_stage(env):
    obs, info = env.reset(seed=17)
    env.action_space.seed(17)
    for _ in range(env.unwrapped.cfg.max_episode_steps):
        obs, _, term, trunc, info = env.step(env.action_space.sample())
        if bool(term.any()) or bool(trunc.any()):
            break
    assert not bool(info["stage_success"][0, SQUARE:CIRCLE + 1].any())


def test_unknown_fault_lists_the_valid_ones(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="valid: no_stabilisation"):
        CoatingExpert(env.unwrapped, faults=("sloppy",))
