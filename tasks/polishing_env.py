"""Shared machinery of srdp-bench's dual-arm polishing tasks (``PolishingTaskEnv``, a ManiSkill ``BaseEnv``).

A task subclass supplies its scene (workpiece, regions, extra bodies), its geometry (where the disc
face is relative to the worked surface) and the stage kinds only it has; this module owns what
every task shares:

* here: configuration, episode resets (robots, mount, the true process on every surface region),
  the action interface (sanitising, the process controller, the env's own IK for both arms), the
  workpiece frame, the task hooks and what the env publishes (``task_spec``);
* ``tasks/process_measurements.py`` (``ProcessMeasurements``): what a control step measures:
  substep-averaged SAPIEN contact forces (``ContactMeter``), the normal polishing force with sensor
  noise, the feed from the disc face's displacement, the left arm's support force, the vibration
  of the compliant mount that polishing load excites, the process on every region, and the
  current stage's completion for the stage tracker;
* ``tasks/stage_kinds.py``: one stage object per row of the stage table (completion, quality
  checks and flags, entry states, each kind in its own class; the task's ``STAGE_CLASSES`` names them);
* ``tasks/entry_states.py`` (``EntryStates``): ``prompt_stage`` and ``skip_to_stage`` for the harness;
* ``tasks/env_outputs.py`` (``EnvOutputs``): the observation's task part, the flat state's layout,
  ``info`` and the task state saved in ``get_state_dict`` for replay.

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

One module, over 400 lines, because it is the ``BaseEnv`` subclass itself: ManiSkill's hooks
(configuration, episode init, stepping) in their fixed order, with the measurements, entry states
and outputs in the mixins named above.
"""

from __future__ import annotations

import dataclasses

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
from .entry_states import EntryStates
from .env_outputs import EnvOutputs
from .process_controller import ACTION_DIM, ProcessController, action_bounds, sanitize
from .process_measurements import ProcessMeasurements
from .process_sim import ProcessRates, RoughnessLaw, SurfaceRegion
from .rotations import matrix_to_quat, quat_to_matrix
from .stage_kinds import N_SHARED_ACC, N_SHARED_TIMERS, ProcessStage, StageKind
from .stage_tracker import StageTracker
from .task_config import TaskConfig, load_task_config
from .task_spec import TaskSpec

# Flags and raw signals the shared stage kinds report; tasks append their own.
SHARED_FLAGS = ("edge_cut", "contact_unstable", "support_unstable", "over_polished", "roughness_out_of_band",
                "under_covered")
SHARED_RAW = ("coverage", "ra_logerr_max", "ra_logerr_min", "depth_max", "edge_cut_steps", "force_cv",
              "contact_loss", "vibration_max", "support_force", "mean_force", "mean_feed")


class PolishingTaskEnv(ProcessMeasurements, EntryStates, EnvOutputs, BaseEnv):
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

    # ------------------------------------------------------------------ task hooks
    def _contact_pairs(self) -> dict[str, tuple]:
        """Hook: name -> (body, body) pairs to measure: the disc on the worked surfaces named ``head*``
        (their sum is the polishing contact) and the left arm on the workpiece named ``support_*``."""
        raise NotImplementedError

    def _locate(self, face_local: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Hook: for the disc face (N, 3) local, the height (N,) above the worked surface (m), that
        surface's outward normal (N, 3) local, and each region's coordinates of the face (for
        ``SurfaceRegion.edge_distance`` / ``patch_weights``)."""
        raise NotImplementedError

    def _task_update(self, a: torch.Tensor, forces: dict[str, torch.Tensor], activity: torch.Tensor) -> None:
        """Hook: measure the task's own stage kinds and set their columns of ``activity`` (N, S) in place."""

    def _object_poses(self) -> dict[str, torch.Tensor]:
        """Hook: task object poses (N, 7) for state observation modes."""
        return {}

    def _task_info(self, info: dict) -> None:
        """Hook: add the task's own info entries."""

    # ------------------------------------------------------------------ published
    @property
    def task_spec(self) -> TaskSpec:
        """What this env publishes of its task (:mod:`.task_spec`): action layout, stages with their
        limits as this env runs them (``stage_time_limit`` included), process presets, version."""
        spec = getattr(self, "_task_spec", None)
        if spec is None:
            spec = self._task_spec = TaskSpec.from_config(self.cfg.path.stem, self.cfg)
        return spec

    def compute_sparse_reward(self, obs, action, info):
        return info["success"].float()
