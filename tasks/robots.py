"""Robots of srdp-bench.

* ``srdp_panda_gripper`` -- ManiSkill's Panda with a stiffer arm, ``pd_ee_pose`` only.
* ``srdp_panda_spindle`` -- a Panda arm (no hand) carrying a rotary polishing
  spindle whose disc head sits on a passive prismatic spring (``head_joint``).

Both agents are controlled in ``pd_ee_pose`` mode: the arm action is an
*absolute* end-effector pose ``[x, y, z, rx, ry, rz]`` of the IK link, in the
robot root frame (``panda_link0``), metres and radians, rotation given as
intrinsic ``XYZ`` euler angles (pytorch3d convention, R = Rx(rx) Ry(ry) Rz(rz)).
``[*p, pi, 0, 0]`` points the tool straight down.  The gripper agent appends
one gripper command, normalised to [-1, 1] (-1: fingers at -0.01 m = squeeze,
1: 0.04 m = open), as in Panda's own ``pd_ee_pose``.  The CPU IK (pinocchio,
100 iterations from the current qpos) silently keeps the current joint target
when it fails, e.g. for an unreachable pose.

Generated URDF/SRDF/mesh files are written to :func:`cache_dir`, content-addressed
and atomically (temp file + ``os.replace``).  When no render device exists
(:func:`render_device_available` is False) the URDFs are written without any
``<visual>`` so the robots still load in a physics-only process.

One module, over 400 lines, because both robots are built from one set of URDF pieces, controller
configs and the spindle head's drive, registered together.
"""

from __future__ import annotations

import functools
import hashlib
import os
import xml.etree.ElementTree as ET
from copy import deepcopy
from pathlib import Path

import numpy as np
import sapien
import torch

from mani_skill import PACKAGE_ASSET_DIR
from mani_skill.agents.base_agent import BaseAgent, Keyframe
from mani_skill.agents.controllers import (
    PDEEPoseControllerConfig,
    PDJointPosControllerConfig,
    PDJointPosMimicControllerConfig,
    deepcopy_dict,
)
from mani_skill.agents.registration import register_agent
from mani_skill.agents.robots.panda import Panda
from mani_skill.utils.structs.link import Link
from mani_skill.utils.structs.pose import Pose

from srdp_bench.atomic_io import atomic_write_text

__all__ = [
    "ARM_STIFFNESS",
    "ARM_DAMPING",
    "ARM_FORCE_LIMIT",
    "HEAD_STIFFNESS",
    "HEAD_DAMPING",
    "HEAD_TRAVEL",
    "TCP_OFFSET",
    "SrdpPandaGripper",
    "SrdpPandaSpindle",
    "cache_dir",
    "render_device_available",
    "gripper_urdf_path",
    "spindle_urdf_path",
]

PANDA_DIR = Path(PACKAGE_ASSET_DIR) / "robots" / "panda"
PANDA_URDF = PANDA_DIR / "panda_v2.urdf"
PANDA_SRDF = PANDA_DIR / "panda_v2.srdf"

# Arm joint PD gains (Nm/rad, Nm s/rad) and torque limits (Nm, the real Panda's
# per-joint limits).  With Panda's default 1e3/1e2 the spindle TCP sags ~7 mm
# from its target under a ~20 N press; 1e4/5e2 gives ~0.5 mm at 10 N and
# ~2 mm at 25 N, and settles a 25 cm move in ~0.4 s (8 control steps @ 20 Hz).
ARM_STIFFNESS = 1e4
ARM_DAMPING = 5e2
ARM_FORCE_LIMIT = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]

# Passive compliant head (prismatic spring along tool z).
HEAD_STIFFNESS = 1500.0  # N/m
HEAD_DAMPING = 25.0  # N s/m
HEAD_TRAVEL = 0.03  # m, head can be pushed back this far into the body

# Spindle geometry, metres / kg, expressed in the tool frame (z out of the tool,
# origin at the flange panda_link8, rotated like panda_hand).
BODY_RADIUS, BODY_LENGTH, BODY_MASS = 0.035, 0.10, 1.0
HEAD_RADIUS, HEAD_THICKNESS, HEAD_MASS = 0.015, 0.01, 0.15
HEAD_CROWN = 0.0008  # m, disc rim below the face centre (tilt tolerance ~ 0.05 rad)
TCP_OFFSET = 0.135  # flange -> uncompressed disc face (body ends at 0.10)

REST_QPOS_ARM = [0.0, np.pi / 8, 0.0, -np.pi * 5 / 8, 0.0, np.pi * 3 / 4, np.pi / 4]
ARM_JOINTS = [f"panda_joint{i}" for i in range(1, 8)]


