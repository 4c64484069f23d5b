"""Shared machinery of srdp-bench's dual-arm polishing tasks (``PolishingTaskEnv``, a ManiSkill ``BaseEnv``).

A task subclass supplies its scene (workpiece, regions, extra bodies), its geometry (where the disc
face is relative to the worked surface) and the stage kinds only it has; this module owns what
every task shares:

* the action interface (sanitising, the process controller, the env's own IK for both arms);
* measurements: substep-averaged SAPIEN contact forces (``ContactMeter``), the normal polishing force
  with sensor noise, the feed from the disc face's displacement, the left arm's support force, and
  the vibration of the compliant mount that polishing load excites;
* the true process on every surface region (``process_sim``) and the polishing accumulators;
* one stage object per row of the stage table (``tasks/stage_kinds.py``: completion, quality
  checks and flags, entry states, each kind in its own class; the task's ``STAGE_CLASSES`` names them);
* the stage tracker, info, observations, prompting entry states for process stages, and the task
  state saved in ``get_state_dict`` for replay.

Action: one flat Box (18,), the paper's a_t, applied at ``control_freq`` (20 Hz); bounds in the
task file's ``[action]`` section, indices in ``tasks/process_controller.py``:

    index  name                      unit  frame               meaning
    0:3    p_left.x, .y, .z          m     world               gripper-arm TCP position target
    3:6    p_right.x, .y, .z         m     world               spindle-arm TCP position target (disc-face point)
    6:9    r_left.x, .y, .z          rad   world               gripper-arm TCP orientation target (axis-angle)
    9:12   r_right.x, .y, .z         rad   world               spindle-arm TCP orientation target (axis-angle)
    12     omega                     rpm   -                   spindle speed command (lagged)
    13     v                         m/s   tool tangent plane  feed: speed limit across the tool axis in process mode
    14     F                         N     tool axis           normal force command (contact flange, process mode)
    15     u_spindle                 1     -                   spindle on when > 0
    16     u_grip                    1     -                   gripper closes when > 0
    17     u_vacuum                  1     -                   vacuum on when > 0

These are process commands, not joint targets. The process controller (rate limits, feed-limited
tangential motion, force through the contact flange plus an admittance correction, spindle lag,
tool-mode thresholds) and the env's own IK (``tasks/arm_ik.py``) turn them into joint targets for
the arms' ``pd_joint_pos`` controllers. That is the ``control_mode`` ManiSkill reports, and the
only one the env accepts, so recorded demonstrations cannot be converted to another control mode.
Process mode = spindle on and F >= 0.5 N. The demos CLI records this layout in its JSON
(``action_layout``, ``control_freq``, ``action_note``; ``srdp_bench.demos.action_layout``).

Frames: "local" = the workpiece link's frame (``self.workpiece_link``), world z up, m.
Hook order in a subclass file follows ManiSkill's task files: ``_load_scene`` (bodies, regions,
``mount``/``mount_joint``/``workpiece_link``), ``_place_objects``, ``_contact_pairs``, ``_locate``,
``_task_update``, ``_object_poses``; its stage kinds are in its ``*_stages`` module.
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import sapien
import torch
from gymnasium.utils import seeding
from gymnasium.vector.utils import batch_space
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SceneConfig, SimConfig

from .arm_ik import ArmIK
from .contact_meter import ContactMeter
from .process_controller import ACTION_DIM, I_VACUUM, ProcessController, action_bounds, sanitize
from .process_sim import ProcessRates, RoughnessLaw, SurfaceRegion
from .rotations import matrix_to_quat, quat_to_matrix
from .stage_kinds import LEFT_DOWN, N_SHARED_ACC, N_SHARED_TIMERS, ProcessStage, StageKind, frame_with_z
from .stage_tracker import StageTracker
from .task_config import TaskConfig, load_task_config
from .task_spec import TaskSpec

SPINDLE_ON_RPM = 500.0     # rpm above which the spindle counts as running
TOUCH_FORCE = 0.5          # N: measured force that counts as contact
SUPPORT_NEAR_PAD = 0.05    # m: left TCP this close to the pad top counts as supporting
ENTRY_IK_PASSES = 4
# Flags and raw signals the shared stage kinds report; tasks append their own.
SHARED_FLAGS = ("edge_cut", "contact_unstable", "support_unstable", "over_polished", "roughness_out_of_band",
                "under_covered")
SHARED_RAW = ("coverage", "ra_logerr_max", "ra_logerr_min", "depth_max", "edge_cut_steps", "force_cv",
              "contact_loss", "vibration_max", "support_force", "mean_force", "mean_feed")


class PolishingTaskEnv(BaseEnv):
    """Base of the polishing tasks; see the module docstring. Subclasses set ``task_file`` and the hooks."""

    SUPPORTED_ROBOTS = [("srdp_panda_gripper", "srdp_panda_spindle")]
    SUPPORTED_REWARD_MODES = ("sparse", "none")
    SUPPORTED_OBS_MODES = ("state", "state_dict", "none", "sensor_data", "rgb", "rgbd", "depth")
    task_file: str = ""
    TASK_FLAGS: tuple[str, ...] = ()
    TASK_RAW: tuple[str, ...] = ()
    N_ACC = N_SHARED_ACC
    N_TIMERS = N_SHARED_TIMERS
    #: stage kind -> the class that runs a stage of that kind (``tasks/stage_kinds.py``); a task names all of its kinds
    STAGE_CLASSES: dict[str, type[StageKind]] = {}
    TASK_STATE: tuple[str, ...] = ()   # extra tensor attributes saved in the task state
    WORKPIECE_POSE: str = ""   # key of the worked part's pose in the state observation (see state_layout)

    def __init__(self, *args, robot_uids=("srdp_panda_gripper", "srdp_panda_spindle"), task_file: str | None = None,
                 stage_time_limit: float | None = None, **kwargs):
        """``stage_time_limit``: one time limit (s) for every stage instead of the task data's, for runs
        that are not benchmark episodes (the process calibration's slow grid passes); None: the task's."""
        if not isinstance(robot_uids, tuple) or len(robot_uids) != 2:
            raise ValueError(f"robot_uids must be a tuple of two robot uids, got {robot_uids!r}")
        self.cfg: TaskConfig = load_task_config(task_file or self.task_file)
        if stage_time_limit is not None:
            if not stage_time_limit > 0:
                raise ValueError(f"stage_time_limit must be > 0 s, got {stage_time_limit!r}")
            self.cfg = dataclasses.replace(self.cfg, stages=tuple(
                dataclasses.replace(st, time_limit=float(stage_time_limit)) for st in self.cfg.stages))
        self.stage_names = self.cfg.stage_names
        missing = sorted({st.kind for st in self.cfg.stages} - set(self.STAGE_CLASSES))
        if missing:
            raise ValueError(f"{type(self).__name__} has no stage class for kind(s) {', '.join(missing)} of "
                             f"{self.cfg.path.name}; it runs: {', '.join(self.STAGE_CLASSES) or 'none'}")
        #: one object per stage of the table, in workflow order (see tasks/stage_kinds.py)
        self.stage_handlers: tuple[StageKind, ...] = tuple(self.STAGE_CLASSES[st.kind](self, st) for st in self.cfg.stages)
        flags = tuple(dict.fromkeys(SHARED_FLAGS + self.TASK_FLAGS))
        self.flag_names = ("out_of_order", "not_started", "timeout") + flags
        self._flags = flags
        self.raw_names = tuple(dict.fromkeys(SHARED_RAW + self.TASK_RAW))
        p = self.cfg["process"]
        self.law = RoughnessLaw.from_process(p)
        self.rates = ProcessRates(p["preston"], p["relax_depth"], p["dust_per_um"],
                                  self.cfg.sections.get("vacuum", {}).get("pickup_rate", 0.0))
        self._np_random_seeded = False
        # Rebuild the scene on every reset: PhysX keeps contact caches across teleports, so without
        # this an episode would depend on the one before it (pass 0 for faster, history-dependent resets).
        kwargs.setdefault("reconfiguration_freq", 1)
        kwargs.setdefault("control_mode", "pd_joint_pos")
        if kwargs["control_mode"] != "pd_joint_pos":
            raise ValueError(f"{type(self).__name__} runs its own process controller; control_mode must be 'pd_joint_pos'")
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

    def _camera(self, key: str, name: str, size: int, fov: float):
        from mani_skill.sensors.camera import CameraConfig
        from mani_skill.utils import sapien_utils
        cam = self.cfg["cameras"][key]
        return CameraConfig(name, sapien_utils.look_at(eye=cam["eye"], target=cam["target"]), size, size, fov, 0.01, 100)

    @property
    def _default_sensor_configs(self):
        return [self._camera("base", "base_camera", 128, np.pi / 2.5)]

    @property
    def _default_human_render_camera_configs(self):
        return self._camera("render", "render_camera", 512, 1.0)

    def _load_agent(self, options: dict):
        lay = self.cfg["layout"]
        super()._load_agent(options, [sapien.Pose(p=lay["left_base"]), sapien.Pose(p=lay["right_base"])])
        self.arm_ik = [ArmIK(agent, agent.ee_link_name, agent.arm_joint_names) for agent in self.agent.agents]
        self.right.flange_stiffness = self.cfg["tool"]["flange_stiffness"]

    def _add_regions(self) -> None:
        """Build ``self.regions`` (name -> SurfaceRegion) from every process stage (``build_region``), in
        workflow order, and the task state; the end of a task's ``_load_scene``."""
        self.regions: dict[str, SurfaceRegion] = {}
        self.region_stage: dict[str, int] = {}
        self._process_handlers = tuple(h for h in self.stage_handlers if isinstance(h, ProcessStage))
        for h in self._process_handlers:
            self.regions[h.st["region"]] = h.build_region()
            self.region_stage[h.st["region"]] = h.index
        self._alloc_task_state()

    def _alloc_task_state(self):
        N, S, d = self.num_envs, len(self.cfg.stages), self.device
        self.tracker = StageTracker(self.cfg.stages, self.cfg.failure_rules, self._flags, self.raw_names, N,
                                    self.cfg.dt, d)
        self.controller = ProcessController(self.cfg["tool"], N, self.cfg.dt, d)
        z = lambda *shape: torch.zeros(N, *shape, device=d)
        self.law_params = z(4)                     # per-env true (C, alpha, beta, gamma)
        self.force_meas = z()                      # N, last measured normal force
        self.feed_meas = z()                       # m/s, achieved tangential speed over the surface
        self.support_force = z()                   # N, left gripper on the workpiece
        self.holding = torch.zeros(N, dtype=torch.bool, device=d)      # gripper holds the pad this step
        self.press_mode = torch.zeros(N, dtype=torch.bool, device=d)   # gripper arm in joint-impedance press mode
        self.vib_hist = z(self.cfg["mount"]["vibration_window"])
        self.vibration = z()                       # m, workpiece vibration amplitude
        self.excite_amp = z()                      # m, mount base-excitation amplitude
        self.sim_time = z()                        # s
        self.counters = z(2)                       # nonfinite, clipped action entries
        self.acc = z(self.N_ACC)                   # per-stage accumulators (ACC_* slots)
        self.timers = z(self.N_TIMERS)             # per-stage timers (TIMER_* slots), s
        self.ref_ready = torch.zeros(N, dtype=torch.bool, device=d)
        self.face_prev = z(3)                      # m, disc face centre at the last step (local frame)
        self.activity = torch.zeros(N, S, dtype=torch.bool, device=d)
        self.last_action = z(ACTION_DIM)
        self._contacts = None
        self._sim_version = 0                      # bumped whenever the physics state changes
        self._frame_cache = None
        self._step_poses: dict | None = None       # poses read after this step's physics (see pose_of)
        self._arm_bases: list[torch.Tensor] | None = None
        self._mount_at_rest = False                # the mount drive target sent last is the rest (bias) target
        self._vib_lockin = self._lockin_rows(self.cfg["mount"]["vibration_window"], self.cfg["mount"]["excite_freq"],
                                             self.cfg.dt).to(d)
        self._stab_idx = next(s.index for s in self.cfg.stages if s.kind == "stabilise")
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

    def step(self, action):
        """As ``BaseEnv.step``; the poses read between this step's physics and its return are read once."""
        try:
            return super().step(action)
        finally:
            self._step_poses = None

    def pose_of(self, entity) -> Pose:
        """``entity.pose`` (a link, actor or articulation), read once per control step after its
        physics (the measurements, observation and evaluation of one step all see one physics state;
        a batched pose read costs ~60 us on a CPU env) and read directly outside that window."""
        cache = self._step_poses
        if cache is None:
            return entity.pose
        pose = cache.get(id(entity))
        if pose is None:
            pose = cache[id(entity)] = entity.pose
        return pose

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        rng = self._batched_episode_rng[env_idx]
        self._place_objects(env_idx, rng)
        self._reset_robots(env_idx, rng)
        self._reset_mount(env_idx)
        self._reset_process(env_idx, rng)

    def _place_objects(self, env_idx: torch.Tensor, rng) -> None:
        """Hook: put the task's bodies at their (randomised) episode start poses."""
        raise NotImplementedError

    def _reset_robots(self, env_idx, rng) -> None:
        n, lay, d = len(env_idx), self.cfg["layout"], self.device
        for agent in self.agent.agents:
            arm = torch.tensor(lay["ready_qpos"], device=d) + torch.as_tensor(
                rng.uniform(-lay["ready_qpos_noise"], lay["ready_qpos_noise"], size=(7,)), dtype=torch.float32,
                device=d).reshape(n, 7)
            rest = torch.as_tensor(agent.keyframes["rest"].qpos, dtype=torch.float32, device=d).repeat(n, 1)
            rest[:, :7] = arm
            agent.reset(rest)
        self._set_press_mode(torch.zeros(self.num_envs, dtype=torch.bool, device=d), force=True)

    def _set_press_mode(self, on: torch.Tensor, force: bool = False) -> None:
        """Gripper arm joint drives for the next step: the ``[press]`` joint impedance where ``on``
        (N,) (its TCP at the support pad), the stiff position gains elsewhere.

        A torque-controlled arm presses a support in impedance mode: soft enough that the press
        force changes by about a newton per millimetre of target error, damped enough that the
        contact still holds the workpiece against the mount's vibration. Changed only on a switch,
        or always with ``force`` (the joints' gains are unknown after a reset or a state restore).
        """
        if bool((on == self.press_mode).all()) and not force:
            return
        self.press_mode = on.clone()
        pr = self.cfg["press"]
        arm = self.left
        gains = ((pr["joint_stiffness"], pr["joint_damping"]) if bool(on.any())
                 else (arm.arm_stiffness, arm.arm_damping))
        for j, limit in zip(arm.robot.active_joints[:7], arm.arm_force_limit):
            j.set_drive_properties(gains[0], gains[1], limit)

    def _reset_mount(self, env_idx) -> None:
        m, n = self.cfg["mount"], len(env_idx)
        self.mount_joint.set_drive_properties(m["stiffness"], m["damping"])
        self.mount_joint.set_drive_target(torch.full((n,), self._mount_bias(), device=self.device)
                                          if self.num_envs > 1 else self._mount_bias())

    def _mount_bias(self) -> float:
        """Drive target (m) that compensates gravity on the mount spring."""
        m = self.cfg["mount"]
        return m["mass"] * 9.81 / m["stiffness"]

    def _reset_process(self, env_idx, rng) -> None:
        """True roughness law, fresh surfaces and cleared task buffers for ``env_idx``."""
        n, d, pr = len(env_idx), self.device, self.cfg["process"]
        law = torch.as_tensor(np.stack([
            np.exp(rng.normal(0.0, pr["perturb_logC"], size=())) * pr["C"],
            rng.normal(pr["alpha"], pr["perturb_exponent"], size=()),
            rng.normal(pr["beta"], pr["perturb_exponent"], size=()),
            rng.normal(pr["gamma"], pr["perturb_exponent"], size=())], axis=-1), dtype=torch.float32, device=d)
        self.law_params[env_idx] = law.reshape(n, 4)
        ra_mean = np.asarray(rng.uniform(pr["initial_ra"][0], pr["initial_ra"][1], size=())).reshape(n)
        seeds = np.asarray(rng.randint(0, 2**31 - 1, size=())).reshape(n)
        for k, h in enumerate(self._process_handlers):
            region = h.region
            ra0, noise = [], []
            for i in range(n):
                g = torch.Generator().manual_seed(int(seeds[i]) + 7919 * k)
                ra0.append(h.initial_ra(float(ra_mean[i]), g))
                noise.append(torch.exp(pr["cell_noise"] * torch.randn(region.num_cells, generator=g)))
                h.init_region_extra(env_idx[i], g)
            region.reset(env_idx, torch.stack(ra0).to(d), torch.stack(noise).to(d))
        self.tracker.reset(env_idx)
        for t in (self.force_meas, self.feed_meas, self.support_force, self.press_mode, self.vib_hist, self.vibration,
                  self.excite_amp, self.sim_time, self.counters, self.acc, self.timers, self.activity, self.last_action):
            t[env_idx] = 0
        for name in self.TASK_STATE:
            getattr(self, name)[env_idx] = 0
        self.ref_ready[env_idx] = False         # references start from the TCP poses at the first step
        self.controller.reset(env_idx)
        self._sim_version += 1
        self._mount_at_rest = True

    # ------------------------------------------------------------------ geometry helpers
    def workpiece_frame(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Workpiece rotation (N, 3, 3) and origin (N, 3) in world, cached until the physics state changes."""
        if self._frame_cache is None or self._frame_cache[0] != self._sim_version:
            pose = self.pose_of(self.workpiece_link)
            self._frame_cache = (self._sim_version, quat_to_matrix(pose.q), pose.p)
        return self._frame_cache[1], self._frame_cache[2]

    def to_local(self, p_world: torch.Tensor) -> torch.Tensor:
        """World points (N, 3) -> workpiece frame (N, 3)."""
        R, p = self.workpiece_frame()
        return ((p_world - p).unsqueeze(1) @ R).squeeze(1)

    def to_world(self, p_local: torch.Tensor, vec: bool = False) -> torch.Tensor:
        """Workpiece-frame points (N, 3) -> world; ``vec`` rotates only (directions)."""
        R, p = self.workpiece_frame()
        out = (R @ p_local.unsqueeze(-1)).squeeze(-1)
        return out if vec else out + p

    @property
    def left(self):
        return self.agent.agents[0]

    @property
    def right(self):
        return self.agent.agents[1]

    def disc_face(self) -> torch.Tensor:
        """World position (N, 3) of the (compressed) disc face centre."""
        tcp = self.pose_of(self.right.tcp)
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
        if a.ndim != 2 or a.shape[-1] != ACTION_DIM or a.shape[0] != self.num_envs:
            raise ValueError(f"action must have shape ({self.num_envs}, {ACTION_DIM}) or ({ACTION_DIM},) for "
                             f"{self.num_envs} env(s), got {tuple(a.shape)}")
        a, nonfinite, clipped = sanitize(a, self._act_lo, self._act_hi)
        self.counters[:, 0] += nonfinite
        self.counters[:, 1] += clipped
        self._init_refs()
        pos, rot, grip = self.controller.step(a, self.force_meas)
        self._apply_flange()
        self.last_action = a
        self.contacts.clear()
        super()._step_action(self._robot_actions(pos, rot, grip))
        self._step_poses = {}     # the physics of this step is done: read each pose once until it returns
        self._after_control(a)
        return a

    def _apply_flange(self, force: bool = False) -> None:
        """Spindle head drive after a controller step: the contact flange holding the commanded
        force in process mode, the passive spring otherwise (all envs share the mode on GPU);
        ``force`` re-applies the drive gains even without a mode switch."""
        self.right.set_head_drive(bool(self.controller.process_mode.any()), self.controller.head_target(), force)

    def _support_vector(self, forces: dict[str, torch.Tensor]) -> torch.Tensor:
        """(N, 3) N: the contact force on the gripper arm from the workpiece (the ``support_*`` pairs)."""
        return sum(f for k, f in forces.items() if k.startswith("support_"))

    def _init_refs(self):
        need = ~self.ref_ready
        if need.any():
            pos = torch.stack([self.left.tcp.pose.p, self.right.tcp_pose.p], 1)
            rot = torch.stack([quat_to_matrix(self.left.tcp.pose.q), quat_to_matrix(self.right.tcp_pose.q)], 1)
            idx = need.nonzero().squeeze(1)
            self.controller.start_references(idx, pos[idx], rot[idx])
            self.face_prev[idx] = self.to_local(self.disc_face())[idx]
            self.ref_ready[idx] = True

    def _robot_actions(self, pos, rot, grip) -> dict:
        out = {}
        quats = matrix_to_quat(rot)   # (N, 2, 4)
        if self._arm_bases is None:   # arm roots are fixed and unrotated (layout.*_base): read once
            self._arm_bases = [agent.robot.pose.p for agent in self.agent.agents_dict.values()]
        for i, (key, agent) in enumerate(self.agent.agents_dict.items()):
            base = self._arm_bases[i]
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
        target = self.excite_amp * torch.sin(phase) + self._mount_bias()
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
            self._contacts = ContactMeter(self.scene, self._contact_pairs(), self.device)
        return self._contacts

    @staticmethod
    def _lockin_rows(window: int, freq_hz: float, dt: float) -> torch.Tensor:
        """(window, 2) matrix taking a window of mount displacement samples (m, oldest first, one per
        control step ``dt`` s) to the least-squares sine and cosine amplitudes at ``freq_hz`` of the
        fit ``z = a + b k + c sin(w k dt) + d cos(w k dt)``; the vibration amplitude is ``|(c, d)|``.

        This is what a vibration monitor tuned to the excitation does (a band-pass or tracking filter
        on an accelerometer at the mount): a steady sinusoid of amplitude A reads A exactly, and the
        offset and drift terms absorb the slow sag and most of a one-step shift of it (a 1 mm step
        inside the 20-step window reads 0.04-0.12 mm depending on where it falls; the
        step-difference RMS this replaces read 0.21 mm wherever it fell).
        """
        k = torch.arange(window, dtype=torch.float64)
        ph = 2 * math.pi * freq_hz * dt * k
        X = torch.stack([torch.ones_like(k), k / window, torch.sin(ph), torch.cos(ph)], dim=1)
        return torch.linalg.pinv(X)[2:4].T.to(torch.float32)

    def _contact_pairs(self) -> dict[str, tuple]:
        """Hook: name -> (body, body) pairs to measure: the disc on the worked surfaces named ``head*``
        (their sum is the polishing contact) and the left arm on the workpiece named ``support_*``."""
        raise NotImplementedError

    def _locate(self, face_local: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Hook: for the disc face (N, 3) local, the height (N,) above the worked surface (m), that
        surface's outward normal (N, 3) local, and each region's coordinates of the face (for
        ``SurfaceRegion.edge_distance`` / ``patch_weights``)."""
        raise NotImplementedError

    def _after_control(self, a: torch.Tensor):
        cfg, dt = self.cfg, self.cfg.dt
        tool = cfg["tool"]
        N, d = self.num_envs, self.device
        # --- measurements
        face_l = self.to_local(self.disc_face())
        height, n_l, coords = self._locate(face_l)
        n_w = self.to_world(n_l, vec=True)
        forces = self.contacts.read()
        f_vec = sum(f for k, f in forces.items() if k.startswith("head"))
        g = torch.Generator(device="cpu").manual_seed(int(self._episode_seed[0]) * 100003 + int(self.elapsed_steps[0]))
        noise = torch.randn(N, generator=g).to(d) * tool["force_noise"]
        f_true = (f_vec * n_w).sum(-1).abs()
        self.force_meas = torch.where(f_true > 1e-3, (f_true + noise).clamp(min=0.0), torch.zeros_like(f_true))
        # feed = tangential displacement of the disc face over the step, in the local frame (the
        # instantaneous link velocity at the step's end under-reads the PD arm's stop-and-go motion)
        disp = face_l - self.face_prev
        tang = disp - (disp * n_l).sum(-1, keepdim=True) * n_l
        self.feed_meas = torch.linalg.norm(tang, dim=-1) / dt
        self.face_prev = face_l
        rpm = self.controller.spindle_rpm
        touching = (height < tool["contact_gap"]) & (self.force_meas > TOUCH_FORCE)
        spinning = rpm > SPINDLE_ON_RPM
        # left support on the pad
        self.support_force = torch.linalg.norm(self._support_vector(forces), dim=-1)
        near_pad = torch.linalg.norm(self.to_local(self.pose_of(self.left.tcp).p) - self._pad_top, dim=-1) < SUPPORT_NEAR_PAD
        self.holding = near_pad & (self.support_force > 1.0)
        self._set_press_mode(near_pad)
        # workpiece vibration amplitude (m) at the excitation frequency over the last window of mount
        # displacement (see _lockin_rows): the mount's sag stepping when the disc touches down or the
        # press force changes is a shift of its rest point, not vibration, and stays out of it
        z = self.mount.get_qpos()[:, 0]
        self.vib_hist = torch.cat([self.vib_hist[:, 1:], z.unsqueeze(1)], dim=1)
        self.vibration = torch.linalg.norm(self.vib_hist @ self._vib_lockin, dim=-1)
        # --- process on each region
        activity = torch.zeros(N, len(self.cfg.stages), dtype=torch.bool, device=d)
        activity[:, self._stab_idx] = self.holding
        law = self.law_params.unbind(1)
        polishing_any = torch.zeros(N, dtype=torch.bool, device=d)
        cur = self.tracker.stage
        for h in self._process_handlers:
            polishing = h.work(touching, spinning, coords[h.st["region"]], height, law, a)
            polishing_any |= polishing
            activity[:, h.index] = polishing
        self._task_update(a, forces, activity)
        self.activity = activity
        # --- completion of the current stage
        complete = self._completion(cur, dt)
        self.tracker.step(activity, complete, self._evaluate_stage)
        ended_now = self.tracker.stage != cur
        if ended_now.any():
            self.acc[ended_now] = 0
            self.timers[ended_now] = 0
        polish_load = torch.where(polishing_any, self.force_meas * (rpm / self.law.omega_ref), torch.zeros_like(rpm))
        self.excite_amp = cfg["mount"]["excite_gain"] * polish_load

    def _task_update(self, a: torch.Tensor, forces: dict[str, torch.Tensor], activity: torch.Tensor) -> None:
        """Hook: measure the task's own stage kinds and set their columns of ``activity`` (N, S) in place."""

    def _completion(self, cur: torch.Tensor, dt: float) -> torch.Tensor:
        """(N,) the current stage ``cur`` (N,) of each env is complete (its stage object's rule)."""
        complete = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        for h in self.stage_handlers:
            mine = cur == h.index
            if mine.any():
                complete |= mine & h.completion(mine, dt)
        return complete

    def _evaluate_stage(self, s: int, mask: torch.Tensor):
        """The tracker's evaluator: stage ``s``'s (success, flags, raw) from its stage object."""
        return self.stage_handlers[s].evaluate()

    # ------------------------------------------------------------------ harness hooks
    def prompt_stage(self, env_idx: torch.Tensor | None = None) -> None:
        """Advance ``env_idx`` (default all) to the entry state of their current stage.

        The paper prompts methods that cannot transition. Here the workflow already moved on when
        the previous stage ended, so the prompt marks the stage as reached by prompting, restarts
        its clock and accumulators, and moves the scene into the stage's entry configuration
        (CPU backend, one env): the stage object's ``enter`` (``tasks/stage_kinds.py``).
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
        self.stage_handlers[int(self.tracker.stage[0])].enter()
        self._sim_version += 1
        self.ref_ready[:] = False
        self._init_refs()

    def _press_pad(self) -> None:
        """Entry state that a successful stabilisation leaves: the closed gripper pressing the pad.

        The TCP is put ``entry_clearance`` above the pad top with its joint drives aimed
        ``entry_depth`` below it in press mode, then the physics settles for ``entry_settle_s``
        (no control step, no process) so the press force is in the stabilisation band when the
        policy takes over; ``support_force`` is measured over the last substeps."""
        pr = self.cfg["press"]
        top = self.to_world(self._pad_top.to(self.device))
        R = LEFT_DOWN.unsqueeze(0)
        self._teleport_tcp(0, top + torch.tensor([[0.0, 0.0, pr["entry_clearance"]]]), R, finger=0.0)
        arm, ik = self.left, self.arm_ik[0]
        target = Pose.create_from_pq(top - torch.tensor([[0.0, 0.0, pr["entry_depth"]]]) - arm.robot.pose.p,
                                     matrix_to_quat(R))
        q = arm.robot.get_qpos().clone()
        q[:, ik.arm_idx] = ik.solve(target)
        arm.robot.set_joint_drive_targets(q, joints=arm.robot.active_joints)
        self._set_press_mode(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))
        n = max(1, round(pr["entry_settle_s"] * self.cfg.sim_freq))
        for k in range(n):
            if k == n - 3:
                self.contacts.clear()
            self.scene.step()
            self.contacts.accumulate()
        self.support_force = torch.linalg.norm(self._support_vector(self.contacts.read()), dim=-1)
        self._sim_version += 1
        self._frame_cache = None

    def skip_to_stage(self, target: int, env_idx: torch.Tensor | None = None) -> None:
        """Jump ``env_idx`` (default all) over the stages before ``target`` without judging them
        (``info["skipped"]``) and build ``target``'s entry state as ``prompt_stage`` does; the
        harness uses this for the paper's simplified ablation workflows. ``target`` may be the
        number of stages (the rest of the workflow is skipped).

        The region of each jumped process stage is left as a passed stage leaves it
        (:meth:`~tasks.process_sim.SurfaceRegion.finish_as_passed`: worked, at the target Ra, a
        chamfer deburred and in band), so the observation's ``surface_finish`` reads it as done,
        as it would after that stage in the full workflow."""
        mask = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        mask[slice(None) if env_idx is None else env_idx] = True
        jumped = self.tracker.skip_to(mask, target)
        for h in self.stage_handlers:
            h.finish_skipped(jumped[:, h.index])
        self.acc[mask] = 0
        self.timers[mask] = 0
        if int(target) < len(self.cfg.stages):
            self.prompt_stage(env_idx)

    def _retract_point(self) -> torch.Tensor:
        """(1, 3) world point where the spindle arm waits out of the way (above its own base)."""
        return torch.tensor([self.cfg["layout"]["right_base"]]) + torch.tensor([[0.45, 0.0, 0.33]])

    def _retract_spindle(self) -> None:
        """Entry-state helper: the spindle arm's TCP at ``_retract_point``, tool axis down."""
        self._teleport_tcp(1, self._retract_point(), frame_with_z(torch.tensor([[0.0, 0.0, -1.0]])))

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
        """Task part of the observation (every mode; object poses in state modes only):

        * ``left_tcp_pose``, ``right_tcp_pose`` (N, 7): TCP poses, world [p m, q wxyz];
        * ``force`` (N, 1) N: normal polishing force of the spindle head, with sensor noise (the
          head's force sensor);
        * ``tool_mode`` (N, 3): spindle rpm / 1000 (tachometer), gripper opening m (finger
          encoders), vacuum on;
        * ``support_force`` (N, 1) N: magnitude of the contact force between the gripper arm and
          the workpiece (the pad press while stabilising), substep-averaged: what the arm's joint
          torque sensing gives;
        * ``surface_finish``: per worked region, (N, ``observation.finish_bins``) processed
          fraction of the region's cells per angular sector about its centre (cells with at least
          the stage's ``min_dwell`` s of disc contact): what a camera sees as the polished area.
          It says where the disc has worked, not how rough the surface is.
        """
        obs = dict(
            left_tcp_pose=self.pose_of(self.left.tcp).raw_pose,
            right_tcp_pose=self.pose_of(self.right.tcp).raw_pose,
            force=self.force_meas.unsqueeze(1),
            tool_mode=torch.stack([self.controller.spindle_rpm / 1000.0,
                                   self.left.robot.get_qpos()[:, -2:].sum(1),
                                   (self.last_action[:, I_VACUUM] > 0).float()], dim=1),
        )
        obs["support_force"] = self.support_force.unsqueeze(1)
        bins = self.cfg["observation"]["finish_bins"]
        obs["surface_finish"] = {name: region.finish_map(self.cfg.stages[self.region_stage[name]]["min_dwell"], bins)
                                 for name, region in self.regions.items()}
        if self._obs_mode in ("state", "state_dict"):
            obs.update(self._object_poses())
        return obs

    @property
    def task_spec(self) -> TaskSpec:
        """What this env publishes of its task (:mod:`.task_spec`): action layout, stages with their
        limits as this env runs them (``stage_time_limit`` included), process presets, version."""
        spec = getattr(self, "_task_spec", None)
        if spec is None:
            spec = self._task_spec = TaskSpec.from_config(self.cfg.path.stem, self.cfg)
        return spec

    def state_layout(self) -> dict[str, tuple[int, int]]:
        """Where each key of the observation lies in the flat ``state`` vector, as ``{"agent/<uid>/qpos":
        (start, stop), ..., "extra/left_tcp_pose": (start, stop), "extra/surface_finish/square": ...}``
        (ManiSkill flattens the state dict in insertion order). What policies may use to find, e.g.,
        the TCP positions in a flat observation; checked against the flat size."""
        obs = self._get_obs_state_dict(self.get_info())
        layout: dict[str, tuple[int, int]] = {}
        pos = 0

        def walk(d: dict, prefix: str) -> None:
            nonlocal pos
            for k, v in d.items():
                if isinstance(v, dict):
                    walk(v, f"{prefix}{k}/")
                    continue
                width = 1 if v.dim() == 1 else int(v.shape[-1])
                layout[prefix + k] = (pos, pos + width)
                pos += width

        walk(obs, "")
        total = int(self.single_observation_space.shape[-1]) if self._obs_mode == "state" else pos
        if pos != total:
            raise RuntimeError(f"state layout covers {pos} values, the flat state has {total}")
        return layout

    def workpiece_pose_key(self) -> str:
        """``state_layout`` key of the pose (p, q wxyz) of the part the process stages work on, published
        so that a policy can express targets and observations in the workpiece's frame."""
        return f"extra/{self.WORKPIECE_POSE}"

    def _object_poses(self) -> dict[str, torch.Tensor]:
        """Hook: task object poses (N, 7) for state observation modes."""
        return {}

    def evaluate(self) -> dict:
        tr = self.tracker
        done = tr.workflow_done
        all_ok = tr.success.all(dim=1)
        info = dict(
            success=done & all_ok, fail=done & ~all_ok, workflow_done=done,
            stage=tr.stage.clone(), stage_done=tr.done.clone(), stage_success=tr.success.clone(),
            stage_category=tr.category.clone(), stage_flags=tr.flags.clone(), stage_signals=tr.raw.clone(),
            transition_done=tr.trans_done.clone(), transition_success=tr.trans_success.clone(),
            transition_reason=tr.trans_reason.clone(), prompted=tr.prompted.clone(), skipped=tr.skipped.clone(),
            activity=self.activity.clone(), force=self.force_meas.clone(), feed=self.feed_meas.clone(),
            spindle_rpm=self.controller.spindle_rpm.clone(), support_force=self.support_force.clone(),
            vibration=self.vibration.clone(),
            action_nonfinite=self.counters[:, 0].clone(), action_clipped=self.counters[:, 1].clone(),
        )
        self._task_info(info)
        for name, region in self.regions.items():
            st = self.cfg.stages[self.region_stage[name]]
            info[f"ra_points_{name}"] = region.ra_points().clone()
            info[f"coverage_{name}"] = region.coverage(st["min_dwell"])
        return info

    def _task_info(self, info: dict) -> None:
        """Hook: add the task's own info entries."""

    def compute_sparse_reward(self, obs, action, info):
        return info["success"].float()

    # ------------------------------------------------------------------ state (for replay)
    _BUFFERS = ("law_params", "force_meas", "feed_meas", "support_force", "press_mode", "vib_hist", "vibration",
                "excite_amp", "sim_time", "counters", "acc", "timers", "ref_ready", "face_prev", "activity", "last_action")

    def _task_state(self) -> dict[str, torch.Tensor]:
        parts = {}
        for prefix, obj in (("tracker", self.tracker), ("ctrl", self.controller)):
            for k, v in obj.state_tensors().items():
                parts[f"{prefix}.{k}"] = v
        for name, region in self.regions.items():
            for k, v in region.state_tensors().items():
                parts[f"{name}.{k}"] = v
        for k in self._BUFFERS + self.TASK_STATE:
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
        self._set_press_mode(self.press_mode.clone(), force=True)   # drive gains follow the restored modes
        self._apply_flange(force=True)

    def _lookup(self, key: str) -> torch.Tensor:
        owner, _, attr = key.partition(".")
        return getattr(self._state_owner(owner), attr) if attr else getattr(self, key)

    def _state_owner(self, owner: str):
        """The object whose tensors are stored under ``owner.*`` in the task state."""
        return {"tracker": self.tracker, "ctrl": self.controller}.get(owner) or self.regions[owner]
