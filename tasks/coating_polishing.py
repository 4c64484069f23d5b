"""CoatingPolishing-v1: dual-arm coating-surface polishing of a spacecraft-cabin section.

Scene (world frame, z up, m): two Panda arms on the floor facing +x, the left one
(``srdp_panda_gripper``) at ``layout.left_base`` and the right one (``srdp_panda_spindle``, a
rotary spindle on a compliant head, 1500 N/m) at ``layout.right_base``. Between them a curved
coated panel (radius 0.8 m) with a square and a circular hole and a support pad on a bracket,
all one body on a compliant mount (prismatic along world z, 4000 N/m). Polishing load excites the
mount near its natural frequency; the left arm pressing on the pad stiffens it. A vacuum cleaner
stands on a holder at ``layout.holder_pos``. Every number lives in ``tasks/data/coating.toml``.

Stages (in order): auxiliary_stabilisation, square_hole_polishing, circular_hole_polishing,
vacuum_grasping, vacuum_cleaning. See the stage table in the data file for every threshold.

Action: flat Box (18,), layout and controller in ``tasks/process_controller.py``:
    [p_left(3), p_right(3), r_left(3), r_right(3), omega rpm, v m/s, F N, u_spindle, u_grip, u_vacuum]
    p_* are TCP position targets (world, m); r_* TCP orientation targets (world, axis-angle). The
    right target is the disc-face point; in process mode the arm places the contact flange at
    mid-stroke past it and the flange presses with F.
Observation (state modes): both arms' qpos/qvel, both TCP poses (world, [p, q wxyz]), the measured
normal contact force f_t (N), the tool mode m_t = [spindle rpm / 1000, gripper opening (m),
vacuum on], what a real cell senses besides (``support_force``, ``surface_finish``; see
``PolishingTaskEnv._get_obs_extra``), and the poses of the cabin and the vacuum. No stage label
and no roughness.
Precision: the gripper arm presses the pad in joint-impedance mode (``[press]``) and the spindle
head is an active contact flange in process mode (``tool.flange_*``), so the press force and the
polishing force move by about a newton per millimetre of target error, as on a torque-controlled
cell with a constant-force actuator (``python -m srdp_bench.tolerance`` measures what each stage
tolerates).
Info: true stage and per-stage results (``stage``, ``stage_done``, ``stage_success``,
``stage_category``, ``stage_flags``, ``stage_signals``, ``transition_done``, ``transition_success``,
``prompted``), the process signals of the step (``force``, ``feed``, ``spindle_rpm``,
``support_force``, ``vibration``, ``activity``), surface state (``ra_points_<region>`` um at the
measurement points, ``coverage_<region>``, ``dust_fraction``) and the action counters
(``action_nonfinite``, ``action_clipped``; cumulative per episode). ``success`` = workflow done
with every stage successful, ``fail`` = workflow done otherwise; either terminates.
Contact forces come from SAPIEN contacts (``tasks/contact_meter.py``: every measured body pair in
one pass over the contact list per physics substep), averaged over the substeps of a control step,
plus Gaussian sensor noise on the polishing force. The feed is the disc face's tangential
displacement over the control step in the cabin frame, divided by dt.
Every reset rebuilds the scene by default (``reconfiguration_freq=1``) so that an episode does not
depend on the one before it.
Randomised per episode (episode seed): cabin x/y/yaw, holder position, initial coating roughness
field, the true law's C and exponents, per-cell noise.
"""

from __future__ import annotations

import math

import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from . import cabin_scene
from .coating_stages import CleanStage, GraspStage, HoleBandStage
from .polishing_env import PolishingTaskEnv
from .process_controller import I_VACUUM
from .rotations import quat_to_matrix
from .stage_kinds import N_SHARED_ACC, N_SHARED_TIMERS, StabiliseStage
from .task_config import load_task_config

TASK_FILE = "coating"
_CFG = load_task_config(TASK_FILE)
TASK_FLAGS = ("dust_left", "grasp_failed")
TASK_RAW = ("dust_fraction",)
LIFT_MARGIN = 0.02         # m: vacuum lifted this far above the holder top counts as grasp-held


