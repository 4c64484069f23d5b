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
    right target is the disc-face point; in process mode the head is pressed past it to reach F.
Observation (state modes): both arms' qpos/qvel, both TCP poses (world, [p, q wxyz]), the measured
normal contact force f_t (N), the tool mode m_t = [spindle rpm / 1000, gripper opening (m),
vacuum on], and the poses of the cabin and the vacuum. No stage label and no roughness.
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

import gymnasium as gym
import numpy as np
import sapien
import torch
from gymnasium.utils import seeding
from gymnasium.vector.utils import batch_space
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SceneConfig, SimConfig

from . import cabin_scene
from .process_controller import (ACTION_DIM, I_FORCE, I_SPINDLE, I_VACUUM, ProcessController, action_bounds,
                                 sanitize)
from .process_sim import HoleBandGeometry, ProcessRates, RoughnessLaw, SurfaceRegion, smooth_field
from .arm_ik import ArmIK
from .contact_meter import ContactMeter
from .robots import HEAD_STIFFNESS
from .rotations import matrix_to_quat, quat_to_matrix
from .stage_tracker import StageTracker
from .task_config import load_task_config

TASK_FILE = "coating"
_CFG = load_task_config(TASK_FILE)
FLAG_NAMES = ("edge_cut", "contact_unstable", "support_unstable", "dust_left", "over_polished",
              "roughness_out_of_band", "under_covered", "grasp_failed")
RAW_NAMES = ("coverage", "ra_logerr_max", "ra_logerr_min", "depth_max", "edge_cut_steps", "force_cv",
             "contact_loss", "vibration_max", "support_force", "dust_fraction", "mean_force", "mean_feed")
SPINDLE_ON_RPM = 500.0     # rpm above which the spindle counts as running
TOUCH_FORCE = 0.5          # N: measured force that counts as contact
LIFT_MARGIN = 0.02         # m: vacuum lifted this far above the holder top counts as grasp-held
ENTRY_HOVER = 0.04         # m: spindle TCP above the surface at a polishing stage's entry
ENTRY_ABOVE_HANDLE = 0.08  # m: open gripper above the vacuum handle at the grasping stage's entry
ENTRY_CLEAN_HEIGHT = 0.08  # m: vacuum bottom above the first region at the cleaning stage's entry
HANDLE_GRIP_OFFSET = 0.005 # m: TCP above the handle centre when holding it
ENTRY_IK_PASSES = 4
GRIPPER_OPEN = 0.04        # m per finger
# Gripper pointing down, fingers closing along world x (the vacuum handle's thin side).
LEFT_DOWN = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]).T


def _frame_with_z(z: torch.Tensor) -> torch.Tensor:
    """(1, 3, 3) rotation whose z axis is ``z`` (1, 3) and whose x axis is as close to world x as possible."""
    z = z / torch.linalg.norm(z, dim=-1, keepdim=True)
    x = torch.tensor([[1.0, 0.0, 0.0]]) - z * z[:, :1]
    x = x / torch.linalg.norm(x, dim=-1, keepdim=True)
    return torch.stack([x, torch.linalg.cross(z, x), z], dim=-1)


