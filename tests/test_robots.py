"""Tests for srdp_bench.tasks.robots (gripper + compliant polishing spindle)."""

import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import sapien
import torch

from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.utils.registration import register_env
from srdp_bench.tasks import robots

# mani_skill's NaN check on torch actions triggers a numpy 2 deprecation per step
pytestmark = pytest.mark.filterwarnings("ignore:__array_wrap__:DeprecationWarning")

GRIPPER_BASE = (-0.5, 0.32, 0.0)
SPINDLE_BASE = (-0.5, -0.32, 0.0)
BOX_TOP = 0.20  # m, workpiece top surface (world z)
BOX_CENTER_ROOT_X = 0.45  # m, box centre in the spindle root frame
BOX_HALF = (0.06, 0.06, BOX_TOP / 2)
DOWN = [np.pi, 0.0, 0.0]  # XYZ euler: tool z pointing down


@register_env("SrdpRobotsTest-v0", max_episode_steps=10_000)
class RobotsTestEnv(BaseEnv):
    """Gripper + spindle Panda, and a static box workpiece under the spindle."""

    SUPPORTED_ROBOTS = [("srdp_panda_gripper", "srdp_panda_spindle")]
    SUPPORTED_REWARD_MODES = ["none"]

    def __init__(self, *args, robot_uids=("srdp_panda_gripper", "srdp_panda_spindle"), **kw):
        super().__init__(*args, robot_uids=robot_uids, **kw)

    def _load_agent(self, options):
        super()._load_agent(options, [sapien.Pose(p=GRIPPER_BASE), sapien.Pose(p=SPINDLE_BASE)])

    def _load_scene(self, options):
        builder = self.scene.create_actor_builder()
        builder.add_box_collision(half_size=BOX_HALF)  # no visual: works without a GPU
        builder.initial_pose = sapien.Pose(
            p=[SPINDLE_BASE[0] + BOX_CENTER_ROOT_X, SPINDLE_BASE[1], BOX_TOP / 2]
        )
        self.box = builder.build_static(name="workpiece")

    def _initialize_episode(self, env_idx, options):
        for agent in self.agent.agents:
            agent.reset(torch.tensor(agent.keyframes["rest"].qpos, dtype=torch.float32))

    def evaluate(self):
        return {}

    def _get_obs_extra(self, info):
        return {}


def make_env():
    return gym.make(
        "SrdpRobotsTest-v0",
        obs_mode="state",
        control_mode="pd_ee_pose",
        sim_backend="physx_cpu",
        render_backend="none",
        reward_mode="none",
    )


@pytest.fixture(scope="module")
def env():
    e = make_env()
    yield e
    e.close()


def agents(env):
    g, s = env.unwrapped.agent.agents
    assert isinstance(g, robots.SrdpPandaGripper) and isinstance(s, robots.SrdpPandaSpindle)
    return g, s


def step(env, gripper_action, spindle_action, n):
    keys = list(env.unwrapped.agent.agents_dict)
    for _ in range(n):
        env.step({keys[0]: np.float32(gripper_action), keys[1]: np.float32(spindle_action)})


def root_pose(agent, pose):
    return agent.robot.pose.inv() * pose