@register_env("CoatingPolishing-v1", max_episode_steps=_CFG.max_episode_steps)
class CoatingPolishingEnv(PolishingTaskEnv):
    """Coating-surface polishing (see module docstring). kwargs as ``BaseEnv``; ``task_file`` picks the data."""

    task_file = TASK_FILE
    task_name = TASK_FILE
    TASK_FLAGS = TASK_FLAGS
    TASK_RAW = TASK_RAW
    WORKPIECE_POSE = "cabin_pose"
    N_ACC = N_SHARED_ACC + 2           # two spare slots: recorded task states keep their layout
    N_TIMERS = N_SHARED_TIMERS + 1     # + coating_stages.TIMER_LIFTED
    STAGE_CLASSES = {"stabilise": StabiliseStage, "polish": HoleBandStage, "grasp": GraspStage, "clean": CleanStage}

    # ------------------------------------------------------------------ scene
    def _load_scene(self, options: dict):
        ground = self.scene.create_actor_builder()
        ground.add_plane_collision(sapien.Pose(p=[0, 0, 0], q=[0.7071068, 0, -0.7071068, 0]))
        ground.initial_pose = sapien.Pose()
        self.ground = ground.build_static(name="ground")
        self.cabin = cabin_scene.build_cabin(self.scene, self.cfg["panel"], self.cfg["mount"])
        self.cabin_link = self.cabin.links_map["cabin_body"]
        self.mount_joint = self.cabin.active_joints_map["cabin_mount_joint"]
        self.mount, self.workpiece_link = self.cabin, self.cabin_link
        self.holder = cabin_scene.build_holder(self.scene, self.cfg["layout"]["holder_height"],
                                               self.cfg["layout"]["holder_pos"])
        self.vacuum = cabin_scene.build_vacuum(self.scene, self.cfg["vacuum"])
        panel = self.cfg["panel"]
        self._add_regions()
        self._pad_top = torch.tensor([[*panel["pad_center"], panel["pad_top_z"]]], device=self.device)  # local (1, 3)
        self._grasp_idx = next(s.index for s in self.cfg.stages if s.kind == "grasp")
        self._clean_idx = next(s.index for s in self.cfg.stages if s.kind == "clean")

    def _place_objects(self, env_idx: torch.Tensor, rng) -> None:
        n = len(env_idx)
        lay, d = self.cfg["layout"], self.device
        # cabin pose
        xy = torch.as_tensor(rng.uniform(-lay["cabin_pose_noise_xy"], lay["cabin_pose_noise_xy"], size=(2,)),
                             dtype=torch.float32, device=d).reshape(n, 2)
        yaw = torch.as_tensor(rng.uniform(-lay["cabin_yaw_noise"], lay["cabin_yaw_noise"], size=(1,)),
                              dtype=torch.float32, device=d).reshape(n)
        p = torch.tensor(lay["cabin_origin"], device=d).repeat(n, 1)
        p[:, :2] += xy
        q = torch.stack([torch.cos(yaw / 2), torch.zeros_like(yaw), torch.zeros_like(yaw), torch.sin(yaw / 2)], 1)
        self.cabin.set_root_pose(Pose.create_from_pq(p, q))
        self.cabin.set_qpos(torch.zeros(n, 1, device=d))
        self.cabin.set_qvel(torch.zeros(n, 1, device=d))
        # vacuum on the holder (holder is static; its x/y noise moves the vacuum on its top)
        hp = torch.tensor(lay["holder_pos"], device=d).repeat(n, 1)
        hxy = torch.as_tensor(rng.uniform(-lay["holder_pos_noise"], lay["holder_pos_noise"], size=(2,)),
                              dtype=torch.float32, device=d).reshape(n, 2)
        vp = hp.clone()
        vp[:, :2] += hxy
        vp[:, 2] = lay["holder_height"] + 0.001
        self.vacuum.set_pose(Pose.create_from_pq(vp, torch.tensor([[1.0, 0, 0, 0]], device=d).repeat(n, 1)))
        self.vacuum.set_linear_velocity(torch.zeros(n, 3, device=d))
        self.vacuum.set_angular_velocity(torch.zeros(n, 3, device=d))

    # ------------------------------------------------------------------ geometry
    def cabin_pose(self) -> Pose:
        return self.cabin_link.pose

    def cabin_frame(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Cabin body rotation (N, 3, 3) and origin (N, 3) in world (the workpiece frame)."""
        return self.workpiece_frame()

    def to_cabin(self, p_world: torch.Tensor) -> torch.Tensor:
        """World points (N, 3) -> cabin frame (N, 3)."""
        return self.to_local(p_world)

    def _contact_pairs(self) -> dict[str, tuple]:
        left, hand = self.left, self.left.robot.links_map["panda_hand"]
        return {
            "head": (self.right.head_link, self.cabin_link),
            "support_finger1": (left.finger1_link, self.cabin_link),
            "support_finger2": (left.finger2_link, self.cabin_link),
            "support_hand": (hand, self.cabin_link),
            "finger1_vacuum": (left.finger1_link, self.vacuum),
            "finger2_vacuum": (left.finger2_link, self.vacuum),
        }

    def _locate(self, face_local):
        radius = self.cfg["panel"]["radius"]
        uv, height = cabin_scene.surface_coords(face_local, radius)
        _, n_c = cabin_scene.surface_point(uv, radius)
        return height, n_c, {name: uv for name in self.regions}

    # ------------------------------------------------------------------ vacuum stages
    def _grasping_vacuum(self, forces: dict[str, torch.Tensor]) -> torch.Tensor:
        """(N,) both fingers push on the vacuum (>= 0.5 N, within 85 deg of the closing direction)."""
        ok = []
        for key, link, sign in (("finger1_vacuum", self.left.finger1_link, 1.0),
                                ("finger2_vacuum", self.left.finger2_link, -1.0)):
            f = forces[key]
            opening = sign * quat_to_matrix(link.pose.q)[:, :, 1]
            cos = (f * opening).sum(-1) / (torch.linalg.norm(f, dim=-1) * torch.linalg.norm(opening, dim=-1)).clamp(min=1e-9)
            ok.append((torch.linalg.norm(f, dim=-1) >= 0.5) & (cos >= math.cos(math.radians(85))))
        return ok[0] & ok[1]

    def _task_update(self, a, forces, activity):
        cfg, dt, N = self.cfg, self.cfg.dt, self.num_envs
        grasped = self._grasping_vacuum(forces) if bool((forces["finger1_vacuum"] != 0).any()) else self._false
        holder_top = cfg["layout"]["holder_height"]
        self.vacuum_lifted = grasped & (self.pose_of(self.vacuum).p[:, 2] > holder_top + LIFT_MARGIN)
        vac_on = grasped & (a[:, I_VACUUM] > 0)
        nozzle = self.to_local(self.pose_of(self.vacuum).p)
        nuv, nh = cabin_scene.surface_coords(nozzle, cfg["panel"]["radius"])
        vc = cfg["vacuum"]
        over = torch.zeros(N, dtype=torch.bool, device=self.device)
        sucking = vac_on & (nh < vc["nozzle_max_height"]) & (nh > -0.01)
        if sucking.any():
            for region in self.regions.values():
                w = region.patch_weights(nuv, vc["nozzle_radius"]) * sucking.unsqueeze(1).float()
                over |= w.sum(1) > 0
                region.vacuum(w, dt, self.rates)
        activity[:, self._grasp_idx] = grasped
        activity[:, self._clean_idx] = over

    def dust_made(self) -> torch.Tensor:
        """(N,) dust generated by polishing over all regions."""
        return sum(r.dust_made.sum(1) for r in self.regions.values())

    def dust_fraction(self) -> torch.Tensor:
        """(N,) remaining / generated dust over all regions."""
        made = self.dust_made()
        left = sum(r.dust.sum(1) for r in self.regions.values())
        return torch.where(made > 0, left / made.clamp(min=1e-12), torch.zeros_like(made))

    # ------------------------------------------------------------------ vacuum geometry
    def handle_height(self) -> float:
        """Height (m) of the vacuum handle's centre above the vacuum's origin."""
        vc = self.cfg["vacuum"]
        return vc["body_size"][2] + 0.5 * vc["handle_size"][2]

    def handle_point(self) -> torch.Tensor:
        """(1, 3) world centre of the vacuum handle."""
        return self.vacuum.pose.p + torch.tensor([[0.0, 0.0, self.handle_height()]])

    # ------------------------------------------------------------------ obs / info
    def _object_poses(self):
        return dict(cabin_pose=self.pose_of(self.cabin_link).raw_pose, vacuum_pose=self.pose_of(self.vacuum).raw_pose)

    def _task_info(self, info: dict) -> None:
        info["dust_fraction"] = self.dust_fraction()
