"""Behaviour of InnerCavityFinishing-v1 that users rely on (physics on the CPU backend)."""

import gymnasium as gym
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

import srdp_bench.tasks  # noqa: F401
from srdp_bench.tasks.process_sim import ChamferRegion, RimChamferGeometry, ProcessRates

KW = dict(sim_backend="physx_cpu", render_backend="none")
ENV_ID = "InnerCavityFinishing-v1"


@pytest.fixture(scope="module")
def env():
    e = gym.make(ENV_ID, obs_mode="state", **KW)
    yield e
    e.close()


def _hold_action(u) -> torch.Tensor:
    """Keep both arms where they are, tools off."""
    from srdp_bench.tasks.rotations import matrix_to_axis_angle, quat_to_matrix
    a = torch.zeros(1, 18)
    a[0, 0:3], a[0, 3:6] = u.left.tcp.pose.p[0], u.right.tcp_pose.p[0]
    a[0, 6:9] = matrix_to_axis_angle(quat_to_matrix(u.left.tcp.pose.q))[0]
    a[0, 9:12] = matrix_to_axis_angle(quat_to_matrix(u.right.tcp_pose.q))[0]
    return a


def test_check_env_passes():
    e = gym.make(ENV_ID, obs_mode="state", **KW)
    check_env(CPUGymWrapper(e.unwrapped), skip_render_check=True, skip_close_check=True)
    e.close()


def test_obs_has_no_stage_or_roughness_and_info_reports_chamfer_and_boss():
    e = gym.make(ENV_ID, obs_mode="state_dict", **KW)
    obs, info = e.reset(seed=0)
    keys = set(obs["extra"].keys())
    assert {"left_tcp_pose", "right_tcp_pose", "force", "tool_mode", "section_pose", "fixture_pose"} <= keys
    assert not any("stage" in k or k.startswith("ra") or "chamfer" in k for k in keys)
    assert info["chamfer_width_mm"].shape == (1, 10) and info["ra_points_boss"].shape[1] >= 9
    assert e.unwrapped.stage_names == ("cooperative_transportation", "auxiliary_stabilisation",
                                       "chamfer_refinement", "assembly_surface_polishing")
    e.close()


def test_same_seed_same_episode_start_and_rollout(env):
    def rollout(seed):
        obs, _ = env.reset(seed=seed)
        a = _hold_action(env.unwrapped)
        out = [obs]
        for _ in range(5):
            obs, *_ = env.step(a)
            out.append(obs)
        return torch.cat(out)
    assert torch.equal(rollout(3), rollout(3))
    assert not torch.equal(rollout(3), rollout(4))


def test_nan_actions_are_clipped_and_counted(env):
    env.reset(seed=1)
    a = _hold_action(env.unwrapped)
    a[0, 3:6] = float("nan")
    a[0, 16] = float("inf")
    obs, _, _, _, info = env.step(a)
    assert torch.isfinite(obs).all()
    assert int(info["action_nonfinite"][0]) == 4


def test_doing_nothing_fails_transport_by_timeout(env):
    env.reset(seed=2)
    u = env.unwrapped
    a = _hold_action(u)
    limit = int(u.cfg.stages[0].time_limit / u.cfg.dt) + 2
    for _ in range(limit):
        _, _, _, _, info = env.step(a)
    assert bool(info["stage_done"][0, 0]) and not bool(info["stage_success"][0, 0])
    flags = {f for f, b in zip(u.flag_names, info["stage_flags"][0, 0].tolist()) if b}
    assert {"not_started", "transport_deviation"} <= flags


def test_section_put_down_off_centre_is_a_transport_deviation(env):
    env.reset(seed=3)
    u = env.unwrapped
    target = u.fixture_target()
    p = target.p.clone()
    p[:, 2] += 0.02
    p[:, 0] += 0.012            # 12 mm off: lands on a corner locator
    u.section.set_root_pose(Pose.create_from_pq(p, target.q))
    a = _hold_action(u)
    for _ in range(40):
        _, _, _, _, info = env.step(a)
        if bool(info["stage_done"][0, 0]):
            break
    assert bool(info["stage_done"][0, 0])
    flags = {f for f, b in zip(u.flag_names, info["stage_flags"][0, 0].tolist()) if b}
    assert flags == {"transport_deviation"}
    assert int(info["stage_category"][0, 0]) == 4   # OTH
    assert float(info["transport_error"][0]) > u.cfg["fixture"]["pose_tolerance"]


def test_spindle_in_the_cavity_wall_is_reported_as_a_wall_collision(env):
    env.reset(seed=4)
    u = env.unwrapped
    u.section.set_root_pose(u.fixture_target())
    for _ in range(3):   # the placed section completes transport once both arms are clear
        env.step(_hold_action(u))
    u.tracker.stage[:] = 2      # chamfer refinement (a process stage)
    sec = u.cfg["section"]
    inner = u.to_world(torch.tensor([[0.0, sec["opening_half"] - 0.004, sec["wall_top"] - 0.03]]))
    a = _hold_action(u)
    a[0, 3:6] = inner[0]        # drive the disc sideways into the +y wall below the rim
    seen = False
    for _ in range(40):
        _, _, _, _, info = env.step(a)
        seen |= bool(info["wall_contact"][0])
    assert seen and int(info["wall_collision_steps"][0]) >= 2


def test_chamfer_removal_takes_the_burr_off_before_widening():
    geom = RimChamferGeometry(0.05, 0.012, 0.007, 0.065, 0.04)
    cells = geom.cells(0.004)
    r = ChamferRegion("chamfer", geom, (0.0, 0.004), 0.004, 10, 1, "cpu", cells=cells, removal_gain=1.0,
                      width_per_um=0.002)
    m = r.num_cells
    r.reset(torch.tensor([0]), torch.full((1, m), 3.0), torch.ones(1, m))
    r.set_initial_edge(torch.tensor([0]), torch.full((1, m), 30.0), torch.full((1, m), 0.35))
    w = torch.zeros(1, m)
    w[0, 0] = 1.0
    rates = ProcessRates(preston=1.0, relax_depth=1.0, dust_per_um=0.0, pickup_rate=0.0)
    r.polish(w, torch.ones(1, 1), torch.tensor([20.0]), torch.tensor([1.0]), 1.0, rates)   # 20 um
    assert float(r.burr()[0, 0]) == pytest.approx(10.0) and float(r.width()[0, 0]) == pytest.approx(0.35)
    r.polish(w, torch.ones(1, 1), torch.tensor([30.0]), torch.tensor([1.0]), 1.0, rates)   # 50 um total
    assert float(r.burr()[0, 0]) == 0.0 and float(r.width()[0, 0]) == pytest.approx(0.35 + 0.002 * 20)
    assert float(r.width()[0, 1]) == pytest.approx(0.35)   # untouched cell keeps its width


def test_random_actions_run_and_do_not_finish_the_workflow(env):
    env.reset(seed=5)
    space = env.action_space
    space.seed(5)
    for _ in range(200):
        obs, _, term, trunc, info = env.step(torch.as_tensor(space.sample()))
        assert torch.isfinite(obs).all()
        if bool(term.any()) or bool(trunc.any()):
            break
    assert not bool(info["success"][0])
    assert not bool(info["stage_success"][0].any())
