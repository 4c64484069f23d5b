"""InnerCavityFinishing-v1: dual-arm finishing inside the cavity of a spacecraft-cabin section.

Scene (world frame, z up, m): the two Panda arms of the coating task (left ``srdp_panda_gripper``,
right ``srdp_panda_spindle``). A cabin section (square block with a confined inner cavity, a
replaceable assembly boss in the cavity centre and a 30 deg chamfer along the inner rim;
``tasks/inner_scene.py``) starts on a loading stand. The workstation fixture beside it is a cradle
with corner locators on a compliant mount (prismatic along world z); polishing load excites the
mount near its natural frequency unless the left arm presses the section's support pad. Every
number lives in ``tasks/data/inner.toml``.

Stages (in order): cooperative_transportation, auxiliary_stabilisation, chamfer_refinement,
assembly_surface_polishing.
* Transport: the gripper holds the section's handle and the spindle's disc lifts the fork lug on
  the other side from below (the shaft slides into the lug's slot; the right arm carries the
  spindle, so this is how it takes its share of the load). Both carry the section to the
  fixture. Complete when the section rests on the cradle, released by both arms, for
  ``hold_time``; successful when its pose in the cradle frame is within the fixture's tolerances
  (else ``transport_deviation``, category OTH).
* Stabilisation: the left arm presses the pad with a force in band.
* Chamfer refinement: the spindle follows the four bevels; cells along the rim carry burrs that
  removal takes off before it widens the chamfer (``process_sim.ChamferRegion``). Success: burrs
  removed, chamfer width in band and uniform at the 10 locations, roughness in band, contact and
  support stable, no wall collision.
* Assembly-surface polishing: a raster over the boss top, which starts with milling marks.
Any spindle-arm link (disc, spindle body, wrist) touching the cavity walls in a process stage with
more than ``tool.collision_force`` for two steps or more is a ``wall_collision`` (OTH).

Action: the coating task's flat Box (18,) (``tasks/process_controller.py``):
    [p_left(3), p_right(3), r_left(3), r_right(3), omega rpm, v m/s, F N, u_spindle, u_grip, u_vacuum]
(u_vacuum has no effect here). Observation (state modes): both arms' qpos/qvel, both TCP poses,
the measured normal contact force, the tool mode, ``support_force`` and ``surface_finish`` (the
chamfer's and the boss's processed fraction per sector; see ``PolishingTaskEnv._get_obs_extra``),
the section pose and the fixture cradle pose. No stage label and no roughness. The pad press and
the spindle head work as in the coating task (joint-impedance press, active contact flange).
Info: as the coating task (stage results, process signals,
``ra_points_chamfer`` / ``ra_points_boss`` um, ``coverage_*``), plus ``chamfer_width_mm`` (N, 10)
at the measurement locations, ``burr_max`` um, ``wall_contact`` (this step), ``wall_collision_steps``
(episode), ``transport_error`` m and ``transport_yaw_error`` rad of the section against the fixture.
Randomised per episode: section x/y/yaw on the stand, initial roughness and milling-mark phase,
burr heights and initial chamfer width, the true law's C and exponents, per-cell noise.
"""

from __future__ import annotations


import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

from . import inner_scene
from .inner_stages import ACC_WALL, BossStage, CavityStabiliseStage, ChamferStage, TransportStage
from .polishing_env import PolishingTaskEnv
from .process_sim import RimChamferGeometry
from .rotations import quat_to_matrix
from .stage_kinds import N_SHARED_ACC, N_SHARED_TIMERS
from .task_config import load_task_config

TASK_FILE = "inner"
_CFG = load_task_config(TASK_FILE)
TASK_FLAGS = ("wall_collision", "transport_deviation", "burr_retained", "chamfer_insufficient", "non_uniform")
TASK_RAW = ("transport_error", "transport_yaw_error", "transport_tilt", "burr_max", "chamfer_width_min",
            "chamfer_width_max", "chamfer_width_std", "wall_collision_steps")
CHAMFER_SELECT = 0.02          # m: disc face this close to a bevel centre line is located on the bevel
WALL_LINKS = ("polish_head", "spindle_body", "panda_link7", "panda_link6")