# --------------------------------------------------------------------------- #
# Render device / cache helpers
# --------------------------------------------------------------------------- #
@functools.lru_cache(maxsize=None)
def render_device_available() -> bool:
    """True if SAPIEN can create render resources (a Vulkan device exists)."""
    try:
        sapien.render.RenderMaterial()
        return True
    except RuntimeError:
        return False


def cache_dir() -> Path:
    """Per-user directory for generated robot files (``$SRDP_BENCH_CACHE_DIR`` or
    ``$XDG_CACHE_HOME/srdp_bench/robots``), created on demand."""
    root = os.environ.get("SRDP_BENCH_CACHE_DIR")
    if root is None:
        xdg = os.environ.get("XDG_CACHE_HOME", str(Path.home() / ".cache"))
        root = os.path.join(xdg, "srdp_bench", "robots")
    path = Path(root)
    path.mkdir(parents=True, exist_ok=True)
    return path


def _write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` unless it already exists (names are content
    hashes), atomically (:func:`srdp_bench.atomic_io.atomic_write_text`)."""
    if path.exists():
        return
    atomic_write_text(path, text)


def _write_robot(stem: str, urdf: str, srdf: str) -> str:
    """Store a URDF and its SRDF (same stem, as SAPIEN expects) under a content
    hash; the SRDF is written first so a visible URDF always has its SRDF."""
    digest = hashlib.sha256((urdf + "\0" + srdf).encode()).hexdigest()[:16]
    base = cache_dir() / f"{stem}-{digest}"
    _write_atomic(base.with_suffix(".srdf"), srdf)
    _write_atomic(base.with_suffix(".urdf"), urdf)
    return str(base.with_suffix(".urdf"))


def _store_obj(prefix: str, lines: list[str]) -> str:
    """Write OBJ ``lines`` to the cache under a content-addressed name; returns the path."""
    text = "\n".join(lines) + "\n"
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    path = cache_dir() / f"{prefix}-{digest}.obj"
    _write_atomic(path, text)
    return str(path)


def _prism_obj(radius: float, length: float, n: int = 24) -> str:
    """Store a closed n-gon prism (cylinder along z, centred at the origin) as
    an OBJ file for convex collision (PhysX has no GPU cylinder); returns path."""
    ang = np.arange(n) * 2 * np.pi / n
    lines = [f"v {radius * np.cos(a):.6f} {radius * np.sin(a):.6f} {z:.6f}"
             for z in (-length / 2, length / 2) for a in ang]
    lines += ["f " + " ".join(str(i + 1) for i in reversed(range(n))),
              "f " + " ".join(str(n + i + 1) for i in range(n))]
    for i in range(n):
        j = (i + 1) % n
        lines.append(f"f {i + 1} {j + 1} {n + j + 1} {n + i + 1}")
    return _store_obj("prism", lines)


def _crowned_disc_obj(radius: float, thickness: float, crown: float, n: int = 24, rings: int = 3) -> str:
    """Store a polishing disc centred at the origin (axis z, spanning z in [-t/2, t/2]) whose +z face
    is crowned: its rim sits ``crown`` m below the face centre. Returns the OBJ path.

    The crown keeps the contact patch off the sharp rim when the disc tilts slightly against the
    surface, so the rim cannot snag on the internal edges between the panel's collision boxes.
    """
    ang = np.arange(n) * 2 * np.pi / n
    verts = [(radius * np.cos(a), radius * np.sin(a), -thickness / 2) for a in ang]  # back ring
    for k in range(rings, 0, -1):                                                      # rim -> inner
        r, z = radius * k / rings, thickness / 2 - crown * (k / rings) ** 2
        verts += [(r * np.cos(a), r * np.sin(a), z) for a in ang]
    verts.append((0.0, 0.0, thickness / 2))
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts]
    ring = lambda k, i: k * n + (i % n) + 1   # 1-based OBJ index; ring 0 = back
    lines.append("f " + " ".join(str(ring(0, i)) for i in reversed(range(n))))
    for k in range(rings):
        for i in range(n):
            lines.append(f"f {ring(k, i)} {ring(k, i + 1)} {ring(k + 1, i + 1)} {ring(k + 1, i)}")
    centre = len(verts)
    for i in range(n):
        lines.append(f"f {ring(rings, i)} {ring(rings, i + 1)} {centre}")
    return _store_obj("disc", lines)


# --------------------------------------------------------------------------- #
# URDF generation
# --------------------------------------------------------------------------- #
def _load_panda_xml(visuals: bool) -> ET.Element:
    """panda_v2.urdf with absolute mesh paths, optionally without visuals."""
    root = ET.parse(PANDA_URDF).getroot()
    for mesh in root.iter("mesh"):
        fname = mesh.get("filename")
        if not os.path.isabs(fname):
            mesh.set("filename", str((PANDA_DIR / fname).resolve()))
    if not visuals:
        for link in root.findall("link"):
            for vis in link.findall("visual"):
                link.remove(vis)
    return root


def _to_string(root: ET.Element) -> str:
    ET.indent(root)
    return '<?xml version="1.0" ?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def gripper_urdf_path(visuals: bool | None = None) -> str:
    """URDF for the gripper agent: stock panda_v2.urdf if visuals are wanted,
    else a visual-free copy (with panda_v2.srdf alongside) in the cache."""
    if visuals is None:
        visuals = render_device_available()
    if visuals:
        return str(PANDA_URDF)
    urdf = _to_string(_load_panda_xml(visuals=False))
    return _write_robot("srdp_panda_gripper_novis", urdf, PANDA_SRDF.read_text())


def _sub(parent: ET.Element, tag: str, **attrib) -> ET.Element:
    return ET.SubElement(parent, tag, {k: str(v) for k, v in attrib.items()})


def _xyz(*v: float) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _add_inertial(link, mass, z, ixx, izz):
    inertial = _sub(link, "inertial")
    _sub(inertial, "origin", xyz=_xyz(0, 0, z), rpy="0 0 0")
    _sub(inertial, "mass", value=mass)
    _sub(inertial, "inertia", ixx=ixx, ixy=0, ixz=0, iyy=ixx, iyz=0, izz=izz)


def _add_cylinder(link, tag, radius, length, z, color=None, mesh=None):
    """Add a z-axis cylinder <visual> (with colour) or <collision> (as mesh)."""
    el = _sub(link, tag)
    _sub(el, "origin", xyz=_xyz(0, 0, z), rpy="0 0 0")
    geom = _sub(el, "geometry")
    if mesh is not None:
        _sub(geom, "mesh", filename=mesh)
    else:
        _sub(geom, "cylinder", radius=radius, length=length)
    if color is not None:
        mat = _sub(el, "material", name=f"{link.get('name')}_{len(link)}")
        _sub(mat, "color", rgba=_xyz(*color))


def _add_joint(root, name, jtype, parent, child, xyz=(0, 0, 0), rpy=(0, 0, 0)):
    joint = _sub(root, "joint", name=name, type=jtype)
    _sub(joint, "origin", xyz=_xyz(*xyz), rpy=_xyz(*rpy))
    _sub(joint, "parent", link=parent)
    _sub(joint, "child", link=child)
    return joint


def _spindle_xml(visuals: bool) -> ET.Element:
    root = _load_panda_xml(visuals)
    root.set("name", "srdp_panda_spindle")
    keep = {f"panda_link{i}" for i in range(9)}
    for link in root.findall("link"):
        if link.get("name") not in keep:
            root.remove(link)
    for joint in root.findall("joint"):
        if joint.find("child").get("link") not in keep:
            root.remove(joint)

    # Spindle body, rotated like panda_hand so the tool frame matches panda_hand_tcp.
    body = _sub(root, "link", name="spindle_body")
    if visuals:
        _add_cylinder(body, "visual", BODY_RADIUS, BODY_LENGTH, BODY_LENGTH / 2,
                      color=(0.55, 0.57, 0.6, 1.0))
    _add_cylinder(body, "collision", 0, 0, BODY_LENGTH / 2,
                  mesh=_prism_obj(BODY_RADIUS, BODY_LENGTH))
    r2, h2 = BODY_RADIUS**2, BODY_LENGTH**2
    _add_inertial(body, BODY_MASS, BODY_LENGTH / 2,
                  BODY_MASS * (3 * r2 + h2) / 12, BODY_MASS * r2 / 2)
    _add_joint(root, "spindle_body_joint", "fixed", "panda_link8", "spindle_body",
               rpy=(0, 0, -np.pi / 4))

    # Massless TCP frame at the uncompressed disc face.
    _sub(root, "link", name="spindle_tcp")
    _add_joint(root, "spindle_tcp_joint", "fixed", "spindle_body", "spindle_tcp",
               xyz=(0, 0, TCP_OFFSET))

    # Polishing disc; link frame = disc face, disc spans z in [-thickness, 0].
    head = _sub(root, "link", name="polish_head")
    if visuals:
        _add_cylinder(head, "visual", HEAD_RADIUS, HEAD_THICKNESS, -HEAD_THICKNESS / 2,
                      color=(0.95, 0.55, 0.1, 1.0))
        stem = TCP_OFFSET - BODY_LENGTH  # spindle shaft reaching into the body
        _add_cylinder(head, "visual", 0.006, stem, -HEAD_THICKNESS - stem / 2,
                      color=(0.3, 0.3, 0.3, 1.0))
    _add_cylinder(head, "collision", 0, 0, -HEAD_THICKNESS / 2,
                  mesh=_crowned_disc_obj(HEAD_RADIUS, HEAD_THICKNESS, HEAD_CROWN))
    r2, h2 = HEAD_RADIUS**2, HEAD_THICKNESS**2
    _add_inertial(head, HEAD_MASS, -HEAD_THICKNESS / 2,
                  HEAD_MASS * (3 * r2 + h2) / 12, HEAD_MASS * r2 / 2)
    joint = _add_joint(root, "head_joint", "prismatic", "spindle_body", "polish_head",
                       xyz=(0, 0, TCP_OFFSET))
    _sub(joint, "axis", xyz="0 0 1")
    _sub(joint, "limit", lower=-HEAD_TRAVEL, upper=0.0, effort=1000, velocity=1.0)
    return root


def _spindle_srdf() -> str:
    """panda_v2.srdf collision pairs among kept links + tool vs wrist links."""
    src = ET.parse(PANDA_SRDF).getroot()
    root = ET.Element("robot", name="srdp_panda_spindle")
    arm = {f"panda_link{i}" for i in range(9)}
    for el in src.findall("disable_collisions"):
        if el.get("link1") in arm and el.get("link2") in arm:
            root.append(deepcopy(el))
    for tool in ("spindle_body", "polish_head"):
        for link in ("panda_link5", "panda_link6", "panda_link7"):
            _sub(root, "disable_collisions", link1=tool, link2=link, reason="Default")
    _sub(root, "disable_collisions", link1="spindle_body", link2="polish_head",
         reason="Default")
    return _to_string(root)


def spindle_urdf_path(visuals: bool | None = None) -> str:
    """Generate (once per content) the spindle URDF + SRDF; returns the URDF path."""
    if visuals is None:
        visuals = render_device_available()
    urdf = _to_string(_spindle_xml(visuals))
    stem = "srdp_panda_spindle" + ("" if visuals else "_novis")
    return _write_robot(stem, urdf, _spindle_srdf())


# --------------------------------------------------------------------------- #
# Agents
# --------------------------------------------------------------------------- #
def _arm_ee_pose_config(agent: BaseAgent) -> PDEEPoseControllerConfig:
    """Absolute EE pose IK controller for the 7 arm joints (see module doc)."""
    return PDEEPoseControllerConfig(
        joint_names=ARM_JOINTS,
        pos_lower=-2.0,
        pos_upper=2.0,
        stiffness=agent.arm_stiffness,
        damping=agent.arm_damping,
        force_limit=agent.arm_force_limit,
        ee_link=agent.ee_link_name,
        urdf_path=agent.urdf_path,
        use_delta=False,
        normalize_action=False,
    )


def _arm_joint_pos_config(agent: BaseAgent) -> PDJointPosControllerConfig:
    """Absolute joint targets (rad) for the 7 arm joints; the tasks solve IK themselves (tasks/arm_ik.py)."""
    return PDJointPosControllerConfig(
        ARM_JOINTS,
        lower=None,
        upper=None,
        stiffness=agent.arm_stiffness,
        damping=agent.arm_damping,
        force_limit=agent.arm_force_limit,
        normalize_action=False,
    )


@register_agent()
class SrdpPandaGripper(Panda):
    """Panda with a stiffer arm; only ``pd_ee_pose`` (7-D: abs. EE pose of
    ``panda_hand_tcp`` + normalised gripper command)."""

    uid = "srdp_panda_gripper"
    arm_stiffness = ARM_STIFFNESS
    arm_damping = ARM_DAMPING
    arm_force_limit = ARM_FORCE_LIMIT

    def __init__(self, *args, **kwargs):
        self.urdf_path = gripper_urdf_path()
        super().__init__(*args, **kwargs)

    @property
    def _controller_configs(self):
        gripper = PDJointPosMimicControllerConfig(
            self.gripper_joint_names,
            lower=-0.01,
            upper=0.04,
            stiffness=self.gripper_stiffness,
            damping=self.gripper_damping,
            force_limit=self.gripper_force_limit,
            mimic={"panda_finger_joint2": {"joint": "panda_finger_joint1"}},
        )
        return deepcopy_dict(
            dict(pd_ee_pose=dict(arm=_arm_ee_pose_config(self), gripper=gripper),
                 pd_joint_pos=dict(arm=_arm_joint_pos_config(self), gripper=gripper))
        )


@register_agent()
class SrdpPandaSpindle(BaseAgent):
    """Panda arm with a polishing spindle on a compliant head (6-D abs. EE pose).

    IK link: ``spindle_tcp`` (uncompressed disc face, z out of the tool).
    The disc ``polish_head`` rides on ``head_joint`` (prismatic, -HEAD_TRAVEL..0 m),
    a passive spring of HEAD_STIFFNESS N/m / HEAD_DAMPING N s/m around 0.
    """

    uid = "srdp_panda_spindle"
    # A spinning disc rubs in every direction, so the net tangential drag on the path is small and
    # kinetic: low friction on the disc avoids stick-slip that a non-rotating contact would show.
    urdf_config = dict(
        _materials=dict(disc=dict(static_friction=0.05, dynamic_friction=0.05, restitution=0.0)),
        link=dict(polish_head=dict(material="disc")),
    )
    keyframes = dict(
        rest=Keyframe(qpos=np.array(REST_QPOS_ARM + [0.0]), pose=sapien.Pose())
    )
    arm_joint_names = ARM_JOINTS
    head_joint_name = "head_joint"
    ee_link_name = "spindle_tcp"
    arm_stiffness = ARM_STIFFNESS
    arm_damping = ARM_DAMPING
    arm_force_limit = ARM_FORCE_LIMIT

    def __init__(self, *args, **kwargs):
        self.urdf_path = spindle_urdf_path()
        super().__init__(*args, **kwargs)

    @property
    def _controller_configs(self):
        return deepcopy_dict(dict(pd_ee_pose=dict(arm=_arm_ee_pose_config(self)),
                                  pd_joint_pos=dict(arm=_arm_joint_pos_config(self))))

    def _after_init(self):
        links = self.robot.links_map
        self.tcp: Link = links[self.ee_link_name]
        self.head_link: Link = links["polish_head"]
        """The disc link; its collision is what touches the workpiece."""
        self.head_joint = self.robot.active_joints_map[self.head_joint_name]
        names = [j.name for j in self.robot.active_joints]
        self._head_qidx = names.index(self.head_joint_name)
        self.head_joint.set_drive_properties(HEAD_STIFFNESS, HEAD_DAMPING)
        self._flange_on = False
        self.flange_stiffness = HEAD_STIFFNESS    # the env sets its task's flange stiffness
        self._set_head_target()

    def _set_head_target(self):
        # On the GPU the target buffer only exists after sim init (default 0 anyway).
        if not self.scene.gpu_sim_enabled or self.scene._gpu_sim_initialized:
            self.head_joint.set_drive_target(0.0)

    def reset(self, init_qpos: torch.Tensor = None):
        super().reset(init_qpos)
        self.set_head_drive(False, force=True)

    def set_head_drive(self, flange: bool, target: torch.Tensor | None = None, force: bool = False) -> None:
        """Head joint drive: the contact flange (``flange_stiffness`` N/m toward ``target`` (N,) m, set by
        the env in process mode) when ``flange``, else the passive spring about the end stop. The gains
        change on a switch, or always with ``force`` (after a reset or a state restore)."""
        if flange:
            self.head_joint.set_drive_target(target if self.scene.gpu_sim_enabled else float(target[0]))
        if flange != self._flange_on or force:
            self._flange_on = flange
            k = self.flange_stiffness if flange else HEAD_STIFFNESS
            self.head_joint.set_drive_properties(k, HEAD_DAMPING)
            if not flange:
                self._set_head_target()

    @property
    def head_compression(self) -> torch.Tensor:
        """(N,) metres the head is pushed back into the body (>= 0)."""
        return (-self.robot.get_qpos()[:, self._head_qidx]).clamp(min=0.0)

    @property
    def tcp_pose(self) -> Pose:
        """World pose of ``spindle_tcp`` (nominal disc face)."""
        return self.tcp.pose

    @property
    def tcp_pos(self) -> torch.Tensor:
        return self.tcp.pose.p

    def is_static(self, threshold: float = 0.2):
        """True where all arm joint speeds are <= threshold rad/s."""
        qvel = self.robot.get_qvel()[:, : len(self.arm_joint_names)]
        return torch.max(torch.abs(qvel), 1)[0] <= threshold