def euler_xyz(rx, ry, rz):
    """Intrinsic XYZ: R = Rx @ Ry @ Rz."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rx @ Ry @ Rz


def rot_angle(R1, R2):
    return np.arccos(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1))


def spindle_hold(s):
    return [*root_pose(s, s.tcp_pose).p[0].tolist(), *DOWN]


ABOVE_BOX = [BOX_CENTER_ROOT_X, 0.0, 0.26, *DOWN]
GRIPPER_HOLD = [0.615, 0.0, 0.17, *DOWN, 1.0]  # ~ rest TCP pose


def approach_box(env):
    """Lift the spindle out of the way, then hover it over the box centre."""
    step(env, GRIPPER_HOLD, [0.60, 0.0, 0.28, *DOWN], 15)
    step(env, GRIPPER_HOLD, ABOVE_BOX, 25)


# --------------------------------------------------------------------------- #
# Generated files
# --------------------------------------------------------------------------- #
def test_spindle_urdf_structure(tmp_path, monkeypatch):
    monkeypatch.setenv("SRDP_BENCH_CACHE_DIR", str(tmp_path))
    path = Path(robots.spindle_urdf_path(visuals=True))
    assert path.parent == tmp_path and path.suffix == ".urdf"
    root = ET.parse(path).getroot()
    links = {l.get("name") for l in root.findall("link")}
    assert links == {f"panda_link{i}" for i in range(9)} | {"spindle_body", "spindle_tcp", "polish_head"}
    joints = {j.get("name"): j for j in root.findall("joint")}
    assert not any("finger" in n or "hand" in n for n in joints)
    head = joints["head_joint"]
    assert head.get("type") == "prismatic"
    assert (head.find("parent").get("link"), head.find("child").get("link")) == ("spindle_body", "polish_head")
    assert head.find("axis").get("xyz") == "0 0 1"
    assert float(head.find("limit").get("lower")) == pytest.approx(-0.03)
    assert float(head.find("limit").get("upper")) == 0.0
    # uncompressed disc face coincides with spindle_tcp
    tcp_xyz = joints["spindle_tcp_joint"].find("origin").get("xyz")
    assert head.find("origin").get("xyz") == tcp_xyz
    for mesh in root.iter("mesh"):
        assert os.path.isabs(mesh.get("filename")) and os.path.isfile(mesh.get("filename"))
    # visuals kept for arm, added for the tool
    vis_links = {l.get("name") for l in root.findall("link") if l.find("visual") is not None}
    assert {"panda_link0", "spindle_body", "polish_head"} <= vis_links
    srdf = ET.parse(path.with_suffix(".srdf")).getroot()
    pairs = {frozenset((d.get("link1"), d.get("link2"))) for d in srdf.findall("disable_collisions")
             if d.get("reason") == "Default"}
    assert frozenset(("spindle_body", "panda_link7")) in pairs
    assert frozenset(("polish_head", "panda_link7")) in pairs
    assert all(l in links for p in pairs for l in p)
    # content addressed: same content -> same file, no temp leftovers
    assert robots.spindle_urdf_path(visuals=True) == str(path)
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.parametrize("which", ["gripper", "spindle"])
def test_stripped_urdf_has_no_visuals(tmp_path, monkeypatch, which):
    monkeypatch.setenv("SRDP_BENCH_CACHE_DIR", str(tmp_path))
    fn = robots.gripper_urdf_path if which == "gripper" else robots.spindle_urdf_path
    path = Path(fn(visuals=False))
    assert path.parent == tmp_path
    text = path.read_text()
    root = ET.fromstring(text)
    assert root.findall(".//visual") == [] and "<visual" not in text
    assert len(root.findall(".//collision")) >= 8
    for mesh in root.iter("mesh"):
        assert os.path.isabs(mesh.get("filename")) and os.path.isfile(mesh.get("filename"))
    assert path.with_suffix(".srdf").is_file()
    if which == "gripper":
        assert robots.gripper_urdf_path(visuals=True) == str(robots.PANDA_URDF)


# --------------------------------------------------------------------------- #
# Agents in a scene
# --------------------------------------------------------------------------- #
def test_agent_setup(env):
    env.reset(seed=0)
    g, s = agents(env)
    assert g.supported_control_modes == ["pd_ee_pose", "pd_joint_pos"] == s.supported_control_modes
    assert g.action_space.shape == (7,) and s.action_space.shape == (6,)
    assert g.ee_link_name == "panda_hand_tcp" and s.ee_link_name == "spindle_tcp"
    # head joint: passive spring, not driven by the arm controller
    assert "head_joint" not in [j.name for j in s.controller.joints]
    assert s.head_joint.stiffness.item() == pytest.approx(robots.HEAD_STIFFNESS)
    assert s.head_joint.damping.item() == pytest.approx(robots.HEAD_DAMPING)
    assert s.robot.active_joints_map["panda_joint1"].stiffness.item() == pytest.approx(robots.ARM_STIFFNESS)
    assert len(s.keyframes["rest"].qpos) == s.robot.max_dof == 8
    assert s.head_compression.shape == (1,) and s.head_compression.item() == pytest.approx(0.0, abs=1e-4)
    # rest keyframe points the tool down; head face coincides with the TCP
    R = s.tcp_pose.to_transformation_matrix()[0, :3, :3].numpy()
    assert R[2, 2] == pytest.approx(-1.0, abs=1e-3)
    assert torch.allclose(s.head_link.pose.p, s.tcp_pose.p, atol=1e-4)


def test_gripper_tracks_absolute_ee_pose(env):
    env.reset(seed=0)
    g, s = agents(env)
    target = np.array([0.45, 0.10, 0.30, np.pi - 0.2, 0.15, 0.3, 1.0])
    step(env, target, spindle_hold(s), 40)
    tcp = root_pose(g, g.tcp_pose)
    err = np.linalg.norm(tcp.p[0].numpy() - target[:3])
    assert err < 0.005, f"gripper EE position error {err * 1e3:.2f} mm"
    R = tcp.to_transformation_matrix()[0, :3, :3].numpy()
    assert rot_angle(R, euler_xyz(*target[3:6])) < np.deg2rad(1.0)


def test_spindle_reaches_target_above_box(env):
    env.reset(seed=0)
    g, s = agents(env)
    approach_box(env)
    tcp = root_pose(s, s.tcp_pose)
    err = np.linalg.norm(tcp.p[0].numpy() - np.array(ABOVE_BOX[:3]))
    assert err < 0.005, f"spindle TCP error {err * 1e3:.2f} mm"
    R = tcp.to_transformation_matrix()[0, :3, :3].numpy()
    assert rot_angle(R, euler_xyz(*DOWN)) < np.deg2rad(1.0)
    assert s.head_compression.item() < 1e-4
    force = env.unwrapped.scene.get_pairwise_contact_forces(s.head_link, env.unwrapped.box)
    assert torch.linalg.norm(force).item() == 0.0


def test_spindle_press_compresses_head_spring(env):
    env.reset(seed=0)
    g, s = agents(env)
    approach_box(env)
    depth = 0.008
    step(env, GRIPPER_HOLD, [BOX_CENTER_ROOT_X, 0.0, BOX_TOP - depth, *DOWN], 30)
    comp = s.head_compression.item()
    assert comp == pytest.approx(depth, abs=0.003), f"compression {comp * 1e3:.2f} mm"
    force = env.unwrapped.scene.get_pairwise_contact_forces(s.head_link, env.unwrapped.box)[0]
    spring = robots.HEAD_STIFFNESS * comp
    assert torch.linalg.norm(force).item() == pytest.approx(spring, rel=0.3)
    assert force[2].item() > 0  # box pushes the head up
    # lifting off releases the spring
    step(env, GRIPPER_HOLD, ABOVE_BOX, 20)
    assert s.head_compression.item() < 5e-4


def test_agents_load_with_stripped_urdf(tmp_path, monkeypatch):
    monkeypatch.setenv("SRDP_BENCH_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(robots, "render_device_available", lambda: False)
    e = make_env()
    try:
        e.reset(seed=0)
        g, s = agents(e)
        for agent in (g, s):
            assert Path(agent.urdf_path).parent == tmp_path
            assert ET.parse(agent.urdf_path).getroot().findall(".//visual") == []
        assert len(s.head_link._objs[0].collision_shapes) == 1
        step(e, GRIPPER_HOLD, spindle_hold(s), 3)
        assert np.isfinite(e.unwrapped.agent.agents[1].robot.get_qpos().numpy()).all()
    finally:
        e.close()


_NO_DEVICE_SCRIPT = r"""
import importlib.util, json, sys
import sapien
try:
    sapien.render.RenderMaterial(); has_device = True
except RuntimeError:
    has_device = False
from srdp_bench.tasks import robots
spec = importlib.util.spec_from_file_location("_robots_test_mod", sys.argv[1])
mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)
env = mod.make_env(); env.reset(seed=0)
g, s = env.unwrapped.agent.agents
mod.step(env, mod.GRIPPER_HOLD, mod.spindle_hold(s), 2)
print(json.dumps(dict(has_device=has_device, available=robots.render_device_available(),
                      urdfs=[g.urdf_path, s.urdf_path])))
"""


def test_loads_without_render_device(tmp_path):
    """Real no-device run: hide the Vulkan ICDs from a fresh interpreter."""
    env = dict(os.environ, VK_ICD_FILENAMES=str(tmp_path / "none.json"),
               SRDP_BENCH_CACHE_DIR=str(tmp_path / "cache"),
               PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    out = subprocess.run([sys.executable, "-c", _NO_DEVICE_SCRIPT, __file__], env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["has_device"] is False and res["available"] is False
    for urdf in res["urdfs"]:
        assert Path(urdf).parent == tmp_path / "cache"
        assert "<visual" not in Path(urdf).read_text()