@register_env("InnerCavityFinishing-v1", max_episode_steps=_CFG.max_episode_steps)
class InnerCavityFinishingEnv(PolishingTaskEnv):
    """Inner-cavity finishing (see module docstring). kwargs as ``BaseEnv``; ``task_file`` picks the data."""

    task_file = TASK_FILE
    task_name = TASK_FILE
    TASK_FLAGS = TASK_FLAGS
    TASK_RAW = TASK_RAW
    WORKPIECE_POSE = "section_pose"
    N_ACC = N_SHARED_ACC + 1           # + inner_stages.ACC_WALL
    N_TIMERS = N_SHARED_TIMERS + 1     # + inner_stages.TIMER_REST
    STAGE_CLASSES = {"transport": TransportStage, "stabilise": CavityStabiliseStage, "chamfer": ChamferStage,
                     "polish": BossStage}
    TASK_STATE = ("wall_steps", "wall_now")

    # ------------------------------------------------------------------ scene
    def _load_scene(self, options: dict):
        cfg, lay, sec, fix = self.cfg, self.cfg["layout"], self.cfg["section"], self.cfg["fixture"]
        ground = self.scene.create_actor_builder()
        ground.add_plane_collision(sapien.Pose(p=[0, 0, 0], q=[0.7071068, 0, -0.7071068, 0]))
        ground.initial_pose = sapien.Pose()
        self.ground = ground.build_static(name="ground")
        self.stand = inner_scene.build_stand(self.scene, lay["stand_pos"], lay["stand_height"], lay["stand_half"])
        self.fixture = inner_scene.build_fixture(self.scene, fix, sec, lay["fixture_pos"], lay["stand_height"],
                                                 cfg["mount"]["mass"])
        self.cradle = self.fixture.links_map["fixture_cradle"]
        self.mount, self.mount_joint = self.fixture, self.fixture.active_joints_map["fixture_mount_joint"]
        self.section = inner_scene.build_section(self.scene, sec)
        links = self.section.links_map
        self.section_body, self.chamfer_link, self.boss_link = (links["section_body"], links["section_chamfer"],
                                                                links["section_boss"])
        self.workpiece_link = self.section_body
        ch = self._chamfer_stage()
        self.chamfer_geom = RimChamferGeometry(sec["opening_half"], sec["bevel_run"], sec["bevel_drop"], sec["wall_top"],
                                               ch["cell_span"],
                                               tuple(ch["points_per_edge"]), ch["point_spread"])
        self._add_regions()
        N, d = self.num_envs, self.device
        self._pad_top = torch.tensor([[*sec["pad_center"], sec["pad_top"]]], device=d)   # local (1, 3)
        self.wall_steps = torch.zeros(N, device=d)     # episode count of steps with a wall collision
        self.wall_now = torch.zeros(N, device=d)       # 1 where this step had one
        self._transport_idx = next(s.index for s in cfg.stages if s.kind == "transport")
        self._weight = sec["mass"] * 9.81

    def _chamfer_stage(self):
        return next(s for s in self.cfg.stages if s.kind == "chamfer")

    def _place_objects(self, env_idx: torch.Tensor, rng) -> None:
        n, lay, d = len(env_idx), self.cfg["layout"], self.device
        xy = torch.as_tensor(rng.uniform(-lay["section_pose_noise_xy"], lay["section_pose_noise_xy"], size=(2,)),
                             dtype=torch.float32, device=d).reshape(n, 2)
        yaw = torch.as_tensor(rng.uniform(-lay["section_yaw_noise"], lay["section_yaw_noise"], size=(1,)),
                              dtype=torch.float32, device=d).reshape(n)
        p = torch.tensor([*lay["stand_pos"], lay["stand_height"] + 0.0005], device=d).repeat(n, 1)
        p[:, :2] += xy
        q = torch.stack([torch.cos(yaw / 2), torch.zeros_like(yaw), torch.zeros_like(yaw), torch.sin(yaw / 2)], 1)
        self.section.set_root_pose(Pose.create_from_pq(p, q))
        self.section.set_root_linear_velocity(torch.zeros(n, 3, device=d))
        self.section.set_root_angular_velocity(torch.zeros(n, 3, device=d))
        self.fixture.set_qpos(torch.zeros(n, 1, device=d))
        self.fixture.set_qvel(torch.zeros(n, 1, device=d))

    # ------------------------------------------------------------------ geometry
    def _contact_pairs(self) -> dict[str, tuple]:
        left, right = self.left, self.right
        links = right.robot.links_map
        pairs = {
            "head_boss": (right.head_link, self.boss_link),
            "head_chamfer": (right.head_link, self.chamfer_link),
            "support_finger1": (left.finger1_link, self.section_body),
            "support_finger2": (left.finger2_link, self.section_body),
            "support_hand": (left.robot.links_map["panda_hand"], self.section_body),
            "section_cradle": (self.section_body, self.cradle),
        }
        for name in WALL_LINKS:
            pairs[f"wall_{name}"] = (links[name], self.section_body)
        return pairs

    def _locate(self, face_local):
        sec = self.cfg["section"]
        g = self.chamfer_geom
        on_bevel = g.edge_distance(face_local) < CHAMFER_SELECT
        k = g.nearest_edge(face_local)
        n_bevel = g.normals.to(face_local.device)[k]
        c_bevel = g.centers.to(face_local.device)[k]
        h_bevel = ((face_local - c_bevel) * n_bevel).sum(-1)
        n_up = torch.zeros_like(face_local)
        n_up[:, 2] = 1.0
        h_boss = face_local[:, 2] - sec["boss_top"]
        height = torch.where(on_bevel, h_bevel, h_boss)
        normal = torch.where(on_bevel.unsqueeze(1), n_bevel, n_up)
        return height, normal, {"chamfer": face_local, "boss": face_local[:, :2]}

    # ------------------------------------------------------------------ task measurements
    def _task_update(self, a, forces, activity):
        st = self._transport_stage()
        lay = self.cfg["layout"]
        wall = sum(torch.linalg.norm(f, dim=-1) for k, f in forces.items() if k.startswith("wall_"))
        self._lug_contact = wall   # during transport the disc lifts the lug: contact is expected there
        cur = self.tracker.stage.clamp(max=len(self.cfg.stages) - 1)
        hit = (wall > self.cfg["tool"]["collision_force"]) & self.tracker.is_polish[cur] & ~self.tracker.workflow_done
        self.wall_now = hit.float()
        self.wall_steps = self.wall_steps + self.wall_now
        self.acc[:, ACC_WALL] += self.wall_now
        bottom = self.pose_of(self.section_body).p[:, 2]
        self.section_resting = torch.linalg.norm(forces["section_cradle"], dim=-1) >= st["rest_force"] * self._weight
        lifted = (bottom > lay["stand_height"] + st["lift_clearance"]) & ~self.section_resting
        self.section_released = (self.support_force < 1.0) & (wall < 0.5)
        activity[:, self._transport_idx] = lifted

    def _transport_stage(self):
        return self.cfg.stages[self._transport_idx]

    # ------------------------------------------------------------------ the fixture
    def fixture_target(self) -> Pose:
        """World pose (N) of the section's bottom centre when placed exactly on the fixture."""
        cp = self.cradle.pose
        top = torch.tensor([0.0, 0.0, self.cfg["layout"]["stand_height"]], device=self.device)
        return Pose.create_from_pq(cp.p + (quat_to_matrix(cp.q) @ top.unsqueeze(-1)).squeeze(-1), cp.q)

    def transport_error(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Section pose against the fixture: centre offset (N,) m, yaw (N,) rad and tilt (N,) rad."""
        cp, sp = self.pose_of(self.cradle), self.pose_of(self.section_body)
        Rc, Rs = quat_to_matrix(cp.q), quat_to_matrix(sp.q)
        rel_p = ((sp.p - cp.p).unsqueeze(1) @ Rc).squeeze(1)
        rel_R = Rc.transpose(1, 2) @ Rs
        yaw = torch.atan2(rel_R[:, 1, 0], rel_R[:, 0, 0]).abs()
        tilt = torch.acos(rel_R[:, 2, 2].clamp(-1.0, 1.0))
        return torch.linalg.norm(rel_p[:, :2], dim=-1), yaw, tilt

    def within_fixture_tolerance(self) -> torch.Tensor:
        """(N,) the section's pose on the fixture is within the fixture's tolerances."""
        fix = self.cfg["fixture"]
        err, yaw, tilt = self.transport_error()
        return (err <= fix["pose_tolerance"]) & (yaw <= fix["yaw_tolerance"]) & (tilt <= fix["tilt_tolerance"])

    def place_on_fixture(self) -> None:
        """The section at rest at its nominal pose on the fixture (what a successful transport leaves)."""
        self.section.set_root_pose(self.fixture_target())
        self.section.set_root_linear_velocity(torch.zeros(1, 3))
        self.section.set_root_angular_velocity(torch.zeros(1, 3))
        self._sim_version += 1

    # ------------------------------------------------------------------ obs / info
    def _object_poses(self):
        return dict(section_pose=self.pose_of(self.section_body).raw_pose, fixture_pose=self.pose_of(self.cradle).raw_pose)

    def _task_info(self, info: dict) -> None:
        chamfer = self.regions["chamfer"]
        err, yaw, _ = self.transport_error()
        info.update(chamfer_width_mm=chamfer.width_points().clone(), burr_max=chamfer.burr().max(1).values,
                    wall_contact=self.wall_now.bool(), wall_collision_steps=self.wall_steps.clone(),
                    transport_error=err, transport_yaw_error=yaw)
