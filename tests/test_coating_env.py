"""Behaviour of CoatingPolishing-v1 that users rely on (physics on the CPU backend)."""

import gymnasium as gym
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

import srdp_bench.tasks  # noqa: F401

KW = dict(sim_backend="physx_cpu", render_backend="none")


@pytest.fixture(scope="module")
def env():
    e = gym.make("CoatingPolishing-v1", obs_mode="state", **KW)
    yield e
    e.close()


def test_check_env_passes():
    e = gym.make("CoatingPolishing-v1", obs_mode="state", **KW)
    check_env(CPUGymWrapper(e.unwrapped), skip_render_check=True, skip_close_check=True)
    e.close()


def test_state_dict_obs_has_no_stage_or_roughness():
    e = gym.make("CoatingPolishing-v1", obs_mode="state_dict", **KW)
    obs, info = e.reset(seed=0)
    keys = set(obs["extra"].keys())
    assert {"left_tcp_pose", "right_tcp_pose", "force", "tool_mode"} <= keys
    assert not any("stage" in k or "ra" == k[:2] for k in keys)
    assert "stage" in info and "ra_points_square" in info
    e.close()


def test_same_seed_same_initial_state_different_seed_differs(env):
    env.reset(seed=5)
    s1 = env.unwrapped.get_state_dict()
    env.reset(seed=5)
    s2 = env.unwrapped.get_state_dict()
    env.reset(seed=6)
    s3 = env.unwrapped.get_state_dict()
    flat = lambda s: torch.cat([v.flatten() for v in _leaves(s)])
    assert torch.equal(flat(s1), flat(s2))
    assert not torch.equal(flat(s1), flat(s3))
    assert not torch.equal(s1["task"]["law_params"], s3["task"]["law_params"])


def _leaves(d):
    for v in d.values():
        yield from (_leaves(v) if isinstance(v, dict) else [v])


def test_nan_inf_and_huge_actions_are_clipped_and_counted(env):
    obs, info = env.reset(seed=1)
    a = torch.zeros(1, 18)
    a[0, :6] = float("nan")
    a[0, 13] = float("inf")
    a[0, 14] = 1e12
    obs, r, term, trunc, info = env.step(a)
    assert torch.isfinite(obs).all()
    assert int(info["action_nonfinite"][0]) == 7 and int(info["action_clipped"][0]) == 1


def test_doing_nothing_succeeds_on_no_polishing_stage(env):
    obs, info = env.reset(seed=2)
    u = env.unwrapped
    hold = torch.zeros(1, 18)
    hold[0, 0:3] = u.left.tcp.pose.p[0]
    hold[0, 3:6] = u.right.tcp_pose.p[0]
    for _ in range(int(u.cfg.stages[0].time_limit / u.cfg.dt) + 5):
        obs, r, term, trunc, info = env.step(hold)
    assert not bool(info["stage_success"][0, 0])
    assert int(info["stage"][0]) >= 1
    assert not bool(info["stage_success"][0, 1:3].any())


def test_rgb_observations_render_the_scene():
    from srdp_bench.tasks.robots import render_device_available
    if not render_device_available():
        pytest.skip("no Vulkan device (scripts/install-vulkan.sh could not install Mesa lavapipe here)")
    e = gym.make("CoatingPolishing-v1", obs_mode="rgb", sim_backend="physx_cpu", render_backend="cpu")
    obs, _ = e.reset(seed=0)
    rgb = obs["sensor_data"]["base_camera"]["rgb"]
    assert rgb.shape == (1, 128, 128, 3) and rgb.dtype == torch.uint8
    assert rgb.float().std() > 5.0, "the image shows more than a flat colour"
    e.close()


def _hold_action(u, grip: float) -> torch.Tensor:
    from srdp_bench.tasks.rotations import matrix_to_axis_angle
    a = torch.zeros(1, 18)
    a[0, 0:3], a[0, 3:6] = u.controller.ref_pos[0, 0], u.controller.ref_pos[0, 1]
    a[0, 6:12] = matrix_to_axis_angle(u.controller.ref_rot[0]).reshape(-1)
    a[0, 16] = grip
    return a


@pytest.mark.parametrize("stage", [1, 3, 4])
def test_prompting_puts_the_env_at_the_stage_entry_state(env, stage):
    env.reset(seed=4)
    u = env.unwrapped
    u.tracker.stage[:] = stage          # as if the workflow had moved on to this stage
    u.prompt_stage()
    rpm_at_entry = float(u.controller.spindle_rpm[0])
    for _ in range(20):
        obs, _, _, _, info = env.step(_hold_action(u, grip=1.0 if stage == 4 else -1.0))
    assert bool(info["prompted"][0, stage]) and int(info["stage"][0]) == stage
    if stage == 1:   # spindle hovering over the square hole's band, stopped as in the demonstrations
        face = u.to_cabin(u.disc_face())
        uv, height = srdp_bench.tasks.cabin_scene.surface_coords(face, u.cfg["panel"]["radius"])
        assert 0.02 < float(height[0]) < 0.06
        assert 0.0 < float(u.regions["square"].geometry.edge_distance(uv)[0]) < 0.03
        assert rpm_at_entry == 0.0
    elif stage == 3:  # open gripper above the vacuum handle
        gap = u.left.tcp.pose.p[0] - u.vacuum.pose.p[0]
        assert abs(float(gap[0])) < 0.01 and abs(float(gap[1])) < 0.01 and 0.15 < float(gap[2]) < 0.25
    else:            # the vacuum is held and there is dust to clean
        assert bool(info["activity"][0, 3]), "vacuum grasped"
        assert float(u.vacuum.pose.p[0, 2]) > u.cfg["layout"]["holder_height"] + 0.05
        assert float(info["dust_fraction"][0]) == pytest.approx(1.0)