@register_env(f"CoatingPolishing-v1", max_episode_steps=_CFG.max_episode_steps)
class CoatingPolishingEnv(BaseEnv):
    """Coating-surface polishing (see module docstring). kwargs as ``BaseEnv``; ``task_file`` picks the data."""

    SUPPORTED_ROBOTS = [("srdp_panda_gripper", "srdp_panda_spindle")]
    SUPPORTED_REWARD_MODES = ("sparse", "none")
    SUPPORTED_OBS_MODES = ("state", "state_dict", "none", "sensor_data", "rgb", "rgbd", "depth")
    task_name = TASK_FILE

    def __init__(self, *args, robot_uids=("srdp_panda_gripper", "srdp_panda_spindle"), task_file: str = TASK_FILE,
                 **kwargs):
        if not isinstance(robot_uids, tuple) or len(robot_uids) != 2:
            raise ValueError(f"robot_uids must be a tuple of two robot uids, got {robot_uids!r}")
        self.cfg = load_task_config(task_file)
        self.stage_names = self.cfg.stage_names
        self.flag_names = ("out_of_order", "not_started", "timeout") + FLAG_NAMES
        self.raw_names = RAW_NAMES
        p = self.cfg["process"]
        self.law = RoughnessLaw(p["C"], p["alpha"], p["beta"], p["gamma"], p["F_ref"], p["omega_ref"], p["v_ref"],
                                p["ra_unit"])
        self.rates = ProcessRates(p["preston"], p["relax_depth"], p["dust_per_um"], self.cfg["vacuum"]["pickup_rate"])
        self._np_random_seeded = False
        # Rebuild the scene on every reset: PhysX keeps contact caches across teleports, so without
        # this an episode would depend on the one before it (pass 0 for faster, history-dependent resets).
        kwargs.setdefault("reconfiguration_freq", 1)
        kwargs.setdefault("control_mode", "pd_joint_pos")
        if kwargs["control_mode"] != "pd_joint_pos":
            raise ValueError("CoatingPolishing-v1 runs its own process controller; control_mode must be 'pd_joint_pos'")
        super().__init__(*args, robot_uids=robot_uids, **kwargs)
        lo, hi = action_bounds(self.cfg["action"])
        self._act_lo, self._act_hi = lo.to(self.device), hi.to(self.device)
        self.single_action_space = gym.spaces.Box(lo.numpy(), hi.numpy(), dtype=np.float32)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    # ------------------------------------------------------------------ configuration
    @property
    def _default_sim_config(self):
        phys = self.cfg["physics"]
        return SimConfig(sim_freq=self.cfg.sim_freq, control_freq=self.cfg.control_freq,
                         scene_config=SceneConfig(contact_offset=phys["contact_offset"],
                                                  solver_position_iterations=phys["solver_position_iterations"]))

    @property
    def _default_sensor_configs(self):
        from mani_skill.sensors.camera import CameraConfig
        from mani_skill.utils import sapien_utils
        pose = sapien_utils.look_at(eye=[0.55, 0.0, 0.75], target=[-0.05, 0.0, 0.15])
        return [CameraConfig("base_camera", pose, 128, 128, np.pi / 2.5, 0.01, 100)]

    @property
    def _default_human_render_camera_configs(self):
        from mani_skill.sensors.camera import CameraConfig
        from mani_skill.utils import sapien_utils
        pose = sapien_utils.look_at(eye=[0.7, 0.5, 0.8], target=[-0.1, 0.0, 0.15])
        return CameraConfig("render_camera", pose, 512, 512, 1.0, 0.01, 100)

    def _load_agent(self, options: dict):
        lay = self.cfg["layout"]
        super()._load_agent(options, [sapien.Pose(p=lay["left_base"]), sapien.Pose(p=lay["right_base"])])
        self.arm_ik = [ArmIK(agent, agent.ee_link_name, agent.arm_joint_names) for agent in self.agent.agents]

    def _load_scene(self, options: dict):
        ground = self.scene.create_actor_builder()
        ground.add_plane_collision(sapien.Pose(p=[0, 0, 0], q=[0.7071068, 0, -0.7071068, 0]))
        ground.initial_pose = sapien.Pose()
        self.ground = ground.build_static(name="ground")
        self.cabin = cabin_scene.build_cabin(self.scene, self.cfg["panel"], self.cfg["mount"])
        self.cabin_link = self.cabin.links_map["cabin_body"]
        self.mount_joint = self.cabin.active_joints_map["cabin_mount_joint"]
        self.holder = cabin_scene.build_holder(self.scene, self.cfg["layout"]["holder_height"],
                                               self.cfg["layout"]["holder_pos"])
        self.vacuum = cabin_scene.build_vacuum(self.scene, self.cfg["vacuum"])
        panel = self.cfg["panel"]
        self.regions: dict[str, SurfaceRegion] = {}
        self.region_stage: dict[str, int] = {}
        for st in self.cfg.stages:
            if st.kind != "polish":
                continue
            shape = st["region"]
            geom = HoleBandGeometry(shape, tuple(panel[f"{shape}_center"]),
                                    panel["square_side"] if shape == "square" else panel["circle_radius"])
            self.regions[shape] = SurfaceRegion(shape, geom, tuple(st["band"]), self.cfg["process"]["cell_size"],
                                                st["n_points"], self.num_envs, self.device)
            self.region_stage[shape] = st.index
        self._alloc_task_state()

    def _alloc_task_state(self):
        N, S, d = self.num_envs, len(self.cfg.stages), self.device
        self.tracker = StageTracker(self.cfg.stages, self.cfg.failure_rules, FLAG_NAMES, RAW_NAMES, N, self.cfg.dt, d)
        self.controller = ProcessController(self.cfg["tool"], HEAD_STIFFNESS, N, self.cfg.dt, d)
        z = lambda *shape: torch.zeros(N, *shape, device=d)
        self.law_params = z(4)                     # per-env true (C, alpha, beta, gamma)
        self.force_meas = z()                      # N, last measured normal force
        self.feed_meas = z()                       # m/s, achieved tangential speed over the surface
        self.support_force = z()                   # N, left gripper on the cabin
        self.vib_hist = z(self.cfg["mount"]["vibration_window"])
        self.vibration = z()                       # m, cabin vibration amplitude
        self.excite_amp = z()                      # m, mount base-excitation amplitude
        self.sim_time = z()                        # s
        self.counters = z(2)                       # nonfinite, clipped action entries
        self.acc = z(12)                           # per-stage accumulators (see _stage_acc_names)
        self.timers = z(3)                         # in-band hold, leave-region, lifted hold (s)
        self.ref_ready = torch.zeros(N, dtype=torch.bool, device=d)
        self.face_prev = z(3)                      # m, disc face centre at the last step (cabin frame)
        self.activity = torch.zeros(N, S, dtype=torch.bool, device=d)
        self.last_action = z(ACTION_DIM)
        self._contacts = None
        self._sim_version = 0                      # bumped whenever the physics state changes
        self._frame_cache = None
        self._mount_at_rest = False                # the mount drive target sent last is the rest (bias) target
        self._vib_gain = math.sin(math.pi * self.cfg["mount"]["excite_freq"] * self.cfg.dt)
        panel = self.cfg["panel"]
        self._pad_top = torch.tensor([[*panel["pad_center"], panel["pad_top_z"]]], device=d)   # cabin frame (1, 3)
        self._grasp_idx = next(s.index for s in self.cfg.stages if s.kind == "grasp")
        self._clean_idx = next(s.index for s in self.cfg.stages if s.kind == "clean")
        self._false = torch.zeros(N, dtype=torch.bool, device=d)

    # ------------------------------------------------------------------ episodes
    def reset(self, seed=None, options=None):
        """As ``BaseEnv.reset``; also seeds ``np_random`` and draws the next seed from it when none is given."""
        if seed is not None:
            first = int(seed[0] if np.iterable(seed) else seed)
            self._np_random, _ = seeding.np_random(first)
            self._np_random_seeded = True
        elif self._np_random_seeded:
            seed = [int(s) for s in self._np_random.integers(0, 2**31 - 1, size=self.num_envs)]
        out = super().reset(seed=seed, options=options)
        self._init_refs()   # pose references valid right after reset (poses are fetched by now on GPU too)
        return out

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        n = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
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
        # robots at rest
        for i, agent in enumerate(self.agent.agents):
            arm = torch.tensor(lay["ready_qpos"], device=d) + torch.as_tensor(
                rng.uniform(-lay["ready_qpos_noise"], lay["ready_qpos_noise"], size=(7,)), dtype=torch.float32,
                device=d).reshape(n, 7)
            rest = torch.as_tensor(agent.keyframes["rest"].qpos, dtype=torch.float32, device=d).repeat(n, 1)
            rest[:, :7] = arm
            agent.reset(rest)
        # mount drive
        m = self.cfg["mount"]
        self.mount_joint.set_drive_properties(m["stiffness"], m["damping"])
        bias = m["cabin_mass"] * 9.81 / m["stiffness"]  # gravity compensation of the mount spring
        self.mount_joint.set_drive_target(torch.full((n,), bias, device=d) if self.num_envs > 1 else bias)
        # process truth and surfaces
        pr = self.cfg["process"]
        law = torch.as_tensor(np.stack([
            np.exp(rng.normal(0.0, pr["perturb_logC"], size=())) * pr["C"],
            rng.normal(pr["alpha"], pr["perturb_exponent"], size=()),
            rng.normal(pr["beta"], pr["perturb_exponent"], size=()),
            rng.normal(pr["gamma"], pr["perturb_exponent"], size=())], axis=-1), dtype=torch.float32, device=d)
        self.law_params[env_idx] = law.reshape(n, 4)
        ra_mean = rng.uniform(pr["initial_ra"][0], pr["initial_ra"][1], size=())
        seeds = rng.randint(0, 2**31 - 1, size=())
        for k, region in enumerate(self.regions.values()):
            ra0, noise = [], []
            for i in range(n):
                g = torch.Generator().manual_seed(int(np.asarray(seeds).reshape(n)[i]) + 7919 * k)
                field = smooth_field(region.uv.cpu(), 1, g)[0]
                ra0.append(float(np.asarray(ra_mean).reshape(n)[i]) * (1 + pr["initial_ra_field"] * field))
                noise.append(torch.exp(pr["cell_noise"] * torch.randn(region.num_cells, generator=g)))
            region.reset(env_idx, torch.stack(ra0).to(d), torch.stack(noise).to(d))
        self.tracker.reset(env_idx)
        for t in (self.force_meas, self.feed_meas, self.support_force, self.vib_hist, self.vibration, self.excite_amp,
                  self.sim_time, self.counters, self.acc, self.timers, self.activity, self.last_action):
            t[env_idx] = 0
        self.ref_ready[env_idx] = False         # references start from the TCP poses at the first step
        self.controller.reset(env_idx)
        self._sim_version += 1
        self._mount_at_rest = True

    # ------------------------------------------------------------------ geometry helpers
    def cabin_pose(self) -> Pose:
        return self.cabin_link.pose

    def cabin_frame(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Cabin body rotation (N, 3, 3) and origin (N, 3) in world, cached until the physics state changes."""
        if self._frame_cache is None or self._frame_cache[0] != self._sim_version:
            pose = self.cabin_link.pose
            self._frame_cache = (self._sim_version, quat_to_matrix(pose.q), pose.p)
        return self._frame_cache[1], self._frame_cache[2]

    def to_cabin(self, p_world: torch.Tensor) -> torch.Tensor:
        """World points (N, 3) -> cabin frame (N, 3)."""
        R, p = self.cabin_frame()
        return ((p_world - p).unsqueeze(1) @ R).squeeze(1)

    def to_world(self, p_cabin: torch.Tensor, vec: bool = False) -> torch.Tensor:
        """Cabin-frame points (N, 3) -> world; ``vec`` rotates only (directions)."""
        R, p = self.cabin_frame()
        out = (R @ p_cabin.unsqueeze(-1)).squeeze(-1)
        return out if vec else out + p

    @property
    def left(self):
        return self.agent.agents[0]

    @property
    def right(self):
        return self.agent.agents[1]

    def disc_face(self) -> torch.Tensor:
        """World position (N, 3) of the (compressed) disc face centre."""
        tcp = self.right.tcp_pose
        axis = quat_to_matrix(tcp.q)[:, :, 2]
        return tcp.p - axis * self.right.head_compression.unsqueeze(-1)

    # ------------------------------------------------------------------ stepping
    def _step_action(self, action):
        if action is None:
            return super()._step_action(None)
        a = torch.as_tensor(np.asarray(action) if not isinstance(action, torch.Tensor) else action,
                            dtype=torch.float32, device=self.device)
        if a.ndim == 1:
            a = a.unsqueeze(0)
        if a.shape[-1] != ACTION_DIM:
            raise ValueError(f"action must have {ACTION_DIM} entries per env, got shape {tuple(a.shape)}")
        a, nonfinite, clipped = sanitize(a, self._act_lo, self._act_hi)
        self.counters[:, 0] += nonfinite
        self.counters[:, 1] += clipped
        self._init_refs()
        pos, rot, grip = self.controller.step(a, self.force_meas)
        self.last_action = a
        self.contacts.clear()
        super()._step_action(self._robot_actions(pos, rot, grip))
        self._after_control(a)
        return a

    def _init_refs(self):
        need = ~self.ref_ready
        if need.any():
            pos = torch.stack([self.left.tcp.pose.p, self.right.tcp_pose.p], 1)
            rot = torch.stack([quat_to_matrix(self.left.tcp.pose.q), quat_to_matrix(self.right.tcp_pose.q)], 1)
            idx = need.nonzero().squeeze(1)
            self.controller.start_references(idx, pos[idx], rot[idx])
            self.face_prev[idx] = self.to_cabin(self.disc_face())[idx]
            self.ref_ready[idx] = True

    def _robot_actions(self, pos, rot, grip) -> dict:
        out = {}
        quats = matrix_to_quat(rot)   # (N, 2, 4)
        for i, (key, agent) in enumerate(self.agent.agents_dict.items()):
            base = agent.robot.pose.p   # arm roots are fixed and unrotated (layout.*_base)
            target = Pose.create_from_pq(pos[:, i] - base, quats[:, i])
            cmd = self.arm_ik[i].solve(target)
            if i == 0:
                cmd = torch.cat([cmd, grip.unsqueeze(1)], dim=1)
            out[key] = cmd
        return out

    def _before_simulation_step(self):
        m = self.cfg["mount"]
        self.sim_time += 1.0 / self.cfg.sim_freq
        excited = bool((self.excite_amp != 0).any())
        if not excited and self._mount_at_rest:
            return
        phase = 2 * math.pi * m["excite_freq"] * (self.sim_time - 1.0 / self.cfg.sim_freq)
        target = self.excite_amp * torch.sin(phase) + m["cabin_mass"] * 9.81 / m["stiffness"]
        if self.gpu_sim_enabled:
            self.mount_joint.set_drive_target(target)
        else:   # the physx joint directly: the batched wrapper costs ~50 us per call on one env
            self.mount_joint._objs[0].set_drive_target(float(target[0]))
        self._mount_at_rest = not excited

    def _after_simulation_step(self):
        self._sim_version += 1
        self.contacts.accumulate()

    @property
    def contacts(self) -> ContactMeter:
        """Substep-averaged contact forces of the pairs the task measures (built on first use)."""
        if self._contacts is None:
            left, hand = self.left, self.left.robot.links_map["panda_hand"]
            self._contacts = ContactMeter(self.scene, {
                "head": (self.right.head_link, self.cabin_link),
                "finger1_cabin": (left.finger1_link, self.cabin_link),
                "finger2_cabin": (left.finger2_link, self.cabin_link),
                "hand_cabin": (hand, self.cabin_link),
                "finger1_vacuum": (left.finger1_link, self.vacuum),
                "finger2_vacuum": (left.finger2_link, self.vacuum),
            }, self.device)
        return self._contacts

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

    def _after_control(self, a: torch.Tensor):
        cfg, dt = self.cfg, self.cfg.dt
        tool, panel = cfg["tool"], cfg["panel"]
        N, d = self.num_envs, self.device
        # --- measurements
        face_c = self.to_cabin(self.disc_face())
        uv, height = cabin_scene.surface_coords(face_c, panel["radius"])
        _, n_c = cabin_scene.surface_point(uv, panel["radius"])
        n_w = self.to_world(n_c, vec=True)
        forces = self.contacts.read()
        f_vec = forces["head"]
        g = torch.Generator(device="cpu").manual_seed(int(self._episode_seed[0]) * 100003 + int(self.elapsed_steps[0]))
        noise = torch.randn(N, generator=g).to(d) * tool["force_noise"]
        f_true = (f_vec * n_w).sum(-1).abs()
        self.force_meas = torch.where(f_true > 1e-3, (f_true + noise).clamp(min=0.0), torch.zeros_like(f_true))
        # feed = tangential displacement of the disc face over the step, in the cabin frame (the
        # instantaneous link velocity at the step's end under-reads the PD arm's stop-and-go motion)
        disp = face_c - self.face_prev
        tang = disp - (disp * n_c).sum(-1, keepdim=True) * n_c
        self.feed_meas = torch.linalg.norm(tang, dim=-1) / dt
        self.face_prev = face_c
        rpm = self.controller.spindle_rpm
        touching = (height < tool["contact_gap"]) & (self.force_meas > TOUCH_FORCE)
        spinning = rpm > SPINDLE_ON_RPM
        # left support on the pad
        sup = forces["finger1_cabin"] + forces["finger2_cabin"] + forces["hand_cabin"]
        self.support_force = torch.linalg.norm(sup, dim=-1)
        near_pad = torch.linalg.norm(self.to_cabin(self.left.tcp.pose.p) - self._pad_top, dim=-1) < 0.05
        holding = near_pad & (self.support_force > 1.0)
        # cabin vibration
        # cabin vibration amplitude (m) from the RMS of step-to-step mount displacement: a sinusoid
        # A sin(w t) sampled every dt has step differences of RMS sqrt(2) A sin(w dt / 2); slow
        # quasi-static sag under the pressing forces barely contributes.
        z = self.cabin.get_qpos()[:, 0]
        self.vib_hist = torch.cat([self.vib_hist[:, 1:], z.unsqueeze(1)], dim=1)
        rms = self.vib_hist.diff(dim=1).pow(2).mean(1).sqrt()
        self.vibration = rms / (math.sqrt(2) * self._vib_gain)
        # --- process on each polished region
        activity = torch.zeros(N, len(self.cfg.stages), dtype=torch.bool, device=d)
        activity[:, 0] = holding
        C, al, be, ga = self.law_params.unbind(1)
        polishing_any = torch.zeros(N, dtype=torch.bool, device=d)
        cur = self.tracker.stage
        for name, region in self.regions.items():
            st = cfg.stages[self.region_stage[name]]
            edge = region.geometry.edge_distance(uv)
            in_region = (edge > -tool["head_radius"]) & (edge < st["band"][1] + tool["head_radius"])
            polishing = touching & spinning & in_region
            polishing_any |= polishing
            activity[:, st.index] = polishing
            if polishing.any():
                w = region.patch_weights(uv, tool["head_radius"]) * polishing.unsqueeze(1).float()
                ra_eq = self.law.ra_eq(self.force_meas, rpm, self.feed_meas.clamp(min=1e-4), C * st["stage_factor"],
                                       al, be, ga)
                region.polish(w, ra_eq.unsqueeze(1), self.force_meas, rpm, dt, self.rates)
            mine = cur == st.index
            engaged = mine & in_region & self.controller.process_mode & (height < 0.02)
            self._accumulate_polish(mine, polishing, engaged, edge, st, a)
        # --- vacuum
        grasped = self._grasping_vacuum(forces) if bool((forces["finger1_vacuum"] != 0).any()) else self._false
        holder_top = cfg["layout"]["holder_height"]
        lifted = grasped & (self.vacuum.pose.p[:, 2] > holder_top + LIFT_MARGIN)
        vac_on = grasped & (a[:, I_VACUUM] > 0)
        nozzle = self.to_cabin(self.vacuum.pose.p)
        nuv, nh = cabin_scene.surface_coords(nozzle, panel["radius"])
        vc = cfg["vacuum"]
        over = torch.zeros(N, dtype=torch.bool, device=d)
        sucking = vac_on & (nh < vc["nozzle_max_height"]) & (nh > -0.01)
        if sucking.any():
            for region in self.regions.values():
                w = region.patch_weights(nuv, vc["nozzle_radius"]) * sucking.unsqueeze(1).float()
                over |= w.sum(1) > 0
                region.vacuum(w, dt, self.rates)
        activity[:, self._grasp_idx] = grasped
        activity[:, self._clean_idx] = over
        self.activity = activity
        # --- completion of the current stage
        complete = self._completion(cur, holding, polishing_any, lifted, dt)
        self.tracker.step(activity, complete, self._evaluate_stage)
        ended_now = self.tracker.stage != cur
        if ended_now.any():
            self.acc[ended_now] = 0
            self.timers[ended_now] = 0
        polish_load = torch.where(polishing_any, self.force_meas * (rpm / self.law.omega_ref), torch.zeros_like(rpm))
        self.excite_amp = cfg["mount"]["excite_gain"] * polish_load

    # accumulators: 0 engaged steps, 1 sum F, 2 sum F^2, 3 lost contact steps, 4 edge-cut steps, 5 vib max,
    # 6 support force sum, 7 support steps, 8 sum feed, 9 polishing steps
    def _accumulate_polish(self, mine, polishing, engaged, edge, st, a):
        acc = self.acc
        e = engaged.float()
        acc[:, 0] += e
        acc[:, 1] += e * self.force_meas
        acc[:, 2] += e * self.force_meas**2
        lost = engaged & (self.force_meas < 0.3 * a[:, I_FORCE])
        acc[:, 3] += lost.float()
        cut = mine & polishing & (edge < st["edge_cut_distance"])
        acc[:, 4] += cut.float()
        acc[:, 5] = torch.where(mine & engaged, torch.maximum(acc[:, 5], self.vibration), acc[:, 5])
        acc[:, 8] += (mine & polishing).float() * self.feed_meas
        acc[:, 9] += (mine & polishing).float()

    def _completion(self, cur, holding, polishing_any, lifted, dt) -> torch.Tensor:
        N = self.num_envs
        complete = torch.zeros(N, dtype=torch.bool, device=self.device)
        for st in self.cfg.stages:
            mine = cur == st.index
            if not mine.any():
                continue
            if st.kind == "stabilise":
                lo, hi = st["support_force"]
                inband = holding & (self.support_force >= lo) & (self.support_force <= hi)
                self.timers[:, 0] = torch.where(mine & inband, self.timers[:, 0] + dt, torch.where(mine, 0.0, self.timers[:, 0]))
                self.acc[:, 6] += (mine & holding).float() * self.support_force
                self.acc[:, 7] += (mine & holding).float()
                complete |= mine & (self.timers[:, 0] >= st["hold_time"])
            elif st.kind == "polish":
                region = self.regions[st["region"]]
                here = self.activity[:, st.index]
                self.timers[:, 1] = torch.where(mine & ~here & self.tracker.started[:, st.index], self.timers[:, 1] + dt,
                                                torch.where(mine, 0.0, self.timers[:, 1]))
                covered = region.coverage(st["min_dwell"]) >= st["coverage_required"]
                complete |= mine & covered & (self.timers[:, 1] >= st["leave_time"])
            elif st.kind == "grasp":
                self.timers[:, 2] = torch.where(mine & lifted, self.timers[:, 2] + dt, torch.where(mine, 0.0, self.timers[:, 2]))
                complete |= mine & (self.timers[:, 2] >= st["hold_time"])
            elif st.kind == "clean":
                complete |= mine & (self.dust_made() > 0) & (self.dust_fraction() <= st["residual_dust"])
        return complete

    def dust_made(self) -> torch.Tensor:
        """(N,) dust generated by polishing over all regions."""
        return sum(r.dust_made.sum(1) for r in self.regions.values())

    def dust_fraction(self) -> torch.Tensor:
        """(N,) remaining / generated dust over all regions."""
        made = self.dust_made()
        left = sum(r.dust.sum(1) for r in self.regions.values())
        return torch.where(made > 0, left / made.clamp(min=1e-12), torch.zeros_like(made))

    def _evaluate_stage(self, s: int, mask: torch.Tensor):
        st = self.cfg.stages[s]
        N, d = self.num_envs, self.device
        f = lambda: torch.zeros(N, dtype=torch.bool, device=d)
        flags, raw = {}, {}
        acc = self.acc
        if st.kind == "stabilise":
            lo, hi = st["support_force"]
            success = self.timers[:, 0] >= st["hold_time"]
            flags["support_unstable"] = ~success
            raw["support_force"] = acc[:, 6] / acc[:, 7].clamp(min=1)
        elif st.kind == "polish":
            region = self.regions[st["region"]]
            cov = region.coverage(st["min_dwell"])
            logerr = torch.log(region.ra_points() / st["target_ra"])
            n_eng = acc[:, 0].clamp(min=1)
            mean_f = acc[:, 1] / n_eng
            var_f = (acc[:, 2] / n_eng - mean_f**2).clamp(min=0)
            cv = torch.sqrt(var_f) / mean_f.clamp(min=1e-6)
            loss = acc[:, 3] / n_eng
            depth = region.depth.max(1).values
            tol = st["log_tolerance"]
            vib_limit = self.cfg.stages[0]["max_vibration"]
            flags["under_covered"] = cov < st["coverage_required"]
            flags["over_polished"] = (depth > st["depth_limit"]) | (logerr.min(1).values < -tol)
            flags["roughness_out_of_band"] = logerr.abs().max(1).values > tol
            flags["edge_cut"] = acc[:, 4] >= 2
            flags["contact_unstable"] = (cv > st["force_cv_limit"]) | (loss > st["contact_loss_limit"])
            flags["support_unstable"] = acc[:, 5] > vib_limit
            success = ~(flags["under_covered"] | flags["over_polished"] | flags["roughness_out_of_band"]
                        | flags["edge_cut"] | flags["contact_unstable"] | flags["support_unstable"])
            raw.update(coverage=cov, ra_logerr_max=logerr.max(1).values, ra_logerr_min=logerr.min(1).values,
                       depth_max=depth, edge_cut_steps=acc[:, 4], force_cv=cv, contact_loss=loss,
                       vibration_max=acc[:, 5], mean_force=mean_f, mean_feed=acc[:, 8] / acc[:, 9].clamp(min=1))
        elif st.kind == "grasp":
            success = self.timers[:, 2] >= st["hold_time"]
            flags["grasp_failed"] = ~success
        else:  # clean
            frac = self.dust_fraction()
            success = (self.dust_made() > 0) & (frac <= st["residual_dust"])
            flags["dust_left"] = ~success
            raw["dust_fraction"] = frac
        return success, flags, raw

    # ------------------------------------------------------------------ harness hooks
    def prompt_stage(self, env_idx: torch.Tensor | None = None) -> None:
        """Advance ``env_idx`` (default all) to the entry state of their current stage.

        The paper prompts methods that cannot transition. Here the workflow already moved on when
        the previous stage ended, so the prompt marks the stage as reached by prompting, restarts
        its clock and accumulators, and moves the scene into the stage's entry configuration
        (CPU backend, one env):
        * polishing: spindle TCP 4 cm above the region's path start, tool axis into the surface,
          spindle at the stage's preset speed (the left arm stays where it is);
        * vacuum grasping: spindle arm retracted, open gripper 8 cm above the vacuum handle;
        * vacuum cleaning: the vacuum held in the closed gripper 8 cm above the first region, and
          nominal dust (1 unit per cell) on the regions if polishing produced none.
        Stabilisation needs no entry state (it is the reset state).
        """
        mask = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        mask[slice(None) if env_idx is None else env_idx] = True
        self.tracker.prompt(mask)
        self.acc[mask] = 0
        self.timers[mask] = 0
        if not mask.any() or self.tracker.workflow_done[mask].all():
            return
        if self.gpu_sim_enabled:
            raise NotImplementedError("prompt_stage entry states are built on the CPU backend only")
        st = self.cfg.stages[int(self.tracker.stage[0])]
        if st.kind == "polish":
            region = self.regions[st["region"]]
            mid = 0.5 * (st["band"][0] + st["band"][1])
            p_c, n_c = cabin_scene.surface_point(region.geometry.offset_point(torch.zeros(1), mid), self.cfg["panel"]["radius"],
                                                 ENTRY_HOVER)
            n_w = self.to_world(n_c, vec=True)
            self._teleport_tcp(1, self.to_world(p_c), _frame_with_z(-n_w))
            self.controller.spindle_rpm[:] = st["spindle_rpm"]
        elif st.kind == "grasp":
            self._teleport_tcp(1, self._retract_point(), _frame_with_z(torch.tensor([[0.0, 0.0, -1.0]])))
            self._teleport_tcp(0, self._handle_point() + torch.tensor([[0.0, 0.0, ENTRY_ABOVE_HANDLE]]), LEFT_DOWN.unsqueeze(0),
                               finger=GRIPPER_OPEN)
        elif st.kind == "clean":
            self._teleport_tcp(1, self._retract_point(), _frame_with_z(torch.tensor([[0.0, 0.0, -1.0]])))
            first = next(iter(self.regions.values()))
            p_c, _ = cabin_scene.surface_point(first.geometry.offset_point(torch.zeros(1), 0.015), self.cfg["panel"]["radius"],
                                               ENTRY_CLEAN_HEIGHT)
            vac_p = self.to_world(p_c)
            grip = vac_p + torch.tensor([[0.0, 0.0, self._handle_height() + HANDLE_GRIP_OFFSET]])
            self._teleport_tcp(0, grip, LEFT_DOWN.unsqueeze(0), finger=0.5 * self.cfg["vacuum"]["handle_size"][0])
            self.vacuum.set_pose(Pose.create_from_pq(vac_p, torch.tensor([[1.0, 0.0, 0.0, 0.0]])))
            self.vacuum.set_linear_velocity(torch.zeros(1, 3))
            self.vacuum.set_angular_velocity(torch.zeros(1, 3))
            if float(self.dust_made()[0]) == 0.0:
                for region in self.regions.values():
                    region.dust[:] = 1.0
                    region.dust_made[:] = 1.0
        self._sim_version += 1
        self.ref_ready[:] = False
        self._init_refs()

    def _handle_height(self) -> float:
        vc = self.cfg["vacuum"]
        return vc["body_size"][2] + 0.5 * vc["handle_size"][2]

    def _handle_point(self) -> torch.Tensor:
        """(1, 3) world centre of the vacuum handle."""
        return self.vacuum.pose.p + torch.tensor([[0.0, 0.0, self._handle_height()]])

    def _retract_point(self) -> torch.Tensor:
        """(1, 3) world point where the spindle arm waits out of the way (above its own base)."""
        return torch.tensor([self.cfg["layout"]["right_base"]]) + torch.tensor([[0.45, 0.0, 0.33]])

    def _teleport_tcp(self, arm: int, p_world: torch.Tensor, R_world: torch.Tensor, finger: float | None = None) -> None:
        """Put arm ``arm``'s TCP at p_world (1, 3) with rotation R_world (1, 3, 3) by IK, at rest.

        ``finger``: gripper finger joint position (m per finger) for the gripper arm; drive targets
        are set to the new configuration so the arm holds it until the next action.
        """
        agent, ik = self.agent.agents[arm], self.arm_ik[arm]
        robot = agent.robot
        base = robot.pose.p
        target = Pose.create_from_pq(p_world - base, matrix_to_quat(R_world))
        for _ in range(ENTRY_IK_PASSES):   # each IK pass starts from the last; far targets need a few
            q = robot.get_qpos().clone()
            q[:, ik.arm_idx] = ik.solve(target)
            if finger is not None:
                q[:, -2:] = finger
            robot.set_qpos(q)
        robot.set_qvel(torch.zeros_like(q))
        robot.set_joint_drive_targets(q, joints=robot.active_joints)

    # ------------------------------------------------------------------ obs / info / reward
    def _get_obs_extra(self, info: dict):
        obs = dict(
            left_tcp_pose=self.left.tcp.pose.raw_pose,
            right_tcp_pose=self.right.tcp_pose.raw_pose,
            force=self.force_meas.unsqueeze(1),
            tool_mode=torch.stack([self.controller.spindle_rpm / 1000.0,
                                   self.left.robot.get_qpos()[:, -2:].sum(1),
                                   (self.last_action[:, I_VACUUM] > 0).float()], dim=1),
        )
        if self._obs_mode in ("state", "state_dict"):
            obs.update(cabin_pose=self.cabin_link.pose.raw_pose, vacuum_pose=self.vacuum.pose.raw_pose)
        return obs

    def evaluate(self) -> dict:
        tr = self.tracker
        done = tr.workflow_done
        all_ok = tr.success.all(dim=1)
        info = dict(
            success=done & all_ok, fail=done & ~all_ok, workflow_done=done,
            stage=tr.stage.clone(), stage_done=tr.done.clone(), stage_success=tr.success.clone(),
            stage_category=tr.category.clone(), stage_flags=tr.flags.clone(), stage_signals=tr.raw.clone(),
            transition_done=tr.trans_done.clone(), transition_success=tr.trans_success.clone(),
            transition_reason=tr.trans_reason.clone(), prompted=tr.prompted.clone(),
            activity=self.activity.clone(), force=self.force_meas.clone(), feed=self.feed_meas.clone(),
            spindle_rpm=self.controller.spindle_rpm.clone(), support_force=self.support_force.clone(),
            vibration=self.vibration.clone(), dust_fraction=self.dust_fraction(),
            action_nonfinite=self.counters[:, 0].clone(), action_clipped=self.counters[:, 1].clone(),
        )
        for name, region in self.regions.items():
            st = self.cfg.stages[self.region_stage[name]]
            info[f"ra_points_{name}"] = region.ra_points().clone()
            info[f"coverage_{name}"] = region.coverage(st["min_dwell"])
        return info

    def compute_sparse_reward(self, obs, action, info):
        return info["success"].float()

    # ------------------------------------------------------------------ state (for replay)
    def _task_state(self) -> dict[str, torch.Tensor]:
        parts = {}
        for prefix, obj in (("tracker", self.tracker), ("ctrl", self.controller)):
            for k, v in obj.state_tensors().items():
                parts[f"{prefix}.{k}"] = v
        for name, region in self.regions.items():
            for k, v in region.state_tensors().items():
                parts[f"{name}.{k}"] = v
        for k in ("law_params", "force_meas", "feed_meas", "support_force", "vib_hist", "vibration", "excite_amp",
                  "sim_time", "counters", "acc", "timers", "ref_ready", "face_prev", "activity", "last_action"):
            parts[k] = getattr(self, k)
        return {k: v.reshape(self.num_envs, -1).float() for k, v in parts.items()}

    def get_state_dict(self):
        state = super().get_state_dict()
        state["task"] = {k: v.clone() for k, v in self._task_state().items()}
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor = None):
        state = dict(state)
        task = state.pop("task", None)
        super().set_state_dict(state, env_idx)
        self._sim_version += 1
        self._mount_at_rest = False
        if task is None:
            return
        task = {k: torch.as_tensor(np.asarray(v) if not isinstance(v, torch.Tensor) else v, device=self.device)
                for k, v in task.items()}
        if env_idx is not None:
            raise NotImplementedError("partial task-state restore is not supported; restore all envs")
        restored: dict[str, dict[str, torch.Tensor]] = {}
        for k, v in task.items():
            ref_full = self._lookup(k)
            v = v.reshape(ref_full.shape).to(ref_full.dtype)
            owner, _, attr = k.partition(".")
            if attr:
                restored.setdefault(owner, {})[attr] = v
            else:
                setattr(self, k, v.clone())
        for owner, tensors in restored.items():
            self._state_owner(owner).load_state_tensors(tensors)

    def _lookup(self, key: str) -> torch.Tensor:
        owner, _, attr = key.partition(".")
        return getattr(self._state_owner(owner), attr) if attr else getattr(self, key)

    def _state_owner(self, owner: str):
        """The object whose tensors are stored under ``owner.*`` in the task state."""
        return {"tracker": self.tracker, "ctrl": self.controller}.get(owner) or self.regions[owner]
